"""Attacks on the ECU's SecOC verification layer: forged, replayed, stale, wrong-key, unpaired.

An attacker here has read dbc/vcas.dbc and sees all genuine traffic: its frames carry a valid
E2E CRC and the genuine counter + 1, and its authenticator frames the right ids and widths. Only
the key is missing. Every attack frame must be rejected (never reach the ECU core) and counted
under its kind, and the genuine frames around it must still get through.

Attack counts: ``pytest --hypothesis-profile=slow`` generates >= 10,000 attack frames per kind
(one or more per example, 10,000 examples); the default run a few hundred.
"""
from __future__ import annotations

import uuid

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc import load_database
from dbc.e2e import protect
from dbc.freshness import FreshnessManager
from dbc.secoc import KeyRing, SecOCKey, secoc_layouts, truncated_mac
from dbc.secoc_link import SecOCTransmitter
from firmware_sim import BrakeEcu
from firmware_sim.core import Frame
from firmware_sim.node import EcuNode
from firmware_sim.secoc_rx import ECU_PROTECTED, EcuSecOC
from hil.secoc_bench import BENCH_TEST_ONLY_KEY

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
DYN = DB.get_message_by_name("VEHICLE_DYNAMICS")
LAY = secoc_layouts(DB)
CYCLE_S = 0.010

#: TEST ONLY: the bench's key, derived from a public label; never provision a vehicle with it.
TEST_ONLY_KEY = BENCH_TEST_ONLY_KEY  # the bench's key (hil.secoc_bench), TEST ONLY
RING = KeyRing(SecOCKey(1, TEST_ONLY_KEY))

SLOW = settings.get_current_profile_name() == "slow"
EXAMPLES = 10_000 if SLOW else 300
#: attack frames each kind's test must have generated (and seen rejected) before it passes
MIN_FRAMES = 10_000 if SLOW else 200
ATTACK = settings(max_examples=EXAMPLES, deadline=None, derandomize=not SLOW,
                  suppress_health_check=[HealthCheck.too_slow])
#: the slow profile runs for minutes per kind on a shared 2-core machine
attack_timeout = pytest.mark.timeout(3600 if SLOW else 300)
#: attack frames rejected per kind over one hypothesis run (the wrappers check the total)
REJECTED: dict[str, int] = {}


def run_attack(kind, search):
    """Run the hypothesis ``search`` and check that it generated enough ``kind`` frames."""
    REJECTED[kind] = 0
    search()
    assert REJECTED[kind] >= MIN_FRAMES, f"{REJECTED[kind]} {kind} attack frames generated"


def request_payload(counter, mode="NONE", decel=0.0):
    values = {s.name: 0 for s in REQ.signals}
    values.update(REQUEST_MODE=mode, TARGET_DECEL=decel)
    return protect(REQ, REQ.encode(values, strict=False), counter)


def dynamics_payload(counter, speed_kmh=50.0, accel_pct=0.0):
    values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed_kmh, "EGO_ACCEL": 0.0,
              "BRAKE_PEDAL": 0.0, "ACCEL_PEDAL": accel_pct}
    return protect(DYN, DYN.encode(values, strict=False), counter)


class Genuine:
    """V-CAS and the vehicle gateway, both holding the key (one transmitter for the test)."""

    def __init__(self, ring=RING):
        self.tx = SecOCTransmitter(DB, ring, FreshnessManager(), ECU_PROTECTED)
        self.counter = 0

    def cycle(self, t, mode="NONE", decel=0.0, accel_pct=0.0):
        c, self.counter = self.counter, (self.counter + 1) % 16
        out = []
        for name, payload in (("VEHICLE_DYNAMICS", dynamics_payload(c, accel_pct=accel_pct)),
                              ("VCAS_BRAKE_REQUEST", request_payload(c, mode, decel))):
            out += [Frame(i, d) for i, d in self.tx.frames(name, payload, t)]
        return out


def linked(warm_cycles=3):
    gen = Genuine()
    rx = EcuSecOC(DB, RING, wall_clock=lambda: 0.0)
    t = 0.0
    for _ in range(warm_cycles):
        assert len(rx(t, gen.cycle(t))) == 2
        t += CYCLE_S
    return gen, rx, t


def auth_frame(name, fv_low, key_id, mac):
    lay = LAY[name]
    return Frame(lay.auth_frame_id, lay.auth_message.encode(
        {"FRESHNESS": fv_low, "KEY_ID": key_id, "MAC": mac}, scaling=False))


def data_of(frames):
    return [f for f in frames if f.can_id in (REQ.frame_id, DYN.frame_id)]


def insert(genuine, attack, where):
    """Attack frames at one of three places: before, between a data frame and its
    authenticator, or after the genuine frames of the tick."""
    if where == 0:
        return attack + genuine
    if where == 1:
        return genuine[:1] + attack + genuine[1:]
    return genuine + attack


names = st.sampled_from(ECU_PROTECTED)
forged_payload = st.one_of(
    st.builds(lambda c, d: request_payload(c, "FULL", d), st.integers(0, 15),
              st.floats(0.0, 12.0)),
    st.builds(lambda c, a: dynamics_payload(c, accel_pct=a), st.integers(0, 15),
              st.floats(0.0, 100.0)),
    st.binary(min_size=8, max_size=8))


# -- forged MAC --------------------------------------------------------------------------------
@ATTACK
@given(st.lists(st.tuples(names, forged_payload, st.integers(0, 4095), st.integers(0, 2**48 - 1),
                          st.booleans()), min_size=1, max_size=3),
       st.integers(0, 2))
def _forged(attacks, where):
    gen, rx, t = linked()
    genuine = gen.cycle(t, "PARTIAL", 3.0)
    evil = []
    for name, payload, fv_low, mac, next_fv in attacks:
        lay = LAY[name]
        if next_fv:  # the freshness the receiver expects next: only the MAC is guessed
            fv_low = (rx.receiver.fvm.rx_last(name) + 1) % 4096
        true = truncated_mac(TEST_ONLY_KEY, lay.data_id, payload,
                             (rx.receiver.fvm.rx_last(name) + 1), 48, 48)
        evil += [Frame(lay.frame_id, payload), auth_frame(name, fv_low, 1, mac ^ (mac == true))]
    before = rx.counts
    out = rx(t, insert(genuine, evil, where))
    assert out == data_of(genuine)  # the genuine request and dynamics, nothing of the forger's
    assert rx.counts["forged"] - before["forged"] == len(attacks)
    assert rx.counts["accepted"] - before["accepted"] == 2
    REJECTED["forged"] += len(attacks)


@attack_timeout
def test_forged_mac_is_rejected_and_genuine_frames_still_pass():
    run_attack("forged", _forged)


# -- replay ------------------------------------------------------------------------------------
@ATTACK
@given(st.integers(3, 60), st.lists(st.integers(0, 10_000), min_size=1, max_size=3),
       st.integers(0, 2))
def _replayed(n_cycles, picks, where):
    gen = Genuine()
    rx = EcuSecOC(DB, RING, wall_clock=lambda: 0.0)
    recorded, t = [], 0.0
    for _ in range(n_cycles):  # the attacker records everything genuine
        frames = gen.cycle(t, "FULL", 6.0)
        recorded.append(frames)
        rx(t, frames)
        t += CYCLE_S
    evil = []
    for p in picks:
        frames = recorded[p % len(recorded)]
        pair = (p // len(recorded)) % (len(frames) // 2)
        evil += frames[2 * pair:2 * pair + 2]  # a data or sync frame and its authenticator
    before = rx.counts
    genuine = gen.cycle(t)
    out = rx(t, insert(genuine, evil, where))
    assert out == data_of(genuine)
    assert rx.counts["replayed"] - before["replayed"] == len(picks)
    REJECTED["replayed"] += len(picks)


@attack_timeout
def test_replayed_frames_are_rejected():
    run_attack("replayed", _replayed)


def test_replay_after_the_receiver_restarts_is_still_refused(tmp_path):
    gen = Genuine()
    store = tmp_path / "ecu-fv.json"
    rx = EcuSecOC(DB, RING, FreshnessManager(store), wall_clock=lambda: 0.0)
    recorded = []
    for k in range(50):
        frames = gen.cycle(k * CYCLE_S, "FULL", 6.0)
        recorded += frames
        rx(k * CYCLE_S, frames)
    rx2 = EcuSecOC(DB, RING, FreshnessManager(store), wall_clock=lambda: 0.0)  # ECU rebooted
    released = []
    for i in range(0, len(recorded), 4):
        released += rx2(1.0 + i * CYCLE_S, recorded[i:i + 4])
    assert released == []
    c = rx2.counts
    assert c["accepted"] == 0 and c["stale"] + c["replayed"] + c["out_of_window"] > 0
    assert c["synced"] == 0  # the recorded sync is older than the persisted floor


# -- stale (withheld, delivered late) ----------------------------------------------------------
@ATTACK
@given(st.integers(1, 8), st.integers(1, 60), st.integers(0, 2),
       st.lists(st.integers(0, 31), min_size=1, max_size=4, unique=True),
       st.floats(0.0, 12.0))
def _stale(n_withheld, n_after, where, chosen, decel):
    gen, rx, t = linked()
    pairs = []
    for _ in range(n_withheld):  # genuine frames the ECU never received
        frames = gen.cycle(t, "FULL", decel)
        pairs += [frames[0:2], frames[2:4]]  # (dynamics, auth), (request, auth)
        t += CYCLE_S
    withheld = [f for i in chosen for f in pairs[i % len(pairs)]]
    if len({i % len(pairs) for i in chosen}) != len(chosen):  # each withheld pair once
        withheld = [f for p in pairs[:len(chosen)] for f in p]
    for _ in range(n_after):  # newer genuine frames arrive and are accepted
        assert len(rx(t, gen.cycle(t))) == 2
        t += CYCLE_S
    evil = withheld  # data + authenticator pairs only (the sync went out during warm-up)
    assert not {f.can_id for f in evil} & {lay.sync_frame_id for lay in LAY.values()}
    before = rx.counts
    genuine = gen.cycle(t)
    out = rx(t, insert(genuine, evil, where))
    assert out == data_of(genuine)
    assert rx.counts["stale"] - before["stale"] == len(evil) // 2
    REJECTED["stale"] += len(evil) // 2


@attack_timeout
def test_stale_frames_are_rejected():
    run_attack("stale", _stale)


# -- wrong key ---------------------------------------------------------------------------------
@ATTACK
@given(st.binary(min_size=16, max_size=16), st.integers(0, 15), st.integers(0, 2),
       st.sampled_from(("NONE", "FULL")))
def _wrong_key(key, key_id, where, mode):
    if key == TEST_ONLY_KEY:
        key = bytes(16) if key != bytes(16) else b"\x01" * 16
    gen, rx, t = linked()
    # a perfect sender with the wrong key: right freshness, right layout, right E2E
    evil_tx = SecOCTransmitter(DB, KeyRing(SecOCKey(key_id, key)), FreshnessManager(),
                               ECU_PROTECTED)
    for name in ECU_PROTECTED:
        evil_tx.fvm._tx_next[name] = rx.receiver.fvm.rx_last(name) + 1
        evil_tx._last_sync[name] = t  # no sync frames: data + authenticator only
    evil = [Frame(i, d) for i, d in evil_tx.frames("VCAS_BRAKE_REQUEST",
                                                   request_payload(gen.counter, mode, 9.0), t)]
    evil += [Frame(i, d) for i, d in evil_tx.frames("VEHICLE_DYNAMICS",
                                                    dynamics_payload(gen.counter, accel_pct=100.0),
                                                    t)]
    before = rx.counts
    genuine = gen.cycle(t)
    out = rx(t, insert(genuine, evil, where))
    assert out == data_of(genuine)
    kind = "forged" if key_id == 1 else "wrong_key"  # id 1 is the one the ECU accepts
    assert rx.counts[kind] - before[kind] == 2
    REJECTED["wrong key"] += 2


@attack_timeout
def test_frames_made_with_another_key_are_rejected():
    run_attack("wrong key", _wrong_key)


def test_retired_key_is_wrong_after_the_rotation_window():
    old, new = SecOCKey(1, TEST_ONLY_KEY, accept_until=100.0), SecOCKey(2, b"N" * 16)
    now = [50.0]
    rx = EcuSecOC(DB, KeyRing(new, (old,)), wall_clock=lambda: now[0])
    gen = Genuine(RING)  # a node not yet updated: still sends with key 1
    assert len(rx(0.0, gen.cycle(0.0))) == 2
    now[0] = 100.0
    assert rx(CYCLE_S, gen.cycle(CYCLE_S)) == []
    assert rx.counts["wrong_key"] == 2


# -- unpaired, unsynced, malformed -------------------------------------------------------------
def test_data_without_authenticator_is_never_used_and_expires_as_unpaired():
    gen, rx, t = linked()
    frames = gen.cycle(t, "FULL", 9.0)
    no_auth = [f for f in frames if f.can_id in (REQ.frame_id, DYN.frame_id)]
    assert rx(t, no_auth) == []
    assert rx(t + CYCLE_S, []) == []  # one ECU cycle: still waiting (pair timeout 10 ms)
    assert rx.counts["unpaired"] == 0
    assert rx(t + 2 * CYCLE_S, []) == []
    assert rx.counts["unpaired"] == 2


def test_authenticator_one_tick_late_still_pairs():
    gen, rx, t = linked()
    frames = gen.cycle(t, "FULL", 9.0)
    assert rx(t, frames[:-1]) == data_of(frames)[:1]  # dynamics pair complete, request waits
    assert rx(t + CYCLE_S, frames[-1:]) == data_of(frames)[1:]


def test_authenticator_bus_timestamp_beyond_the_pair_timeout_is_unpaired():
    gen, rx, t = linked()
    frames = [f._replace(timestamp_s=5.0) for f in gen.cycle(t)]
    frames[-1] = frames[-1]._replace(timestamp_s=5.0 + 0.011)
    assert rx(t, frames) == data_of(frames)[:1]
    assert rx.counts["unpaired"] == 1


def test_nothing_is_used_before_the_sync_frame():
    gen = Genuine()
    gen.cycle(0.0)  # the sync frames went out before the ECU listened
    rx = EcuSecOC(DB, RING, wall_clock=lambda: 0.0)
    assert rx(CYCLE_S, gen.cycle(CYCLE_S)) == []
    assert rx.counts["unsynced"] == 2
    for name in ECU_PROTECTED:  # the next periodic sync (every second) brings it in
        gen.tx._last_sync[name] = -10.0
    assert len(rx(2 * CYCLE_S, gen.cycle(2 * CYCLE_S))) == 2
    assert rx.counts["synced"] == 2


def test_an_unsynced_frame_is_consumed_with_its_authenticator_not_also_counted_unpaired():
    gen = Genuine()
    gen.cycle(0.0)
    rx = EcuSecOC(DB, RING, wall_clock=lambda: 0.0)
    rx(CYCLE_S, gen.cycle(CYCLE_S))
    rx(1.0, [])  # long after the pair timeout: nothing is left held
    assert rx.counts["unsynced"] == 2 and rx.counts["unpaired"] == 0


def test_on_reject_names_the_frame_each_rejection_is_about_and_when_it_came():
    from dbc.secoc_link import SecOCReceiver
    gen, seen = Genuine(), []
    rx = SecOCReceiver(DB, RING, FreshnessManager(), ECU_PROTECTED, wall_clock=lambda: 0.0,
                       on_reject=lambda kind, fid, t: seen.append((kind, fid, t)))
    assert len(rx.receive(0.0, gen.cycle(0.0))) == 2 and seen == []
    frames = gen.cycle(CYCLE_S, "FULL", 9.0)
    req_auth = LAY["VCAS_BRAKE_REQUEST"].auth_frame_id
    forged = [f._replace(data=f.data[:2] + bytes(6)) if f.can_id == req_auth else f
              for f in frames]
    rx.receive(CYCLE_S, forged)  # the request's MAC is wrong: the authenticator is the culprit
    assert seen == [("forged", req_auth, CYCLE_S)]
    rx.receive(CYCLE_S + 0.5, [])  # the request it held expires unpaired, timed when it came
    assert seen[1:] == [("unpaired", REQ.frame_id, CYCLE_S)]
    rx.receive(0.6, [Frame(REQ.frame_id, bytes(3))])
    assert seen[2:] == [("malformed", REQ.frame_id, 0.6)]
    assert rx.counts["forged"] == rx.counts["unpaired"] == rx.counts["malformed"] == 1


def test_gap_beyond_the_acceptance_window_needs_the_next_sync():
    gen, rx, t = linked()
    for _ in range(LAY["VCAS_BRAKE_REQUEST"].acceptance_window + 1):
        gen.cycle(t)  # lost
        t += CYCLE_S
        for name in ECU_PROTECTED:
            gen.tx._last_sync[name] = t  # and no sync meanwhile
    assert rx(t, gen.cycle(t)) == []
    assert rx.counts["out_of_window"] == 2


def test_malformed_protected_frames_are_dropped():
    gen, rx, t = linked()
    bad = [Frame(REQ.frame_id, bytes(6)), Frame(REQ.frame_id, bytes(8), is_remote=True),
           Frame(LAY["VCAS_BRAKE_REQUEST"].auth_frame_id, bytes(7))]
    other = Frame(0x7FF, bytes(8))
    ext = Frame(REQ.frame_id, bytes(8), is_extended=True)  # another id: not ours to judge
    assert rx(t, bad + [other, ext]) == [other, ext]
    assert rx.counts["malformed"] == 3


# -- the ECU core behind the filter, over a bus -------------------------------------------------
def _bus_pair():
    ch = f"secoc-{uuid.uuid4().hex[:12]}"
    return can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)


def _send(bus, frames):
    for f in frames:
        bus.send(can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=False))


@pytest.mark.parametrize("secoc", [False, True])
def test_forger_cannot_brake_or_latch_override_through_the_node(secoc):
    """The issue's attack: forged FULL requests with counter + 1 after genuine NONE frames and a
    forged kick-down. Without SecOC it brakes (the attack is real); with it nothing happens."""
    ecu_bus, peer_bus = _bus_pair()
    try:
        ecu = BrakeEcu(DB)
        node = EcuNode(ecu_bus, ecu, rx_filter=EcuSecOC(DB, RING, wall_clock=lambda: 0.0)
                       if secoc else None)
        gen = Genuine()
        states, decels = set(), []
        for k in range(300):
            t = k * CYCLE_S
            genuine = gen.cycle(t) if secoc else data_of(gen.cycle(t))
            _send(peer_bus, genuine)
            if k >= 50:
                c = gen.counter  # the genuine counter + 1, valid CRC
                _send(peer_bus, [Frame(REQ.frame_id, request_payload(c, "FULL", 9.8)),
                                 auth_frame("VCAS_BRAKE_REQUEST", k % 4096, 1, k)])
                if k % 3 == 0:
                    _send(peer_bus, [Frame(DYN.frame_id, dynamics_payload(c, accel_pct=100.0))])
            node.tick(now_s=t)
            states.add(ecu.state)
            decels.append(ecu.commanded_decel_mps2)
        if secoc:
            assert max(decels) == 0.0 and not states & {"ACTIVE", "OVERRIDE", "FAULT"}
            counts = node.rx_filter.counts
            assert counts["forged"] == 250 and counts["accepted"] == 600
        else:
            assert max(decels) > 5.0 or states & {"OVERRIDE", "FAULT"}
    finally:
        ecu_bus.shutdown()
        peer_bus.shutdown()


def test_genuine_brake_request_still_brakes_through_the_filter():
    ecu_bus, peer_bus = _bus_pair()
    try:
        ecu = BrakeEcu(DB)
        node = EcuNode(ecu_bus, ecu, rx_filter=EcuSecOC(DB, RING, wall_clock=lambda: 0.0))
        gen = Genuine()
        for k in range(60):
            _send(peer_bus, gen.cycle(k * CYCLE_S, "NONE" if k < 10 else "FULL", 6.0))
            node.tick(now_s=k * CYCLE_S)
        assert ecu.state == "ACTIVE" and ecu.commanded_decel_mps2 == pytest.approx(6.0, abs=0.01)
    finally:
        ecu_bus.shutdown()
        peer_bus.shutdown()
