"""Brake ECU core: hydraulics, status frames, state machine walk-through, mode semantics.

The numbers below restate the brake ECU specification (README "Simulated brake ECU") on purpose instead of
importing them: changing a calibration in firmware_sim/limits.py must break a test.
"""
from __future__ import annotations

import math

import pytest

from dbc.e2e import check_crc, protect
from firmware_sim import BrakeEcu, EcuLimits, Frame, HydraulicModel, HydraulicParams
from firmware_sim.core import first_order_lag, rate_limit

CYCLE_S = 0.010
INIT_S = 0.050
DEAD_TIME_S = 0.030
TAU_S = 0.120
MAX_DECEL_MPS2 = 10.0
BAR_PER_MPS2 = 10.0
PREFILL_BAR = 3.0
RISE_MPS3 = 250.0
FALL_MPS3 = 50.0


class Sim:
    """Drives one BrakeEcu with a simulated clock; frames packed by DBC signal name only."""

    def __init__(self, db, ecu=None, t0=100.0):
        self.db = db
        self.ecu = ecu if ecu is not None else BrakeEcu(db)
        self.req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
        self.dyn = db.get_message_by_name("VEHICLE_DYNAMICS")
        self.status = db.get_message_by_name("BRAKE_ECU_STATUS")
        self.t = t0
        self.req_counter = 0
        self.dyn_counter = 0
        self.speed_kmh = 50.0
        self.brake_pct = 0.0
        self.accel_pct = 0.0
        self.send_dynamics = True
        self.tx: list[tuple[float, Frame]] = []

    def request(self, mode="FULL", decel=0.0, counter=None):
        if counter is None:
            counter, self.req_counter = self.req_counter, (self.req_counter + 1) % 16
        values = {s.name: 0 for s in self.req.signals}
        values.update(REQUEST_MODE=mode, TARGET_DECEL=decel, CONFIDENCE=90, TTC=1.0)
        return Frame(self.req.frame_id, protect(self.req, self.req.encode(values, strict=False),
                                                counter))

    def dynamics(self):
        counter, self.dyn_counter = self.dyn_counter, (self.dyn_counter + 1) % 16
        values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": self.speed_kmh, "EGO_ACCEL": 0.0,
                  "BRAKE_PEDAL": self.brake_pct, "ACCEL_PEDAL": self.accel_pct}
        return Frame(self.dyn.frame_id, protect(self.dyn, self.dyn.encode(values, strict=False),
                                                counter))

    def step(self, frames=(), dt=CYCLE_S):
        self.t = round(self.t + dt, 6)
        out = self.ecu.step(self.t, list(frames))
        self.tx.extend((self.t, f) for f in out)
        return out

    def cycle(self, mode=None, decel=0.0, n=1, dt=CYCLE_S):
        for _ in range(n):
            frames = [self.dynamics()] if self.send_dynamics else []
            if mode is not None:
                frames.append(self.request(mode, decel))
            self.step(frames, dt)

    def boot(self):
        self.ecu.step(self.t, [])
        self.cycle(dt=INIT_S)  # INIT is over after 50 ms
        self.cycle("NONE", n=2)  # E2E: two good frames in sequence make the request usable
        assert self.ecu.state == "STANDBY" and self.ecu.request_accepted

    def decoded(self):
        return [(t, self.status.decode(f.data)) for t, f in self.tx]


@pytest.fixture
def sim(db):
    s = Sim(db)
    s.boot()
    return s


# -- physics helpers ---------------------------------------------------------------------------
def test_first_order_lag_is_exact_exponential():
    assert first_order_lag(0.0, 10.0, TAU_S, TAU_S) == pytest.approx(10 * (1 - math.exp(-1)))
    x = 0.0
    for _ in range(120):  # 120 x 1 ms == one tau in one go
        x = first_order_lag(x, 10.0, 0.001, TAU_S)
    assert x == pytest.approx(first_order_lag(0.0, 10.0, 0.120, TAU_S))
    assert first_order_lag(3.0, 10.0, 0.0, TAU_S) == 3.0


def test_rate_limit_rises_and_falls_at_its_rates():
    assert rate_limit(0.0, 10.0, 0.01, 250.0, 50.0) == pytest.approx(2.5)
    assert rate_limit(10.0, 0.0, 0.01, 250.0, 50.0) == pytest.approx(9.5)
    assert rate_limit(1.0, 0.0, 0.01, 250.0, math.inf) == 0.0
    assert rate_limit(9.9, 10.0, 1.0, 250.0, 50.0) == 10.0  # never overshoots


# -- hydraulic model ---------------------------------------------------------------------------
def _step_response(dt_s, t_end_s=1.0, demand=10.0):
    hyd = HydraulicModel()
    hyd.update(0.0, demand)
    out, t = [(0.0, 0.0)], 0.0
    n = int(round(t_end_s / dt_s))
    for k in range(1, n + 1):
        t = k * dt_s
        hyd.update(t, demand)
        out.append((t, hyd.decel_mps2))
    return hyd, out


def test_hydraulic_dead_time_then_63_percent_at_tau_then_saturation():
    hyd, trace = _step_response(0.001)
    before = [a for t, a in trace if t <= DEAD_TIME_S + 1e-9]
    assert max(before) == 0.0, "nothing moves within the 30 ms dead time"
    after = dict((round(t, 3), a) for t, a in trace)
    assert after[round(DEAD_TIME_S + 0.001, 3)] > 0.0
    assert after[round(DEAD_TIME_S + TAU_S, 3)] == pytest.approx(MAX_DECEL_MPS2 * (1 - math.exp(-1)),
                                                                 abs=0.01)
    assert after[round(DEAD_TIME_S + 3 * TAU_S, 3)] == pytest.approx(9.502, abs=0.01)
    assert max(a for _, a in trace) <= MAX_DECEL_MPS2
    assert hyd.pressure_bar == pytest.approx(BAR_PER_MPS2 * hyd.decel_mps2)


def test_hydraulic_response_does_not_depend_on_step_size():
    fine = dict((round(t, 3), a) for t, a in _step_response(0.001, 0.5, 6.0)[1])
    coarse = dict((round(t, 3), a) for t, a in _step_response(0.010, 0.5, 6.0)[1])
    for t in (0.03, 0.05, 0.12, 0.15, 0.3, 0.5):
        assert coarse[t] == pytest.approx(fine[t], abs=1e-9)
    once = HydraulicModel()
    once.update(0.0, 6.0)
    once.update(0.5, 6.0)
    assert once.decel_mps2 == pytest.approx(fine[0.5], abs=1e-9)


def test_hydraulic_demand_above_max_saturates_and_release_decays():
    hyd = HydraulicModel()
    hyd.update(0.0, 25.0)
    hyd.update(2.0, 0.0)
    assert hyd.decel_mps2 == pytest.approx(MAX_DECEL_MPS2, abs=1e-6)
    hyd.update(2.0 + DEAD_TIME_S, 0.0)
    assert hyd.decel_mps2 == pytest.approx(MAX_DECEL_MPS2, abs=1e-6)  # release has dead time too
    hyd.update(2.0 + DEAD_TIME_S + TAU_S, 0.0)
    assert hyd.decel_mps2 == pytest.approx(MAX_DECEL_MPS2 * math.exp(-1), abs=0.01)
    hyd.update(10.0, 0.0)
    assert hyd.decel_mps2 == 0.0 and hyd.pressure_bar == 0.0


def test_hydraulic_prefill_builds_pressure_without_deceleration():
    hyd = HydraulicModel()
    hyd.update(0.0, 0.0, PREFILL_BAR)
    hyd.update(1.0, 0.0, PREFILL_BAR)
    assert hyd.decel_mps2 == 0.0
    assert hyd.pressure_bar == pytest.approx(PREFILL_BAR, abs=1e-3)


def test_hydraulic_params_and_limits_reject_nonsense():
    with pytest.raises(ValueError):
        HydraulicParams(tau_s=0)
    with pytest.raises(ValueError):
        HydraulicParams(dead_time_s=-0.01)
    with pytest.raises(ValueError):
        EcuLimits(request_timeout_s=float("nan"))
    with pytest.raises(ValueError):
        EcuLimits(pedal_released_max_pct=50.0)  # above the override threshold: no exit
    with pytest.raises(ValueError, match="foreign_sender_action"):
        EcuLimits(foreign_sender_action="ignore")
    with pytest.raises(ValueError, match="foreign_alive_s"):
        EcuLimits(foreign_alive_s=0.2, foreign_sequence_live_s=0.1)
    with pytest.raises(ValueError, match="foreign_confirm_frames"):
        EcuLimits(foreign_confirm_frames=0)
    with pytest.raises(TypeError):
        EcuLimits(arm_speed_min_kmh="5")


# -- status frames -----------------------------------------------------------------------------
def test_status_every_10ms_of_now_with_consecutive_counters_and_valid_crc(db):
    s = Sim(db, t0=7.0)
    s.ecu.step(s.t, [])
    for _ in range(400):  # 1 ms steps for 0.4 s
        frames = [s.dynamics()] if _ % 10 == 0 else []
        s.step(frames, dt=0.001)
    times = [t for t, _ in s.tx]
    assert len(times) == 40
    gaps = {round(b - a, 6) for a, b in zip(times, times[1:])}
    assert gaps == {CYCLE_S}
    counters = [s.status.decode(f.data)["COUNTER"] for _, f in s.tx]
    assert counters == [(counters[0] + i) % 16 for i in range(len(counters))]
    for _, f in s.tx:
        assert f.can_id == s.status.frame_id and not f.is_extended and len(f.data) == 8
        assert check_crc(s.status, f.data)


def test_status_at_most_one_per_step_when_steps_are_late(db):
    s = Sim(db)
    s.ecu.step(s.t, [])
    for _ in range(10):
        s.step(dt=0.025)
    assert len(s.tx) == 10  # one per late step, never a burst of stale copies
    counters = [s.status.decode(f.data)["COUNTER"] for _, f in s.tx]
    assert counters == list(range(1, 11))


def test_status_reports_state_decel_pressure_and_acceptance(sim):
    sim.cycle("FULL", 6.0, n=60)
    t, st = sim.decoded()[-1]
    assert st["ECU_STATE"] == "ACTIVE"
    assert st["REQUEST_ACCEPTED"] == "ACCEPTED" and st["REJECT_REASON"] == "NONE"
    assert st["COMMANDED_DECEL"] == pytest.approx(6.0, abs=0.01)
    assert st["ACTUAL_DECEL"] == pytest.approx(sim.ecu.actual_decel_mps2, abs=0.011)
    assert st["BRAKE_PRESSURE"] == pytest.approx(sim.ecu.brake_pressure_bar, abs=0.26)
    assert st["BRAKE_PRESSURE"] == pytest.approx(BAR_PER_MPS2 * st["ACTUAL_DECEL"], abs=0.5)
    assert 5.5 < st["ACTUAL_DECEL"] <= 6.0


# -- start-up ----------------------------------------------------------------------------------
def test_init_then_standby_and_frames_during_init_are_ignored(db):
    s = Sim(db)
    states = []
    s.ecu.step(s.t, [])
    states.append(s.ecu.state)
    for _ in range(4):
        s.cycle("FULL", 8.0)
        states.append(s.ecu.state)
        assert s.ecu.commanded_decel_mps2 == 0.0
    assert states == ["INIT"] * 5  # 0..40 ms
    s.cycle("FULL", 8.0)  # 50 ms: INIT over
    assert s.ecu.state != "INIT"
    assert s.ecu.counters["IGNORED"] == 8
    assert [st["ECU_STATE"] for _, st in s.decoded()][:4] == ["INIT"] * 4


def test_closed_by_default_standby_without_requests(db):
    s = Sim(db)
    s.ecu.step(s.t, [])
    s.cycle(n=100)  # armed by dynamics, but nobody asks for braking
    assert s.ecu.state == "STANDBY"
    assert s.ecu.commanded_decel_mps2 == 0.0 and s.ecu.actual_decel_mps2 == 0.0
    assert not s.ecu.request_accepted


def test_reset_is_a_power_cycle(sim):
    sim.cycle("FULL", 5.0, n=20)
    assert sim.ecu.state == "ACTIVE"
    sim.ecu.reset()
    assert sim.ecu.state == "INIT" and sim.ecu.actual_decel_mps2 == 0.0
    assert sim.ecu.counters["ACCEPTED"] == 0
    sim.boot()
    sim.cycle("FULL", 5.0, n=5)
    assert sim.ecu.state == "ACTIVE"


# -- mode semantics ----------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["NONE", "WARN"])
def test_none_and_warn_never_decelerate(sim, mode):
    sim.cycle(mode, 8.0, n=50)
    assert sim.ecu.state == "STANDBY" and sim.ecu.request_accepted
    assert sim.ecu.commanded_decel_mps2 == 0.0
    assert sim.ecu.actual_decel_mps2 == 0.0 and sim.ecu.brake_pressure_bar == 0.0


def test_prefill_builds_prefill_pressure_only(sim):
    sim.cycle("PREFILL", 8.0, n=100)
    assert sim.ecu.state == "ACTIVE" and sim.ecu.request_accepted
    assert sim.ecu.commanded_decel_mps2 == 0.0 and sim.ecu.actual_decel_mps2 == 0.0
    assert sim.ecu.brake_pressure_bar == pytest.approx(PREFILL_BAR, abs=0.01)
    sim.cycle("NONE", n=100)
    assert sim.ecu.state == "STANDBY" and sim.ecu.brake_pressure_bar < 0.01
    assert sim.decoded()[-1][1]["BRAKE_PRESSURE"] == 0.0


@pytest.mark.parametrize("mode", ["PARTIAL", "FULL"])
def test_partial_and_full_follow_target_within_jerk_limit(sim, mode):
    prev, t_prev = sim.ecu.commanded_decel_mps2, sim.t
    trace = []
    for _ in range(10):
        sim.cycle(mode, 7.0)
        c = sim.ecu.commanded_decel_mps2
        assert c - prev <= RISE_MPS3 * (sim.t - t_prev) + 1e-9
        trace.append(c)
        prev, t_prev = c, sim.t
    assert trace[0] == pytest.approx(RISE_MPS3 * CYCLE_S)
    assert trace[-1] == pytest.approx(7.0)
    sim.cycle(mode, 3.0)  # asking for less releases at the request release rate
    assert sim.ecu.commanded_decel_mps2 == pytest.approx(7.0 - FALL_MPS3 * CYCLE_S)
    sim.cycle("NONE", n=1)
    assert sim.ecu.state == "STANDBY"
    assert sim.ecu.commanded_decel_mps2 == pytest.approx(7.0 - 2 * FALL_MPS3 * CYCLE_S)
    sim.cycle("NONE", n=30)
    assert sim.ecu.commanded_decel_mps2 == 0.0


def test_end_to_end_delay_from_request_to_deceleration(db):
    fast = BrakeEcu(db, EcuLimits(decel_rise_rate_max_mps3=1e6))
    s = Sim(db, fast)
    s.boot()
    s.cycle("FULL", 10.0)
    t_acc = s.t
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == 10.0
    seen = {}
    for _ in range(300):
        frames = [s.dynamics()] + ([s.request("FULL", 10.0)] if _ % 10 == 9 else [])
        s.step(frames, dt=0.001)
        seen[round(s.t - t_acc, 3)] = s.ecu.actual_decel_mps2
    assert seen[DEAD_TIME_S] == 0.0 and seen[DEAD_TIME_S + 0.001] > 0.0
    assert seen[round(DEAD_TIME_S + TAU_S, 3)] == pytest.approx(6.32, abs=0.02)


def test_default_calibration_reaches_95_percent_in_half_a_second(sim):
    sim.cycle("FULL", 10.0, n=50)
    assert sim.ecu.actual_decel_mps2 >= 0.95 * MAX_DECEL_MPS2
    assert sim.ecu.actual_decel_mps2 <= MAX_DECEL_MPS2


def test_firmware_sim_never_imports_vcas_or_actuation():
    """The ECU is an independent implementation of the DBC contract (dependency direction)."""
    import ast
    from pathlib import Path

    import firmware_sim

    roots = set()
    for path in Path(firmware_sim.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                roots.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                roots.add(node.module.split(".")[0])
    assert "dbc" in roots and "can" in roots
    assert not roots & {"vcas", "actuation", "hil", "bench"}, roots


def test_a_dbc_without_the_ecu_messages_is_a_contract_error():
    import cantools

    from dbc import ContractError

    foreign = cantools.database.load_string(
        'VERSION ""\nBU_: A\nBO_ 5 X: 8 A\n SG_ S : 0|8@1+ (1,0) [0|255] "" A\n', strict=True)
    with pytest.raises(ContractError, match="VCAS_BRAKE_REQUEST"):
        BrakeEcu(foreign)


# -- tests added for surviving mutants (docs/mutation-report.md, firmware_sim/core.py) ----------
def test_no_time_passed_changes_nothing():
    """dt 0 (a repeated step at the same time, or a clock held after stepping back) leaves the
    brake exactly where it is: no lag step (u + (x - u) is not x in floating point), and no
    release, not even an immediate one; a negative dt moves nothing either."""
    assert first_order_lag(0.1, 9.7, 0.0, TAU_S) == 0.1
    assert rate_limit(5.0, 0.0, 0.0, 250.0, math.inf) == 5.0
    assert rate_limit(0.0, 5.0, -0.01, 250.0, 50.0) == 0.0
    assert rate_limit(5.0, 0.0, -0.01, 250.0, 50.0) == 5.0


def test_a_late_step_continues_a_rise_that_began_before_it(db):
    """The rise limiter counts real elapsed time from when the target rose: a step 20 ms late
    during a brake that is still ramping to an unchanged target ramps over all 20 ms (the same
    deceleration as two 10 ms steps), not just one task period."""
    results = []
    for late in (False, True):
        s = Sim(db)
        s.boot()
        s.cycle("FULL", 8.0)  # the ramp starts: 2.5 m/s^2 after 10 ms at 250 m/s^3
        if late:
            s.cycle("FULL", 8.0, dt=0.020)  # the same target again, one step 20 ms late
        else:
            s.cycle("FULL", 8.0, n=2)
        results.append(s.ecu.commanded_decel_mps2)
    assert results[0] == pytest.approx(3 * RISE_MPS3 * CYCLE_S)  # 7.5, still below 8
    assert results[1] == pytest.approx(results[0])
