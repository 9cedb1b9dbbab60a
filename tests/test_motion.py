"""vcas.motion: the paper's Eq. 1-3 against hand-computed values, TTC from scale and its
constant-acceleration form, range cues and the per-track motion filters."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vcas.errors import UserError
from vcas.geometry import default_rig, rear_box_px
from vcas.motion import (InvalidFrameRate, MotionConfig, MotionEstimator, fuse_inverse_variance,
                         ground_range_m, paper_relative_acceleration, paper_speed_kmh,
                         pixel_displacement_px, required_decel_mps2, ttc_constant_accel,
                         ttc_from_scale, ttc_kinematic_s, width_range_m)

RIG = default_rig()
CENTER = RIG.camera("center")


# -- Eq. 1 / Eq. 2 -------------------------------------------------------------------------------
def test_eq1_pixel_displacement_hand_values():
    assert pixel_displacement_px(10, 20, 13, 24) == 5.0  # 3-4-5
    assert pixel_displacement_px(0, 0, 0, 0) == 0.0
    d = pixel_displacement_px(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([6.0, 1.0]),
                              np.array([8.0, -1.0]))
    np.testing.assert_allclose(d, [10.0, 2.0])


def test_eq2_speed_hand_values():
    # 10 px per frame / 20 px/m * 30 frame/s = 15 m/s = 54 km/h
    assert paper_speed_kmh(10.0, 20.0, time_const_fps=30.0) == pytest.approx(54.0)
    assert paper_speed_kmh(10.0, time_const_fps=25.0) == pytest.approx(45.0)  # ppm defaults to 20
    assert paper_speed_kmh(4.0, 40.0, time_const_fps=15.6) == pytest.approx(4 / 40 * 15.6 * 3.6)
    np.testing.assert_allclose(paper_speed_kmh(np.array([0.0, 20.0]), time_const_fps=30.0), [0.0, 108.0])


@pytest.mark.parametrize("fps", [0, 0.0, -30.0, float("nan"), float("inf"), "x", None])
def test_eq2_rejects_a_frame_rate_that_is_not_positive(fps):
    with pytest.raises(InvalidFrameRate, match="time_const_fps") as exc:
        paper_speed_kmh(10.0, time_const_fps=fps)
    # a ValueError for API callers and a UserError (one CLI line) for config mistakes
    assert isinstance(exc.value, ValueError) and isinstance(exc.value, UserError)


def test_eq2_rejects_bad_ppm():
    with pytest.raises(ValueError, match="ppm"):
        paper_speed_kmh(1.0, 0.0, time_const_fps=30.0)


# -- Eq. 3 ----------------------------------------------------------------------------------------
def test_eq3_step_hand_value():
    # halves of 10 at 10 km/h and 20 km/h: (20 - 10) / (20 * 0.0625) = 10 / 1.25 = 8
    assert paper_relative_acceleration([10.0] * 10 + [20.0] * 10) == pytest.approx(8.0)
    assert paper_relative_acceleration([20.0] * 10 + [10.0] * 10) == pytest.approx(-8.0)
    assert paper_relative_acceleration([7.0] * 20) == 0.0


def test_eq3_ramp_and_beta():
    ramp = list(range(20))  # mean(10..19) - mean(0..9) = 10
    assert paper_relative_acceleration(ramp) == pytest.approx(10 / 1.25)
    assert paper_relative_acceleration(ramp, beta=0.125) == pytest.approx(10 / 2.5)


def test_eq3_needs_a_full_queue_and_uses_the_last_20():
    assert paper_relative_acceleration([1.0] * 19) is None
    assert paper_relative_acceleration([]) is None
    # 25 samples: the first five (huge) are outside the queue
    assert paper_relative_acceleration([1000.0] * 5 + [10.0] * 10 + [20.0] * 10) == pytest.approx(8.0)
    assert paper_relative_acceleration([1.0] * 10 + [float("nan")] + [1.0] * 9) is None
    with pytest.raises(ValueError):
        paper_relative_acceleration([1.0] * 20, queue_len=7)


# -- TTC -----------------------------------------------------------------------------------------
def test_ttc_from_scale_hand_values():
    assert ttc_from_scale(1.1, 0.1) == pytest.approx(1.0)
    assert ttc_from_scale(1.01, 1 / 30) == pytest.approx(1 / 30 / 0.01)
    assert ttc_from_scale(1.0, 0.1) is None  # not closing
    assert ttc_from_scale(0.95, 0.1) is None  # receding
    assert ttc_from_scale(float("nan"), 0.1) is None
    with pytest.raises(ValueError):
        ttc_from_scale(1.1, 0.0)


@pytest.mark.parametrize("closing_mps,x0", [(13.9, 40.0), (5.0, 15.0), (22.0, 60.0)])
def test_ttc_from_scale_of_an_approaching_box_within_5_percent(closing_mps, x0):
    """Box sizes from the pinhole camera, one frame apart at 30 fps, TTC = dt / (s - 1)."""
    dt = 1 / 30
    for k in range(0, int((x0 - 3) / closing_mps / dt)):
        x_prev = x0 - closing_mps * k * dt
        x_now = x_prev - closing_mps * dt
        b0, b1 = rear_box_px(CENTER, x_prev, 0.0), rear_box_px(CENTER, x_now, 0.0)
        s = (b1[3] - b1[1]) / (b0[3] - b0[1])
        true_ttc = x_now / closing_mps
        assert ttc_from_scale(s, dt) == pytest.approx(true_ttc, rel=0.05)


def test_ttc_constant_accel_matches_the_kinematic_solution():
    # r = 20 m, closing at 10 m/s, closing speed falling by 2 m/s^2 (A = +2): TTC = 2 s,
    # dTTC/dt = -1 + r A / V^2 = -0.6, C = 0.4; contact at t with 20 - 10 t + t^2 = 0
    t_true = (10 - math.sqrt(100 - 80)) / 2
    assert ttc_constant_accel(2.0, -0.6) == pytest.approx(t_true, rel=1e-12)
    assert ttc_kinematic_s(20.0, 10.0, -2.0) == pytest.approx(t_true, rel=1e-12)
    # closing speed growing (lead brakes): C < 0, contact earlier than TTC
    c = -0.5
    r, v = 20.0, 10.0
    a_c = -c * v * v / r  # C = -r a_c / v^2
    assert ttc_constant_accel(2.0, c - 1.0) == pytest.approx(ttc_kinematic_s(r, v, a_c), rel=1e-12)
    assert ttc_constant_accel(2.0, c - 1.0) < 2.0


def test_ttc_constant_accel_edge_cases():
    assert ttc_constant_accel(2.0, -1.0) == pytest.approx(2.0)  # C = 0: constant speed
    assert ttc_constant_accel(2.0, -1.0 + 1e-9) == pytest.approx(2.0, rel=1e-8)  # C ~ 0
    assert ttc_constant_accel(2.0, -0.4) is None  # C = 0.6 > 0.5: stops before contact
    assert ttc_constant_accel(None, 0.0) is None
    assert ttc_constant_accel(-1.0, 0.0) is None
    assert ttc_constant_accel(2.0, float("nan")) is None


def test_ttc_kinematic_cases():
    assert ttc_kinematic_s(30.0, 10.0) == pytest.approx(3.0)
    assert math.isnan(ttc_kinematic_s(30.0, 0.0))  # equal speed, no accel: never
    assert math.isnan(ttc_kinematic_s(30.0, -5.0))  # pulling away
    assert ttc_kinematic_s(27.0, 0.0, 6.0) == pytest.approx(3.0)  # 27 = 6 t^2 / 2
    assert math.isnan(ttc_kinematic_s(30.0, 5.0, -1.0))  # 25 < 60: stops in time
    assert ttc_kinematic_s(0.0, 5.0) == 0.0
    vec = ttc_kinematic_s(np.array([30.0, 30.0, 27.0]), np.array([10.0, -5.0, 0.0]),
                          np.array([0.0, 0.0, 6.0]))
    np.testing.assert_allclose(vec, [3.0, np.nan, 3.0])


def test_required_decel_hand_values():
    # 14 m/s, 25 m, 0.2 s delay, 1 m margin: 14^2 / (2 * (25 - 2.8 - 1)) = 196 / 42.4
    assert required_decel_mps2(25.0, 14.0, 0.0, 0.2, 1.0) == pytest.approx(196 / 42.4)
    assert required_decel_mps2(25.0, 0.0, 3.0) == pytest.approx(3.0)
    assert required_decel_mps2(25.0, -4.0, -1.0) == 0.0
    assert required_decel_mps2(0.0, 10.0) == pytest.approx(100 / 0.2)  # gap gone: floor 0.1 m


@settings(max_examples=200, deadline=None)
@given(st.floats(0.5, 100), st.floats(0.1, 40), st.floats(-5, 10), st.floats(0.01, 5))
def test_ttc_kinematic_is_monotone_in_danger(r, v, a, dv):
    """More closing speed or a smaller gap never gives a later contact."""
    t0 = ttc_kinematic_s(r, v, a)
    t_faster = ttc_kinematic_s(r, v + dv, a)
    t_closer = ttc_kinematic_s(max(r - dv, 0.0), v, a)
    if not math.isnan(t0):
        assert not math.isnan(t_faster) and t_faster <= t0 + 1e-9
        assert not math.isnan(t_closer) and t_closer <= t0 + 1e-9


# -- range cues ----------------------------------------------------------------------------------
def test_ground_and_width_range_of_projected_cars():
    xs, ys = np.array([6.0, 15.0, 40.0]), np.array([0.0, 1.5, -3.5])
    boxes = np.array([rear_box_px(CENTER, x, y) for x, y in zip(xs, ys)])
    xg, yg, sg = ground_range_m(CENTER, boxes, row_std_px=1.0)
    np.testing.assert_allclose(xg, xs, rtol=1e-9)
    np.testing.assert_allclose(yg, ys, atol=1e-9)
    # one row of error matters more far away: sigma ~ r^2 / (f h)
    assert sg[0] < sg[1] < sg[2]
    assert sg[2] == pytest.approx(40 ** 2 / (CENTER.focal_length_px * CENTER.height_m), rel=0.05)
    xw, yw, sw = width_range_m(CENTER, boxes, np.full(3, 1.8), width_std_px=1.0, width_rel_std=0.1)
    np.testing.assert_allclose(xw, xs, rtol=1e-9)
    assert (sw / xw > 0.1).all()
    xw_bad, _, _ = width_range_m(CENTER, boxes, np.array([np.nan, 1.8, 1.8]))
    assert math.isnan(xw_bad[0])


def test_fuse_inverse_variance():
    v, s = fuse_inverse_variance([np.array([10.0, 10.0, np.nan]), np.array([20.0, np.nan, np.nan])],
                                 [np.array([1.0, 1.0, 1.0]), np.array([1.0, 1.0, 1.0])])
    np.testing.assert_allclose(v[:2], [15.0, 10.0])
    np.testing.assert_allclose(s[:2], [1 / math.sqrt(2), 1.0])
    assert math.isnan(v[2]) and math.isnan(s[2])
    v, _ = fuse_inverse_variance([np.array([0.0]), np.array([3.0])], [np.array([1.0]), np.array([2.0])])
    assert v[0] == pytest.approx(3.0 * 0.25 / 1.25)


# -- the per-track estimator -----------------------------------------------------------------------
def _closing_run(closing_mps=13.9, x0=55.0, fps=30.0, noise_px=0.5, seed=0, y=0.0):
    rng = np.random.default_rng(seed)
    est = MotionEstimator(RIG, fps)
    out = []
    for k in range(int((x0 - 4) / closing_mps * fps)):
        t = k / fps
        x = x0 - closing_mps * t
        b = rear_box_px(CENTER, x, y) + rng.normal(0, noise_px, 4)
        e = est.update(t, k, [7], [1], [b], [True], ["car"])
        out.append((x, e))
    return out


def test_estimator_range_speed_and_ttc_of_a_closing_car():
    v = 50 / 3.6
    for x, e in _closing_run(v):
        if x > 40:  # filters converging
            continue
        assert e.range_m[0] == pytest.approx(x, rel=0.05)
        assert e.closing_speed_mps[0] == pytest.approx(v, rel=0.15)
        if x < 25:
            assert e.ttc_s[0] == pytest.approx(x / v, rel=0.10)
            assert e.ttc_scale_s[0] == pytest.approx(x / v, rel=0.10)
            assert e.ttc_range_s[0] == pytest.approx(x / v, rel=0.10)
        assert abs(e.lateral_m[0]) < 0.3


def test_estimator_scale_ttc_within_5_percent_on_average():
    v = 50 / 3.6
    errs = []
    for seed in range(3):
        for x, e in _closing_run(v, seed=seed, noise_px=0.3):
            if 8 < x < 30:
                errs.append(e.ttc_scale_s[0] / (x / v) - 1)
    assert abs(np.mean(errs)) < 0.05
    assert np.percentile(np.abs(errs), 90) < 0.08


def test_estimator_reports_not_closing_for_a_steady_lead():
    rng = np.random.default_rng(1)
    est = MotionEstimator(RIG, 30.0)
    for k in range(90):
        b = rear_box_px(CENTER, 25.0, 0.0) + rng.normal(0, 0.5, 4)
        e = est.update(k / 30, k, [1], [1], [b], [True], ["car"])
    assert e.range_m[0] == pytest.approx(25.0, rel=0.05)
    assert abs(e.closing_speed_mps[0]) < 1.5
    # a steady lead gives no TTC, or one far beyond any warning
    assert math.isnan(e.ttc_s[0]) or e.ttc_s[0] > 10.0


def test_estimator_paper_speed_and_queue():
    est = MotionEstimator(RIG, 30.0, MotionConfig())
    for k in range(25):
        x1 = 100 + 2.0 * k  # 2 px per frame to the right
        e = est.update(k / 30, k, [3], [1], [[x1, 150, x1 + 40, 180]], [True], ["car"])
        if k == 0:
            assert math.isnan(e.speed_kmh[0])
        else:
            assert e.speed_kmh[0] == pytest.approx(2 / 20 * 30 * 3.6)
        if k < 20:  # 20 speeds need 21 frames
            assert math.isnan(e.rel_accel[0])
    assert e.rel_accel[0] == pytest.approx(0.0, abs=1e-9)


def test_estimator_coasting_track_stops_reporting_rates():
    est = MotionEstimator(RIG, 30.0, MotionConfig(max_coast_s=0.3))
    for k in range(40):
        b = rear_box_px(CENTER, 30.0 - 0.4 * k, 0.0)
        e = est.update(k / 30, k, [1], [1], [b], [True], ["car"])
    assert np.isfinite(e.ttc_s[0])
    for k in range(40, 52):  # 12 frames (0.4 s) without a measurement
        e = est.update(k / 30, k, [1], [1], [b], [False], ["car"])
        if (k - 39) / 30 < 0.29:  # up to 0.3 s: extrapolated
            assert np.isfinite(e.range_m[0]) and np.isfinite(e.ttc_s[0])
    assert math.isnan(e.ttc_s[0]) and math.isnan(e.range_m[0])


def test_estimator_cut_box_keeps_a_sane_ttc():
    """A close car's box is cut by the tile bottom: the height and the ground cue drop out, the
    width keeps the scale TTC right."""
    v = 10 / 3.6
    est = MotionEstimator(RIG, 30.0)
    rng = np.random.default_rng(3)
    for k in range(int(8.0 / v * 30)):
        x = 10.0 - v * k / 30
        b = rear_box_px(CENTER, x, 0.0) + rng.normal(0, 0.5, 4)
        b[3] = min(b[3], 360.0)
        e = est.update(k / 30, k, [1], [1], [b], [True], ["car"])
        if 2.5 < x < 3.8:  # bottom already cut (below about 4 m)
            assert b[3] == 360.0
            assert e.ttc_s[0] == pytest.approx(x / v, rel=0.15)


def _approach_with_detector_cut_boxes(cfg: MotionConfig, short_px: float):
    """CCRs 10 km/h on the default rig (640x360), the target's box as a real detector gives it
    once the car's bottom has left the image: ending ``short_px`` above the tile's bottom row
    (YOLOX on the camera bench: 5-13 px at 720 rows), not on it. (x, range, TTC) per frame."""
    v = 10 / 3.6
    est = MotionEstimator(RIG, 30.0, cfg)
    rng = np.random.default_rng(5)
    out = []
    for k in range(int(8.5 / v * 30)):
        x = 10.0 - v * k / 30
        b = rear_box_px(CENTER, x, 0.0) + rng.normal(0, 0.3, 4)
        if b[3] > 360.0 - short_px:
            b[3] = 360.0 - short_px
        e = est.update(k / 30, k, [1], [1], [b], [True], ["car"])
        out.append((x, e.range_m[0], e.ttc_s[0]))
    return out


@pytest.mark.parametrize("short_px", [2.5, 4.0, 6.0])
def test_estimator_box_cut_short_of_the_edge_keeps_the_range_falling(short_px):
    """The box ends a few pixels above the bottom row (1-3 % of its height): it is cut all the
    same, the ground cue drops out and the width gives the range, which follows the car in to
    1.5 m instead of freezing at the edge's ground range (about 4 m); the TTC stays right."""
    for x, r, ttc in _approach_with_detector_cut_boxes(MotionConfig(), short_px):
        if 1.5 < x < 3.6:
            assert r == pytest.approx(x, abs=0.25 + 0.1 * x)
            assert ttc == pytest.approx(x / (10 / 3.6), rel=0.2)


def test_estimator_absolute_edge_margin_alone_freezes_the_range_of_a_cut_box():
    """The failure the relative margin removes (the camera bench's CCRs 10 km/h): with only the
    2 px margin a box ending 4 px short of the edge is read as whole, its bottom as the car's
    contact with the road: the range stays above 3.7 m while the car comes to 2 m."""
    frames = _approach_with_detector_cut_boxes(MotionConfig(edge_margin_rel=0.0), 4.0)
    near = [r for x, r, _ in frames if 1.5 < x < 2.5]
    assert near and min(near) > 3.7


def test_estimator_relative_edge_margin_leaves_whole_boxes_whole():
    """A car whose box bottom lies more than edge_margin_rel of its height above the edge keeps
    its ground cue: the range of a standing car at 4.5 m (bottom 20 px above the edge) is as
    exact as the ground cue's, tighter than the width cue alone gives."""
    b = rear_box_px(CENTER, 4.5, 0.0)
    assert 360 - b[3] > MotionConfig().edge_margin_rel * (b[3] - b[1]) + 5
    both = MotionEstimator(RIG, 30.0).update(0.0, 0, [1], [1], [b], [True], ["car"])
    width_only = MotionEstimator(RIG, 30.0, MotionConfig(edge_margin_rel=0.45)).update(
        0.0, 0, [1], [1], [b], [True], ["car"])
    assert both.range_m[0] == pytest.approx(4.5, abs=0.02)
    assert both.range_std_m[0] < 0.5 * width_only.range_std_m[0]


def test_estimator_input_checks():
    with pytest.raises(InvalidFrameRate):
        MotionEstimator(RIG, 0.0)
    est = MotionEstimator(RIG, 30.0)
    est.update(1.0, 0, [], [], np.zeros((0, 4)), [], [])
    with pytest.raises(ValueError, match="increase"):
        est.update(1.0, 1, [], [], np.zeros((0, 4)), [], [])
    with pytest.raises(ValueError, match="lengths"):
        est.update(2.0, 2, [1, 2], [1], [[0, 0, 1, 1]], [True], ["car"])


def test_estimator_reuses_rows_of_forgotten_tracks():
    est = MotionEstimator(RIG, 30.0)
    for k in range(60):  # 60 frames, a new track id every frame: rows are recycled
        est.update(k / 30, k, [k, k + 1000], [1, 1], [[300, 200, 340, 230], [100, 190, 130, 215]],
                   [True, True], ["car", "car"])
    assert len(est._row) == 2
    assert est._cap <= 32


def test_motion_config_validation():
    with pytest.raises(ValueError, match="paper_queue_len"):
        MotionConfig(paper_queue_len=7)
    with pytest.raises(ValueError, match="object_widths_m"):
        MotionConfig(object_widths_m={"car": -1.0})
    with pytest.raises(ValueError):
        MotionConfig(ground_row_std_px=float("nan"))
    for bad in (-0.01, 0.5, 0.9):
        with pytest.raises(ValueError, match="edge_margin_rel"):
            MotionConfig(edge_margin_rel=bad)
    with pytest.raises(ValueError, match="edge_margin_px"):
        MotionConfig(edge_margin_px=-1.0)
    MotionConfig(edge_margin_rel=0.0)  # the absolute margin alone is allowed


def test_motion_estimates_are_read_only_copies():
    from vcas.motion import MotionEstimates

    ids = np.array([3, 4])
    m = MotionEstimates(ids, *([np.array([1.0, np.nan])] * 13))
    assert all(not getattr(m, f).flags.writeable for f in ("track_ids", "range_m", "ttc_s"))
    with pytest.raises(ValueError, match="read-only"):
        m.ttc_s[0] = 0.1
    assert ids.flags.writeable
    with pytest.raises(ValueError, match="range_m has 1 entries for 2 tracks"):
        MotionEstimates(ids, *([np.ones(2)] * 2 + [np.ones(1)] + [np.ones(2)] * 10))
