"""Sensor models: the objects sensor's projection through the calibrated rig, its detector model,
and the renderer (images agree with the projected boxes; lamps read by the real analyzer)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hil.render import SceneRenderer, clip_polygon_near
from hil.sensors import (LatencyLine, ObjectsSensor, SensorConfig, box_corners, project_box,
                         truth_boxes)
from hil.world import TARGET_BODY, EgoState, TargetState
from vcas.brakelight import BrakeLightAnalyzer
from vcas.geometry import default_rig

RIG = default_rig()
EXACT = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0)
EGO = EgoState(0.0, 10.0)


def target(x, y=0.0, lamps=False):
    return TargetState(0.0, x, y, 0.0, 0.0, lamps)


@pytest.mark.parametrize("d", [5.0, 10.0, 25.0, 60.0, 120.0])
def test_rear_width_in_pixels_is_f_times_width_over_depth(d):
    (tr,) = truth_boxes(RIG, EGO, target(d), EXACT)
    cam = RIG.cameras[1]
    assert tr.camera_id == 1
    x1, y1, x2, y2 = tr.xyxy
    # the rear face is nearest, so it spans the box's image width
    assert x2 - x1 == pytest.approx(cam.focal_length_px * TARGET_BODY.width_m / d, rel=1e-9)
    assert (x1 + x2) / 2 == pytest.approx(cam.cx_px)
    # bottom edge = where the rear meets the road: perception's flat-road range gets d back
    gx, gy = cam.ground_point((x1 + x2) / 2, y2)
    assert gx == pytest.approx(d, rel=1e-6) and gy == pytest.approx(0.0, abs=1e-9)


def test_detections_are_in_stitched_pixels_with_camera_ids():
    sensor = ObjectsSensor(EXACT, RIG)
    # beside the ego in the left lane, a little ahead: left tile, and the centre one sees its rear
    truths = sensor.truth(EGO, target(2.0, 3.5))
    cams = sorted(t.camera_id for t in truths)
    assert cams == [0, 1]
    dets = sensor.detections(truths, 1.5, 7)
    assert dets.timestamp_s == 1.5 and dets.frame_index == 7
    for box, cid in zip(dets.xyxy, dets.camera_id):
        tile_x0 = cid * EXACT.tile_width_px
        assert tile_x0 <= box[0] < box[2] <= tile_x0 + EXACT.tile_width_px
        assert 0 <= box[1] < box[3] <= EXACT.tile_height_px
    assert set(dets.class_name) == {"car"}


def test_a_car_behind_the_cameras_is_not_seen_and_clipping_keeps_boxes_finite():
    assert truth_boxes(RIG, EGO, target(-10.0, 3.5), EXACT) == []
    # straddling the near plane of the left camera: projected from the clipped box, finite
    corners = box_corners(-2.0, 3.5, TARGET_BODY)
    box = project_box(RIG.cameras[0], corners, 0.3)
    assert box is not None and all(math.isfinite(v) for v in box)


def test_tiles_not_ok_yield_no_detections():
    sensor = ObjectsSensor(EXACT, RIG)
    truths = sensor.truth(EGO, target(2.0, 3.5))
    dets = sensor.detections(truths, 0.0, 0, tiles_ok=(False, True, True))
    assert list(dets.camera_id) == [1]


def test_noise_and_dropout_follow_the_configured_statistics():
    cfg = SensorConfig(noise_px=2.0, noise_rel_pct=0.0, dropout_pct=20.0, seed=3)
    sensor = ObjectsSensor(cfg, RIG)
    truths = sensor.truth(EGO, target(20.0))
    x1 = []
    n = 4000
    for i in range(n):
        d = sensor.detections(truths, i * 0.033, i)
        if len(d):
            x1.append(d.xyxy[0, 0] - RIG.cameras[0].width_px)
    assert len(x1) / n == pytest.approx(0.8, abs=0.03)
    assert np.std(x1) == pytest.approx(2.0, rel=0.08)
    assert np.mean(x1) == pytest.approx(truths[0].xyxy[0], abs=0.15)
    # same seed, same detections: runs are reproducible
    a = ObjectsSensor(cfg, RIG).detections(truths, 0.0, 0)
    b = ObjectsSensor(cfg, RIG).detections(truths, 0.0, 0)
    assert np.array_equal(a.xyxy, b.xyxy)


def test_latency_line_delivers_in_order_when_due():
    line = LatencyLine()
    line.put(0.05, "a")
    line.put(0.083, "b")
    assert line.pop_ready(0.049) == []
    assert line.pop_ready(0.05) == ["a"]
    assert line.pop_ready(1.0) == ["b"] and len(line) == 0


def test_polygon_near_clip():
    sq = np.array([[-1, 0, -1.0], [1, 0, -1.0], [1, 0, 3.0], [-1, 0, 3.0]])
    out = clip_polygon_near(sq, 0.5)
    assert (out[:, 2] >= 0.5 - 1e-12).all() and len(out) == 4
    behind = sq.copy()
    behind[:, 2] = [-1.0, -1.0, -3.0, 0.49]
    assert clip_polygon_near(behind, 0.5).shape == (0, 3)


# -- render -----------------------------------------------------------------------------------
RENDER = SceneRenderer(RIG)


@pytest.mark.parametrize("d, y", [(8.0, 0.0), (20.0, 0.9), (40.0, -0.45)])
def test_rendered_car_fills_its_projected_box(d, y):
    tgt = target(d, y)
    img = RENDER.render(EGO, tgt)[1]
    empty = RENDER.render(EGO, None)[1]
    (tr,) = truth_boxes(RIG, EGO, tgt, EXACT)
    x1, y1, x2, y2 = tr.xyxy
    changed = np.any(img.astype(int) != empty.astype(int), axis=2)
    ys, xs = np.nonzero(changed)
    # every pixel the car changed lies inside its box (1 px of anti-aliasing), and it covers it
    assert xs.min() >= x1 - 1.5 and xs.max() <= x2 + 1.5
    assert ys.min() >= y1 - 1.5 and ys.max() <= y2 + 1.5
    assert xs.max() - xs.min() >= (x2 - x1) - 3 and ys.max() - ys.min() >= (y2 - y1) - 3


@pytest.mark.parametrize("d", [6.0, 15.0, 30.0, 50.0])
def test_real_brake_light_analysis_reads_the_rendered_lamps(d):
    an = BrakeLightAnalyzer()
    states = {}
    for lamps in (False, True):
        tgt = target(d, 0.0, lamps)
        img = RENDER.render(EGO, tgt)[1]
        (tr,) = truth_boxes(RIG, EGO, tgt, EXACT)
        states[lamps] = an.classify_image(img, tr.xyxy)[0].state
    assert states == {False: "off", True: "on"}


def test_dashes_stream_past_and_the_static_road_does_not():
    a = RENDER.render(EgoState(0.0, 10.0), None)[1]
    b = RENDER.render(EgoState(4.0, 10.0), None)[1]
    c = RENDER.render(EgoState(12.0, 10.0), None)[1]  # one dash period later
    assert not np.array_equal(a, b)
    assert np.array_equal(a, c)


# -- lamp boxes: the detector's brake_on / brake_off classes (the paper's fine-tuned RT-DETR) ----
def test_no_lamp_boxes_by_default():
    sensor = ObjectsSensor(EXACT, RIG)
    dets = sensor.detections(sensor.truth(EGO, target(20.0, lamps=True)), 0.0, 0)
    assert list(dets.class_name) == ["car"]


@pytest.mark.parametrize("lit, name", [(True, "brake_on"), (False, "brake_off")])
def test_a_lamp_box_over_each_detected_target_says_its_lamp_state(lit, name):
    cfg = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0, lamp_boxes=True,
                       lamp_box_recall_pct=100.0, lamp_box_score=0.7)
    sensor = ObjectsSensor(cfg, RIG)
    truths = sensor.truth(EGO, target(2.0, 3.5, lamps=lit))  # seen by two cameras
    dets = sensor.detections(truths, 0.0, 0)
    names = list(dets.class_name)
    assert names == ["car", "car", name, name]
    cars, lamps = dets[np.array([n == "car" for n in names])], dets[np.array([n == name for n in names])]
    assert np.array_equal(cars.xyxy, lamps.xyxy)
    assert list(cars.camera_id) == list(lamps.camera_id)
    assert list(lamps.score) == [0.7, 0.7] and list(cars.score) == [cfg.score] * 2


def test_lamp_box_recall_and_the_boxes_noise_unchanged_by_lamp_boxes():
    base = dict(noise_px=2.0, noise_rel_pct=0.0, dropout_pct=10.0, seed=5)
    plain = ObjectsSensor(SensorConfig(**base), RIG)
    lamped = ObjectsSensor(SensorConfig(**base, lamp_boxes=True, lamp_box_recall_pct=30.0), RIG)
    truths = plain.truth(EGO, target(20.0, lamps=True))
    n, n_cars, n_lamps = 3000, 0, 0
    for i in range(n):
        a, b = plain.detections(truths, i / 30, i), lamped.detections(truths, i / 30, i)
        cars = b[np.array([c == "car" for c in b.class_name], bool)] if len(b) else b
        assert np.array_equal(a.xyxy, cars.xyxy)  # the lamps draw from their own stream
        n_cars += len(cars)
        n_lamps += len(b) - len(cars)
    assert n_lamps / n_cars == pytest.approx(0.3, abs=0.03)


@pytest.mark.parametrize("kw, msg", [
    ({"lamp_box_recall_pct": -1.0}, "lamp_box_recall_pct must lie in 0..100"),
    ({"lamp_box_recall_pct": 100.5}, "lamp_box_recall_pct must lie in 0..100"),
    ({"lamp_box_score": 0.5}, r"lamp_box_score must lie in \(0.5, 1\]"),
    ({"lamp_box_score": 1.01}, r"lamp_box_score must lie in \(0.5, 1\]"),
])
def test_lamp_box_settings_are_checked(kw, msg):
    with pytest.raises(ValueError, match=msg):
        SensorConfig(**kw)
    SensorConfig(lamp_box_recall_pct=0.0, lamp_box_score=1.0)  # the edges themselves are fine


@pytest.mark.timeout(120)
def test_ccrb_40m_2mps2_warns_in_time_when_the_detector_sees_the_lamps(tmp_path):
    """CCRb 40 m / -2 m/s^2: from the boxes alone the lead's 2 m/s^2 is 0.5 sigma of the range
    filter at 35 m and the warning leads the brake by 1.00 s; with the lamps classified it
    counts from the first lit frame and leads by more than the 1.2 s a driver needs."""
    from hil.runner import BenchConfig, RunOptions, run
    from hil.scenarios import apply_overrides, get_scenario

    scn = apply_overrides(get_scenario("ccrb"), ["gap_m=40", "target_accel_mps2=-2"])
    lead = {}
    for lamps in (False, True):
        bench = BenchConfig(sensor=SensorConfig(lamp_boxes=lamps))
        rep = run(RunOptions(scn, tmp_path / str(lamps), bench=bench, plot=False))
        assert rep["outcome"] == "avoided"
        lead[lamps] = rep["warning_lead_s"]
    assert lead[False] < 1.2 <= lead[True]
