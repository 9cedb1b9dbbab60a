"""Property: every frame the bench's attacker node (hil/attackers.py) sends, of every kind, is
rejected by the ECU's SecOC filter, and every genuine frame still gets through.

The HIL tests (tests/test_hil_attacks.py) run each attack closed loop a few times; this one
drives the attacker itself with generated genuine traffic (modes, speeds, pedal), attack kind,
EVERY, flood rate, seed and start time, and hands what is on the bus, in bus order, to the ECU's
filter. The frame-level kinds (forged MAC, replayed, stale, wrong key) are generated directly in
tests/test_secoc_attacks.py. ``--hypothesis-profile=slow``: 10,000 examples per kind and >= 10,000
attacker frames per kind (checked); the default profile a few hundred.
"""
from __future__ import annotations

from collections import deque

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import load_database
from dbc.e2e import protect
from dbc.freshness import FreshnessManager
from dbc.secoc import KeyRing, SecOCKey
from dbc.secoc_link import SecOCTransmitter
from firmware_sim.core import Frame
from firmware_sim.secoc_rx import ECU_PROTECTED, EcuSecOC
from hil.attackers import Attacker
from hil.faults import parse_fault
from hil.secoc_bench import BENCH_TEST_ONLY_KEY

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
DYN = DB.get_message_by_name("VEHICLE_DYNAMICS")
RING = KeyRing(SecOCKey(1, BENCH_TEST_ONLY_KEY))
SLOW = settings.get_current_profile_name() == "slow"
EXAMPLES = 10_000 if SLOW else 200
MIN_FRAMES = 10_000 if SLOW else 300
CYCLE_S = 0.010
slow_timeout = pytest.mark.timeout(3600 if SLOW else 300)


class _Wire:
    """The attacker's end of the bus: what the others sent, and what it sends."""

    def __init__(self) -> None:
        self.rx: deque = deque()
        self.tx: list[can.Message] = []

    def recv(self, timeout=None):
        return self.rx.popleft() if self.rx else None

    def send(self, msg, timeout=None) -> None:
        self.tx.append(msg)


def _genuine(tx, k, t, mode, decel, speed, pedal):
    req = {s.name: 0 for s in REQ.signals}
    req.update(REQUEST_MODE=mode, TARGET_DECEL=decel)
    dyn = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed, "EGO_ACCEL": 0.0, "BRAKE_PEDAL": 0.0,
           "ACCEL_PEDAL": pedal}
    out = []
    for name, msg, values in (("VEHICLE_DYNAMICS", DYN, dyn), ("VCAS_BRAKE_REQUEST", REQ, req)):
        payload = protect(msg, msg.encode(values, strict=False), k % 16)
        out += [(fid, data) for fid, data in tx.frames(name, payload, t)]
    return out


cycles = st.lists(st.tuples(st.sampled_from(["NONE", "WARN", "PARTIAL", "FULL"]),
                            st.floats(0.0, 10.0), st.floats(0.0, 120.0), st.floats(0.0, 30.0)),
                  min_size=5, max_size=30)
SPECS = {
    "forge-brake": st.builds(lambda e, w: f"forge-brake:{e}@{w}", st.integers(1, 8),
                             st.sampled_from(["0", "0.02", "0.05"])),
    "forge-release": st.just("forge-release"),
    "forge-kickdown": st.builds(lambda e, w: f"forge-kickdown:{e}@{w}", st.integers(1, 8),
                                st.sampled_from(["0", "0.03"])),
    "replay": st.sampled_from(["replay", "replay@0.05", "replay@0.1"]),
    "flood": st.builds(lambda r: f"flood:{r}@0", st.sampled_from([100, 500, 1000, 3000])),
}
SENT: dict[str, int] = {}


def _attack(spec, traffic, seed):
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), ECU_PROTECTED)
    ecu = EcuSecOC(DB, RING, wall_clock=lambda: 0.0)
    wire = _Wire()
    att = Attacker(wire, DB, parse_fault(spec), seed=seed)
    sent = n_auth = genuine_data = 0
    for k, (mode, decel, speed, pedal) in enumerate(traffic):
        t = k * CYCLE_S
        frames = _genuine(tx, k, t, mode, decel, speed, pedal)
        for fid, data in frames:
            wire.rx.append(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        wire.tx.clear()
        att.fire(t)
        if att.kind == "flood":
            att.fire(t + 0.005)
        evil = [Frame(m.arbitration_id, bytes(m.data)) for m in wire.tx]
        sent += len(evil)
        n_auth += sum(1 for f in evil if f.can_id not in (REQ.frame_id, DYN.frame_id))
        data_ids = {REQ.frame_id, DYN.frame_id}
        genuine = [Frame(fid, data) for fid, data in frames]
        want = [f for f in genuine if f.can_id in data_ids]
        genuine_data += len(want)
        out = ecu(t, genuine + evil)
        # what reaches the core is exactly the genuine data frames of this cycle, in order
        assert [(f.can_id, f.data) for f in out] == [(f.can_id, f.data) for f in want]
    assert ecu(len(traffic) * CYCLE_S + 1.0, []) == []  # what is still held expires
    c = ecu.counts
    assert c["accepted"] == genuine_data  # (the sync frames count as synced)
    # each attacker pair is rejected once at its authenticator (forged, or replayed/stale for
    # a recorded genuine pair), and a forged pair's data frame expires unpaired: nothing else
    assert n_auth == sent - n_auth  # one authenticator per data frame (the bus carries them)
    assert c["forged"] + c["replayed"] + c["stale"] == n_auth, c
    assert c["unpaired"] == c["forged"], c
    assert c["wrong_key"] == c["out_of_window"] == c["malformed"] == c["unsynced"] == 0
    return sent


def _run(kind):
    SENT[kind] = 0

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=not SLOW)
    @given(SPECS[kind], cycles, st.integers(0, 2**31))
    def search(spec, traffic, seed):
        SENT[kind] += _attack(spec, traffic, seed)

    search()
    assert SENT[kind] >= MIN_FRAMES, f"{SENT[kind]} {kind} attacker frames generated"


@slow_timeout
@pytest.mark.parametrize("kind", list(SPECS))
def test_every_attacker_frame_is_rejected_and_genuine_frames_pass(kind):
    _run(kind)
