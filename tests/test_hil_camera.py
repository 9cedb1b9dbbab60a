"""The ``camera`` sensor (hil.camera): photo-real target geometry, matte, lamps, the one-line
error without ../shared, and one short closed-loop run through the real YOLOX detector.

Needs ../shared/data/dashcam (the pictures) for everything that draws; the closed-loop run also
../shared/models/yolox_nano_416.onnx and onnxruntime. Each is skipped cleanly without them."""
from __future__ import annotations

import importlib.util
import json
import math

import numpy as np
import pytest

from hil.camera import DEFAULT_SHARED, TARGETS_JSON, CameraConfig, CameraSensor, shared_problem
from hil.scenarios import apply_overrides, get_scenario
from hil.sensors import ObjectsSensor, SensorConfig
from hil.world import EgoState, TargetState
from vcas.errors import UserError
from vcas.geometry import default_rig

HAVE_PICTURES = shared_problem() is None
MODEL = DEFAULT_SHARED / "models" / "yolox_nano_416.onnx"
needs_pictures = pytest.mark.skipif(not HAVE_PICTURES, reason="../shared/data/dashcam not present")

# no optics, noise, shadow or glow: what is drawn is the matted car alone
PLAIN = CameraConfig(blur_sigma_px=0.0, noise_sigma=0.0, shadow=0.0, lamp_glow=0.0)
RIG = default_rig(640, 360)
SCFG = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0)


def test_the_annotation_is_consistent():
    """Boxes are the silhouettes' extents; lamps lie inside their car; files are dashcam stills
    named relative to ../shared (nothing of ../shared is in the repository)."""
    data = json.loads(TARGETS_JSON.read_text())
    assert len(data["targets"]) >= 2
    for t in data["targets"]:
        assert t["file"].startswith("data/dashcam/")
        poly = np.asarray(t["matte"], float)
        x1, y1, x2, y2 = t["box"]
        assert poly[:, 0].min() == x1 and poly[:, 0].max() == x2
        assert poly[:, 1].min() == y1 and poly[:, 1].max() == y2
        for lx1, ly1, lx2, ly2 in t["lamps"]:
            assert x1 <= lx1 < lx2 <= x2 and y1 <= ly1 < ly2 <= y2
    assert "MIT" in data["licence"]


def test_without_shared_the_sensor_fails_with_one_line(tmp_path):
    problem = shared_problem(tmp_path)
    assert problem is not None and "\n" not in problem and str(tmp_path) in problem
    with pytest.raises(UserError, match="needs the dashcam pictures"):
        CameraSensor(RIG, CameraConfig(shared_dir=str(tmp_path)), SCFG)


def test_a_run_without_shared_is_refused_before_anything_runs(tmp_path):
    from hil.runner import BenchConfig, RunOptions, run

    bench = BenchConfig(camera=CameraConfig(shared_dir=str(tmp_path / "nothing")))
    with pytest.raises(UserError, match="needs the dashcam pictures"):
        run(RunOptions(get_scenario("ccrs"), tmp_path / "out", sensor="camera", bench=bench,
                       plot=False))
    assert not (tmp_path / "out").exists()


def _alpha_box(cs: CameraSensor, box, shape=(360, 640)):
    got = cs.warp(box, shape)
    (x0, y0, _, _), _, wa, _ = got
    ys, xs = np.nonzero(wa > 0.5)
    # the 0.5 level of a pixel-sampled edge: a pixel is inside when its centre is
    return (x0 + xs.min(), y0 + ys.min(), x0 + xs.max() + 1, y0 + ys.max() + 1), got


@needs_pictures
@pytest.mark.parametrize("sprite", [0, 2])
@pytest.mark.parametrize("range_m,lateral_m", [(6.0, 0.0), (12.0, 1.5), (25.0, -2.0),
                                               (40.0, 0.0), (60.0, 3.5)])
def test_the_composited_car_covers_the_projected_ground_truth_box(sprite, range_m, lateral_m):
    """Issue 11: the composited box matches the projected ground truth within 2 px, at several
    ranges and lateral offsets (the ground truth from hil.sensors, as the reports use it)."""
    cs = CameraSensor(RIG, replace_cfg(sprite=sprite), SCFG)
    ego, tgt = EgoState(0.0, 10.0), TargetState(0.0, range_m, lateral_m, 0.0, 0.0, False)
    truth = [t for t in ObjectsSensor(SCFG, RIG).truth(ego, tgt) if t.camera_id == 1]
    assert len(truth) == 1
    drawn, _ = _alpha_box(cs, cs.rear_box(1, ego, tgt))
    assert np.allclose(drawn, truth[0].xyxy, atol=2.0), (drawn, truth[0].xyxy)


def replace_cfg(**kw) -> CameraConfig:
    from dataclasses import replace

    return replace(PLAIN, **kw)


@needs_pictures
def test_the_rendered_frame_changes_only_around_the_target():
    """The picture itself: drawn with the target against drawn without it, every changed pixel
    lies within the feather's reach (3 sigma) of the ground-truth box."""
    cs = CameraSensor(RIG, PLAIN, SCFG)
    ego = EgoState(0.0, 10.0)
    tgt = TargetState(0.0, 15.0, 0.5, 0.0, 0.0, False)
    with_car = cs.render(ego, tgt)[1].astype(int)
    without = cs.render(ego, None)[1].astype(int)
    ys, xs = np.nonzero(np.abs(with_car - without).max(axis=2) > 0)
    (t,) = [t for t in ObjectsSensor(SCFG, RIG).truth(ego, tgt) if t.camera_id == 1]
    reach = 3 * PLAIN.feather_px + 1
    assert xs.min() >= t.xyxy[0] - reach and xs.max() + 1 <= t.xyxy[2] + reach
    assert ys.min() >= t.xyxy[1] - reach and ys.max() + 1 <= t.xyxy[3] + reach
    # and most of the box is car: the silhouette fills the box, the corners excepted
    assert len(xs) > 0.7 * (t.xyxy[2] - t.xyxy[0]) * (t.xyxy[3] - t.xyxy[1])


@needs_pictures
@pytest.mark.parametrize("range_m", [8.0, 30.0])
def test_the_matte_is_soft_and_not_a_rectangle(range_m):
    cs = CameraSensor(RIG, CameraConfig(), SCFG)
    ego, tgt = EgoState(0.0, 10.0), TargetState(0.0, range_m, 0.0, 0.0, 0.0, False)
    box = cs.rear_box(1, ego, tgt)
    (bx0, by0, bx1, by1), ((x0, y0, _, _), _, wa, _) = _alpha_box(cs, box)
    # a soft edge: across the left and right edges on the middle row the matte takes values
    # between 0.05 and 0.95 (a pasted rectangle jumps from 0 to 1)
    row = wa[int((by0 + by1) / 2) - y0]
    soft = (row > 0.05) & (row < 0.95)
    mid = (bx0 + bx1) / 2 - x0
    assert soft[:int(mid)].any() and soft[int(mid):].any()
    # not a rectangle: the box's top corners (the roof is narrower than the body) are outside
    for cx in (bx0, bx1 - 1):
        assert wa[by0 - y0, cx - x0] < 0.2
    # yet its middle is solid car
    assert wa[int((by0 + by1) / 2) - y0, int(mid)] > 0.99


@needs_pictures
@pytest.mark.parametrize("sprite", [0, 1, 2])
def test_lit_lamps_differ_from_lamps_off_in_the_lamp_regions(sprite):
    cfg = replace_cfg(sprite=sprite, lamp_glow=0.6)
    cs = CameraSensor(RIG, cfg, SCFG)
    ego = EgoState(0.0, 10.0)
    off = cs.render(ego, TargetState(0.0, 10.0, 0.0, 0.0, 0.0, False))[1].astype(float)
    on = cs.render(ego, TargetState(0.0, 10.0, 0.0, 0.0, 0.0, True))[1].astype(float)
    box = cs.rear_box(1, ego, TargetState(0.0, 10.0, 0.0, 0.0, 0.0, True))
    (x0, y0, x1, y1), _, wa, wl = cs.warp(box, off.shape[:2])
    lamp = np.zeros(off.shape[:2], bool)
    lamp[y0:y1, x0:x1] = wl > 0.7
    assert lamp.sum() > 20
    red_gain = on[lamp][:, 2].mean() - off[lamp][:, 2].mean()
    assert red_gain > 40  # brighter red
    sat_on = on[lamp][:, 2] - on[lamp][:, :2].max(axis=1)
    sat_off = off[lamp][:, 2] - off[lamp][:, :2].max(axis=1)
    assert sat_on.mean() > sat_off.mean() + 20  # more saturated
    # the rest of the car is the same: its lower part (bumper) lies beyond the glow
    u1, v1, u2, v2 = box
    low = np.zeros_like(lamp)
    low[int(v2 - 0.15 * (v2 - v1)):int(v2) - 1, int(u1 + 0.3 * (u2 - u1)):int(u2 - 0.3 * (u2 - u1))] = True
    assert np.abs(on[low] - off[low]).max() < 3
    # and a glow: just outside the lamp rectangles the frame is redder than with lamps off
    near = np.zeros_like(lamp)
    near[y0:y1, x0:x1] = (wl > 0.02) & (wl < 0.3)
    assert (on[near][:, 2] - off[near][:, 2]).mean() > 2


@needs_pictures
def test_noise_makes_every_frame_new_for_the_freeze_detector():
    cs = CameraSensor(RIG, CameraConfig(), SCFG)
    ego, tgt = EgoState(0.0, 10.0), TargetState(0.0, 20.0, 0.0, 0.0, 0.0, False)
    a, b = cs.render(ego, tgt), cs.render(ego, tgt)
    assert all((x != y).any() for x, y in zip(a, b))
    noise = a[1].astype(float) - b[1].astype(float)
    assert 1.0 < noise.std() / math.sqrt(2) < 4.0  # about noise_sigma = 2 grey levels


@needs_pictures
@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None or not MODEL.is_file(),
                    reason="needs onnxruntime and ../shared/models/yolox_nano_416.onnx")
def test_closed_loop_through_the_real_detector(tmp_path):
    """CCRs 30 km/h from TTC 2.5 s (20.8 m), 15 frames/s on 1280x720 tiles (the README's sweep
    setting): YOLOX reads the composited frames, the target is found at its starting range, the
    brake avoids the collision, and the report carries the detection quality by range bin."""
    from hil.runner import BenchConfig, RunOptions, run

    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=30", "ttc_start_s=2.5"])
    bench = BenchConfig(sensor=SensorConfig(fps_hz=15.0, tile_width_px=1280, tile_height_px=720))
    rep = run(RunOptions(scn, tmp_path, sensor="camera", bench=bench, plot=False))
    assert rep["detector"].startswith("yolox") and "far field" in rep["detector"]
    assert rep["outcome"] == "avoided"
    dq = rep["detection_quality"]
    assert dq["first_detected_range_m"] is not None
    assert dq["first_detected_range_m"] >= 0.95 * scn.start_gap_m - 1.0
    b = dq["bins"]["10-20m"]
    assert b["truths"] > 5 and b["recall"] >= 0.9 and b["mean_iou"] > 0.7


def test_the_objects_sensor_at_another_tile_size_sees_the_same_target(tmp_path):
    """--bench sensor.tile_width_px=1280 (the camera sensor's far-field resolution, and the
    objects sensor beside it in a camera sweep): perception reads the boxes against the rig at
    that size, not the config's 640x360 (which dropped every box as outside the tiles)."""
    from hil.runner import BenchConfig, RunOptions, run

    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=20", "ttc_start_s=2.5"])
    out = {}
    for w, h in ((640, 360), (1280, 720)):
        bench = BenchConfig(sensor=SensorConfig(tile_width_px=w, tile_height_px=h))
        out[w] = run(RunOptions(scn, tmp_path / str(w), bench=bench, plot=False))
    assert out[640]["outcome"] == out[1280]["outcome"] == "avoided"
    # (the brake comes at another TTC: box noise and the tracker's gates are in pixels)
    assert out[1280]["first_brake_ttc_s"] is not None and out[1280]["min_gap_m"] > 0.2


def test_a_camera_sweep_without_shared_is_one_line_before_anything_runs(tmp_path):
    from hil.sweep import run_sweep

    with pytest.raises(UserError, match="needs the dashcam pictures"):
        run_sweep("euro-ncap", tmp_path / "sw", sensor="camera", only=["ccrs-10kmh-100pct"],
                  bench_data={"camera": {"shared_dir": str(tmp_path / "none")}}, progress=False)
    assert not (tmp_path / "sw").exists()


def test_the_cli_says_what_is_missing_in_one_line(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    p = subprocess.run([sys.executable, "-m", "vcas", "hil", "run", "ccrs", "--sensor", "camera",
                        "--bench", f"camera.shared_dir={tmp_path}", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "needs the dashcam pictures" in lines[0] and not p.stdout


@needs_pictures
@pytest.mark.parametrize("sprite", [0, 1, 2])
def test_one_picture_of_a_photo_real_target_gives_its_lamp_state(sprite):
    # issue 15, item 3: pictures whose lamp state is known (real car rears, their annotated
    # lamps lit by the camera sensor); the single-picture mode (no history, no debounce) reads
    # them right at 8-40 m on the camera sensor's 1280x720 tiles
    from dataclasses import replace

    from vcas.brakelight import BrakeLightAnalyzer

    cs = CameraSensor(default_rig(1280, 720), replace(CameraConfig(), sprite=sprite),
                      SensorConfig(tile_width_px=1280, tile_height_px=720))
    ego = EgoState(0.0, 10.0)
    for x in (8.0, 15.0, 25.0, 40.0):
        for lit in (False, True):
            tgt = TargetState(0.0, x, 0.0, 0.0, 0.0, lit)
            state, obs = BrakeLightAnalyzer().classify_image(cs.render(ego, tgt)[1],
                                                             cs.rear_box(1, ego, tgt))
            assert state.state == ("on" if lit else "off"), (x, lit, state.score)
            if lit:
                assert obs.pair is not None  # from the tail-lamp pair


# -- night (issue 15, item 4) ---------------------------------------------------------------------
def _luma_of(img):
    return (0.114 * img[..., 0] + 0.587 * img[..., 1] + 0.299 * img[..., 2]).astype(float)


@needs_pictures
def test_the_night_scene_is_the_day_scene_in_the_low_beams_light():
    day = CameraSensor(RIG, PLAIN, SCFG)
    night = CameraSensor(RIG, PLAIN, SCFG, night=True)
    ego = EgoState(0.0, 10.0)
    d, n = _luma_of(day.render(ego, None)[1]), _luma_of(night.render(ego, None)[1])
    cam = RIG.cameras[1]
    hor = int(cam.horizon_v_px())
    beam = night._render.illumination
    ambient = night._render.config.night_ambient
    # above the horizon only the ambient light; on the road each row as lit at its distance
    assert n[: hor - 2].mean() == pytest.approx(ambient * d[: hor - 2].mean(), rel=0.15, abs=1.0)
    for x in (8.0, 15.0, 30.0):
        v = int(hor + cam.height_m * cam.focal_length_px / x)
        want = max(beam(x), ambient) * d[v].mean()
        assert n[v].mean() == pytest.approx(want, rel=0.1, abs=1.5), x
    # beyond the beam's reach the road is as dark as the sky
    v = int(hor + cam.height_m * cam.focal_length_px / 80.0)
    assert n[v].mean() <= ambient * d[v].mean() + 1.5


@needs_pictures
@pytest.mark.parametrize("sprite", [0, 1, 2])
def test_by_night_the_tail_lamps_glow_and_the_brake_lamps_glow_brighter(sprite):
    cs = CameraSensor(RIG, replace_cfg(sprite=sprite), SCFG, night=True)
    ego = EgoState(0.0, 10.0)
    tgt = TargetState(0.0, 15.0, 0.0, 0.0, 0.0, False)
    off = cs.render(ego, tgt)[1].astype(float)
    on = cs.render(ego, TargetState(0.0, 15.0, 0.0, 0.0, 0.0, True))[1].astype(float)
    (x0, y0, x1, y1), _, wa, wl = cs.warp(cs.rear_box(1, ego, tgt), off.shape[:2])
    lamp = np.zeros(off.shape[:2], bool)
    lamp[y0:y1, x0:x1] = wl > 0.7
    body = np.zeros_like(lamp)
    body[y0:y1, x0:x1] = (wa > 0.95) & (wl < 0.01)
    # tail lamps lit without braking: red, far brighter than the body in the beams' light (a
    # white car at 15 m gets a third of daylight)
    assert off[lamp][:, 2].mean() > 120 and off[lamp][:, 2].mean() > off[body][:, 2].mean() + 80
    assert off[body].mean() < 0.5 * CameraSensor(RIG, replace_cfg(sprite=sprite), SCFG).render(
        ego, tgt)[1].astype(float)[body].mean()  # and the body darker than by day
    assert (off[lamp][:, 2] - off[lamp][:, :2].max(axis=1)).mean() > 80
    # braking: brighter still, towards white (over-exposed)
    assert on[lamp].mean() > off[lamp].mean() + 40


@needs_pictures
@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None or not MODEL.is_file(),
                    reason="needs onnxruntime and ../shared/models/yolox_nano_416.onnx")
def test_the_real_detector_finds_the_night_target_within_the_beams_reach():
    # what YOLOX makes of the night composites: the car in the low beams is found; what the
    # beams do not reach it does not see (so a night run depends on the beam's range)
    from hil.detection_quality import iou
    from vcas.ingest import stitch

    cs = CameraSensor(RIG, CameraConfig(sprite=0), SCFG, night=True)
    det = cs.make_detector()
    ego = EgoState(0.0, 10.0)
    found = {}
    for x in (8.0, 15.0, 20.0, 60.0):
        tgt = TargetState(0.0, x, 0.0, 0.0, 0.0, False)
        d = det.detect(stitch(cs.render(ego, tgt), (640, 360), 0.0, 1))
        (t,) = [q for q in ObjectsSensor(SCFG, RIG).truth(ego, tgt) if q.camera_id == 1]
        box = np.array(t.xyxy) + [640, 0, 640, 0]
        ious = [iou(b, box) for b in d.xyxy]
        found[x] = max(ious, default=0.0) >= 0.5
    assert found == {8.0: True, 15.0: True, 20.0: True, 60.0: False}


@needs_pictures
@pytest.mark.parametrize("sprite", [0, 1, 2])
@pytest.mark.parametrize("x", [10.0, 25.0])
def test_by_night_a_braking_photo_real_car_is_seen_against_its_own_tail_lamps(sprite, x):
    # the annotated cars have no CHMSL, and by night their tail lamps are lit in every frame:
    # one picture cannot tell braking from tail lamps, the rise against the track's own lamps a
    # second ago does (vcas.brakelight: the rise cue); tail lamps alone never read as braking
    from vcas.brakelight import BrakeLightAnalyzer

    cs = CameraSensor(RIG, CameraConfig(sprite=sprite), SCFG, night=True)
    an = BrakeLightAnalyzer()
    ego = EgoState(0.0, 10.0)
    states = []
    for k in range(60):  # 1.2 s tail lamps, then 0.8 s braking, at 30 frames/s
        t = k / 30
        tgt = TargetState(t, x, 0.0, 0.0, 0.0, t >= 1.2)
        x1, y1, x2, y2 = cs.rear_box(1, ego, tgt)
        frame = np.hstack(cs.render(ego, tgt))
        states.append(an.update([1], np.array([[x1 + 640, y1, x2 + 640, y2]]), [1], frame,
                                timestamp_s=t)[1].state)
    assert an.night
    assert set(states[:36]) == {"off"}
    assert set(states[40:]) == {"on"}  # from the debounce's third lit frame on


@needs_pictures
@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None or not MODEL.is_file(),
                    reason="needs onnxruntime and ../shared/models/yolox_nano_416.onnx")
def test_a_night_run_on_the_camera_sensor_reads_the_night_frames(tmp_path, monkeypatch):
    # half a second of following at 2 s headway (27.8 m) at night: the camera sensor draws the
    # night scene, the real detector finds the car in the beams, nothing brakes
    from hil import camera as cam_mod
    from hil.runner import RunOptions, run

    seen = []
    orig = cam_mod.CameraSensor.render

    def render(self, ego, tgt):
        seen.append(self.night)
        return orig(self, ego, tgt)

    monkeypatch.setattr(cam_mod.CameraSensor, "render", render)
    scn = apply_overrides(get_scenario("fa-following-2s"), ["night=true", "duration_s=0.5"])
    rep = run(RunOptions(scn, tmp_path, sensor="camera", plot=False))
    assert seen and all(seen) and rep["params"]["night"] is True
    assert rep["brake_request_frames"] == 0 and not rep["false_warning"]
    b = rep["detection_quality"]["bins"]["20-40m"]
    assert b["truths"] >= 10 and b["recall"] >= 0.9
