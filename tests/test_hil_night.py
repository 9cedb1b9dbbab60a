"""Night (issue 15, item 4): the night scene of the render sensor, the night detector model, the
night scenarios and suite, and the brake-light analysis on night pixels."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from hil.render import RenderConfig, SceneRenderer
from hil.runner import RunOptions, run
from hil.scenarios import (SCENARIOS, apply_overrides, get_scenario, motion_signature,
                           night_matrix)
from hil.sensors import ObjectsSensor, SensorConfig, truth_boxes
from hil.sweep import SUITE_SENSORS, plan
from hil.world import EgoState, TargetState
from vcas.brakelight import BrakeLightAnalyzer, analyze_rear, scene_value
from vcas.cli import main
from vcas.geometry import default_rig

RIG = default_rig()
EXACT = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0, night_noise_rel_pct=0.0,
                     night_dropout_pct=0.0)
EGO = EgoState(0.0, 10.0)
NIGHT = SceneRenderer(RIG, RenderConfig(night=True))
DAY = SceneRenderer(RIG)


def target(x, y=0.0, lamps=False):
    return TargetState(0.0, x, y, 0.0, 0.0, lamps)


def crop(img, tgt):
    (tr,) = [t for t in truth_boxes(RIG, EGO, tgt, EXACT) if t.camera_id == 1]
    x1, y1, x2, y2 = (int(round(v)) for v in tr.xyxy)
    return img[y1:y2, x1:x2], tr.xyxy


# -- the scene ----------------------------------------------------------------------------------
def test_the_night_scene_is_dark_and_the_analysis_calls_it_night():
    for r, night in ((NIGHT, True), (DAY, False)):
        v = scene_value(r.render(EGO, target(20.0))[1])
        assert (v < 70) == night  # BrakeLightConfig.night_scene_value_u8


def test_the_low_beams_light_the_body_less_with_distance():
    # the body colour, sampled on the centre line 0.8 m up (between the plate and the window)
    def body_v(x):
        img = NIGHT.render(EGO, target(x))[1]
        c, (x1, y1, x2, y2) = crop(img, target(x))
        h = c.shape[0]
        return float(c[int(h * 0.47), c.shape[1] // 2].max())

    near, mid, far = body_v(8.0), body_v(25.0), body_v(55.0)
    assert near > mid > far
    assert far <= 0.07 * 120 + 2  # night_ambient of the body's brightest channel
    assert NIGHT.illumination(70.0) == 0.0 and NIGHT.illumination(5.0) == RenderConfig().beam_peak
    assert DAY.illumination(70.0) == 1.0


@pytest.mark.parametrize("x", [6.0, 20.0, 45.0])
def test_tail_lamps_are_lit_all_night_and_the_chmsl_only_when_braking(x):
    off, _ = crop(NIGHT.render(EGO, target(x))[1], target(x))
    on, _ = crop(NIGHT.render(EGO, target(x, lamps=True))[1], target(x, lamps=True))
    o_off, o_on = analyze_rear(off, night=True), analyze_rear(on, night=True)
    # the pair is seen, lit, in both; only the braking car shows a CHMSL and is brighter
    assert o_off.pair is not None and o_on.pair is not None
    assert o_off.pair_value_u8 > 120  # a lit tail lamp, not the unlit one of the day scene
    assert o_off.chmsl is None and o_on.chmsl is not None
    assert o_on.pair_value_u8 > o_off.pair_value_u8 + 40


@pytest.mark.parametrize("x", [5.0, 12.0, 20.0, 30.0, 40.0, 50.0, 60.0])
def test_the_real_analysis_tells_brake_lamps_from_tail_lamps_at_night(x):
    an = BrakeLightAnalyzer()
    states = {}
    for lamps in (False, True):
        tgt = target(x, lamps=lamps)
        img = NIGHT.render(EGO, tgt)[1]
        _, box = crop(img, tgt)
        obs = an.classify_image(img, box)[0]
        states[lamps] = obs.state
    assert states == {False: "off", True: "on"}


def test_oncoming_headlights_are_drawn_and_are_not_brake_lamps():
    ego = EgoState(20.0, 10.0)  # the glare car is 110 m ahead in the next lane left
    xg = NIGHT.glare_x_m(ego.x_m)
    assert xg == pytest.approx(110.0)
    img = NIGHT.render(ego, None)[1]
    dark = SceneRenderer(RIG, RenderConfig(night=True, glare=False)).render(ego, None)[1]
    ys, xs = np.nonzero(np.any(img != dark, axis=2))
    assert len(xs) > 0 and img[ys, xs].min(axis=1).max() > 200  # white, not red
    # a crop around the headlights: white discs, no red lamp, no brake light
    cam = RIG.cameras[1]
    u, v = cam.project(np.array([[xg, 3.5, 0.7]]))[0][0]
    c = img[int(v) - 12:int(v) + 12, int(u) - 24:int(u) + 24]
    obs = analyze_rear(c, night=True)
    assert obs.score < 0.45 and obs.chmsl is None


def test_glare_sweeps_towards_the_ego_and_comes_again():
    xs = [NIGHT.glare_x_m(e) for e in np.arange(0.0, 72.0, 0.5)]
    assert xs[0] == 150.0 and all(a > b for a, b in zip(xs, xs[1:]))
    assert 5.0 <= min(xs) and NIGHT.glare_x_m(72.5) == pytest.approx(150.0)


def test_the_day_scene_has_no_glare_and_no_lit_tail_lamps():
    img = DAY.render(EgoState(20.0, 10.0), target(40.0))[1]
    assert scene_value(img) > 70
    c, _ = crop(DAY.render(EGO, target(20.0))[1], target(20.0))
    assert analyze_rear(c, night=False).pair_value_u8 < 120


# -- the detector model -------------------------------------------------------------------------
def _edge_errors(night: bool, n: int = 400) -> tuple[float, int]:
    cfg = SensorConfig(noise_px=0.0, noise_rel_pct=0.5, dropout_pct=0.0)
    s = ObjectsSensor(cfg, RIG, night=night)
    truths = [t for t in s.truth(EGO, target(20.0)) if t.camera_id == 1]
    err, seen = [], 0
    for k in range(n):
        d = s.detections(truths, k / 30, k)
        if len(d):
            seen += 1
            err.append(d.xyxy[0, 2] - (truths[0].xyxy[2] + 640))
    return float(np.std(err)), seen


def test_the_night_detector_is_noisier_and_drops_more():
    (sd_day, seen_day), (sd_night, seen_night) = _edge_errors(False), _edge_errors(True)
    size = 554.0 * 1.8 / 20.0  # the box's width, px
    assert sd_day == pytest.approx(0.005 * size, rel=0.15)
    assert sd_night == pytest.approx(0.02 * size, rel=0.15)  # 0.5 + 1.5 % by default
    assert seen_day == 400 and 360 <= seen_night <= 396  # 3 % dropped, seeded


def test_a_day_sensor_is_unchanged_by_the_night_settings():
    a = ObjectsSensor(SensorConfig(night_noise_rel_pct=9.0, night_dropout_pct=50.0), RIG)
    b = ObjectsSensor(SensorConfig(), RIG)
    tr = a.truth(EGO, target(15.0))
    for k in range(30):
        assert np.array_equal(a.detections(tr, k / 30, k).xyxy, b.detections(tr, k / 30, k).xyxy)


@pytest.mark.parametrize("kw, msg", [({"night_noise_rel_pct": -0.1}, "night_noise_rel_pct"),
                                     ({"night_dropout_pct": 100.5}, "night_dropout_pct")])
def test_night_settings_are_checked(kw, msg):
    with pytest.raises(ValueError, match=msg):
        SensorConfig(**kw)


# -- scenarios and the suite --------------------------------------------------------------------
def test_the_night_matrix():
    runs = night_matrix()
    names = [s.name for s in runs]
    assert len(runs) == 19 and len(set(names)) == 19
    assert all(s.night and n.startswith("night-") for s, n in zip(runs, names))
    assert "night-ccrs-50kmh-100pct" in names and "night-ccrb-12m-6mps2-100pct" in names
    fa = [s for s in runs if not s.expect_brake]
    assert len(fa) == sum(not s.expect_brake for s in SCENARIOS.values()) == 6
    assert [s.run_id for s in plan("night")] == names and SUITE_SENSORS["night"] == "render"


def test_night_is_another_test_than_day():
    day = get_scenario("ccrs")
    assert motion_signature(day) != motion_signature(replace(day, night=True))
    assert apply_overrides(day, ["night=true"]).night is True


# -- closed loop --------------------------------------------------------------------------------
def test_a_night_run_defaults_to_the_render_sensor_and_avoids(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["hil", "run", "ccrs", "--set", "night=true", "--set", "ego_speed_kmh=30",
               "--out", str(out), "--no-plot"])
    assert rc == 0, capsys.readouterr().err
    rep = json.loads((out / "report.json").read_text())
    assert rep["params"]["night"] is True and rep["outcome"] == "avoided"
    assert rep["detection_quality"] is not None  # pixels were read: the render sensor


def test_the_night_suite_runs_on_pixels_by_default(tmp_path, capsys):
    rc = main(["hil", "sweep", "night", "--jobs", "1", "--out", str(tmp_path),
               "--only", "night-fa-lead-gentle-brake"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert cap.out.startswith("night sweep (scorer ttc, sensor render, 1 jobs): 1 runs")
    s = json.loads((tmp_path / "summary.json").read_text())
    (row,) = s["runs"]
    # the lead brakes gently with its lamps lit: no brake request at night either
    assert row["scenario"] == "night-fa-lead-gentle-brake" and row["false_activation"] is False


def test_the_lamp_pair_lets_night_ccrb_12m_6mps2_stop_in_time(tmp_path):
    # the hardest night test: a lead 12 m ahead brakes at 6 m/s^2. The noisier night boxes
    # alone see its deceleration too late; the lamp pair's rate and acceleration do not
    # (vcas.lamp_scale). Both runs on the same sensor seed.
    from vcas.config import AppConfig

    scn = {s.name: s for s in night_matrix()}["night-ccrb-12m-6mps2-100pct"]
    with_lamps = run(RunOptions(scn, tmp_path / "lamps", sensor="render", plot=False))
    off = AppConfig({"brakelight": {"lamp_rate": "off"}}).validate()
    without = run(RunOptions(scn, tmp_path / "box", sensor="render", plot=False, app_config=off))
    assert with_lamps["outcome"] == "avoided" and with_lamps["min_gap_m"] > 0.5
    assert without["outcome"] == "collision"
