"""What the brake ECU reports about each decision: REQUEST_ACCEPTED (a bool), REJECT_REASON and
the per-reason counters, which count request frames (one per frame, none for a step without
one). A technician reads these from the status frame and the counters; each path of the state
machine is walked here with the simulated clock. (Written against the survivors of the
mutation run of ``firmware_sim/core.py``, docs/mutation-report.md.)"""
from __future__ import annotations

import pytest

from firmware_sim import BrakeEcu, EcuLimits, Frame
from test_ecu_core import INIT_S, Sim
from test_ecu_safety import (CYCLE_S, STANDSTILL_HOLD_S, US, _brake_cut_by_a_timeout_at_crawl_speed,
                             booted, engaged)


def delta(before: dict, after: dict) -> dict:
    return {k: after.get(k, 0) - before.get(k, 0) for k in set(before) | set(after)
            if after.get(k, 0) != before.get(k, 0)}


def decision(ecu):
    return ecu.request_accepted, ecu.reject_reason


def test_override_walk_reports_each_decision_and_counts_frames_only(db):
    s = engaged(db, decel=3.0)
    s.brake_pct = 80.0  # the driver brakes harder than asked
    c0 = dict(s.ecu.counters)
    s.cycle("FULL", 3.0)
    assert s.ecu.state == "OVERRIDE"
    assert decision(s.ecu) == (False, "DRIVER_OVERRIDE") and s.ecu.request_accepted is False
    assert delta(c0, s.ecu.counters) == {"DRIVER_OVERRIDE": 1}
    # still asked to brake while overridden: each frame is one DRIVER_OVERRIDE
    c0 = dict(s.ecu.counters)
    s.cycle("FULL", 3.0, n=4)
    assert s.ecu.request_accepted is False and s.ecu.reject_reason == "DRIVER_OVERRIDE"
    assert delta(c0, s.ecu.counters) == {"DRIVER_OVERRIDE": 4}
    # the requests stop: OVERRIDE holds, says so, and counts nothing (no frame, no TIMEOUT)
    c0 = dict(s.ecu.counters)
    s.cycle(n=6)
    assert s.ecu.state == "OVERRIDE"
    assert s.ecu.request_accepted is False and s.ecu.reject_reason == "DRIVER_OVERRIDE"
    assert delta(c0, s.ecu.counters) == {}
    # NONE while the foot is still on the pedal: honoured (nothing to do), still OVERRIDE; the
    # first frame after the silence only re-qualifies the E2E reference
    c0 = dict(s.ecu.counters)
    s.cycle("NONE", n=3)
    assert s.ecu.state == "OVERRIDE"
    assert s.ecu.request_accepted is True and s.ecu.reject_reason == "NONE"
    assert delta(c0, s.ecu.counters) == {"REQUALIFYING": 1, "ACCEPTED": 2}
    # released and NONE: back to STANDBY, one ACCEPTED per frame
    s.brake_pct = 0.0
    c0 = dict(s.ecu.counters)
    s.cycle("NONE", n=2)
    assert s.ecu.state == "STANDBY"
    assert s.ecu.request_accepted is True and s.ecu.reject_reason == "NONE"
    assert delta(c0, s.ecu.counters) == {"ACCEPTED": 2}


def test_each_timeout_counts_once_and_reports_timeout(db):
    s = engaged(db)
    c0 = dict(s.ecu.counters)
    s.cycle(n=5)  # requests stop for 50 ms: one timeout, however many steps it lasts
    assert s.ecu.state == "TIMEOUT"
    assert s.ecu.request_accepted is False and s.ecu.reject_reason == "TIMEOUT"
    assert delta(c0, s.ecu.counters) == {"TIMEOUT": 1}
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted is True
    s.cycle(n=5)
    assert s.ecu.counters["TIMEOUT"] == c0.get("TIMEOUT", 0) + 2


def test_before_any_request_the_reason_is_none_not_timeout(db):
    """An ECU that never saw a request frame is not in TIMEOUT: it says NONE (nothing asked)."""
    s = Sim(db)
    s.ecu.step(s.t, [])
    s.cycle(dt=INIT_S)
    s.cycle(n=10)  # dynamics only
    assert s.ecu.state == "STANDBY"
    assert s.ecu.request_accepted is False and s.ecu.reject_reason == "NONE"
    assert s.ecu.counters.get("TIMEOUT", 0) == 0


def test_not_armed_is_a_plain_false(db):
    s = booted(db, dynamics=False)
    s.cycle("FULL", 8.0, n=3)
    assert s.ecu.request_accepted is False and s.ecu.reject_reason == "NOT_ARMED"


def test_each_frame_of_a_standstill_hold_is_accepted_and_counted(db):
    s = engaged(db, decel=8.0)
    s.speed_kmh = 0.0
    s.cycle("FULL", 8.0)
    c0 = dict(s.ecu.counters)
    s.cycle("FULL", 8.0, n=20)
    assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted is True
    assert delta(c0, s.ecu.counters) == {"ACCEPTED": 20}


@pytest.mark.parametrize("after_s, resumes", [(STANDSTILL_HOLD_S, True),
                                              (STANDSTILL_HOLD_S + US, False)])
def test_resuming_after_a_timeout_exactly_at_the_hold_time(db, after_s, resumes):
    """A brake cut by a request timeout below the arm speed resumes when the requests come
    back at most standstill_hold_max_s after the cut (exactly then included)."""
    s, t_cut = _brake_cut_by_a_timeout_at_crawl_speed(db)
    while round(t_cut + after_s - s.t, 6) > 2 * CYCLE_S:
        s.cycle()
    # the first frame after the silence re-qualifies the E2E reference; the second one decides
    s.step([s.dynamics(), s.request("FULL", 6.0)], dt=round(t_cut + after_s - CYCLE_S - s.t, 6))
    assert s.ecu.reject_reason == "REQUALIFYING"
    s.cycle("FULL", 6.0)
    assert round(s.t - t_cut, 6) == round(after_s, 6)
    if resumes:
        assert s.ecu.state == "ACTIVE" and s.ecu.reject_reason == "NONE"
    else:
        assert s.ecu.state != "ACTIVE" and s.ecu.reject_reason == "STANDSTILL"


def test_each_accepted_braking_frame_is_counted(db):
    s = engaged(db)
    c0 = dict(s.ecu.counters)
    s.cycle("FULL", 6.0, n=7)
    assert delta(c0, s.ecu.counters) == {"ACCEPTED": 7}


def test_a_refused_request_says_rejected_on_the_bus(db):
    s = booted(db, dynamics=False)
    s.cycle("FULL", 8.0, n=3)
    st = s.status.decode(s.tx[-1][1].data)
    assert st["REQUEST_ACCEPTED"] == "REJECTED" and st["REJECT_REASON"] == "NOT_ARMED"


def test_standstill_refusal_is_a_plain_false(db):
    s = booted(db, speed_kmh=0.0)
    s.cycle("FULL", 6.0, n=3)
    assert s.ecu.request_accepted is False and s.ecu.reject_reason == "STANDSTILL"


def test_prefill_is_held_at_standstill_as_it_was_asked(db):
    """PREFILL started while moving and held below the arm speed keeps its pressure without
    deceleration; FULL held there is deceleration without the prefill offset."""
    s = engaged(db, mode="PREFILL")
    s.speed_kmh = 0.0
    s.cycle("PREFILL", 0.0, n=100)
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == 0.0
    assert s.ecu.brake_pressure_bar == pytest.approx(3.0, abs=0.01)  # the prefill, lagged
    f = engaged(db, decel=6.0)
    f.speed_kmh = 0.0
    f.cycle("FULL", 6.0, n=100)
    assert f.ecu.state == "ACTIVE"
    assert f.ecu.brake_pressure_bar == pytest.approx(10.0 * f.ecu.actual_decel_mps2, rel=1e-9)


def test_status_frame_is_a_standard_frame(db):
    s = booted(db)
    assert all(f.is_extended is False for _, f in s.tx)


# -- the status schedule: the ECU's own 10 ms grid from its first step ---------------------------
def _status_times(db, t0, steps):
    s = Sim(db, t0=t0)
    s.ecu.step(s.t, [])
    s.tx.append((s.t, None))  # the first status frame goes out at the first step
    for dt in steps:
        s.step(dt=dt)
    return [round(t - t0, 6) for t, _ in s.tx]


def test_status_frames_keep_the_phase_of_the_first_step(db):
    """Started at t0 = 100.0037 s (not on a multiple of 10 ms), stepped every 1 ms: a status
    frame every 10 ms after t0, on t0's own grid."""
    times = _status_times(db, 100.0037, [0.001] * 50)
    assert times == [round(0.01 * k, 6) for k in range(6)]


@pytest.mark.parametrize("gap_s", [0.02, 0.035, 0.05])
def test_a_late_step_sends_once_and_the_grid_goes_on(db, gap_s):
    """A step that comes gap_s late sends one status frame (late), and the next one comes on
    the next slot of the original grid: never a burst, never a shifted grid, no slot skipped
    beyond those the gap covered."""
    times = _status_times(db, 100.0037, [0.001] * 5 + [round(gap_s - 0.005, 6)] + [0.001] * 30)
    late = round(gap_s, 6)
    nxt = round((int(gap_s / 0.01 + 1e-9) + 1) * 0.01, 6)
    assert times[:3] == [0.0, late, nxt]
    assert all(round(b - a, 6) == 0.01 for a, b in zip(times[2:], times[3:]))


# -- a power cycle is a new ECU -----------------------------------------------------------------
def _scripted_run(db, ecu):
    """A fixed run with a counter jump of 4, a 120 ms dynamics gap whose first frame after it
    says the driver brakes, crawl speed and a request beyond the (reduced) hydraulic maximum;
    returns every status frame (time, bytes)."""
    s = Sim(db, ecu=ecu)
    s.boot()
    s.cycle("FULL", 10.0, n=10)
    s.req_counter = (s.req_counter + 3) % 16  # a step of 4: inside max_delta_counter = 5
    s.cycle("FULL", 10.0, n=10)
    s.send_dynamics = False
    s.cycle("FULL", 10.0, n=12)
    s.send_dynamics, s.brake_pct = True, 80.0  # the first frame after the gap: driver brakes
    s.cycle("FULL", 10.0, n=3)
    s.brake_pct, s.speed_kmh = 0.0, 3.0
    s.cycle("NONE", n=5)
    s.cycle("FULL", 10.0, n=5)
    return [(t, bytes(f.data)) for t, f in s.tx]


def _configs():
    from dbc.e2e import E2EConfig
    from firmware_sim import HydraulicParams

    return {"limits": dict(limits=EcuLimits(dynamics_timeout_s=0.15)),
            "e2e": dict(e2e=E2EConfig(max_delta_counter=5)),
            "hydraulics": dict(hydraulics=HydraulicParams(max_decel_mps2=6.0))}


@pytest.mark.parametrize("which", ["limits", "e2e", "hydraulics"])
def test_reset_is_a_new_ecu_with_the_same_configuration(db, which):
    """A power cycle (reset) gives what a new ECU with the same limits, E2E configuration and
    hydraulics gives, frame for frame; and each of these settings changes the run (so a reset
    that fell back to a default would show)."""
    kw = _configs()[which]
    fresh = _scripted_run(db, BrakeEcu(db, **kw))
    used = BrakeEcu(db, **kw)
    _scripted_run(db, used)
    used.reset()
    assert _scripted_run(db, used) == fresh
    assert _scripted_run(db, BrakeEcu(db)) != fresh


def test_status_values_beyond_the_dbc_range_are_sent_as_its_limit(db):
    """A brake line stronger than the DBC can carry (30 bar per m/s^2: 300 bar at 10 m/s^2,
    BRAKE_PRESSURE ends at 250) reports 250, never a wrapped raw value."""
    from firmware_sim import HydraulicParams

    s = Sim(db, BrakeEcu(db, hydraulics=HydraulicParams(pressure_bar_per_mps2=30.0)))
    s.boot()
    s.cycle("FULL", 10.0, n=150)
    assert s.ecu.brake_pressure_bar > 290.0
    st = s.status.decode(s.tx[-1][1].data)
    assert st["BRAKE_PRESSURE"] == 250.0 and st["ACTUAL_DECEL"] == pytest.approx(10.0, abs=0.02)
