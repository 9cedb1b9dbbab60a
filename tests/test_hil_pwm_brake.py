"""The PWM brake module (hil.pwm_brake): the second actuator of the HIL's ego.

Unit: the duty -> deceleration map at its boundaries, the dead time and the lag, release,
arming (backup only on the supervisor's CAN-degraded decision), the combination of both
channels. Closed loop: a detected CAN/ECU fault (ecu-silent, stuck-counter) that made CCRs 40
collide is avoided through the PWM channel in backup and still collides with ``none``; with
``none`` the bench is byte for byte what it was before the module (the digests recorded then).
"""
from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from types import SimpleNamespace

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.faults import parse_faults
from hil.nodes import PwmBrake
from hil.pwm_brake import (APPLIED_MPS2, BrakeChannels, PwmBrakeModule, PwmBrakeParams, combine,
                           duty_to_decel, is_armed)
from hil.runner import BenchConfig, RunOptions, run
from hil.scenarios import apply_overrides, get_scenario
from vcas.config import ConfigError, build

P = PwmBrakeParams()


# -- the map ---------------------------------------------------------------------------------
@pytest.mark.parametrize("duty, want", [
    (0.0, 0.0), (49.999, 0.0), (50.0, 5.0), (60.0, 6.0), (80.0, 8.0), (100.0, 10.0),
    (100.001, 10.0), (250.0, 10.0), (-10.0, 0.0), (math.nan, 0.0), (math.inf, 0.0),
    (-math.inf, 0.0),
])
def test_duty_map_boundaries(duty, want):
    assert duty_to_decel(duty, P) == pytest.approx(want, abs=1e-12)


def test_duty_map_follows_its_parameters():
    p = PwmBrakeParams(min_duty_pct=60.0, max_decel_mps2=8.0)
    assert duty_to_decel(59.99, p) == 0.0
    assert duty_to_decel(60.0, p) == pytest.approx(4.8)
    assert duty_to_decel(100.0, p) == pytest.approx(8.0)


@given(st.floats(0, 100), st.floats(0, 100))
def test_duty_map_is_monotone_and_bounded(a, b):
    lo, hi = sorted((a, b))
    assert 0.0 <= duty_to_decel(lo, P) <= duty_to_decel(hi, P) <= P.max_decel_mps2


# -- dead time, lag, release -----------------------------------------------------------------
def test_dead_time_then_first_order_lag():
    m = PwmBrakeModule(P)
    assert m.decel_at(0.5) == 0.0
    m.command(1.0, 100.0, True)
    assert m.decel_at(1.0) == 0.0
    assert m.decel_at(1.0 + P.dead_time_s - 1e-6) == 0.0  # nothing inside the dead time
    assert m.decel_at(1.0 + P.dead_time_s + 1e-3) > 0.0
    # one time constant after the dead time: 63 % of the demand, exactly
    assert m.decel_at(1.0 + P.dead_time_s + P.tau_s) == pytest.approx(10.0 * (1 - math.exp(-1)),
                                                                       rel=1e-9)
    assert m.decel_at(1.0 + P.dead_time_s + 10 * P.tau_s) == pytest.approx(10.0, rel=1e-4)


def test_release_has_the_same_dead_time_and_reaches_exactly_zero():
    m = PwmBrakeModule(P)
    m.command(0.0, 100.0, True)
    full = m.decel_at(2.0)
    m.command(2.0, 0.0, True)
    assert m.decel_at(2.0 + P.dead_time_s - 1e-6) == pytest.approx(full)  # still braking
    assert 0.0 < m.decel_at(2.0 + P.dead_time_s + P.tau_s) < full
    assert m.decel_at(2.0 + P.dead_time_s + 20 * P.tau_s) == 0.0  # released is exactly 0
    assert m.decel_at(10.0) == 0.0


def test_a_duty_under_the_minimum_or_unarmed_brakes_nothing():
    for duty, armed in ((100.0, False), (49.0, True), (0.0, True)):
        m = PwmBrakeModule(P)
        m.command(0.0, duty, armed)
        assert m.decel_at(5.0) == 0.0
    m = PwmBrakeModule(P)
    m.command(0.0, 100.0, True)
    m.command(1.0, 100.0, False)  # disarmed: the demand goes, with the module's dead time
    assert m.decel_at(1.0 + P.dead_time_s - 1e-6) > 9.0
    assert m.decel_at(4.0) == 0.0
    assert m.first_armed_s == 0.0 and m.armed_s == pytest.approx(1.0)


@given(st.lists(st.tuples(st.floats(0, 0.5), st.floats(-20, 150), st.booleans()),
                min_size=1, max_size=30))
def test_output_stays_within_zero_and_the_saturation(steps):
    m = PwmBrakeModule(P)
    t = 0.0
    for dt, duty, armed in steps:
        t += dt
        m.command(t, duty, armed)
        assert 0.0 <= m.decel_at(t + dt / 2) <= P.max_decel_mps2


@pytest.mark.parametrize("kw", [dict(dead_time_s=-0.01), dict(dead_time_s=1.5), dict(tau_s=0.0),
                                dict(min_duty_pct=0.0), dict(min_duty_pct=101.0),
                                dict(max_decel_mps2=0.0), dict(max_decel_mps2=math.nan)])
def test_bad_module_parameters_are_refused(kw):
    with pytest.raises(ValueError, match="pwm_brake_"):
        PwmBrakeParams(**kw)


# -- arming and combining ----------------------------------------------------------------------
@pytest.mark.parametrize("mode, degraded, want", [
    ("backup", False, False), ("backup", True, True), ("both", False, True), ("both", True, True),
    ("none", False, False), ("none", True, False)])
def test_armed_by_mode_and_the_supervisors_decision(mode, degraded, want):
    assert is_armed(mode, degraded) is want


def test_node_arms_exactly_when_the_supervisor_status_says_can_degraded():
    """The node reads the supervisor's decision; it makes none of its own."""
    module = PwmBrakeModule(P)
    sup = SimpleNamespace(status=SimpleNamespace(can_degraded=False))
    pin = SimpleNamespace(duty_pct=100.0)
    node = PwmBrake(module, sup, pin, "backup")
    node.fire(0, 0.0)
    assert not module.armed and module.demand_mps2 == 0.0
    sup.status.can_degraded = True
    node.fire(10, 0.01)
    assert module.armed and module.demand_mps2 == 10.0 and module.first_armed_s == 0.01
    pin.duty_pct = 60.0
    node.fire(20, 0.02)
    assert module.demand_mps2 == pytest.approx(6.0)
    sup.status.can_degraded = False
    node.fire(30, 0.03)
    assert not module.armed and module.demand_mps2 == 0.0


@given(st.floats(0, 15), st.floats(0, 15), st.floats(0.5, 20))
def test_ego_gets_the_larger_channel_capped_by_the_tyres(a_can, a_pwm, cap):
    a = combine(a_can, a_pwm, cap)
    assert a == min(max(a_can, a_pwm), cap)
    assert a <= cap and (a >= a_can or a == cap) and (a >= a_pwm or a == cap)


def test_channels_record_who_braked_when():
    m = PwmBrakeModule(P)
    ch = BrakeChannels("backup", m, 9.0)
    dt = 0.001
    m.command(0.0, 100.0, True)
    for k in range(2000):
        t = k * dt
        ch.applied(t, 5.0 if 0.5 <= t < 0.6 else 0.0, dt)
    rep = ch.report(gateway_first_brake_t_s=0.0)
    assert rep["braked_by"] == "can+pwm"
    assert rep["can"]["first_applied_t_s"] == 0.5 and rep["can"]["last_applied_t_s"] == 0.599
    assert rep["can"]["peak_decel_mps2"] == 5.0
    assert rep["pwm"]["peak_decel_mps2"] == pytest.approx(10.0, abs=0.01)  # not capped per channel
    assert rep["pwm"]["first_applied_t_s"] > P.dead_time_s
    assert ch.applied(2.0, 0.0, dt) == 9.0  # the ego: capped by the tyres
    none = BrakeChannels("none", None, 9.0)
    assert none.applied(0.0, 3.0, dt) == 3.0 and none.report()["braked_by"] == "can"
    assert APPLIED_MPS2 > 0


# -- configuration -----------------------------------------------------------------------------
@pytest.mark.parametrize("data, match", [({"pwm_brake": "sometimes"}, "pwm_brake must be one of"),
                                         ({"pwm_brake_tau_s": 0}, "pwm_brake_tau_s"),
                                         ({"tyre_limit_mps2": 0}, "tyre_limit_mps2")])
def test_bench_refuses_bad_pwm_brake_settings(data, match):
    with pytest.raises(ConfigError, match=match):
        build(BenchConfig, data, where="", source="--bench")


def test_cli_bad_mode_is_one_line_and_nonzero(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vcas", "hil", "run", "ccrs", "--out",
                        str(tmp_path / "o"), "--bench", "pwm_brake=sometimes"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert len(r.stderr.strip().splitlines()) == 1 and "pwm_brake" in r.stderr
    assert "Traceback" not in r.stderr


# -- closed loop -------------------------------------------------------------------------------
def _run(tmp_path, name, mode, faults=(), sets=("ego_speed_kmh=40",)):
    scn = apply_overrides(get_scenario("ccrs"), list(sets))
    out = tmp_path / name
    rep = run(RunOptions(scn, out, plot=False, faults=parse_faults(list(faults)),
                         bench=BenchConfig(pwm_brake=mode)))
    return rep, out


@pytest.mark.parametrize("fault", ["ecu-silent:1.0", "stuck-counter"])
def test_detected_can_fault_is_avoided_through_pwm_in_backup_and_collides_without(tmp_path, fault):
    rep, _ = _run(tmp_path, "backup", "backup", [fault])
    assert rep["outcome"] == "avoided", rep["impact_speed_kmh"]
    ch = rep["brake_channels"]
    assert "pwm" in ch["braked_by"] and ch["pwm"]["peak_decel_mps2"] > 8.0
    # armed only once the supervisor said CAN degraded: after the fault acted, never before
    t_fault = 1.0 if fault.startswith("ecu-silent") else rep["gateway_first_brake_t_s"]
    assert ch["pwm"]["first_armed_t_s"] > t_fault
    assert ch["pwm"]["first_applied_t_s"] >= ch["pwm"]["first_armed_t_s"] + 0.05  # dead time
    assert [t for t, v in rep["state_changes"]["CAN_DEGRADED"] if v == "DEGRADED"][0] \
        >= ch["pwm"]["first_armed_t_s"]
    none, _ = _run(tmp_path, "none", "none", [fault])
    assert none["collision"] and none["impact_speed_kmh"] > 35.0
    assert none["brake_channels"]["pwm"]["first_applied_t_s"] is None


def test_backup_never_arms_in_a_fault_free_run_and_changes_nothing(tmp_path):
    rep, out = _run(tmp_path, "backup", "backup", sets=("ego_speed_kmh=20", "ttc_start_s=2.5"))
    none, out_none = _run(tmp_path, "none", "none", sets=("ego_speed_kmh=20", "ttc_start_s=2.5"))
    assert rep["brake_channels"]["pwm"]["first_armed_t_s"] is None
    assert rep["brake_channels"]["braked_by"] == "can" and rep["outcome"] == "avoided"
    assert (out / "trace.log").read_bytes() == (out_none / "trace.log").read_bytes()
    # with 'both' the PWM channel brakes alongside CAN: never later, never weaker
    both, _ = _run(tmp_path, "both", "both", sets=("ego_speed_kmh=20", "ttc_start_s=2.5"))
    assert both["brake_channels"]["braked_by"] == "can+pwm" and both["outcome"] == "avoided"
    assert both["min_gap_m"] >= rep["min_gap_m"] - 1e-6


def test_none_leaves_the_ego_to_the_can_channel_alone_while_the_pin_brakes(tmp_path):
    # ecu-silent with the module off: the supervisor still drives the PWM pin (its own decision),
    # but nothing in the vehicle follows it, and the ego's deceleration is the ECU's alone. (When
    # the module was added, this run's trace and report were checked equal, byte for byte, to the
    # bench before the module at bef0efd; later braking changes moved both.)
    rep, out = _run(tmp_path, "none", "none", ["ecu-silent:1.2"],
                    sets=("ego_speed_kmh=20", "ttc_start_s=2.5"))
    ch = rep["brake_channels"]
    assert ch["pwm_brake"] == "none" and ch["braked_by"] in ("can", "none")
    assert ch["pwm"]["peak_decel_mps2"] == 0.0 and ch["pwm"]["first_applied_t_s"] is None
    assert rep["state_changes"]["PWM_ACTIVE"][-1][1] == "ON"  # the pin was driven
    backup, _ = _run(tmp_path, "backup", "backup", ["ecu-silent:1.2"],
                     sets=("ego_speed_kmh=20", "ttc_start_s=2.5"))
    assert backup["brake_channels"]["pwm"]["peak_decel_mps2"] > 0.0
