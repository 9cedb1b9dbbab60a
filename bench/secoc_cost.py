"""Benchmark: what SecOC costs per frame, beside the E2E CRC timed in the same run. ONE JSON line.

Per VCAS_BRAKE_REQUEST frame, each measured over ``--frames`` frames, best of ``--repeats``
rounds (the least disturbed one on a shared machine), in microseconds:

e2e_us       baseline: encode the request's signals and apply E2E Profile 2 (CRC + counter),
             what every frame costs without SecOC.
mac_us       CMAC-AES-128 of the 16-byte authenticator input alone (``cryptography``).
tx_us        the gateway's SecOC work for one frame: next freshness value (memory store), MAC,
             authenticator frame encoded (:meth:`dbc.secoc_link.SecOCTransmitter.frames`).
rx_us        the ECU's work for one frame: hold the data frame, decode the authenticator,
             rebuild the full freshness value, verify the MAC, record it
             (:meth:`dbc.secoc_link.SecOCReceiver.receive`).
secoc_us     tx_us + rx_us: the MAC + freshness cost per frame, both ends (target <= 50 us).
forged_rx_us the receiver's cost for one forged frame (MAC fails, then classified): what a
             flood of forgeries costs the ECU per frame.
fsync_ms     one reservation write of the persisted store (temporary file, fsync, rename, fsync
             of the directory) in ``--store-dir``: once per ``TX_BLOCK`` frames for a sender,
             once per ``RX_BLOCK`` for a receiver, done by a background thread.
persisted_next_tx_us  next freshness value from a persisted store over 3 blocks, background
             writes included: what the send path really waits.

    python bench/secoc_cost.py
    python bench/secoc_cost.py --frames 20000 --store-dir /var/lib/vcas
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._machine import cpu_model  # noqa: E402
from dbc import load_database  # noqa: E402
from dbc.e2e import protect  # noqa: E402
from dbc.freshness import RX_BLOCK, TX_BLOCK, FreshnessManager  # noqa: E402
from dbc.secoc import KeyRing, SecOCKey, authenticator_input, cmac_aes128  # noqa: E402
from dbc.secoc_link import SecOCReceiver, SecOCTransmitter  # noqa: E402

NAME = "VCAS_BRAKE_REQUEST"
#: TEST ONLY: a fixed bench key (the bench sends nothing to a vehicle).
TEST_ONLY_KEY = bytes(range(16))


def _best(fn, n: int, repeats: int) -> float:
    """Best mean time per call of ``fn(i)`` over ``repeats`` rounds of ``n`` calls, in us."""
    best = float("inf")
    for r in range(repeats):
        t0 = time.perf_counter()
        for i in range(r * n, (r + 1) * n):
            fn(i)
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000, help="frames per round (default 5000)")
    ap.add_argument("--repeats", type=int, default=5, help="rounds; the best is reported (default 5)")
    ap.add_argument("--store-dir", default=None,
                    help="directory for the fsync measurement (default: a temporary directory)")
    args = ap.parse_args(argv)
    if args.frames < 100 or args.repeats < 1:
        print("secoc_cost: error: --frames must be >= 100 and --repeats >= 1", file=sys.stderr)
        return 2
    n, reps = args.frames, args.repeats
    db = load_database()
    req = db.get_message_by_name(NAME)
    ring = KeyRing(SecOCKey(1, TEST_ONLY_KEY))
    values = {s.name: 0 for s in req.signals}
    values.update(REQUEST_MODE="FULL", TARGET_DECEL=6.0)

    def e2e(i):
        return protect(req, req.encode(values, strict=False), i)

    payloads = [e2e(i) for i in range(16)]

    def mac(i):
        return cmac_aes128(TEST_ONLY_KEY, authenticator_input(0x1100, payloads[i % 16], i, 48))

    tx = SecOCTransmitter(db, ring, FreshnessManager(), (NAME,), sync_period_s=1e12)
    tx.frames(NAME, payloads[0], 0.0)  # the one-off sync pair, outside the timing

    def send(i):
        return tx.frames(NAME, payloads[i % 16], 0.0)

    # the receiver's input: genuine frames made up front, fed one data + authenticator at a time
    tx2 = SecOCTransmitter(db, ring, FreshnessManager(), (NAME,), sync_period_s=1e12)
    pairs = [tx2.frames(NAME, payloads[0], 0.0)]
    pairs += [tx2.frames(NAME, payloads[i % 16], 0.0) for i in range(n * reps)]

    class F:  # a firmware_sim Frame's shape, without importing the simulator
        __slots__ = ("can_id", "data", "is_extended", "is_remote", "timestamp_s")

        def __init__(self, can_id, data):
            self.can_id, self.data = can_id, data
            self.is_extended = self.is_remote = False
            self.timestamp_s = None

    frames = [[F(i, d) for i, d in p] for p in pairs]
    rx = SecOCReceiver(db, ring, FreshnessManager(), (NAME,), wall_clock=lambda: 0.0)
    rx.receive(0.0, frames[0])

    def receive(i):
        return rx.receive(0.0, frames[i + 1])

    forged = [[f[0], F(f[1].can_id, bytes(f[1].data[:2]) + bytes(6))] for f in frames[1:]]

    def receive_forged(i):
        return rx.receive(0.0, forged[i % len(forged)])

    e2e_us = _best(e2e, n, reps)
    mac_us = _best(mac, n, reps)
    tx_us = _best(send, n, reps)
    rx_us = _best(receive, n, reps)
    assert rx.counts["accepted"] == n * reps + 1, rx.counts  # every genuine frame verified
    forged_us = _best(receive_forged, n // 5, reps)
    assert rx.counts["forged"] > 0

    with tempfile.TemporaryDirectory(dir=args.store_dir) as d:
        fvm = FreshnessManager(Path(d) / "fv.json")
        fvm.next_tx(NAME, 2 ** 48 - 1)
        k = 50
        t0 = time.perf_counter()
        for i in range(k):
            fvm._flush()  # one reservation write, as the background writer does it
        fsync_ms = (time.perf_counter() - t0) / k * 1e3
        # the send path with a persisted store: the writes happen behind it
        t0 = time.perf_counter()
        for i in range(3 * TX_BLOCK):
            fvm.next_tx(NAME, 2 ** 48 - 1)
        persisted_next_us = (time.perf_counter() - t0) / (3 * TX_BLOCK) * 1e6
        fvm.close()

    out = {
        "bench": "secoc_cost", "frames": n, "repeats": reps,
        "e2e_us": round(e2e_us, 2), "mac_us": round(mac_us, 2), "tx_us": round(tx_us, 2),
        "rx_us": round(rx_us, 2), "secoc_us": round(tx_us + rx_us, 2),
        "secoc_over_e2e": round((tx_us + rx_us) / e2e_us, 2), "target_us": 50,
        "forged_rx_us": round(forged_us, 2), "fsync_ms": round(fsync_ms, 3),
        "persisted_next_tx_us": round(persisted_next_us, 2),
        "tx_block": TX_BLOCK, "rx_block": RX_BLOCK,
        "loadavg_1min": round(os.getloadavg()[0], 2),
        "cryptography": __import__("cryptography").__version__,
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {os.cpu_count()} cpu {cpu_model()}",
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
