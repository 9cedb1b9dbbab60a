"""Benchmark: brake-request latency and cyclic jitter of the CAN requester. Prints ONE JSON line.

latency  time from ``BrakeRequester.set_command(<new REQUEST_MODE>)`` being called to a second bus
         (another node on the same channel) having received the frame with that mode. Measured
         with ``time.perf_counter`` in the calling thread, which then blocks on the second bus, so
         it includes set_command itself (encode + E2E protect + bus.send) and the receive path.
         With ``--secoc`` ([can] secoc = true, a key made for the run) it ends when the
         request's authenticator frame has arrived too: the decision -> usable-by-the-ECU time.
cycle    deviation of the intervals between consecutive *cyclic* VCAS_BRAKE_REQUEST frames from
         the configured period (10 ms), from the frames' timestamps (socketcan: kernel receive
         time; virtual: send time). The immediate frames (first frame of each new mode) are left
         out; they do not move the cyclic grid.

Each sample waits a random 0..20 ms first, so mode changes land at random phases of the cycle.

raw      ``raw_p50_ms``/``raw_p99_ms``: the same measurement for a ready-made frame sent with a
         plain ``bus.send`` from a third bus, interleaved with the samples above (so under the
         same load, with the requester's threads running). The difference to ``p99_ms`` is what
         the requester adds; ``set_command_p99_ms`` is the call alone.

baseline ``sleep_p99_ms``: the p99 overshoot of a plain ``time.sleep(period)`` on this machine,
         measured before the run. No thread-based 10 ms scheduler in Python can be steadier than
         that, so it tells the machine's share of ``cycle_p99_ms`` from the requester's.

    python bench/can_latency.py --interface virtual --samples 1000
    python bench/can_latency.py -i socketcan -c vcan0
    python bench/can_latency.py -i socketcan -c vcan0 --secoc
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from actuation.bus import open_bus  # noqa: E402
from actuation.can_requester import BrakeRequester, CanConfig  # noqa: E402
from actuation.command import BrakeCommand, BrakeReason, RequestMode  # noqa: E402
from dbc import load_database  # noqa: E402

MODES = (RequestMode.WARN, RequestMode.PREFILL, RequestMode.PARTIAL, RequestMode.FULL, RequestMode.NONE)


def command(mode: RequestMode) -> BrakeCommand:
    if mode is RequestMode.NONE:
        return BrakeCommand.release(BrakeReason.NONE)
    return BrakeCommand(mode, 2.0 * int(mode), 25.0 * int(mode), 0.2 * int(mode), 1.0, BrakeReason.TTC, 0.0)


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    if not s:
        return float("nan")
    k = (len(s) - 1) * q / 100.0
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-i", "--interface", default="virtual", help="virtual | socketcan | ...")
    ap.add_argument("-c", "--channel", default=None, help="default: vcan0 for socketcan, a private name for virtual")
    ap.add_argument("--samples", type=int, default=1000, help="latency samples and cyclic intervals (default 1000; the README numbers use >= 1000, fewer make p99 meaningless)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="CanConfig.rt_priority: SCHED_FIFO priority of the cyclic threads (0: off)")
    ap.add_argument("--baseline-samples", type=int, default=300,
                    help="plain time.sleep(period) calls measured first (0: skip)")
    ap.add_argument("--secoc", action="store_true",
                    help="[can] secoc = true with a key made for this run: latency then ends "
                         "when the request's authenticator frame has arrived")
    args = ap.parse_args(argv)
    if args.samples < 1:
        print("can_latency: error: --samples must be >= 1", file=sys.stderr)
        return 2
    channel = args.channel or ("vcan0" if args.interface == "socketcan" else f"bench-{os.getpid()}")
    db = load_database()
    req_msg = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    req_id = req_msg.frame_id
    mode_sig = req_msg.get_signal_by_name("REQUEST_MODE")
    rng = random.Random(args.seed)
    key_dir = None
    auth_id = None
    secoc_kw = {}
    if args.secoc:
        import tempfile

        from dbc.secoc import KeyRing, secoc_layouts, write_key_file

        key_dir = tempfile.TemporaryDirectory(prefix="vcas-bench-key-")
        key_file = Path(key_dir.name) / "gateway.key"
        write_key_file(key_file, KeyRing.single(os.urandom(16)))  # this run only
        secoc_kw = {"secoc": True, "secoc_key_file": str(key_file)}
        auth_id = secoc_layouts(db)["VCAS_BRAKE_REQUEST"].auth_frame_id
    config = CanConfig(interface=args.interface, channel=channel, rt_priority=args.rt_priority,
                       **secoc_kw)
    load_1min = os.getloadavg()[0]

    sleep_over = []
    for _ in range(max(0, args.baseline_samples)):
        t = time.perf_counter()
        time.sleep(config.request_period_s)
        sleep_over.append((time.perf_counter() - t - config.request_period_s) * 1e3)

    # the raw baseline's probe frame: the highest 11-bit id the DBC does not use
    used = {m.frame_id for m in db.messages}
    probe_id = next(i for i in range(0x7FF, 0, -1) if i not in used)
    try:
        tx = open_bus(args.interface, channel, config.bitrate_bps)
        probe_bus = open_bus(args.interface, channel, config.bitrate_bps)
        rx = open_bus(args.interface, channel, config.bitrate_bps,
                      can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                   for i in (req_id, probe_id, auth_id) if i is not None])
    except Exception as exc:  # noqa: BLE001 - one line for the user
        print(f"can_latency: error: {exc}", file=sys.stderr)
        return 1

    def mode_of(msg: can.Message) -> int:
        # decode by name through cantools would cost more than the frame; read the one signal
        return int(req_msg.decode(bytes(msg.data), decode_choices=False)[mode_sig.name])

    latencies: list[float] = []
    calls: list[float] = []  # how long set_command itself took
    raw: list[float] = []  # plain bus.send of a ready frame on a third bus -> rx.recv
    probe = can.Message(arbitration_id=probe_id, is_extended_id=False, data=bytes(8))
    stamps: list[tuple[float, bool]] = []  # (timestamp, is_immediate)
    requester = BrakeRequester(tx, config, db=db)
    current = RequestMode.NONE
    try:
        requester.start()
        time.sleep(0.05)
        last_mode = None

        def take(msg: can.Message) -> int:
            nonlocal last_mode
            if msg.arbitration_id in (probe_id, auth_id):
                return -1
            m = mode_of(msg)
            stamps.append((msg.timestamp, last_mode is not None and m != last_mode))
            last_mode = m
            return m

        while (m := rx.recv(0)) is not None:
            take(m)
        def idle(max_s: float) -> None:
            deadline = time.perf_counter() + rng.uniform(0.0, max_s)
            while (left := deadline - time.perf_counter()) > 0:
                m = rx.recv(left)
                if m is not None:
                    take(m)
            while (m := rx.recv(0)) is not None:
                take(m)

        for i in range(args.samples):
            # the same path without the requester: what the bus and this machine cost
            idle(0.010)
            t0 = time.perf_counter()
            probe_bus.send(probe)
            while True:
                m = rx.recv(0.5)
                if m is None:
                    raise RuntimeError("probe frame not received within 0.5 s")
                if m.arbitration_id == probe_id:
                    raw.append(time.perf_counter() - t0)
                    break
                take(m)
            idle(0.020)
            current = MODES[(MODES.index(current) + 1) % len(MODES)]
            t0 = time.perf_counter()
            requester.set_command(command(current))
            calls.append(time.perf_counter() - t0)
            while True:
                m = rx.recv(0.5)
                if m is None:
                    raise RuntimeError(f"no frame with mode {current.name} within 0.5 s")
                if take(m) == int(current):
                    while auth_id is not None:  # SecOC: usable once its authenticator is in
                        m = rx.recv(0.5)
                        if m is None:
                            raise RuntimeError("no authenticator frame within 0.5 s")
                        if m.arbitration_id == auth_id:
                            break
                        take(m)
                    latencies.append(time.perf_counter() - t0)
                    break
        # keep collecting cyclic frames until there are enough intervals
        while sum(1 for _, imm in stamps if not imm) <= args.samples:
            m = rx.recv(0.5)
            if m is None:
                raise RuntimeError("cyclic frames stopped")
            take(m)
        stats = requester.stats
    except RuntimeError as exc:
        print(f"can_latency: error: {exc}", file=sys.stderr)
        return 1
    finally:
        requester.stop()
        tx.shutdown()
        probe_bus.shutdown()
        rx.shutdown()
        if key_dir is not None:
            key_dir.cleanup()

    cyclic = [t for t, imm in stamps if not imm]
    period = config.request_period_s
    dev = [abs((b - a) - period) for a, b in zip(cyclic, cyclic[1:])]
    ms = [x * 1e3 for x in latencies]
    out = {
        "bench": "can_latency",
        "interface": args.interface,
        "channel": channel,
        "samples": len(ms),
        "p50_ms": round(percentile(ms, 50), 4),
        "p99_ms": round(percentile(ms, 99), 4),
        "max_ms": round(max(ms), 4),
        "set_command_p50_ms": round(percentile(calls, 50) * 1e3, 4),
        "set_command_p99_ms": round(percentile(calls, 99) * 1e3, 4),
        "raw_p50_ms": round(percentile(raw, 50) * 1e3, 4),
        "raw_p99_ms": round(percentile(raw, 99) * 1e3, 4),
        "cycle_samples": len(dev),
        "cycle_period_ms": period * 1e3,
        "cycle_mean_ms": round((cyclic[-1] - cyclic[0]) / (len(cyclic) - 1) * 1e3, 4),
        "cycle_p50_ms": round(percentile(dev, 50) * 1e3, 4),
        "cycle_p99_ms": round(percentile(dev, 99) * 1e3, 4),
        "cycle_max_ms": round(max(dev) * 1e3, 4),
        "sleep_p50_ms": round(percentile(sleep_over, 50), 4) if sleep_over else None,
        "sleep_p99_ms": round(percentile(sleep_over, 99), 4) if sleep_over else None,
        "skipped_frames": stats["skipped"]["VCAS_BRAKE_REQUEST"],
        "immediate_frames": stats["immediate"],
        "send_errors": stats["send_errors"],
        "rt_priority": args.rt_priority,
        "secoc": bool(args.secoc),
        "loadavg_1min": round(load_1min, 2),
        "python_can": can.__version__,
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {os.cpu_count()} cpu {platform.system()} {platform.release()}",
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
