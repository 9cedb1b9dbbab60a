"""Brake ECU: loss is not a second sender; a foreign node on the request id (latch / keep);
re-qualification after silence; the rise limiter over a gap; every request signal range-checked.

README "Safety" cites these tests next to the guarantees they show.
"""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dbc import load_database, out_of_range
from dbc.e2e import protect
from firmware_sim import BrakeEcu, EcuLimits, Frame
from firmware_sim.sequences import SequenceTracker
from test_ecu_core import CYCLE_S, RISE_MPS3, Sim

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
STATUS = DB.get_message_by_name("BRAKE_ECU_STATUS")


def engaged(action="latch", decel=6.0):
    s = Sim(DB, BrakeEcu(DB, EcuLimits(foreign_sender_action=action)))
    s.boot()
    s.cycle("FULL", decel, n=10)
    assert s.ecu.state == "ACTIVE"
    return s


def rogue_frame(counter, mode="NONE", decel=0.0):
    values = {sig.name: 0 for sig in REQ.signals}
    values.update(REQUEST_MODE=mode, TARGET_DECEL=decel)
    return Frame(REQ.frame_id, protect(REQ, REQ.encode(values, strict=False), counter))


def raw_request(counter, **raw):
    values = {sig.name: 0 for sig in REQ.signals}
    values.update(REQUEST_MODE=4, TARGET_DECEL=300, CONFIDENCE=180, PWM_DUTY=200, TTC=20)
    values.update(raw)
    return Frame(REQ.frame_id, protect(REQ, REQ.encode(values, scaling=False, strict=False), counter))


def last_status(s):
    return STATUS.decode(s.tx[-1][1].data)


# -- loss is not a second sender -----------------------------------------------------------------
_LOSS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_LOSS
@given(st.lists(st.booleans(), min_size=20, max_size=200),
       st.sampled_from(["FULL", "PARTIAL", "NONE"]))
def test_any_loss_pattern_never_latches_and_never_looks_foreign(kept, mode):
    """One sender, any subset of its frames lost (up to 100 %): never FAULT, never a DTC, and
    braking resumes within two frames once frames come through again."""
    s = engaged()
    for keep in kept:
        frame = s.request(mode, 6.0)  # the counter advances whether or not the frame arrives
        s.step([s.dynamics()] + ([frame] if keep else []))
        assert s.ecu.state != "FAULT" and s.ecu.dtc == "NONE" and not s.ecu.foreign_sender
        assert s.ecu.counters["SECOND_SENDER"] == 0 and s.ecu.foreign is None
    s.cycle(mode, 6.0, n=3)
    assert s.ecu.state == ("ACTIVE" if mode != "NONE" else "STANDBY") and s.ecu.request_accepted


def test_loss_ends_in_timeout_and_recovers():
    s = engaged()
    for _ in range(6):  # 60 ms without a frame
        s.request("FULL", 6.0)
        s.step([s.dynamics()])
    assert s.ecu.state == "TIMEOUT" and s.ecu.reject_reason == "TIMEOUT"
    s.cycle("FULL", 6.0, n=1)
    assert s.ecu.state == "TIMEOUT" and s.ecu.reject_reason == "REQUALIFYING"  # first frame
    s.cycle("FULL", 6.0, n=1)
    assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted
    assert last_status(s)["DTC"] == "NONE" and last_status(s)["FOREIGN_SENDER"] == "NONE"


@pytest.mark.parametrize("step", [0, 3])
def test_frozen_or_skipping_counter_is_a_sender_fault_not_a_foreign_node(step):
    """stuck-counter / skip-counter: E2E refuses the data (TIMEOUT), nothing latches."""
    s = engaged()
    c = s.req_counter
    for _ in range(30):
        c = (c + step) % 16
        s.step([s.dynamics(), s.request("FULL", 6.0, counter=c)])
        assert s.ecu.state != "FAULT" and s.ecu.dtc == "NONE"
    assert s.ecu.state == "TIMEOUT" and s.ecu.commanded_decel_mps2 < 6.0


# -- a foreign node --------------------------------------------------------------------------------
def _with_rogue(s, n, mode="NONE", decel=0.0, start=8, ours=6.0):
    other = start
    for _ in range(n):
        s.step([s.dynamics(), s.request("FULL", ours)], dt=CYCLE_S / 2)
        s.step([rogue_frame(other, mode, decel)], dt=CYCLE_S / 2)  # half a cycle later
        other = (other + 1) % 16


def test_foreign_node_latch_reports_whose_frames_how_many_since_when():
    s = engaged("latch")
    t0 = s.t
    _with_rogue(s, 2)
    assert s.ecu.state == "FAULT" and s.ecu.dtc == "FOREIGN_SEQUENCE"
    rep = s.ecu.foreign
    assert rep["frames"] == 2 and rep["mode"] == "NONE" and rep["counter"] == 9
    assert rep["sequence"] == 2 and rep["action"] == "latch"
    assert t0 < rep["first_seen_s"] <= s.t
    _with_rogue(s, 5, start=10)  # still counted while latched
    assert s.ecu.foreign["frames"] == 7 and s.ecu.foreign["last_seen_s"] == pytest.approx(s.t)
    s.cycle("FULL", 6.0, n=3)
    st_ = last_status(s)
    assert st_["ECU_STATE"] == "FAULT" and st_["DTC"] == "FOREIGN_SEQUENCE"
    assert st_["FOREIGN_SENDER"] == "SEEN" and st_["REJECT_REASON"] == "SECOND_SENDER"


def test_foreign_node_keep_honours_the_qualified_sequence():
    s = engaged("keep", decel=6.0)
    _with_rogue(s, 30, mode="NONE")  # the intruder asks for NONE: AEB must not be switched off
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == pytest.approx(6.0)
    assert s.ecu.dtc == "FOREIGN_SEQUENCE" and s.ecu.foreign_sender
    assert s.ecu.counters["FOREIGN_SENDER"] >= 27 and s.ecu.counters["SECOND_SENDER"] == 0
    assert s.ecu.foreign["frames"] >= 29 and s.ecu.foreign["action"] == "keep"
    assert last_status(s)["FOREIGN_SENDER"] == "SEEN"
    s.cycle("FULL", 6.0, n=10)  # the intruder is gone (its sequence stops being alive)
    assert not s.ecu.foreign_sender and s.ecu.dtc == "FOREIGN_SEQUENCE"  # the code is stored
    assert last_status(s)["FOREIGN_SENDER"] == "NONE" and s.ecu.state == "ACTIVE"


def test_foreign_node_keep_never_brakes_for_the_intruder():
    s = engaged("keep", decel=2.0)
    _with_rogue(s, 30, mode="FULL", decel=10.0, ours=2.0)
    assert s.ecu.commanded_decel_mps2 <= 2.0 + 1e-9  # never the intruder's 10 m/s^2


def test_foreign_node_before_anything_is_qualified_keep_honours_nobody():
    s = Sim(DB, BrakeEcu(DB, EcuLimits(foreign_sender_action="keep")))
    s.ecu.step(s.t, [])
    s.cycle(dt=0.05)
    a, b = 0, 8
    for _ in range(20):
        s.step([s.dynamics(), rogue_frame(a, "FULL", 8.0)], dt=CYCLE_S / 2)
        s.step([rogue_frame(b, "FULL", 8.0)], dt=CYCLE_S / 2)
        a, b = (a + 1) % 16, (b + 1) % 16
    assert s.ecu.commanded_decel_mps2 <= RISE_MPS3 * CYCLE_S  # at most the frame before detection
    assert s.ecu.foreign_sender and s.ecu.state != "ACTIVE"


@pytest.mark.parametrize("action, state", [("latch", "FAULT"), ("keep", "ACTIVE")])
def test_flood_on_the_request_id(action, state):
    s = engaged(action)
    for _ in range(12):  # three frames per cycle, one sequence: only the rate shows it
        s.step([s.dynamics(), s.request("FULL", 6.0), s.request("FULL", 6.0),
                s.request("FULL", 6.0)])
    assert s.ecu.dtc == "FOREIGN_FLOOD" and s.ecu.state == state


def test_sequence_tracker_tells_loss_from_interleaving():
    tr = SequenceTracker(0.01, 2, live_s=0.1, confirm_frames=2, alive_s=0.035)
    for i, c in enumerate([0, 1, 5, 6]):  # 3 frames lost between 1 and 5, 40 ms
        tr.feed(c, [0.0, 0.01, 0.05, 0.06][i])
    assert len(tr.sequences) == 1 and tr.interleaved(0.06) is None
    tr.feed(12, 0.065)
    tr.feed(7, 0.07)
    tr.feed(13, 0.075)
    assert tr.interleaved(0.075) is not None
    tr.expire(1.0)
    assert tr.sequences == []
    tr.reset()
    for k in range(6):  # more sequences than max_sequences: the oldest is dropped
        tr.feed((k * 5) % 16, 0.0)
    assert len(tr.sequences) == 4


# -- re-qualification, rise limiter over a gap -------------------------------------------------
def test_gap_in_step_calls_requalifies_and_bounds_the_rise():
    s = Sim(DB)
    s.boot()
    s.cycle("NONE", n=3)
    # the firmware task does not run for 200 ms; the next frame must not be used at once ...
    initial = s.ecu.e2e_counts["VCAS_BRAKE_REQUEST"]["INITIAL"]
    s.step([s.dynamics(), s.request("FULL", 8.0)], dt=0.2)
    assert s.ecu.e2e_counts["VCAS_BRAKE_REQUEST"]["INITIAL"] == initial + 1  # a new start
    assert s.ecu.state == "TIMEOUT" and s.ecu.commanded_decel_mps2 == 0.0
    s.step([s.dynamics(), s.request("FULL", 8.0)])
    assert s.ecu.state == "ACTIVE"
    # ... and the rise after it is one task period's worth, not the whole gap
    assert s.ecu.commanded_decel_mps2 == pytest.approx(RISE_MPS3 * CYCLE_S)


def test_rise_is_bounded_by_one_period_when_the_request_arrives_after_a_late_step():
    s = Sim(DB)
    s.boot()
    s.cycle("NONE", n=3)
    s.step([s.dynamics(), s.request("FULL", 8.0)], dt=0.03)  # late, but within the timeout
    assert s.ecu.commanded_decel_mps2 == pytest.approx(RISE_MPS3 * CYCLE_S)


# -- range checks against the DBC ------------------------------------------------------------
@pytest.mark.parametrize("raw", [dict(CONFIDENCE=255), dict(PWM_DUTY=255), dict(REASON=12),
                                 dict(REQUEST_MODE=7), dict(TARGET_DECEL=601)])
def test_out_of_range_request_signals_are_rejected_and_counted(raw):
    s = Sim(DB)
    s.boot()
    before = s.ecu.counters["RANGE"]
    for _ in range(5):
        counter, s.req_counter = s.req_counter, (s.req_counter + 1) % 16
        s.step([s.dynamics(), raw_request(counter, **raw)])
        # RANGE; the step in which the last good NONE goes stale reports the TIMEOUT instead
        assert s.ecu.commanded_decel_mps2 == 0.0 and s.ecu.reject_reason in ("RANGE", "TIMEOUT")
    assert s.ecu.reject_reason == "RANGE" and s.ecu.counters["RANGE"] == before + 5


def test_in_range_extremes_are_honoured():
    s = Sim(DB)
    s.boot()
    for _ in range(3):
        counter, s.req_counter = s.req_counter, (s.req_counter + 1) % 16
        s.step([s.dynamics(), raw_request(counter, CONFIDENCE=200, PWM_DUTY=200, TTC=255,
                                          REASON=8, TARGET_DECEL=300)])
    assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted


def test_out_of_range_dynamics_are_counted_and_disarm():
    s = Sim(DB)
    s.boot()
    dyn = DB.get_message_by_name("VEHICLE_DYNAMICS")
    values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": 40000, "EGO_ACCEL": 0, "BRAKE_PEDAL": 255,
              "ACCEL_PEDAL": 0}
    for _ in range(3):
        counter, s.dyn_counter = s.dyn_counter, (s.dyn_counter + 1) % 16
        f = Frame(dyn.frame_id, protect(dyn, dyn.encode(values, scaling=False, strict=False),
                                        counter))
        s.step([f, s.request("FULL", 6.0)])
    assert s.ecu.counters["DYNAMICS_RANGE"] == 3 and not s.ecu.armed
    assert out_of_range(dyn, f.data) == ["EGO_SPEED", "BRAKE_PEDAL"]


# -- tests added for surviving mutants (docs/mutation-report.md, firmware_sim/core.py) ----------
def test_foreign_report_keeps_first_seen_and_follows_the_intruders_latest_frame():
    s = engaged("latch")
    _with_rogue(s, 2)
    first = s.ecu.foreign
    assert first["dtc"] == "FOREIGN_SEQUENCE" and first["last_seen_s"] == pytest.approx(s.t, abs=1e-9)
    assert first["first_seen_s"] == first["last_seen_s"]  # reported at once, in the same step
    _with_rogue(s, 5, mode="FULL", decel=8.0, start=10)  # counters 10..14, while latched
    rep = s.ecu.foreign
    assert rep["first_seen_s"] == first["first_seen_s"]  # since when: the first detection
    assert rep["last_seen_s"] == pytest.approx(s.t, abs=1e-9)  # step time in seconds, exactly
    assert (rep["frames"], rep["counter"], rep["mode"], rep["dtc"]) == (7, 14, "FULL",
                                                                        "FOREIGN_SEQUENCE")
    assert set(rep) == {"dtc", "first_seen_s", "last_seen_s", "frames", "sequence", "counter",
                        "mode", "action"}  # the documented fields (BrakeEcu.foreign), no others


def test_foreign_report_adds_up_frames_when_a_second_intruder_follows_the_first():
    s = engaged("keep")
    _with_rogue(s, 4, start=8)
    first = s.ecu.foreign
    s.cycle("FULL", 6.0, n=20)  # the first intruder is gone and forgotten
    assert not s.ecu.foreign_sender
    _with_rogue(s, 4, start=3)  # another counter sequence
    rep = s.ecu.foreign
    assert rep["sequence"] != first["sequence"]
    assert rep["first_seen_s"] == first["first_seen_s"]
    assert rep["frames"] == first["frames"] + 4


def test_while_latched_every_request_frame_is_counted_and_remote_ones_are_not_the_intruders():
    s = engaged("latch")
    _with_rogue(s, 2)
    assert s.ecu.state == "FAULT"
    latched, frames = s.ecu.counters["FAULT_LATCHED"], s.ecu.foreign["frames"]
    for k in range(4):  # the intruder's next frames, but as remote frames: no data to count
        rogue = rogue_frame(10 + k)
        s.step([s.dynamics(), Frame(rogue.can_id, rogue.data, is_remote=True)])
    assert s.ecu.foreign["frames"] == frames
    assert s.ecu.counters["FAULT_LATCHED"] == latched + 4  # one per request frame, any kind
