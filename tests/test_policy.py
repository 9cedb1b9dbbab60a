"""Brake policy: stage boundaries, hysteresis, hold, jerk limit, stale/invalid input, emergency.

The expected values are restated here from the documented algorithm (README "Actuation"),
not read back from the implementation's helpers.
"""
from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings, strategies as st

from actuation.command import BrakeReason, RequestMode
from actuation.policy import MAX_DECEL_MPS2, BrakePolicy, PolicyConfig
from vcas.types import RiskAssessment, RiskReason

M = RequestMode
CFG = PolicyConfig()
H = CFG.hysteresis_confidence
# (stage, entry threshold), restated from the defaults the docs promise
STAGES = [(M.WARN, 0.4), (M.PREFILL, 0.5), (M.PARTIAL, 0.6), (M.FULL, 0.8)]
EPS = 1e-9


def ra(c: float, t: float, reason=RiskReason.TTC, valid=True, ttc=1.5) -> RiskAssessment:
    if not valid:
        return RiskAssessment.invalid(t)
    return RiskAssessment(c, ttc, 7, reason, True, t)


def settle(policy: BrakePolicy, c: float, t0: float = 0.0, duration_s: float = 1.0, dt: float = 0.01,
           reason=RiskReason.TTC):
    """Feed a constant confidence for ``duration_s`` (long enough for the ramp to settle)."""
    cmd = None
    t = t0
    for _ in range(int(round(duration_s / dt)) + 1):
        cmd = policy.update(ra(c, t, reason), t)
        t += dt
    return cmd, t


def expected_rising(c: float) -> RequestMode:
    mode = M.NONE
    for stage, thr in STAGES:
        if c > thr:
            mode = stage
    return mode


# -- config ------------------------------------------------------------------------------------
def test_defaults_match_the_documented_numbers():
    assert [CFG.threshold(s) for s, _ in STAGES] == [t for _, t in STAGES]
    assert CFG.brake_confidence == 0.6  # the paper: > 60 % brakes
    assert (CFG.hysteresis_confidence, CFG.min_hold_s, CFG.max_age_s) == (0.05, 1.0, 0.3)


def test_max_decel_is_the_dbc_range_of_target_decel(db):
    sig = db.get_message_by_name("VCAS_BRAKE_REQUEST").get_signal_by_name("TARGET_DECEL")
    assert MAX_DECEL_MPS2 == sig.maximum


@pytest.mark.parametrize("changes", [
    {"warn_confidence": 0.0},
    {"warn_confidence": 0.55},  # above prefill
    {"prefill_confidence": 0.6},  # equal to brake
    {"brake_confidence": 0.85},  # above full
    {"full_confidence": 1.0},
    {"hysteresis_confidence": -0.01},
    {"hysteresis_confidence": 0.1},  # = smallest gap: release thresholds would cross
    {"min_hold_s": -0.1},
    {"max_age_s": 0.0},
    {"future_tolerance_s": -1e-3},
    {"emergency_min_confidence": 1.0},
    {"partial_min_decel_mps2": 0.0},
    {"partial_min_decel_mps2": 7.0},  # above partial max
    {"full_decel_mps2": 5.0},  # below partial max
    {"full_decel_mps2": 12.5},  # beyond TARGET_DECEL
    {"prefill_decel_mps2": 4.0},  # above partial min
    {"decel_rise_mps3": 0.0},
    {"decel_fall_mps3": -5.0},
    {"emergency_duty_pct": 150.0},  # duty outside 0..100
    {"emergency_duty_pct": 70.0},  # below the FULL band (80..100)
    {"min_hold_s": float("nan")},
    {"max_age_s": float("inf")},
    {"brake_confidence": True},
])
def test_config_rejects_bad_values(changes):
    with pytest.raises(ValueError) as err:
        dataclasses.replace(CFG, **changes)
    assert list(changes)[0] in str(err.value) or "thresholds" in str(err.value) \
        or "decelerations" in str(err.value)


# -- stage boundaries ----------------------------------------------------------------------------
@pytest.mark.parametrize("stage,thr", STAGES)
@pytest.mark.parametrize("offset,enters", [(-1e-6, False), (-EPS, False), (0.0, False),
                                           (EPS, True), (1e-6, True)])
def test_rising_boundary_of_every_stage(stage, thr, offset, enters):
    cmd, _ = settle(BrakePolicy(), thr + offset)
    below = M(stage - 1)
    assert cmd.mode is (stage if enters else below)


def test_dense_rising_sweep_matches_the_thresholds():
    for i in range(1001):
        c = i / 1000
        cmd, _ = settle(BrakePolicy(), c, duration_s=0.5, dt=0.05)
        assert cmd.mode is expected_rising(c), c


@pytest.mark.parametrize("stage,thr", STAGES)
@pytest.mark.parametrize("offset,kept", [(1e-6, True), (EPS, True), (0.0, False), (-EPS, False),
                                         (-1e-6, False)])
def test_falling_boundary_is_threshold_minus_hysteresis(stage, thr, offset, kept):
    p = BrakePolicy()
    _, t = settle(p, min(1.0, thr + 0.01))
    assert p.stage is stage
    # drop to just around T - h and wait well past the hold time
    cmd, _ = settle(p, thr - H + offset, t0=t, duration_s=2.0)
    if kept:
        assert p.stage is stage
    else:
        assert p.stage is M(stage - 1)


def test_hysteresis_band_does_not_chatter():
    """A confidence oscillating inside [T - h, T] around the brake threshold never releases."""
    p = BrakePolicy()
    _, t = settle(p, 0.61)
    modes = set()
    for k in range(400):
        c = 0.6 - 0.04 * (k % 2)  # 0.60 / 0.56, both above 0.55
        modes.add(p.update(ra(c, t), t).mode)
        t += 0.033
    assert modes == {M.PARTIAL}


def test_escalation_skips_stages_at_once():
    p = BrakePolicy()
    assert p.update(ra(0.3, 0.0), 0.0).mode is M.NONE
    assert p.update(ra(0.95, 0.01), 0.01).mode is M.FULL


# -- hold --------------------------------------------------------------------------------------
def test_de_escalation_waits_for_the_hold_time_since_the_last_demand():
    p = BrakePolicy()
    _, t = settle(p, 0.7)  # PARTIAL; last demand at t - 0.01
    t_demand = t - 0.01
    hold = CFG.min_hold_s
    assert p.update(ra(0.2, t_demand + 0.1), t_demand + 0.1).mode is M.PARTIAL
    assert p.update(ra(0.2, t_demand + hold - 1e-6), t_demand + hold - 1e-6).mode is M.PARTIAL
    assert p.stage is M.PARTIAL
    p.update(ra(0.2, t_demand + hold), t_demand + hold)
    assert p.stage is M.NONE


def test_a_renewed_demand_restarts_the_hold():
    p = BrakePolicy(dataclasses.replace(CFG, min_hold_s=0.5))  # times below assume 0.5 s
    p.update(ra(0.7, 0.0), 0.0)
    p.update(ra(0.2, 0.3), 0.3)  # below threshold, held
    p.update(ra(0.7, 0.4), 0.4)  # demanded again
    p.update(ra(0.2, 0.8), 0.8)  # 0.4 s after the renewed demand: still held
    assert p.stage is M.PARTIAL
    p.update(ra(0.2, 0.9), 0.9)
    assert p.stage is M.NONE


def test_de_escalation_goes_to_the_demanded_stage_and_holds_it():
    p = BrakePolicy(dataclasses.replace(CFG, min_hold_s=0.5))  # times below assume 0.5 s
    p.update(ra(0.9, 0.0), 0.0)  # FULL
    p.update(ra(0.52, 0.5), 0.5)  # hold over -> PREFILL demanded (0.52 > 0.5)
    assert p.stage is M.PREFILL
    p.update(ra(0.1, 0.9), 0.9)  # PREFILL entered at 0.5: held until 1.0
    assert p.stage is M.PREFILL
    p.update(ra(0.1, 1.0), 1.0)
    assert p.stage is M.NONE


def test_zero_hold_releases_on_the_next_frame():
    p = BrakePolicy(dataclasses.replace(CFG, min_hold_s=0.0))
    p.update(ra(0.7, 0.0), 0.0)
    p.update(ra(0.2, 0.001), 0.001)
    assert p.stage is M.NONE


# -- jerk limit ----------------------------------------------------------------------------------
def test_rise_is_limited_to_decel_rise_mps3():
    p = BrakePolicy()
    dt = 0.001
    prev = p.update(ra(0.95, 0.0), 0.0)
    assert prev.mode is M.FULL and prev.target_decel_mps2 == 0.0  # no time has passed yet
    for k in range(1, 400):
        cmd = p.update(ra(0.95, k * dt), k * dt)
        assert cmd.target_decel_mps2 - prev.target_decel_mps2 <= CFG.decel_rise_mps3 * dt + 1e-9
        expected = min(CFG.full_decel_mps2, CFG.decel_rise_mps3 * k * dt)
        assert cmd.target_decel_mps2 == pytest.approx(expected, abs=1e-9)
        prev = cmd
    assert prev.target_decel_mps2 == CFG.full_decel_mps2


def test_release_after_hold_ramps_down_and_only_then_sends_none():
    p = BrakePolicy()
    for k in range(1001):  # FULL, settled; last demand at exactly 1.000 s
        p.update(ra(0.95, k / 1000), k / 1000)
    hold_ms = round(CFG.min_hold_s * 1000)
    ramp_ms = round(CFG.full_decel_mps2 / CFG.decel_fall_mps3 * 1000)
    cmds = [p.update(ra(0.0, (1000 + j) / 1000), (1000 + j) / 1000) for j in range(1, 1700)]
    for j, cmd in enumerate(cmds, start=1):
        if j < hold_ms:  # held: FULL and PWM on
            assert cmd.mode is M.FULL and cmd.pwm_duty_pct == 80.0, j
        elif j == hold_ms + ramp_ms - 1:  # the ramp's last step: 0 or one step above, by rounding
            assert cmd.target_decel_mps2 <= CFG.decel_fall_mps3 * 0.001 + 1e-9
        elif j < hold_ms + ramp_ms:  # stage NONE: PWM off at once, CAN ramps the brake off
            assert cmd.pwm_duty_pct == 0.0, j
            assert cmd.mode is M.PARTIAL and cmd.target_decel_mps2 > 0, j
        else:
            assert cmd.mode is M.NONE and cmd.target_decel_mps2 == 0.0, j
    for a, b in zip(cmds, cmds[1:]):
        assert a.target_decel_mps2 - b.target_decel_mps2 <= CFG.decel_fall_mps3 * 0.001 + 1e-9


def test_full_to_partial_falls_at_the_fall_rate():
    p = BrakePolicy()
    _, t = settle(p, 0.95)
    t_demand = t - 0.01
    target = 4.5 + (0.65 - 0.7) / 0.2 * 3.0  # PARTIAL at c = 0.65: 3.75 m/s^2
    prev = CFG.full_decel_mps2
    k = 0
    while True:
        now = t + k * 0.001
        cmd = p.update(ra(0.65, now), now)
        if now < t_demand + CFG.min_hold_s - 1e-9:
            assert cmd.mode is M.FULL and cmd.target_decel_mps2 == CFG.full_decel_mps2
        else:
            assert cmd.mode is M.PARTIAL
            assert cmd.target_decel_mps2 == pytest.approx(max(target, prev - CFG.decel_fall_mps3 * 0.001))
        prev = cmd.target_decel_mps2
        if prev == pytest.approx(target):
            break
        k += 1
        assert k < 100_000, "never settled at the PARTIAL target"
    assert now == pytest.approx(t_demand + CFG.min_hold_s + (CFG.full_decel_mps2 - target)
                                / CFG.decel_fall_mps3, abs=0.002)


def test_partial_decel_is_linear_between_thresholds():
    for c, expected in ((0.6 + 1e-9, 3.0), (0.7, 4.5), (0.8, 6.0)):
        cmd, _ = settle(BrakePolicy(), c)
        assert cmd.mode is M.PARTIAL
        assert cmd.target_decel_mps2 == pytest.approx(expected, abs=1e-6)
    cmd, _ = settle(BrakePolicy(), 0.55)
    assert cmd.mode is M.PREFILL and cmd.target_decel_mps2 == CFG.prefill_decel_mps2


def test_clock_stepping_back_does_not_jump_the_ramp():
    p = BrakePolicy()
    p.update(ra(0.95, 1.0), 1.0)
    a = p.update(ra(0.95, 1.0), 1.01).target_decel_mps2
    b = p.update(ra(0.95, 1.0), 0.5 + 0.51).target_decel_mps2  # same now: dt 0
    c = p.update(ra(0.95, 1.0), 1.005).target_decel_mps2  # earlier than before: dt 0
    assert a == b == c


# -- PWM mapping ---------------------------------------------------------------------------------
@pytest.mark.parametrize("c,duty", [(0.0, 0.0), (0.45, 0.0), (0.55, 0.0), (0.6, 0.0),
                                    (0.6 + 1e-9, 60.0), (0.65, 65.0), (0.8, 80.0), (0.85, 85.0),
                                    (1.0, 100.0)])
def test_duty_is_the_confidence_in_percent_while_braking(c, duty):
    cmd, _ = settle(BrakePolicy(), c)
    assert cmd.pwm_duty_pct == pytest.approx(duty, abs=1e-6)


def test_held_stage_keeps_its_duty_floor():
    p = BrakePolicy()
    p.update(ra(0.7, 0.0), 0.0)
    assert p.update(ra(0.3, 0.1), 0.1).pwm_duty_pct == pytest.approx(60.0)
    p2 = BrakePolicy()
    p2.update(ra(0.9, 0.0), 0.0)
    assert p2.update(ra(0.3, 0.1), 0.1).pwm_duty_pct == pytest.approx(80.0)


# -- stale / invalid / future ----------------------------------------------------------------------
def _braking_policy():
    p = BrakePolicy()
    _, t = settle(p, 0.95)
    assert p.decel_mps2 == CFG.full_decel_mps2
    return p, t


@pytest.mark.parametrize("make", [
    lambda t: None,
    lambda t: RiskAssessment.invalid(t),
    lambda t: ra(0.95, t - CFG.max_age_s - 1e-6),
    lambda t: ra(0.95, t - 5.0),
    lambda t: ra(0.95, t + CFG.future_tolerance_s + 1e-6),
    lambda t: ra(0.95, t + 10.0, reason=RiskReason.BRAKE_LIGHT_NEAR),
], ids=["none", "invalid", "just-stale", "stale", "just-future", "future-emergency"])
def test_bad_input_releases_at_once_and_resets(make):
    p, t = _braking_policy()
    cmd = p.update(make(t), t)
    assert cmd.mode is M.NONE and cmd.target_decel_mps2 == 0.0 and cmd.pwm_duty_pct == 0.0
    assert cmd.reason is BrakeReason.PERCEPTION_STALE
    assert p.last_problem
    # braking restarts from zero (jerk-limited), not from the old deceleration
    again = p.update(ra(0.95, t + 0.01), t + 0.01)
    assert again.mode is M.FULL
    assert again.target_decel_mps2 == pytest.approx(CFG.decel_rise_mps3 * 0.01)


@pytest.mark.parametrize("age,ok", [(0.0, True), (0.3 - 1e-9, True), (0.3, True), (0.3 + 1e-9, False)])
def test_age_boundary(age, ok):
    t = 100.0
    cmd = BrakePolicy().update(ra(0.7, t - age), t)
    assert (cmd.mode is M.PARTIAL) is ok


@pytest.mark.parametrize("ahead,ok", [(0.0, True), (0.001, True), (0.001 + 1e-6, False)])
def test_future_boundary(ahead, ok):
    t = 0.0
    cmd = BrakePolicy().update(ra(0.7, t + ahead), t)
    assert (cmd.mode is M.PARTIAL) is ok


def test_now_must_be_finite():
    with pytest.raises(ValueError):
        BrakePolicy().update(ra(0.7, 0.0), float("nan"))


# -- emergency ---------------------------------------------------------------------------------
def test_brake_light_near_goes_full_at_once():
    p = BrakePolicy()
    cmd = p.update(ra(0.55, 0.0, reason=RiskReason.BRAKE_LIGHT_NEAR), 0.0)
    assert cmd.mode is M.FULL and cmd.pwm_duty_pct == 100.0
    assert cmd.reason is BrakeReason.BRAKE_LIGHT_NEAR


@pytest.mark.parametrize("c,mode", [(0.5, M.WARN), (0.5 + 1e-9, M.FULL)])
def test_emergency_needs_more_than_its_minimum_confidence(c, mode):
    assert BrakePolicy().update(ra(c, 0.0, reason=RiskReason.BRAKE_LIGHT_NEAR), 0.0).mode is mode


def test_emergency_is_held_then_follows_the_confidence():
    p = BrakePolicy()
    p.update(ra(0.9, 0.0, reason=RiskReason.BRAKE_LIGHT_NEAR), 0.0)
    hold = CFG.min_hold_s
    held = p.update(ra(0.3, hold - 0.01), hold - 0.01)
    assert held.mode is M.FULL and held.pwm_duty_pct == 100.0
    p.update(ra(0.3, hold), hold)
    assert p.stage is M.NONE


# -- properties --------------------------------------------------------------------------------
step = st.tuples(
    st.floats(0.0, 0.2),  # dt_s
    st.floats(0.0, 1.0),  # confidence
    st.sampled_from(["ok", "ok", "ok", "invalid", "none", "stale", "future"]),
    st.sampled_from(list(RiskReason)),
)


def _assessment(kind, c, reason, t):
    if kind == "none":
        return None
    if kind == "invalid":
        return RiskAssessment.invalid(t)
    if kind == "stale":
        return RiskAssessment(c, None, 1, reason, True, t - CFG.max_age_s - 0.01)
    if kind == "future":
        return RiskAssessment(c, None, 1, reason, True, t + 0.5)
    return RiskAssessment(c, None, 1, reason, True, t)


@settings(max_examples=150, deadline=None)
@given(st.lists(step, min_size=1, max_size=80))
def test_property_outputs_in_range_and_bad_input_is_none(steps):
    p = BrakePolicy()
    t = 0.0
    for dt, c, kind, reason in steps:
        t += dt
        cmd = p.update(_assessment(kind, c, reason, t), t)
        assert 0.0 <= cmd.pwm_duty_pct <= 100.0
        assert 0.0 <= cmd.target_decel_mps2 <= MAX_DECEL_MPS2
        if kind != "ok":
            assert cmd.mode is M.NONE and cmd.pwm_duty_pct == 0.0 and cmd.target_decel_mps2 == 0.0
        if cmd.pwm_duty_pct > 0:  # PWM brakes only in a braking stage, never below its floor
            assert cmd.mode >= M.PARTIAL and cmd.pwm_duty_pct >= 100 * CFG.brake_confidence - 1e-9


@settings(max_examples=150, deadline=None)
@given(st.lists(step, min_size=2, max_size=80))
def test_property_decel_never_exceeds_the_jerk_limit_except_fail_safe_release(steps):
    p = BrakePolicy()
    t = 0.0
    prev = p.update(None, t)
    for dt, c, kind, reason in steps:
        t += dt
        cmd = p.update(_assessment(kind, c, reason, t), t)
        delta = cmd.target_decel_mps2 - prev.target_decel_mps2
        if kind == "ok":
            assert -CFG.decel_fall_mps3 * dt - 1e-9 <= delta <= CFG.decel_rise_mps3 * dt + 1e-9
        else:  # the documented exception: immediate release on invalid/stale/future/None
            assert cmd.target_decel_mps2 == 0.0
        prev = cmd


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_property_higher_constant_confidence_never_gives_a_lower_steady_mode(c1, c2):
    lo, hi = sorted((c1, c2))
    m_lo, _ = settle(BrakePolicy(), lo, duration_s=1.0, dt=0.05)
    m_hi, _ = settle(BrakePolicy(), hi, duration_s=1.0, dt=0.05)
    assert m_lo.mode <= m_hi.mode
    assert m_lo.target_decel_mps2 <= m_hi.target_decel_mps2 + 1e-9
    assert m_lo.pwm_duty_pct <= m_hi.pwm_duty_pct + 1e-9


# -- forward collision warning ------------------------------------------------------------------
def raw(c: float, t: float, warning: bool, reason=RiskReason.TTC) -> RiskAssessment:
    return RiskAssessment(c, 2.0, 7, reason, True, t, warning=warning)


@pytest.mark.parametrize("c", [0.0, 0.1, 0.3, 0.4 - 1e-6, 0.4, 0.4 + 1e-6, 0.45, 0.5])
def test_warning_demands_warn_whatever_the_confidence_and_never_brakes(c):
    cmd = BrakePolicy().update(raw(c, 0.0, True), 0.0)
    assert cmd.mode is (M.PREFILL if c > 0.5 else M.WARN) and cmd.warning
    assert cmd.target_decel_mps2 == 0.0 and cmd.pwm_duty_pct == 0.0
    plain = BrakePolicy().update(raw(c, 0.0, False), 0.0)
    assert plain.mode is expected_rising(c) and plain.warning is (plain.mode >= M.WARN)


@pytest.mark.parametrize("c,mode", [(0.55, M.PREFILL), (0.61, M.PARTIAL), (0.81, M.FULL)])
def test_warning_does_not_change_a_higher_stage(c, mode):
    a, b = BrakePolicy(), BrakePolicy()
    ca, cb = a.update(raw(c, 0.0, True), 0.0), b.update(raw(c, 0.0, False), 0.0)
    assert ca.mode is cb.mode is mode and ca.warning and cb.warning
    assert (ca.target_decel_mps2, ca.pwm_duty_pct) == (cb.target_decel_mps2, cb.pwm_duty_pct)


def test_warning_is_held_for_the_hold_time_then_released():
    p = BrakePolicy()
    assert p.update(raw(0.0, 0.0, True), 0.0).warning
    for t in (0.1, 0.5, CFG.min_hold_s - 0.01):
        cmd = p.update(raw(0.0, t, False), t)
        assert cmd.mode is M.WARN and cmd.warning
    cmd = p.update(raw(0.0, CFG.min_hold_s, False), CFG.min_hold_s)
    assert cmd.mode is M.NONE and not cmd.warning


@pytest.mark.parametrize("kind", ["none", "invalid", "stale", "future"])
def test_no_warning_from_bad_input(kind):
    p = BrakePolicy()
    assert p.update(raw(0.0, 0.0, True), 0.0).warning
    t = 0.05
    a = {"none": None, "invalid": RiskAssessment.invalid(t),
         "stale": raw(0.0, t - CFG.max_age_s - 0.01, True),
         "future": raw(0.0, t + 0.5, True)}[kind]
    cmd = p.update(a, t)
    assert cmd.mode is M.NONE and not cmd.warning and cmd.reason is BrakeReason.PERCEPTION_STALE
    # an invalid assessment cannot carry a warning at all
    assert not RiskAssessment(0.0, None, None, RiskReason.NONE, False, 0.0, warning=True).warning


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.floats(0.001, 0.2), st.floats(0.0, 1.0), st.booleans(),
                          st.sampled_from(["ok", "ok", "ok", "stale", "none"])),
                min_size=1, max_size=60))
def test_property_warning_output_and_it_never_changes_the_brake(steps):
    """BrakeCommand.warning is exactly "mode >= WARN"; bad input never warns; the warning flag
    of the input changes nothing but the WARN stage (same deceleration, same duty)."""
    with_w, without = BrakePolicy(), BrakePolicy()
    t = 0.0
    for dt, c, w, kind in steps:
        t += dt
        ts = t - CFG.max_age_s - 0.01 if kind == "stale" else t
        a = None if kind == "none" else raw(c, ts, w)
        b = None if kind == "none" else raw(c, ts, False)
        cw, cn = with_w.update(a, t), without.update(b, t)
        assert cw.warning is (cw.mode >= M.WARN)
        if kind != "ok":
            assert not cw.warning and cw.mode is M.NONE
        assert cw.target_decel_mps2 == pytest.approx(cn.target_decel_mps2)
        assert cw.pwm_duty_pct == pytest.approx(cn.pwm_duty_pct)
        assert cw.mode >= cn.mode and (cw.mode == cn.mode or cw.mode is M.WARN)


# -- tests added for surviving mutants (docs/mutation-report.md, actuation/policy.py) ------------
# Exactly representable numbers (0.25, 0.125, ...) so that a boundary is hit exactly, not 1 ulp off.
EXACT = dict(warn_confidence=0.25, prefill_confidence=0.5, brake_confidence=0.625,
             full_confidence=0.75, hysteresis_confidence=0.0625)


@pytest.mark.parametrize("changes", [
    {"hysteresis_confidence": 0.0},  # no hysteresis at all
    {**EXACT, "hysteresis_confidence": 0.125 - 2 ** -20},  # just below the smallest gap (0.125)
    {"emergency_min_confidence": 0.0},
    {"prefill_decel_mps2": 3.0},  # = partial_min_decel_mps2
    {"partial_min_decel_mps2": 6.0},  # = partial_max_decel_mps2
    {"partial_max_decel_mps2": 10.0},  # = full_decel_mps2
    {"full_decel_mps2": MAX_DECEL_MPS2},  # the top of TARGET_DECEL
    {"partial_min_decel_mps2": 0.5},  # any positive PARTIAL minimum
    {"decel_rise_mps3": 0.5, "decel_fall_mps3": 0.5},  # slow ramps, still > 0
    {"emergency_duty_pct": 80.0},  # the bottom of the FULL band (100 * full_confidence)
    {"emergency_duty_pct": 100.0},
    {"min_hold_s": 0.0, "future_tolerance_s": 0.0, "max_age_s": 0.01},
    {"min_hold_s": 5.0, "future_tolerance_s": 0.1, "max_age_s": 1.0},
])
def test_config_accepts_every_limit_exactly_at_its_edge(changes):
    cfg = dataclasses.replace(CFG, **changes)
    assert all(getattr(cfg, k) == v for k, v in changes.items())


@pytest.mark.parametrize("changes,message", [
    ({"warn_confidence": 0.0, "hysteresis_confidence": 0.0}, "^thresholds must satisfy 0 < warn"),
    ({"warn_confidence": 0.5, "hysteresis_confidence": 0.0}, "^thresholds must satisfy"),  # = prefill
    ({"prefill_confidence": 0.6, "hysteresis_confidence": 0.0}, "^thresholds must satisfy"),  # = brake
    ({"brake_confidence": 0.8, "hysteresis_confidence": 0.0}, "^thresholds must satisfy"),  # = full
    ({**EXACT, "hysteresis_confidence": 0.125}, r"^hysteresis_confidence must lie in \[0, 0\.125\)"),
    # the first gap is warn_confidence itself (distance from 0), not the prefill threshold
    ({"warn_confidence": 0.04}, r"^hysteresis_confidence must lie in \[0, 0\.04\)"),
    ({"decel_fall_mps3": 0.0}, "^decel_rise_mps3 and decel_fall_mps3 must be > 0, got 100.0, 0.0$"),
    ({"decel_rise_mps3": 0.0}, "^decel_rise_mps3 and decel_fall_mps3 must be > 0"),
    ({"full_decel_mps2": 5.0}, "^decelerations must satisfy 0 <= prefill_decel_mps2"),
    ({"emergency_duty_pct": 79.5}, r"^emergency_duty_pct must lie in 80\.\.100 \(the FULL duty band\)"),
    ({"emergency_duty_pct": 100.5}, r"^emergency_duty_pct must lie in 80\.\.100"),
    ({"min_hold_s": -0.1}, r"^min_hold_s must be a number in 0\.\.5 s, got -0\.1$"),
    ({"max_age_s": 2.0}, r"^max_age_s must be a number in 0\.01\.\.1 s, got 2\.0$"),
    ({"future_tolerance_s": 0.5}, r"^future_tolerance_s must be a number in 0\.\.0\.1 s, got 0\.5$"),
])
def test_config_refuses_one_beyond_each_limit_with_its_own_message(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(CFG, **changes)


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(PolicyConfig)
                                   if f.name not in ("max_age_s", "future_tolerance_s", "min_hold_s")])
@pytest.mark.parametrize("value", [True, "0.5", float("nan"), float("inf")])
def test_config_names_a_non_number_field(field, value):
    """A bool (even True == 1, a valid decel_rise_mps3), a string, NaN or inf is refused with
    the field's own message, not a TypeError or a message about another field."""
    with pytest.raises(ValueError, match=f"^{field} must be a finite number, got {value!r}"[:-1]):
        dataclasses.replace(CFG, **{field: value})


def test_age_exactly_max_age_is_still_fresh():
    cfg = dataclasses.replace(CFG, max_age_s=0.25)
    assert BrakePolicy(cfg).update(ra(0.7, 0.75), 1.0).mode is M.PARTIAL  # age exactly 0.25 s
    assert BrakePolicy(cfg).update(ra(0.7, 0.75 - 2 ** -30), 1.0).mode is M.NONE


@pytest.mark.parametrize("make,problem", [
    (lambda t: None, "^no assessment$"),
    (lambda t: RiskAssessment.invalid(t), "^invalid assessment$"),
    (lambda t: ra(0.9, t + 0.5), "^assessment timestamp 0.500 s in the future$"),
    (lambda t: ra(0.9, t - 0.5), r"^assessment stale \(0.500 s old > max_age_s 0.3\)$"),
])
def test_release_says_why_and_keeps_its_timestamp(make, problem):
    import re
    p = BrakePolicy()
    assert p.last_problem is None  # nothing to report before the first update
    cmd = p.update(make(10.0), 10.0)
    assert re.match(problem, p.last_problem), p.last_problem
    assert cmd.mode is M.NONE and cmd.timestamp_s == 10.0
    good = p.update(ra(0.7, 10.1, ttc=1.25), 10.1)
    assert p.last_problem is None  # good data clears the reason
    assert good.timestamp_s == 10.1 and good.ttc_s == 1.25


@pytest.mark.parametrize("now", [True, "1.0", float("inf"), float("nan")])
def test_now_must_be_a_finite_number_with_its_message(now):
    with pytest.raises(ValueError, match="^now_s must be a finite number, got "):
        BrakePolicy().update(ra(0.7, 0.0), now)


def test_prefill_requests_its_configured_deceleration_and_warn_none():
    cfg = dataclasses.replace(CFG, prefill_decel_mps2=2.0)
    cmd, _ = settle(BrakePolicy(cfg), 0.55)
    assert cmd.mode is M.PREFILL and cmd.target_decel_mps2 == 2.0
    cmd, _ = settle(BrakePolicy(cfg), 0.45)
    assert cmd.mode is M.WARN and cmd.target_decel_mps2 == 0.0


def test_emergency_duty_stays_while_full_is_still_demanded():
    """After a brake-light emergency, FULL demanded by the confidence alone keeps the emergency
    duty; once the stage has left FULL, a later FULL from confidence has the confidence duty."""
    cfg = dataclasses.replace(CFG, emergency_duty_pct=95.0)
    p = BrakePolicy(cfg)
    assert p.update(ra(0.85, 0.0, reason=RiskReason.BRAKE_LIGHT_NEAR), 0.0).pwm_duty_pct == 95.0
    assert p.update(ra(0.85, 0.1), 0.1).pwm_duty_pct == 95.0  # TTC, still FULL: emergency kept
    t = 0.1 + CFG.min_hold_s
    p.update(ra(0.3, t), t)
    assert p.stage is M.NONE  # the hold is over: released
    assert p.update(ra(0.85, t + 0.01), t + 0.01).pwm_duty_pct == pytest.approx(85.0)
