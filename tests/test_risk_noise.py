"""Decisions that account for the measured noise (vcas.motion: lambda from the range's second
differences and the scale filters' innovations; vcas.risk step 7c: a track's TTB is the median of
its last N dead-reckoned TTBs, N from lambda) and the headway warning (vcas.risk step 9b)."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vcas.geometry import default_rig, rear_box_px
from vcas.motion import MotionConfig, MotionEstimator
from collections import deque

from vcas.risk import (RiskConfig, TrackInfo, TtcScorer, headway_s, persistent_ttb_s,
                       ttb_median_frames, ttb_median_frames_in_span)

CFG = RiskConfig()
RIG = default_rig()
CENTER = RIG.camera("center")
DT = 1 / 30


# -- step 7c: N from lambda ----------------------------------------------------------------------
def test_median_frames_boundaries():
    k = CFG.ttb_median_frames_per_sigma  # 3
    for lam in (None, 0.0, 0.5, 1.0, float("nan")):
        assert ttb_median_frames(lam) == 1  # at or below the modelled noise: no filter
    assert ttb_median_frames(1.0001) == 3
    # x = k (sqrt(lambda) - 1) = 1 exactly -> 2 ceil(1) + 1 = 3; just above -> 5
    at = (1 + 1 / k) ** 2
    assert ttb_median_frames(at) == 3
    assert ttb_median_frames(at * (1 + 1e-6)) == 5
    at2 = (1 + 2 / k) ** 2
    assert ttb_median_frames(at2) == 5
    assert ttb_median_frames(at2 * (1 + 1e-6)) == 7
    # capped at ttb_median_max_frames (9), an even cap gives the odd number below it
    assert ttb_median_frames(1e4) == CFG.ttb_median_max_frames == 9
    assert ttb_median_frames(1e4, replace(CFG, ttb_median_max_frames=8)) == 7
    assert ttb_median_frames(1e4, replace(CFG, ttb_median_max_frames=1)) == 1
    assert ttb_median_frames(4.0, replace(CFG, ttb_median_frames_per_sigma=0.0)) == 1


@given(st.floats(0.0, 1e3), st.floats(0.0, 1e3))
@settings(max_examples=200, deadline=None)
def test_median_frames_never_fall_with_more_noise(lam, more):
    n0, n1 = ttb_median_frames(lam), ttb_median_frames(lam + more)
    assert n1 >= n0 and n1 % 2 == 1 and 1 <= n1 <= CFG.ttb_median_max_frames


# -- step 7c: the median of dead-reckoned TTBs ---------------------------------------------------
def falling(ttb0, n, dips=None):
    """n frames of a TTB that falls 1:1 from ttb0 (t_j = j DT), with {frame: value} dips."""
    dips = dips or {}
    return [(dips.get(j, ttb0 - j * DT), j * DT) for j in range(n)]


def test_persistent_ttb_dead_reckons_a_steady_fall_without_delay():
    h = falling(2.0, 9)
    t = 8 * DT
    for n in (1, 3, 9):
        assert persistent_ttb_s(h, t, n) == pytest.approx(2.0 - t)
    # asked later than the last frame: every entry predicts for then
    assert persistent_ttb_s(h, t + 0.1, 9) == pytest.approx(2.0 - t - 0.1)


def test_persistent_ttb_ignores_a_dip_shorter_than_half_the_window():
    t = 4 * DT
    truth = 2.0 - t
    one = falling(2.0, 5, {4: 0.1})
    assert persistent_ttb_s(one, t, 1) == pytest.approx(0.1)  # N = 1: the raw value
    assert persistent_ttb_s(one, t, 3) == pytest.approx(truth)
    two = falling(2.0, 5, {3: 0.1 + DT, 4: 0.1})
    assert persistent_ttb_s(two, t, 3) == pytest.approx(0.1)  # 2 of 3: it counts
    assert persistent_ttb_s(two, t, 5) == pytest.approx(truth)  # 2 of 5: not yet
    three = falling(2.0, 5, {2: 0.1 + 2 * DT, 3: 0.1 + DT, 4: 0.1})
    assert persistent_ttb_s(three, t, 5) == pytest.approx(0.1)  # 3 of 5: it counts


def test_persistent_ttb_none_is_no_collision_and_short_histories():
    assert persistent_ttb_s([], 0.0, 3) is None
    assert persistent_ttb_s([(1.0, 0.0)], 0.0, 0) is None
    assert persistent_ttb_s([(None, 0.0), (None, DT), (0.5, 2 * DT)], 2 * DT, 3) is None
    # sorted: 0.5 - 2 DT (the first, dead-reckoned), 0.5 (the last), inf (None)
    assert persistent_ttb_s([(0.5, 0.0), (None, DT), (0.5, 2 * DT)], 2 * DT, 3) \
        == pytest.approx(0.5)
    # fewer entries than N: the median of those, the upper one of an even count
    h = [(1.0, 0.0), (0.2, 0.0)]
    assert persistent_ttb_s(h, 0.0, 9) == pytest.approx(1.0)
    assert persistent_ttb_s(h, 0.0, 9, quantile=0.0) == pytest.approx(0.2)
    # quantiles: index round(q (n - 1))
    h = [(v, 0.0) for v in (0.5, 0.1, 0.4, 0.2, 0.3)]
    assert persistent_ttb_s(h, 0.0, 5, quantile=0.0) == pytest.approx(0.1)
    assert persistent_ttb_s(h, 0.0, 5, quantile=0.25) == pytest.approx(0.2)
    assert persistent_ttb_s(h, 0.0, 5) == pytest.approx(0.3)


ttbs = st.one_of(st.none(), st.floats(-1.0, 5.0))


@given(st.lists(ttbs, min_size=1, max_size=12), st.integers(0, 11), st.floats(0.0, 3.0),
       st.integers(1, 12), st.sampled_from([0.0, 0.25, 0.5]))
@settings(max_examples=300, deadline=None)
def test_persistent_ttb_is_monotone(vals, i, lower, n, q):
    """A frame that predicted less time never leaves more (so more danger never brakes later)."""
    h = [(v, j * DT) for j, v in enumerate(vals)]
    i %= len(h)
    v = h[i][0]
    h2 = list(h)
    h2[i] = ((5.0 if v is None else v) - lower, h[i][1])
    t = len(h) * DT
    a, b = persistent_ttb_s(h, t, n, q), persistent_ttb_s(h2, t, n, q)
    assert (b if b is not None else math.inf) <= (a if a is not None else math.inf) + 1e-12


# -- step 7c in the scorer ------------------------------------------------------------------------
def spike_run(noise_scale, spike_frames, frames=30, at=15, cfg=CFG):
    """A car 22 m ahead closing at 6 m/s (TTB 2.9 s: no brake, range held) whose closing acceleration
    reads 8 m/s^2 (significant) for ``spike_frames`` frames from frame ``at``: the brake
    confidence of each frame."""
    s = TtcScorer(cfg)
    out = []
    for k in range(frames):
        r = 22.0  # held: TTB 2.9 s every frame
        spike = at <= k < at + spike_frames
        i = TrackInfo(1, 1, range_m=r, closing_speed_mps=6.0, rate_per_s=6.0 / r,
                      rate_std_per_s=0.0, ttc_s=r / 6.0, in_corridor=True, corridor_overlap=1.0,
                      lateral_m=0.0, closing_accel_mps2=8.0 if spike else 0.0,
                      closing_accel_std_mps2=0.5, noise_scale=noise_scale)
        out.append(s.assess([i], k * DT, k).confidence)
    return out


def test_noise_asks_a_closing_acceleration_to_persist():
    assert max(spike_run(None, 0)) == 0.0  # the steady approach alone: no brake
    # the modelled noise (N = 1): three frames pass the rise debounce
    assert max(spike_run(None, 3)) > 0.5
    assert max(spike_run(None, 2)) == 0.0  # the debounce: 3 frames
    # lambda = 4: N = 2 ceil(3 (2 - 1)) + 1 = 7: a spike of 3 frames never holds the median;
    # one of 4 holds it for 4 frames (while the window holds 4 of them): past the debounce
    assert ttb_median_frames(4.0) == 7
    assert max(spike_run(4.0, 3)) == 0.0
    assert max(spike_run(4.0, 4)) > 0.5
    # lambda = 25: N = 2 ceil(12) + 1 = 25, capped at 9: 5 frames are needed
    assert max(spike_run(25.0, 4)) == 0.0
    assert max(spike_run(25.0, 5)) > 0.5


@pytest.mark.parametrize("dt, n, want", [
    (1 / 30, 9, 9), (1 / 30, 7, 7), (1 / 15, 9, 5), (1 / 15, 3, 3), (1 / 10, 9, 3),
    (1 / 5, 9, 1), (1 / 30, 1, 1),
])
def test_the_window_spans_at_most_8_frame_intervals_of_30_fps(dt, n, want):
    """A real step of TTB never waits longer at a lower frame rate than at 30 fps."""
    assert ttb_median_frames_in_span(falling(2.0, 9) if dt == DT else
                                     [(2.0 - j * dt, j * dt) for j in range(9)], n) == want


@pytest.mark.parametrize("fps, want", [(29.97, 9), (30 / 1.01, 9), (30 / 1.02, 7),
                                       (15 / 1.02, 5), (15 / 1.05, 3)])
def test_the_window_allows_a_tenth_of_an_interval_of_jitter(fps, want):
    """As the coasting and debounce windows (Risk, steps 1 and 8), the span may be a tenth of
    an interval longer: an NTSC camera at 29.97 fps, or one whose median interval is 1 % long,
    keeps the 9 frames of 30 fps (8 intervals 0.1 % and 1 % over 8/30 s); 2 % long it has 7
    (the count stays odd); at 15 fps 2 % long keeps its 5."""
    dt = 1.0 / fps
    assert ttb_median_frames_in_span([(2.0 - j * dt, j * dt) for j in range(9)], 9) == want


def test_the_span_is_read_from_the_median_frame_interval():
    h = [(2.0, t) for t in (0.0, DT, 2 * DT, 4 * DT, 5 * DT, 6 * DT)]  # one frame missing
    assert ttb_median_frames_in_span(h, 9) == 9
    assert ttb_median_frames_in_span(h[:1], 9) == 9  # one entry: no interval known yet
    assert ttb_median_frames_in_span(h, 9, replace(CFG, ttb_median_max_span_s=0.0)) == 1


def near_car(r=3.0):
    return TrackInfo(1, 1, range_m=r, closing_speed_mps=6.0, rate_per_s=6.0 / r,
                     rate_std_per_s=0.0, ttc_s=r / 6.0, in_corridor=True, corridor_overlap=1.0,
                     lateral_m=0.0, closing_accel_mps2=0.0, closing_accel_std_mps2=0.5,
                     noise_scale=25.0)


@pytest.mark.parametrize("braking", [False, True])
def test_persistence_delays_the_start_of_a_brake_never_its_escalation(braking):
    raw = TtcScorer(CFG).evaluate(near_car())[3]["ttb_s"]
    s = TtcScorer(CFG)
    s._last_c = 1.0 if braking else 0.0
    t = 8 * DT
    hist = (t, deque([(raw + 1.0 + (t - j * DT), j * DT) for j in range(8)], maxlen=9),
            deque(maxlen=9))  # 8 frames that saw 1 s more time to brake
    ttb = s.evaluate(near_car(), 0.0, None, None, hist)[3]["ttb_s"]
    assert ttb == pytest.approx(raw if braking else raw + 1.0)


# -- step 9b: the headway warning ----------------------------------------------------------------
def test_headway_boundaries():
    v = CFG.fcw_headway_min_speed_mps
    assert headway_s(10.0, v) == pytest.approx(10.0 / v)
    assert headway_s(10.0, v - 1e-6) is None  # slow traffic: no headway
    assert headway_s(None, 14.0) is None
    assert headway_s(10.0, None) is None
    assert headway_s(-1.0, 14.0) == 0.0


def headway_run(gap_s, frames=40, ego_mps=50 / 3.6, cfg=None, lateral_m=0.0, overlap=1.0,
                gaps=None):
    """A lead at a constant time gap (not closing): the warning of each frame."""
    cfg = cfg or replace(CFG, fcw_min_track_frames=1, fcw_debounce_frames=1)
    s = TtcScorer(cfg)
    out = []
    for k in range(frames):
        g = gap_s if gaps is None else gaps(k)
        i = TrackInfo(1, 1, range_m=g * ego_mps, closing_speed_mps=0.0, rate_per_s=0.0,
                      rate_std_per_s=0.01, in_corridor=True, corridor_overlap=overlap,
                      lateral_m=lateral_m, closing_accel_mps2=0.0, closing_accel_std_mps2=0.5)
        a = s.assess([i], k * DT, k, ego_speed_mps=ego_mps)
        assert a.confidence == 0.0  # a warning, never a brake
        out.append(a.warning)
    return out


def test_headway_warning_after_its_frames_below_the_threshold():
    n = CFG.fcw_headway_frames  # 10
    w = headway_run(CFG.fcw_headway_s - 1e-3)
    assert not any(w[:n - 1]) and all(w[n - 1:])
    assert not any(headway_run(CFG.fcw_headway_s))  # strictly below
    assert not any(headway_run(CFG.fcw_headway_s + 1e-3))
    assert not any(headway_run(2.0))  # following at 2 s never warns
    # one frame above the threshold starts the count again
    w = headway_run(0.8, gaps=lambda k: 1.2 if k == 5 else 0.8)
    assert not any(w[:15]) and all(w[15:])


def test_headway_warning_needs_the_ego_speed_the_path_and_a_mature_track():
    assert not any(headway_run(0.5, ego_mps=CFG.fcw_headway_min_speed_mps - 0.01))
    assert any(headway_run(0.5, ego_mps=CFG.fcw_headway_min_speed_mps))
    assert not any(headway_run(0.5, lateral_m=2.0))  # beside the path
    assert not any(headway_run(0.5, overlap=0.2))  # not fully in the path
    # the default: a track of fcw_min_track_frames (10) and 2 raw frames in a row
    w = headway_run(0.5, cfg=CFG)
    assert w.index(True) == max(CFG.fcw_min_track_frames, CFG.fcw_headway_frames) \
        + CFG.fcw_debounce_frames - 2
    # without the ego's speed no headway is known
    s = TtcScorer(replace(CFG, fcw_min_track_frames=1, fcw_debounce_frames=1))
    i = TrackInfo(1, 1, range_m=5.0, closing_speed_mps=0.0, rate_per_s=0.0, in_corridor=True,
                  corridor_overlap=1.0, lateral_m=0.0)
    assert not any(s.assess([i], k * DT, k).warning for k in range(30))


@given(st.floats(0.05, 3.0), st.floats(0.0, 2.0), st.floats(8.34, 40.0))
@settings(max_examples=60, deadline=None)
def test_headway_warning_is_monotone_in_the_gap(gap_s, closer_s, ego_mps):
    """A shorter time gap never takes the warning away."""
    far = headway_run(gap_s, frames=14, ego_mps=ego_mps)
    near = headway_run(max(0.01, gap_s - closer_s), frames=14, ego_mps=ego_mps)
    assert all(n or not f for f, n in zip(far, near))


def test_new_risk_config_values_are_checked():
    for kw in ({"fcw_headway_s": -0.1}, {"fcw_headway_frames": 0}, {"ttb_median_max_frames": 0},
               {"ttb_median_frames_per_sigma": -1.0}, {"near_entry_quantile": 0.6},
               {"near_entry_quantile": -0.1}, {"fcw_headway_min_speed_mps": -1.0}):
        with pytest.raises(ValueError):
            RiskConfig(**kw)
    with pytest.raises(ValueError):
        TrackInfo(1, 1, noise_scale=-1.0)


# -- vcas.motion: lambda ------------------------------------------------------------------------
def lead_run(noise_px, cfg=MotionConfig(), accel_mps2=0.0, seed=0, frames=90, x0=15.0):
    """A lead x0 ahead, closing with ``accel_mps2`` from rest, boxes with ``noise_px`` jitter."""
    rng = np.random.default_rng(seed)
    est = MotionEstimator(RIG, 30.0, cfg)
    e = None
    for k in range(frames):
        t = k * DT
        b = rear_box_px(CENTER, x0 - 0.5 * accel_mps2 * t * t, 0.0) + rng.normal(0, noise_px, 4)
        e = est.update(t, k, [1], [1], [b], [True], ["car"])
    return e


def test_noise_scale_measures_box_noise_and_leaves_the_filter_as_modelled():
    quiet, noisy = lead_run(0.3), lead_run(6.0)
    assert quiet.noise_scale[0] < 2.0
    assert noisy.noise_scale[0] > 4.0
    # lambda is reported, the filters (gain and stds) stay the model's: the same estimates as
    # with lambda held at 1
    plain = lead_run(6.0, MotionConfig(noise_scale_max=1.0))
    assert plain.noise_scale[0] == 1.0
    for name in ("range_m", "closing_speed_mps", "closing_accel_mps2", "closing_accel_std_mps2",
                 "rate_per_s", "rate_std_per_s"):
        assert getattr(noisy, name)[0] == pytest.approx(getattr(plain, name)[0]), name
    # more jitter, more lambda (roughly its square: the range is the ground cue here)
    assert lead_run(3.0).noise_scale[0] < noisy.noise_scale[0]


def test_noise_scale_is_blind_to_a_lead_that_brakes():
    """A lead braking at 6 m/s^2 moves the range by a_c dt^2 = 7 mm per frame squared: it must
    not read as noise (the innovations of the filter would)."""
    cfg = MotionConfig(noise_scale_min=0.01)
    braking = lead_run(0.05, cfg, accel_mps2=6.0, frames=60, x0=30.0)
    steady = lead_run(0.05, cfg, frames=60, x0=30.0)
    assert braking.noise_scale[0] < 1.0
    assert braking.noise_scale[0] < 2.0 * steady.noise_scale[0]


def test_noise_config_values_are_checked():
    for kw in ({"noise_window_s": 0.0}, {"noise_scale_min": 0.0},
               {"noise_scale_min": 2.0, "noise_scale_max": 1.0}):
        with pytest.raises(ValueError):
            MotionConfig(**kw)
