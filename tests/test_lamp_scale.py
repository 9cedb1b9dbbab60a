"""vcas.lamp_scale: the tail-lamp pair's separation, the closing rate and acceleration it gives,
their fusion with the motion stage's, and the back end using them by night only."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.render import RenderConfig, SceneRenderer
from hil.sensors import SensorConfig, truth_boxes
from hil.world import EgoState, TargetState
from vcas.backend import PerceptionBackend
from vcas.brakelight import BrakeLightConfig
from vcas.geometry import default_rig
from vcas.ingest import stitch
from vcas.lamp_scale import LampScale, fuse_rates, pair_separation_px
from vcas.types import Detections

SHIFT = 4


def _lamp(img, x0, x1, y0, y1, bgr=(30, 30, 200)):
    pts = np.round(np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]) * (1 << SHIFT))
    cv2.fillPoly(img, [pts.astype(np.int32)], bgr, lineType=cv2.LINE_AA, shift=SHIFT)


def _pair_image(left_c: float, right_c: float, w: float = 6.0):
    img = np.full((60, 200, 3), 20, np.uint8)
    _lamp(img, left_c - w / 2, left_c + w / 2, 20.0, 26.0)
    _lamp(img, right_c - w / 2, right_c + w / 2, 20.0, 26.0)
    return img


def _boxes(left_c, right_c, w=6.0):
    return ((left_c - w / 2, 20.0, left_c + w / 2, 26.0),
            (right_c - w / 2, 20.0, right_c + w / 2, 26.0))


# -- step 1: separation -------------------------------------------------------------------------
@pytest.mark.parametrize("left, right", [(50.0, 150.0), (50.3, 131.7), (70.25, 90.6)])
def test_the_separation_is_sub_pixel(left, right):
    img = _pair_image(left, right)
    sep = pair_separation_px(img, (0, 0), _boxes(left, right), 1)
    # anti-aliased edges: the centroid is the lamp's centre to a few hundredths of a pixel
    assert sep == pytest.approx(right - left, abs=0.05)


def test_a_crop_that_cuts_a_lamp_still_measures_it_whole():
    left, right = 50.0, 150.0
    img = _pair_image(left, right)
    x0 = 49  # the crop starts in the middle of the left lamp: its blob box there is cut
    cut = ((0.0, 20.0, left + 3 - x0, 26.0), (right - 3 - x0, 20.0, right + 3 - x0, 26.0))
    sep = pair_separation_px(img, (x0, 0), cut, 1)
    assert sep == pytest.approx(right - left, abs=0.05)


def test_a_shrunk_crops_boxes_are_scaled_back():
    left, right = 50.0, 150.0
    img = _pair_image(left, right)
    half = tuple(tuple(v / 2 for v in b) for b in _boxes(left, right))
    assert pair_separation_px(img, (0, 0), half, 2) == pytest.approx(100.0, abs=0.05)


def test_white_glare_beside_a_lamp_does_not_pull_its_centre():
    left, right = 50.0, 150.0
    img = _pair_image(left, right)
    cv2.circle(img, (57, 23), 2, (240, 245, 255), -1)  # a headlight's white blob next to the lamp
    assert pair_separation_px(img, (0, 0), _boxes(left, right), 1) == pytest.approx(100.0, abs=0.05)
    img2 = _pair_image(left, right)
    img2[21:25, 55:59] = (30, 30, 200)  # the same blob in red would: it is weighed
    assert abs(pair_separation_px(img2, (0, 0), _boxes(left, right), 1) - 100.0) > 0.2


def test_a_lamp_without_red_has_no_centre():
    img = np.full((60, 200, 3), 20, np.uint8)
    _lamp(img, 47, 53, 20, 26)
    assert pair_separation_px(img, (0, 0), _boxes(50.0, 150.0), 1) is None


# -- step 2: rate and acceleration --------------------------------------------------------------
FS = 800.0  # focal length (px) x lamp spacing (m)
DT = 1 / 30


def _series(ls: LampScale, r0: float, v: float, a: float = 0.0, n: int = 20, tid: int = 1,
            noise=None):
    t = 0.0
    for k in range(n):
        t = k * DT
        r = r0 - v * t - a * t * t / 2
        s = FS / r * (1.0 if noise is None else 1.0 + noise[k])
        ls.observe(tid, t, s)
    return t, r0 - v * t - a * t * t / 2


@pytest.mark.parametrize("r0, v", [(40.0, 11.1), (12.0, 2.8), (25.0, -3.0), (30.0, 0.0)])
def test_the_rate_is_exact_at_a_constant_closing_speed(r0, v):
    ls = LampScale()
    t, r = _series(ls, r0, v)
    rho, sigma = ls.rate(1, t)
    assert rho == pytest.approx(v / r, abs=1e-9)
    # exact points: the residual floor (0.4 % of the inverse separation) sets sigma
    tau = np.arange(-9, 1) * DT  # the 0.3 s window, both ends included: 10 analyses
    assert sigma == pytest.approx(0.004 / math.sqrt(((tau - tau.mean()) ** 2).sum()), rel=0.01)


@pytest.mark.parametrize("a", [6.0, 2.0, -3.0])
def test_the_acceleration_is_exact_at_a_constant_closing_acceleration(a):
    ls = LampScale()
    t, r = _series(ls, 20.0, 5.0, a)
    acc, sigma = ls.accel(1, t, r)
    assert acc == pytest.approx(a, abs=1e-6)
    # sigma grows with the range: far away the lamps say little about an acceleration
    _, s2 = ls.accel(1, t, 2 * r)
    assert s2 == pytest.approx(2 * sigma)


def test_noisy_separations_give_an_honest_sigma():
    rng = np.random.default_rng(3)
    errs, sigmas = [], []
    for trial in range(200):
        ls = LampScale()
        t, r = _series(ls, 20.0, 8.0, noise=rng.normal(0, 0.01, 20), tid=trial)
        rho, sigma = ls.rate(trial, t)
        errs.append(rho - 8.0 / r)
        sigmas.append(sigma)
    # the spread of the error matches the sigma claimed (within sampling error)
    assert np.std(errs) == pytest.approx(np.mean(sigmas), rel=0.25)


def test_too_few_analyses_give_no_rate_and_a_frame_without_a_pair_starts_afresh():
    ls = LampScale()
    for k in range(4):
        ls.observe(1, k * DT, FS / (20 - k * 0.3))
    assert ls.rate(1, 3 * DT) is None  # 4 < min_points 5
    ls.observe(1, 4 * DT, FS / 18.8)
    assert ls.rate(1, 4 * DT) is not None
    assert ls.accel(1, 4 * DT, 18.8) is None  # 5 < accel_min_points 9
    ls.observe(1, 5 * DT, None)  # the pair is lost
    assert ls.rate(1, 5 * DT) is None
    assert ls.rate(2, 0.0) is None and ls.accel(1, 0.0, None) is None


def test_old_analyses_leave_the_window():
    ls = LampScale(window_s=0.3)
    _series(ls, 30.0, 10.0, n=10)
    assert ls.rate(1, 9 * DT) is not None
    assert ls.rate(1, 9 * DT + 0.25) is None  # only 1-2 analyses within 0.3 s of now


def test_forget_and_reset():
    ls = LampScale()
    _series(ls, 30.0, 10.0, tid=1)
    _series(ls, 30.0, 10.0, tid=2)
    ls.forget_except([2])
    assert ls.rate(1, 19 * DT) is None and ls.rate(2, 19 * DT) is not None
    ls.reset()
    assert ls.rate(2, 19 * DT) is None


@pytest.mark.parametrize("kw", [{"window_s": 0.0}, {"min_points": 2}, {"accel_min_points": 3},
                                {"noise_rel": 0.0}, {"accel_window_s": math.nan}])
def test_bad_settings_are_refused(kw):
    with pytest.raises(ValueError):
        LampScale(**kw)


@pytest.mark.parametrize("kw", [{"lamp_rate_window_s": 0.0}, {"lamp_rate_min_points": 2},
                                {"lamp_accel_min_points": 3}, {"lamp_accel_max_std_mps2": 0.0},
                                {"lamp_rate": "day"}, {"lamp_rate_noise_rel": -1.0}])
def test_bad_brakelight_lamp_settings_are_refused(kw):
    with pytest.raises(ValueError):
        BrakeLightConfig(**kw)


# -- step 3: fusion -----------------------------------------------------------------------------
finite = st.floats(-5, 5, allow_nan=False)
pos = st.floats(1e-3, 10, allow_nan=False)


@given(finite, pos, finite, pos)
def test_the_fused_rate_lies_between_and_is_surer_than_either(r1, s1, r2, s2):
    rho, sigma = fuse_rates(r1, s1, r2, s2)
    assert min(r1, r2) - 1e-9 <= rho <= max(r1, r2) + 1e-9
    assert sigma <= min(s1, s2) + 1e-12
    assert fuse_rates(r2, s2, r1, s1) == pytest.approx((rho, sigma))


def test_fusion_weighs_by_inverse_variance_and_falls_back_to_the_lamps():
    assert fuse_rates(1.0, 0.1, 2.0, 0.1) == pytest.approx((1.5, 0.1 / math.sqrt(2)))
    assert fuse_rates(1.0, 0.3, 2.0, 0.1)[0] == pytest.approx(1.9)
    assert fuse_rates(None, None, 0.5, 0.02) == (0.5, 0.02)
    assert fuse_rates(1.0, 0.0, 0.5, 0.02) == (0.5, 0.02)


# -- the back end -------------------------------------------------------------------------------
RIG = default_rig(640, 360)
EXACT = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0)


def _approach(night: bool, lamps_at_night: bool = True, v: float = 40 / 3.6, gap0: float = 45.0):
    """A CCRs approach rendered at night or by day, boxes with 3 % edge noise: the TTC error
    of every frame from 30 m to 8 m."""
    rnd = SceneRenderer(RIG, RenderConfig(night=night, glare=False))
    cfg = BrakeLightConfig(lamp_rate="night" if lamps_at_night else "off")
    be = PerceptionBackend(RIG, 30.0, "ttc", brakelight=cfg)
    rng = np.random.default_rng(7)
    errs = []
    for k in range(130):
        t = k / 30
        ego = EgoState(v * t, v)
        tgt = TargetState(t, gap0, 0.0, 0.0, 0.0, False)
        gap = gap0 - v * t
        if gap < 8.0:
            break
        (tr,) = [q for q in truth_boxes(RIG, ego, tgt, EXACT) if q.camera_id == 1]
        x1, y1, x2, y2 = tr.xyxy
        n = rng.normal(0.0, 0.03 * (x2 - x1), 4)
        box = np.array([[x1 + 640 + n[0], y1 + n[1], x2 + 640 + n[2], y2 + n[3]]])
        frame = stitch(rnd.render(ego, tgt), (640, 360), t, k, capture_timestamps_s=[t] * 3)
        dets = Detections(box, np.array([0.9]), np.array([2]), np.array(["car"], dtype=object),
                          np.array([1]), t, k)
        res = be.update(dets, t, frame)
        info = next(iter(res.info.values()), None)
        if gap <= 30.0 and info is not None and info.ttc_s is not None:
            errs.append(info.ttc_s - gap / v)
    return np.array(errs), be


def test_by_night_the_lamps_make_the_ttc_far_less_noisy():
    with_lamps, be = _approach(True)
    without, _ = _approach(True, lamps_at_night=False)
    assert be.brakelights.night and len(with_lamps) > 50 and len(without) == len(with_lamps)
    rms = lambda e: float(np.sqrt(np.mean(e * e)))  # noqa: E731
    assert rms(with_lamps) < 0.5 * rms(without)
    assert rms(with_lamps) < 0.1  # s


def test_by_day_the_lamps_change_nothing():
    a, be = _approach(False)
    b, _ = _approach(False, lamps_at_night=False)
    assert not be.brakelights.night and be.brakelights.separations == {}
    assert np.array_equal(a, b)
