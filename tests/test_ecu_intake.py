"""How the brake ECU takes in request frames: duck-typed frames, interface timestamps it must
not trust, the rate window's edge, which of two senders is the intruder, the foreign flag's
life time, the counter reject reason and the rise limiter at the request timeout's edge.
(Written against the survivors of the mutation run of ``firmware_sim/core.py``,
docs/mutation-report.md.)"""
from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from dbc import load_database
from firmware_sim import BrakeEcu, EcuLimits, Frame
from test_ecu_core import CYCLE_S, Sim
from test_ecu_foreign import _with_rogue
from test_ecu_safety import US, booted, engaged

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")


def test_a_frame_object_with_only_id_data_and_format_is_a_timed_data_frame(db):
    """The core takes any object with can_id, data and is_extended: no is_remote means a data
    frame, no timestamp_s means the step's time (not a malformed frame, not a remote one)."""
    s = booted(db)
    for _ in range(5):
        f = s.request("FULL", 6.0)
        duck = SimpleNamespace(can_id=f.can_id, data=f.data, is_extended=False)
        s.step([s.dynamics(), duck])
    assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted is True
    assert s.ecu.counters["MALFORMED"] == 0 and s.ecu.counters["DLC"] == 0


@pytest.mark.parametrize("bad_ts", [0.0, -1.0, math.inf, -math.inf, math.nan, True])
def test_an_interface_timestamp_that_is_not_a_positive_time_is_replaced_by_the_step_time(db, bad_ts):
    """A zero, negative, non-finite or boolean timestamp would put every frame at one instant:
    20 frames 10 ms apart would then look like a flood and latch FAULT."""
    s = booted(db)
    for _ in range(20):
        f = s.request("FULL", 6.0)
        s.step([s.dynamics(), Frame(f.can_id, f.data, timestamp_s=bad_ts)])
    assert s.ecu.state == "ACTIVE" and s.ecu.dtc == "NONE"


def test_a_bus_clock_that_starts_near_zero_is_still_used(db):
    """Timestamps of 0.01..0.30 s (an interface whose clock starts at 0) are real times: a
    backlog of 30 frames sent 10 ms apart, drained by one late step, is not a flood."""
    s = booted(db)
    burst = []
    for i in range(30):
        f = s.request("NONE")
        burst.append(Frame(f.can_id, f.data, timestamp_s=0.01 * (i + 1)))
    s.step([s.dynamics()] + burst, dt=0.3)
    assert s.ecu.state != "FAULT" and s.ecu.dtc == "NONE"


@pytest.mark.parametrize("last_at, flood", [(1.0, False), (1.0 - 1 / 1024, True)])
def test_the_rate_window_holds_frames_younger_than_its_length(last_at, flood):
    """request_rate_max_frames (15) frames per request_rate_window_s: a frame exactly one
    window older than the newest has left it. Window 15/128 s, frames 1/128 s apart (dyadic:
    the differences are exact); the 16th frame exactly one window after the first (or a little
    sooner: then 16 frames are within the window, a flood)."""
    window = 15 / 128
    limits = EcuLimits(request_rate_window_s=window)
    s = Sim(DB, BrakeEcu(DB, limits))
    s.boot()
    t_bus = 1.0 - window
    times = [t_bus + k / 128 for k in range(15)] + [t_bus + window * last_at]
    for t in times:
        f = s.request("NONE")
        s.step([s.dynamics(), Frame(f.can_id, f.data, timestamp_s=2.0 + t)])
    assert (s.ecu.dtc == "FOREIGN_FLOOD") is flood


def test_the_intruder_is_the_sequence_that_is_not_ours_even_when_it_came_first(db):
    """An intruder that starts while the gateway is silent is the older sequence; once the
    gateway's own sequence qualifies and the two interleave, the report names the intruder's
    sequence, counter and mode, not ours. (Without SecOC the intruder's frames alone did
    brake while it was the only sender: a CRC-valid stream cannot be told from ours.)"""
    s = booted(db)
    s.cycle(n=15)  # 150 ms without requests: the gateway's sequence is forgotten
    ic = [7]

    def intruder():
        f = s.request("FULL", 9.0, counter=ic[0])
        ic[0] = (ic[0] + 1) % 16
        return f

    for k in range(12):  # every 40 ms
        s.step([s.dynamics()] + ([intruder()] if k % 4 == 0 else []))
    intruder_seq = s.ecu._sequences.sequences[-1].ident
    for k in range(3):  # the gateway comes back every 10 ms; the intruder's next frame at k = 2
        s.step([s.dynamics(), s.request("NONE")] + ([intruder()] if k == 2 else []))
    rep = s.ecu.foreign
    assert s.ecu.state == "FAULT" and rep["dtc"] == "FOREIGN_SEQUENCE"
    assert rep["sequence"] == intruder_seq
    assert rep["mode"] == "FULL" and rep["counter"] == (ic[0] - 1) % 16


def test_an_undefined_mode_of_an_intruder_is_reported_by_its_raw_value(db):
    s = Sim(DB, BrakeEcu(DB, EcuLimits(foreign_sender_action="keep")))
    s.boot()
    c = 8
    for _ in range(6):
        values = {sig.name: 0 for sig in REQ.signals}
        values["REQUEST_MODE"] = 9  # no such mode in the DBC
        from dbc.e2e import protect
        rogue = Frame(REQ.frame_id, protect(REQ, REQ.encode(values, scaling=False, strict=False), c))
        c = (c + 1) % 16
        s.step([s.dynamics(), s.request("NONE"), rogue])
    assert s.ecu.foreign is not None and s.ecu.foreign["mode"] == "RAW_9"


@pytest.mark.parametrize("after_s, refused", [(0.035, True), (0.035 + US, False)])
def test_off_sequence_frames_are_refused_for_foreign_alive_s_after_the_last_evidence(
        after_s, refused):
    """keep: for foreign_alive_s (35 ms, the edge included) after the last foreign evidence, a
    frame off the qualified sequence is refused as FOREIGN_SENDER before the E2E check; after
    that it is judged by E2E like any frame (a counter jump: COUNTER)."""
    s = Sim(DB, BrakeEcu(DB, EcuLimits(foreign_sender_action="keep")))
    s.boot()
    s.cycle("FULL", 6.0, n=10)
    _with_rogue(s, 6)  # an intruder half a cycle after each of our frames, its own counter
    assert s.ecu.foreign_sender
    s.cycle("FULL", 6.0, n=6)  # the intruder is gone; our frames see it interleaved for 35 ms
    t_evidence = s.ecu.foreign["last_seen_s"]
    assert t_evidence < s.t - CYCLE_S
    c0 = dict(s.ecu.counters)
    # a counter that continues neither our sequence nor the intruder's (last 13, silent for
    # ~65 ms: steps of up to 8 would still continue it)
    ours = (s.req_counter - 1) % 16
    c = next(c for c in range(16) if (c - 13) % 16 > 10 and (c - ours) % 16 > 3)
    stray = s.request("FULL", 6.0, counter=c)
    s.step([stray], dt=round(t_evidence + after_s - s.t, 6))
    assert s.ecu.reject_reason == ("FOREIGN_SENDER" if refused else "COUNTER")
    assert s.ecu.counters["FOREIGN_SENDER"] - c0["FOREIGN_SENDER"] == (1 if refused else 0)


def test_a_counter_jump_is_a_counter_error_not_requalifying(db):
    s = engaged(db)
    c0 = s.ecu.counters["COUNTER"]
    s.step([s.dynamics(), s.request("FULL", 6.0, counter=(s.req_counter + 5) % 16)])
    assert s.ecu.reject_reason == "COUNTER" and s.ecu.counters["COUNTER"] == c0 + 1
    s = engaged(db)
    s.req_counter = (s.req_counter - 1) % 16  # the same counter again: REPEATED
    s.step([s.dynamics(), s.request("FULL", 6.0)])
    assert s.ecu.reject_reason == "COUNTER" and s.ecu.request_accepted is False


@pytest.mark.parametrize("gap_s, after", [(0.02, 7.5), (0.03, 8.0), (0.03 + US, 5.0)])
def test_a_request_exactly_request_timeout_after_the_last_one_continues_it(db, gap_s, after):
    """FULL 8 m/s^2, risen to 2.5 in its first 10 ms; the next frame comes after a gap in the
    steps. Within request_timeout_s (30 ms, the edge included) the request was in force the
    whole time and the rise covers the gap (250 m/s^3 x gap, up to the target); after it the
    request had lapsed and the brake rises from now (one 10 ms task period: +2.5)."""
    s = booted(db)
    s.step([s.dynamics(), s.request("FULL", 8.0)])
    assert s.ecu.commanded_decel_mps2 == pytest.approx(2.5)
    s.step([s.dynamics(), s.request("FULL", 8.0)], dt=gap_s)
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == pytest.approx(after)


# -- the rise and fall limiter over the step -----------------------------------------------------
def test_the_rise_in_the_step_a_request_arrives_is_exactly_one_period(db):
    s = booted(db)
    s.step([s.dynamics(), s.request("FULL", 8.0)])
    assert s.ecu.commanded_decel_mps2 == 2.5  # 250 m/s^3 x 10 ms, nothing less


def test_a_lower_request_after_a_timeout_falls_at_its_rate_over_the_whole_late_step(db):
    """After a timeout the brake ramps out; a FULL 4 m/s^2 (below what is still commanded)
    arrives in a step 50 ms late: the target rose (from 0), but the command falls towards it at
    the normal release rate (50 m/s^3) over the whole 50 ms, not over one task period."""
    s = engaged(db, decel=8.0)
    s.cycle(n=5)
    assert s.ecu.state == "TIMEOUT"
    s.step([s.dynamics(), s.request("FULL", 4.0)])  # re-qualifies the E2E reference only
    c0 = s.ecu.commanded_decel_mps2
    s.step([s.dynamics(), s.request("FULL", 4.0)], dt=0.05)
    assert s.ecu.state == "ACTIVE"
    assert s.ecu.commanded_decel_mps2 == pytest.approx(max(4.0, c0 - 50.0 * 0.05), abs=1e-9)


def test_the_hydraulics_run_on_the_ecu_clock(db):
    """The ECU's actual deceleration is exactly the hydraulic model's response to its
    commanded deceleration at the step times."""
    from firmware_sim import HydraulicModel

    s = booted(db)
    hyd = HydraulicModel()
    ecu_first = s.t
    hyd.update(ecu_first, 0.0)
    for k in range(40):
        s.step([s.dynamics(), s.request("FULL" if k < 25 else "NONE", 7.0)],
               dt=0.007 if k % 3 else 0.013)
        hyd.update(s.t, s.ecu.commanded_decel_mps2)
        assert s.ecu.actual_decel_mps2 == hyd.decel_mps2, k
