"""vcas.risk: the ego corridor, the confidence mappings, both scorers, and closed scenarios run
through the whole back end from projected detections (a 1.8 m x 1.5 m car rear seen by the
default rig at 30 fps with pixel noise)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vcas.backend import PerceptionBackend
from vcas.config import build
from vcas.errors import ConfigError, UserError
from vcas.geometry import default_rig, rear_box_px
from vcas.risk import (EgoCorridor, PaperScorer, RiskConfig, TrackInfo, TtcScorer,
                       brake_confidence_of_ttb, make_scorer, required_decel_now_mps2,
                       time_to_brake_s)
from vcas.types import Detections, RiskReason

RIG = default_rig()
CFG = RiskConfig()
V50 = 50 / 3.6


# -- scenario simulation ---------------------------------------------------------------------------
def detections_of(x_m, y_m, t, k, rng, noise_px=1.0):
    """Boxes of the target's rear in every camera that sees all of it, stitched coordinates,
    clipped to the tile; empty when too small or out of view."""
    rows, cams = [], []
    for ci, cam in enumerate(RIG.cameras):
        b = rear_box_px(cam, x_m, y_m)
        if b is None:
            continue
        b = b + rng.normal(0, noise_px, 4)
        b[[0, 2]] = np.clip(b[[0, 2]], 0, cam.width_px)
        b[[1, 3]] = np.clip(b[[1, 3]], 0, cam.height_px)
        if b[2] - b[0] < 3 or b[3] - b[1] < 3:
            continue
        b[[0, 2]] += ci * cam.width_px
        rows.append(b)
        cams.append(ci)
    n = len(rows)
    return Detections(np.array(rows).reshape(-1, 4), [0.9] * n, [0] * n, ["car"] * n, cams, t, k)


def simulate(traj, duration_s, seed=0, noise_px=1.0, scorer="ttc", fps=30.0, risk=CFG):
    """``traj(t) -> (gap_m, lateral_m)`` of the target relative to the ego front bumper."""
    rng = np.random.default_rng(seed)
    be = PerceptionBackend(RIG, fps, scorer, risk=risk)
    out = []
    for k in range(int(duration_s * fps)):
        t = k / fps
        x, y = traj(t)
        if x < 0.3 and abs(y) < 1.8:  # contact (a car in another lane may be beside us)
            break
        res = be.update(detections_of(x, y, t, k, rng, noise_px), t)
        assert res.risk.valid
        out.append((t, x, y, res))
    return out


def first_above(run, threshold=0.6):
    for t, x, y, res in run:
        if res.risk.confidence > threshold:
            return t, x, res
    return None


def max_confidence(run):
    return max(res.risk.confidence for *_, res in run)


# -- closing: early enough -------------------------------------------------------------------------
@pytest.mark.parametrize("ego_kmh,target_kmh,lateral_m,limit_ttc_s", [
    (50.0, 0.0, 0.0, 0.84),  # Euro NCAP CCRs 50 km/h, 100 % overlap
    (30.0, 0.0, -0.9, 0.56),  # CCRs 30 km/h, 50 % overlap
    (80.0, 20.0, 0.0, 0.98),  # CCRm 80 km/h onto 20 km/h
])
def test_ttc_scorer_brakes_at_the_last_moment_and_warns_first(ego_kmh, target_kmh, lateral_m,
                                                              limit_ttc_s):
    """Last-moment braking: > 0.6 (PARTIAL) after the physical limit's TTC plus the time the
    bench's actuation adds (jerk ramp to 9 instead of 10 m/s^2), within 0.5 s of it; > 0.8 (FULL)
    still before the limit; the warning at least 1.2 s before the first brake."""
    vc = (ego_kmh - target_kmh) / 3.6
    x0 = vc * 4.0  # a Euro NCAP run starts at TTC 4 s
    for seed in range(2):
        # the bench's detector noise (hil.sensors: 0.5 px + 0.5 %), not the 1 px used elsewhere
        run = simulate(lambda t: (x0 - vc * t, lateral_m), 4.0, seed=seed, noise_px=0.6)
        hit = first_above(run)
        assert hit is not None, "never braked"
        t, x, res = hit
        assert limit_ttc_s + 0.1 <= x / vc <= limit_ttc_s + 0.5, f"first > 0.6 at true TTC {x / vc:.2f} s"
        assert res.risk.reason in (RiskReason.TTC, RiskReason.CLOSING_ACCEL)
        assert res.risk.ttc_s == pytest.approx(x / vc, rel=0.25)
        assert res.risk.warning
        warn = next(tt for tt, *_, r in run if r.risk.warning)
        assert t - warn >= 1.2, f"warning only {t - warn:.2f} s before the brake"
        full = first_above(run, CFG.full_confidence)
        assert full is not None and full[1] / vc >= limit_ttc_s


def test_ttc_scorer_follows_a_lead_that_brakes_hard():
    """CCRb 12 m / -6 m/s^2, both at 50 km/h: the request must follow the target's braking within
    1.18 s to avoid contact with a 10 m/s^2 actuator (../shared/REFERENCE.md)."""
    def gap(t):
        tb = max(0.0, t - 1.0)
        ts = min(tb, V50 / 6.0)
        return 12.0 + (V50 * ts - 3.0 * ts * ts) - V50 * tb, 0.0

    for seed in range(2):
        hit = first_above(simulate(gap, 3.5, seed=seed))
        assert hit is not None and hit[0] - 1.0 <= 1.18


# -- false activations: stays low ------------------------------------------------------------------
def _pulling_away(t):
    return 15.0 + (0.0 if t < 0.5 else (t - 0.5) ** 2), 0.0  # +2 m/s^2 from equal speed


def _next_lane_stationary(t):
    return 60.0 - V50 * t, -3.5


def _overtaken_in_next_lane(t):
    return -6.0 + (80 / 3.6 - V50) * t, 3.5  # starts beside us, 80 vs 50 km/h


def _cut_out(t):
    y = 0.0 if t < 0.5 else min(3.5, 3.5 * (t - 0.5) / 2.5)
    return 40.0 - (50 - 30) / 3.6 * t, y


def _following_2s(t):
    return 2.0 * V50, 0.0


def _lead_gentle_brake(t):
    tb = max(0.0, t - 1.0)
    ts = min(tb, (10 / 3.6) / 1.0)
    return 2.0 * V50 - 0.5 * ts * ts - (tb - ts) * (10 / 3.6), 0.0


@pytest.mark.parametrize("traj,duration", [
    (_pulling_away, 6.0), (_next_lane_stationary, 4.3), (_overtaken_in_next_lane, 4.0),
    (_cut_out, 6.5), (_following_2s, 5.0), (_lead_gentle_brake, 6.0),
], ids=["pulling-away", "next-lane-stationary", "overtaken-next-lane", "cut-out",
        "following-2s", "lead-gentle-brake"])
def test_ttc_scorer_stays_low_without_a_threat(traj, duration):
    for seed in range(2):
        run = simulate(traj, duration, seed=seed, noise_px=1.5)
        assert max_confidence(run) < 0.4
        assert not any(res.risk.warning for *_, res in run)  # no false warning either


@pytest.mark.parametrize("traj", [_next_lane_stationary, _overtaken_in_next_lane])
def test_next_lane_cars_do_close_but_stay_outside_the_corridor(traj):
    """What keeps the confidence at zero for them is the corridor, not a missing TTC."""
    run = simulate(traj, 4.0)
    infos = [i for *_, res in run for i in res.info.values()]
    assert any(i.ttc_s is not None and i.ttc_s < 1.6 for i in infos)
    assert not any(i.in_corridor for i in infos)


def test_cut_out_was_a_threat_while_in_lane():
    """The cut-out target is seen in the corridor first, then leaves it (the test above is not
    passing just because the target is never in the path)."""
    run = simulate(_cut_out, 6.5)
    in_corr = [any(i.in_corridor for i in res.info.values()) for *_, res in run]
    assert any(in_corr[:40]) and not any(in_corr[-60:])


# -- the paper scorer through the chain ------------------------------------------------------------
def test_paper_scorer_rises_for_a_closing_car_and_is_zero_for_a_steady_lead():
    vc = V50
    closing = simulate(lambda t: (55.6 - vc * t, 0.0), 3.9, scorer="paper", noise_px=0.3)
    assert first_above(closing) is not None
    top = max(closing, key=lambda r: r[3].risk.confidence)[3].risk
    assert top.reason == RiskReason.ACCEL_TREND and top.scorer == "paper"
    steady = simulate(_following_2s, 3.0, scorer="paper", noise_px=0.3)
    assert max_confidence(steady) < 0.6


# -- corridor --------------------------------------------------------------------------------------
def test_corridor_overlap_of_projected_cars():
    cor = EgoCorridor(RIG, CFG)
    cam = RIG.camera("center")
    boxes = np.array([rear_box_px(cam, 20.0, y) for y in (0.0, 1.2, 3.5, -3.5)])
    ov = cor.overlap(np.ones(4, int), boxes)
    assert ov[0] == 1.0
    assert 0.2 < ov[1] < 0.8  # half a car width off: partly in the 2.4 m corridor
    assert ov[2] == 0.0 and ov[3] == 0.0  # next lanes
    far = rear_box_px(cam, CFG.corridor_max_range_m + 10, 0.0)
    assert cor.overlap([1], far[None]) [0] == 0.0  # beyond the grid
    assert cor.overlap([5], boxes[:1])[0] == 0.0  # no such camera


def test_corridor_polygon_edges_are_the_projected_road_lines():
    cor = EgoCorridor(RIG, CFG)
    cam = RIG.camera("center")
    hw = CFG.ego_width_m / 2 + CFG.corridor_margin_m
    for x in (5.0, 15.0, 40.0):
        (ul, v), = cam.project(np.array([[x, hw, 0.0]]))[0]
        (ur, _), = cam.project(np.array([[x, -hw, 0.0]]))[0]
        lo, hi = cor.row_interval(1, np.array([v]))
        assert lo[0] == pytest.approx(ul, abs=1e-6) and hi[0] == pytest.approx(ur, abs=1e-6)
    # the side cameras see only the near end of the corridor, at the bottom corner of their tile
    left = cor.polygons[0]
    assert len(left) >= 3 and left[:, 1].min() > cam.cy_px


# -- confidence mappings ---------------------------------------------------------------------------
def test_brake_confidence_of_ttb_boundaries_and_monotone_sweep():
    f = brake_confidence_of_ttb
    assert f(CFG.fcw_lead_s) == 0.0 and f(CFG.fcw_lead_s + 1e-6) == 0.0 and f(10.0) == 0.0
    assert f(CFG.fcw_lead_s - 1e-6) > 0.0
    assert f(CFG.partial_lead_s) == pytest.approx(CFG.brake_confidence)
    assert f(CFG.partial_lead_s - 1e-6) > CFG.brake_confidence  # the policy's "> 60 %": PARTIAL
    assert f(CFG.partial_lead_s + 1e-6) < CFG.brake_confidence
    assert f(0.0) == pytest.approx(CFG.full_confidence)
    assert f(-1e-6) > CFG.full_confidence  # FULL exactly from the last moment on
    assert f(1e-6) < CFG.full_confidence
    assert f(-CFG.full_overshoot_s) == 1.0 and f(-5.0) == 1.0
    assert f(None) == 0.0 and f(float("nan")) == 0.0
    ts = np.linspace(-1, 4, 5001)
    c = np.array([f(t) for t in ts])
    assert (np.diff(c) <= 1e-12).all() and c.min() == 0.0 and c.max() == 1.0


def _limit_request_ttc(v_mps, dead_s=0.03, tau_s=0.12, a_max=10.0, dt=1e-4):
    """The physical limit restated independently (../shared/REFERENCE.md): latest request TTC that
    still stops short of a stationary target with dead time + first-order lag, by bisection on a
    fine Euler integration."""
    def stops_short(ttc0):
        x, v, a, t = v_mps * ttc0, v_mps, 0.0, 0.0
        while v > 0:
            if t >= dead_s:
                a += (a_max - a) * dt / tau_s
            v = max(0.0, v - a * dt)
            x -= v * dt
            t += dt
        return x > 0
    lo, hi = 0.0, 3.0
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if stops_short(mid) else (mid, hi)
    return hi


@pytest.mark.parametrize("kmh,ref_ttc", [(10, 0.26), (20, 0.41), (30, 0.56), (40, 0.70), (50, 0.84)])
def test_ttb_zero_is_the_physical_limit_with_the_reference_actuator(kmh, ref_ttc):
    """With the reference actuator (30 ms, 120 ms, 10 m/s^2) and no margin, TTB = 0 lands on the
    latest request TTC of ../shared/REFERENCE.md within 40 ms; the defaults brake later than that
    never, and within 0.5 s of it."""
    v = kmh / 3.6
    assert _limit_request_ttc(v) == pytest.approx(ref_ttc, abs=0.015)
    # the closed form (v tau of lag distance) is exact once settled, a little early below 20 km/h
    ttc0 = brentq_ttc(lambda r: time_to_brake_s(r, v, 0.0, 10.0, 0.15, 0.0), v)
    assert ref_ttc - 0.005 <= ttc0 <= ref_ttc + 0.04
    # the defaults: TTB = partial_lead_s is the first request, capture time -> bus adds
    # decision_delay_s (counted in T)
    first = brentq_ttc(lambda r: time_to_brake_s(r, v, 0.0, CFG.available_decel_mps2,
                                                 CFG.brake_delay_s, CFG.standstill_margin_m)
                       - CFG.partial_lead_s, v) - CFG.decision_delay_s
    assert ref_ttc < first <= ref_ttc + 0.5


def brentq_ttc(g, v):
    """TTC r / v at which g(r) crosses 0 (g increasing in r), by bisection."""
    lo, hi = 1e-3, 100.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if g(mid) >= 0 else (mid, hi)
    return hi / v


def test_ttb_boundaries():
    A, T, m = 9.0, 0.3, 0.5
    # not closing, not closing faster: never
    assert time_to_brake_s(20.0, 0.0, 0.0, A, T, m) == math.inf
    assert time_to_brake_s(20.0, -3.0, 0.0, A, T, m) == math.inf
    # closing but the relative motion stops by itself (lead pulls away) before the gap is gone
    assert time_to_brake_s(20.0, 2.0, -1.0, A, T, m) == math.inf
    # inside the margin already, or a lead braking harder than we can: too late
    assert time_to_brake_s(0.4, 5.0, 0.0, A, T, m) == -T
    assert time_to_brake_s(30.0, 0.0, 9.5, A, T, m) == -T
    # constant closing speed: s* = (r - m) / v - v / (2A)
    assert time_to_brake_s(20.0, 10.0, 0.0, A, T, m) == pytest.approx(19.5 / 10 - 10 / 18 - T)
    # a lead braking from equal speed closes in
    assert time_to_brake_s(12.0, 0.0, 6.0, A, T, m) < time_to_brake_s(40.0, 0.0, 6.0, A, T, m) < 5
    # ... but a denormal deceleration (a K underflows to 0) is no braking: never, not a
    # ZeroDivisionError (found by hypothesis: r 0.75, v 0, a 5e-324)
    assert time_to_brake_s(0.75, 0.0, 5e-324, A, 0.315, m) == math.inf
    assert time_to_brake_s(20.0, 0.0, 1e-12, A, T, m) > 1e5  # tiny but representable: far off
    # a_req reaches A exactly when TTB reaches 0
    for r, v, a in ((20.0, 10.0, 0.0), (12.0, 2.0, 3.0), (30.0, 15.0, -0.5)):
        lo, hi = 0.6, r
        for _ in range(60):  # range at which TTB = 0
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if time_to_brake_s(mid, v, a, A, T, m) >= 0 else (mid, hi)
        assert required_decel_now_mps2(hi, v, a, T, m) == pytest.approx(A, rel=1e-6)
    assert required_decel_now_mps2(0.5, 5.0, 0.0, T, m) == math.inf
    assert required_decel_now_mps2(20.0, -1.0, 0.0, T, m) == 0.0
    assert required_decel_now_mps2(20.0, 0.0, 2.0, T, m) == pytest.approx(2.0 + 0.36 / (2 * (19.91 - m)))


_R = st.floats(0.6, 80.0)
_V = st.floats(-5.0, 30.0)
_A = st.floats(-3.0, 8.0)


@settings(max_examples=300, deadline=None)
@given(_R, _V, _A, st.floats(0.0, 5.0), st.floats(0.0, 5.0), st.floats(0.0, 3.0))
def test_ttb_is_monotone_in_range_closing_speed_and_acceleration(r, v, a, dr, dv, da):
    """A smaller range, a larger closing speed or a larger closing acceleration never leaves
    more time to brake (so never a lower confidence)."""
    A, T, m = 9.0, 0.315, 0.5
    base = time_to_brake_s(r, v, a, A, T, m)
    tol = 1e-9 * max(1.0, abs(base)) if math.isfinite(base) else 0.0  # rounding, relative
    assert time_to_brake_s(r + dr, v, a, A, T, m) >= base - tol
    assert time_to_brake_s(r, v + dv, a, A, T, m) <= base + tol
    assert time_to_brake_s(r, v, a + da, A, T, m) <= base + tol
    assert base >= -T


@settings(max_examples=200, deadline=None)
@given(_R, st.floats(0.5, 30.0), st.floats(0.0, 6.0), st.floats(0.01, 1.0))
def test_ttb_falls_one_to_one_with_time_while_the_motion_holds(r, v, a, dt):
    A, T, m = 9.0, 0.315, 0.5
    ttb0 = time_to_brake_s(r, v, a, A, T, m)
    r1, v1 = r - v * dt - a * dt * dt / 2, v + a * dt
    if not (dt < ttb0 < 10) or r1 <= m:
        return
    assert time_to_brake_s(r1, v1, a, A, T, m) == pytest.approx(ttb0 - dt, abs=1e-6)


# -- scorers on TrackInfo --------------------------------------------------------------------------
def info(**kw) -> TrackInfo:
    base = dict(track_id=1, camera_id=1, in_corridor=True, corridor_overlap=1.0, range_m=20.0,
                ttc_s=None, rate_per_s=None, rate_std_per_s=0.0, closing_speed_mps=0.0,
                closing_accel_mps2=0.0, closing_accel_std_mps2=1.0)
    base.update(kw)
    if base.get("ttc_s") is not None and kw.get("rate_per_s") is None:
        base["rate_per_s"] = 1.0 / base["ttc_s"]
    return TrackInfo(**base)


def test_no_target_or_not_closing_is_zero_and_valid():
    s = TtcScorer()
    for k, infos in enumerate([{}, {1: info()}, {1: info(ttc_s=0.5, in_corridor=False)},
                               {1: info(rate_per_s=-0.3)}]):
        a = s.assess(infos, k / 30, k)
        assert a.valid and a.confidence == 0.0 and a.reason == RiskReason.NONE


def test_rise_debounce_and_release_rate():
    cfg = RiskConfig(debounce_frames=3, release_rate_per_s=2.0)
    s = TtcScorer(cfg)
    danger = {1: info(ttc_s=0.5)}
    got = [s.assess(danger, k / 30, k).confidence for k in range(4)]
    assert got == [0.0, 0.0, 1.0, 1.0]
    # one dangerous frame between calm ones never shows
    s.reset()
    got = [s.assess(d, k / 30, k).confidence for k, d in enumerate([{}, danger, {}, {}, danger, {}])]
    assert got == [0.0] * 6
    # after the danger, the confidence falls at 2 /s (1/15 per frame at 30 fps), not at once
    s.reset()
    for k in range(3):
        s.assess(danger, k / 30, k)
    falls = [s.assess({}, (3 + k) / 30, 3 + k) for k in range(3)]
    assert [a.confidence for a in falls] == pytest.approx([1 - 2 / 30, 1 - 4 / 30, 1 - 6 / 30])
    # while held up, it still names the target it stands for (gone now: no TTC)
    assert all(a.target_track_id == 1 and a.reason == RiskReason.TTC and a.ttc_s is None
               for a in falls)


def test_most_relevant_target_wins():
    s = TtcScorer(RiskConfig(debounce_frames=1))
    a = s.assess({1: info(track_id=1, ttc_s=2.5), 2: info(track_id=2, ttc_s=1.0),
                  3: info(track_id=3, ttc_s=0.3, in_corridor=False)}, 0.0)
    assert a.target_track_id == 2 and a.ttc_s == pytest.approx(1.0)


def test_uncertain_rate_is_discounted():
    s = TtcScorer(RiskConfig(debounce_frames=1))
    sure = s.evaluate(info(ttc_s=1.2, rate_std_per_s=0.05))[0]
    unsure = s.evaluate(info(ttc_s=1.2, rate_std_per_s=0.6))[0]
    assert sure > CFG.brake_confidence > unsure


def test_closing_acceleration_and_brake_light_raise_the_confidence():
    s = TtcScorer(RiskConfig(debounce_frames=1))
    base = info(range_m=20.0, ttc_s=2.6)
    c0, ttc0, r0, _ = s.evaluate(base)
    c1, ttc1, r1, _ = s.evaluate(replace(base, closing_accel_mps2=4.0, closing_accel_std_mps2=1.0))
    c2, ttc2, r2, d2 = s.evaluate(replace(base, brake_light="on"))
    assert c1 > c0 and ttc1 < ttc0 and r1 == RiskReason.CLOSING_ACCEL
    assert c2 > c0 and d2["brake_light_prior"] and r2 == RiskReason.CLOSING_ACCEL
    # an insignificant acceleration (inside its noise) changes nothing, nor a negative one
    # (mostly our own braking: counting it would release the brake that makes it so)
    c3 = s.evaluate(replace(base, closing_accel_mps2=0.29, closing_accel_std_mps2=1.0))[0]
    assert c3 == c0
    c5 = s.evaluate(replace(base, closing_accel_mps2=-5.0, closing_accel_std_mps2=0.1))[0]
    assert c5 == c0
    # equal speed, but the lead brakes hard close ahead: a collision without closing speed yet
    c4, ttc4, r4, _ = s.evaluate(info(range_m=12.0, rate_per_s=0.0, closing_accel_mps2=6.0,
                                      closing_accel_std_mps2=1.0))
    assert ttc4 == pytest.approx(2.0) and c4 > 0.4 and r4 == RiskReason.CLOSING_ACCEL


def test_partial_overlap_weights_the_confidence():
    s = TtcScorer(RiskConfig(debounce_frames=1))
    full = s.evaluate(info(ttc_s=1.0, corridor_overlap=1.0))[0]
    part = s.evaluate(info(ttc_s=1.0, corridor_overlap=CFG.corridor_full_overlap / 2))[0]
    assert full > 0 and part == pytest.approx(full / 4)  # (overlap / full overlap)^2


@settings(max_examples=300, deadline=None)
@given(st.floats(0.5, 80), st.floats(0.05, 6), st.floats(0.0, 0.5), st.floats(-3, 8),
       st.floats(0.01, 2), st.floats(0.1, 1), st.booleans(), st.floats(0.01, 3))
def test_ttc_scorer_is_monotone_in_danger(r, ttc, rate_sd, acc, acc_sd, overlap, light, d):
    """A smaller TTC, a larger closing acceleration, a larger overlap or a lit brake light never
    lowers the confidence (a smaller range at the same TTC means a lower speed: not covered)."""
    s = TtcScorer(RiskConfig(debounce_frames=1))
    base = info(range_m=r, ttc_s=ttc, rate_per_s=1 / ttc, rate_std_per_s=rate_sd,
                closing_accel_mps2=acc, closing_accel_std_mps2=acc_sd, corridor_overlap=overlap,
                brake_light="on" if light else "off")
    c = s.evaluate(base)[0]
    assert 0.0 <= c <= 1.0
    sooner = s.evaluate(replace(base, ttc_s=ttc / (1 + d), rate_per_s=(1 + d) / ttc))[0]
    harder = s.evaluate(replace(base, closing_accel_mps2=acc + d))[0]
    more = s.evaluate(replace(base, corridor_overlap=min(1.0, overlap + d)))[0]
    lit = s.evaluate(replace(base, brake_light="on"))[0]
    assert sooner >= c - 1e-9 and harder >= c - 1e-9 and more >= c - 1e-9 and lit >= c - 1e-9


def test_paper_scorer_mapping_and_brake_light_near():
    s = PaperScorer()
    full = CFG.paper_accel_full_kmh
    assert s.assess({1: info(rel_accel=0.6 * full)}, 0.0).confidence == pytest.approx(0.6)
    assert s.assess({1: info(rel_accel=0.61 * full)}, 0.0).confidence > 0.6  # the paper's > 60 %
    assert s.assess({1: info(rel_accel=2 * full)}, 0.0).confidence == 1.0
    a = s.assess({1: info(rel_accel=-3.0)}, 0.0)
    assert a.confidence == 0.0 and a.valid and a.reason == RiskReason.NONE
    near = s.assess({1: info(rel_accel=0.0, brake_light="on", range_m=CFG.brake_light_near_m - 1)}, 0.0)
    assert near.confidence == 1.0 and near.reason == RiskReason.BRAKE_LIGHT_NEAR
    assert near.target_track_id == 1
    far = s.assess({1: info(rel_accel=0.0, brake_light="on", range_m=CFG.brake_light_near_m + 5)}, 0.0)
    assert far.confidence == 0.0
    aside = s.assess({1: info(brake_light="on", range_m=5.0, in_corridor=False)}, 0.0)
    assert aside.confidence == 0.0
    assert s.assess({1: info(rel_accel=None)}, 0.0).confidence == 0.0  # queue not full yet


def test_stale_coasting_tracks_are_not_scored():
    s = TtcScorer(RiskConfig(debounce_frames=1, max_coast_frames=5))
    assert s.assess({1: info(ttc_s=0.5, time_since_update=5)}, 0.0).confidence == 1.0
    s.reset()
    assert s.assess({1: info(ttc_s=0.5, time_since_update=6)}, 0.0).confidence == 0.0


def test_risk_config_validation_and_factory():
    with pytest.raises(ValueError, match="partial_lead_s < fcw_lead_s"):
        RiskConfig(partial_lead_s=3.0)
    with pytest.raises(ValueError, match="brake_confidence < full_confidence"):
        RiskConfig(full_confidence=0.5)
    with pytest.raises(ValueError, match="fcw_debounce_frames"):
        RiskConfig(fcw_debounce_frames=0)
    with pytest.raises(ValueError, match="scorer"):
        RiskConfig(scorer="magic")
    with pytest.raises(ConfigError, match="did you mean 'ttc_warn_s'"):
        build(RiskConfig, {"ttc_warn": 3.0}, where="risk")
    with pytest.raises(UserError, match="unknown risk scorer"):
        make_scorer("magic")
    assert make_scorer(None, RiskConfig(scorer="paper")).name == "paper"
    assert make_scorer().name == "ttc"
    with pytest.raises(ValueError, match="brake_light"):
        TrackInfo(1, 1, brake_light="maybe")
    with pytest.raises(ValueError, match="ttc_s"):
        TrackInfo(1, 1, ttc_s=-1.0)
    with pytest.raises(ValueError):
        TrackInfo(1, 1, range_m=math.inf)


# -- only target roles (vehicles, pedestrians) are collision targets ------------------------------
DANGER = dict(ttc_s=0.5, rel_accel=3 * CFG.paper_accel_full_kmh, brake_light="on", range_m=5.0)


@pytest.mark.parametrize("role", ["other", "", "brake_on", "brake_off"])
def test_only_target_role_tracks_are_scored(role):
    """Defence in depth behind the detector's class map: a closing track of any other role never
    raises the confidence, in either scorer (a replayed "traffic light" reached 1.0)."""
    danger = DANGER
    for scorer in (TtcScorer(RiskConfig(debounce_frames=1)), PaperScorer()):
        assert scorer.assess({1: info(**danger)}, 0.0).confidence == 1.0  # a vehicle: brake
        scorer.reset()
        a = scorer.assess({1: info(role=role, **danger)}, 0.1)
        assert a.valid and a.confidence == 0.0 and a.target_track_id is None
        assert scorer.candidates([info(role=role, **danger)]) == []
        # next to a harmless vehicle it is not the target either
        scorer.reset()
        mixed = {1: info(track_id=1, role=role, **danger), 2: info(track_id=2)}
        assert scorer.assess(mixed, 0.2).confidence == 0.0


def test_pedestrians_are_targets_by_default_and_can_be_display_only():
    ped = {1: info(role="pedestrian", **DANGER)}
    assert TtcScorer(RiskConfig(debounce_frames=1)).assess(ped, 0.0).confidence == 1.0
    only_cars = RiskConfig(debounce_frames=1, target_roles=["vehicle"])
    assert only_cars.target_roles == ("vehicle",)
    assert TtcScorer(only_cars).assess(ped, 0.0).confidence == 0.0
    for bad in ([], ["other"], "vehicle", ["vehicle", "tree"]):
        with pytest.raises(ValueError, match="target_roles"):
            RiskConfig(target_roles=bad)


def test_track_info_role_is_validated():
    assert TrackInfo(1, 1).role == "vehicle"
    with pytest.raises(ValueError, match="role must be one of"):
        TrackInfo(1, 1, role="lamp post")
