"""vcas.brakelight and ``vcas brakelight``: generated rear views (lamps lit / unlit, day / night),
the detector route, debounce, the night baseline, and the real dashcam stills."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from vcas.brakelight import (BrakeLightAnalyzer, BrakeLightConfig, BrakeLightState, analyze_rear,
                             match_lamp_boxes, observation_score, scene_value)
from vcas.cli import main
from vcas.types import Detections

BODIES = {"blue": (140, 110, 60), "white": (235, 235, 235), "black": (25, 25, 25),
          "silver": (170, 170, 165)}


def rear_view(lit: bool, night: bool = False, body=(140, 110, 60), chmsl: bool = True,
              size=(300, 200), box=(90, 60, 210, 150), bloom: bool = True):
    """A car-coloured rear: body, rear window, two tail lamps mirrored about the centre at the
    same height, a CHMSL above the window. Day: unlit lamps dark red, lit bright saturated red
    with an over-exposed core. Night: dark scene, tail lamps always on (medium red), braking makes
    them brighter and larger (bloom) and lights the CHMSL."""
    w_img, h_img = size
    img = np.full((h_img, w_img, 3), (20, 20, 22) if night else (170, 160, 150), np.uint8)
    x1, y1, x2, y2 = box
    w = x2 - x1
    cv2.rectangle(img, (x1, y1), (x2, y2), (30, 30, 35) if night else body, -1)
    cv2.rectangle(img, (x1 + 15, y1 + 8), (x2 - 15, y1 + 35), (10, 10, 10) if night else (45, 45, 45), -1)
    if lit:
        lamp = (40, 40, 255)
    else:
        lamp = (30, 30, 170) if night else (25, 25, 110)
    grow = 2 if (lit and night and bloom) else 0
    for lx in (x1 + 8, x2 - 8 - 22):
        cv2.rectangle(img, (lx - grow, y1 + 42 - grow), (lx + 22 + grow, y1 + 54 + grow), lamp, -1)
        if lit:
            cv2.rectangle(img, (lx + 6, y1 + 45), (lx + 16, y1 + 51), (230, 230, 255), -1)
    if chmsl:
        c = (40, 40, 255) if lit else ((12, 12, 40) if night else (25, 25, 90))
        cv2.rectangle(img, (x1 + w // 2 - 12, y1 + 2), (x1 + w // 2 + 12, y1 + 6), c, -1)
    return img, box


def crop(img, box):
    x1, y1, x2, y2 = box
    return img[y1:y2, x1:x2]


# -- one crop --------------------------------------------------------------------------------------
@pytest.mark.parametrize("body", list(BODIES))
def test_day_lit_and_unlit(body):
    on_img, box = rear_view(True, body=BODIES[body])
    off_img, _ = rear_view(False, body=BODIES[body])
    on = analyze_rear(crop(on_img, box), night=False)
    off = analyze_rear(crop(off_img, box), night=False)
    assert on.pair is not None and on.chmsl is not None
    assert on.score >= 0.9
    assert off.score <= 0.1
    # the pair is left and right of the centre, at one height
    (l, r) = on.pair
    w = crop(on_img, box).shape[1] / round(crop(on_img, box).shape[1] / 48)
    assert l[2] < w / 2 < r[0]
    assert abs((l[1] + l[3]) - (r[1] + r[3])) <= 2


def test_day_pair_without_chmsl_is_still_on():
    img, box = rear_view(True, chmsl=False)
    obs = analyze_rear(crop(img, box), night=False)
    assert obs.chmsl is None and obs.pair is not None
    assert obs.score >= BrakeLightConfig().on_score


def test_night_single_picture_tail_lamps_are_not_brake_lamps():
    tail, box = rear_view(False, night=True)
    brake, _ = rear_view(True, night=True)
    t = analyze_rear(crop(tail, box), night=True)
    b = analyze_rear(crop(brake, box), night=True)
    assert t.pair is not None  # the lit tail lamps are found...
    assert t.score < BrakeLightConfig().off_score  # ...but without a CHMSL they are not braking
    assert b.chmsl is not None and b.score >= 0.9
    assert b.energy > 1.3 * t.energy


def test_night_is_detected_from_the_scene():
    night, box = rear_view(False, night=True)
    day, _ = rear_view(False, night=False)
    assert scene_value(night) < BrakeLightConfig().night_scene_value_u8 < scene_value(day)
    assert analyze_rear(crop(night, box)).night is True  # from the crop when not told


def test_no_lamps_no_score():
    plain = np.full((90, 120, 3), (140, 110, 60), np.uint8)
    obs = analyze_rear(plain)
    assert obs.score == 0.0 and obs.pair is None and obs.chmsl is None
    assert analyze_rear(np.zeros((1, 1, 3), np.uint8)).score == 0.0


def test_a_single_red_blob_is_not_a_pair():
    img = np.full((90, 120, 3), (140, 110, 60), np.uint8)
    cv2.rectangle(img, (10, 40), (35, 52), (40, 40, 255), -1)  # one lit lamp only (left)
    obs = analyze_rear(img, night=False)
    assert obs.pair is None
    assert obs.score < BrakeLightConfig().on_score


# -- per-track state -------------------------------------------------------------------------------
def test_debounce_needs_n_consecutive_frames():
    cfg = BrakeLightConfig(debounce_frames=3)
    an = BrakeLightAnalyzer(cfg)
    assert an.state(5).state == "unknown"
    assert an.observe(5, 0.0).state == "off"
    # a one-frame spike does not switch
    assert an.observe(5, 0.95).state == "off"
    assert an.observe(5, 0.1).state == "off"
    # three in a row do, on the third
    assert [an.observe(5, 0.9).state for _ in range(3)] == ["off", "off", "on"]
    # between off_score and on_score nothing changes (hysteresis)
    assert [an.observe(5, 0.5).state for _ in range(5)] == ["on"] * 5
    assert [an.observe(5, 0.2).state for _ in range(3)] == ["on", "on", "off"]
    an.forget_except([])
    assert an.state(5).state == "unknown"


def test_night_sequence_uses_the_tracks_own_baseline():
    """Tail lamps on for a while, then braking without a visible CHMSL (occluded): only the
    brightness rise against the track's baseline can tell."""
    cfg = BrakeLightConfig(debounce_frames=3)
    an = BrakeLightAnalyzer(cfg)
    tail, box = rear_view(False, night=True, chmsl=False)
    brake, _ = rear_view(True, night=True, chmsl=False)
    states = []
    for _ in range(10):
        states.append(an.observe_crop(1, crop(tail, box), night=True)[0].state)
    assert set(states) == {"off"}
    on = [an.observe_crop(1, crop(brake, box), night=True)[0] for _ in range(4)]
    assert [s.state for s in on] == ["off", "off", "on", "on"]
    off = [an.observe_crop(1, crop(tail, box), night=True)[0].state for _ in range(4)]
    assert off == ["on", "on", "off", "off"]
    # without the baseline the same braking frame is not enough
    single = analyze_rear(crop(brake, box), cfg, night=True)
    assert single.score < cfg.on_score
    assert observation_score(single, None, cfg) == single.score


def test_detector_classes_are_matched_to_the_vehicle_they_overlap():
    vehicles = np.array([[100, 100, 200, 180], [300, 100, 400, 180], [100, 100, 200, 180]], float)
    cams = np.array([0, 0, 1])
    lamps = Detections(np.array([[110, 120, 190, 170], [305, 105, 395, 175], [0, 0, 20, 20]]),
                       [0.8, 0.7, 0.9], [30, 31, 30], ["brake_on", "brake_off", "brake_on"],
                       [0, 0, 0])
    got = match_lamp_boxes(vehicles, cams, lamps)
    assert got == {0: pytest.approx(0.8), 1: pytest.approx(0.3)}  # 1 - score for brake_off
    an = BrakeLightAnalyzer(BrakeLightConfig(debounce_frames=2))
    for _ in range(3):
        out = an.update([11, 12, 13], vehicles, cams, image=None, lamps=lamps)
    assert out[11] == BrakeLightState("on", 0.8, "detector")
    assert out[12].state == "off" and out[12].source == "detector"
    assert out[13].state == "unknown"  # other camera, no image: nothing known


def test_update_analyses_the_most_relevant_tracks_first_within_the_budget():
    img, box = rear_view(True)
    big = np.zeros((200, 900, 3), np.uint8)
    for i in range(3):
        big[:, i * 300:(i + 1) * 300] = img
    boxes = np.array([[box[0] + 300 * i, box[1], box[2] + 300 * i, box[3]] for i in range(3)], float)
    an = BrakeLightAnalyzer(BrakeLightConfig(max_analyses_per_frame=2))
    out = an.update([7, 8, 9], boxes, [0, 0, 0], image=big)
    assert out[7].state == "on" and out[8].state == "on"
    assert out[9].state == "unknown"
    out = an.update([7, 8, 9], boxes, [0, 0, 0], image=big, tile_ok={0: False})
    assert out[7].score == 1.0  # a dropped camera's blank tile is not analysed: state kept


def test_budget_goes_to_priority_tracks_first_then_rotates_over_the_others():
    img, box = rear_view(True)
    big = np.zeros((200, 1500, 3), np.uint8)
    for i in range(5):
        big[:, i * 300:(i + 1) * 300] = img
    boxes = np.array([[box[0] + 300 * i, box[1], box[2] + 300 * i, box[3]] for i in range(5)], float)
    ids = [10, 11, 12, 13, 14]
    an = BrakeLightAnalyzer(BrakeLightConfig(max_analyses_per_frame=2))
    seen = []
    for _ in range(4):
        before = {t: an.state(t).source for t in ids}
        an.update(ids, boxes, [0] * 5, image=big, n_priority=1)
        # the priority track is analysed every frame, one of the other four in turn
        seen.append({t for t in ids if an.state(t).source and not before[t]})
    assert 10 in seen[0]
    others = set().union(*seen) - {10}
    assert others == {11, 12, 13, 14}


def test_config_validation():
    with pytest.raises(ValueError, match="source"):
        BrakeLightConfig(source="magic")
    with pytest.raises(ValueError, match="0..255"):
        BrakeLightConfig(lit_value_u8=300)
    with pytest.raises(ValueError, match="off_score"):
        BrakeLightConfig(on_score=0.4, off_score=0.6)


# -- real pictures ---------------------------------------------------------------------------------
# Car boxes read off the stills by eye (1280x720): in test1 / test4 / test6 a black saloon in the
# lane ahead-right and a white saloon further right, both with both tail lamps in view. Ground
# truth, by eye on 3x crops: neither is braking (highway cruise; the centre high-mounted stop
# lamps at the top of the rear windows are dark; the red of the tail lamps is their tail-light
# function). So the right answer for every one of them is "off": a real false-positive check.
DASHCAM_CARS = {
    "test1.jpg": [(815, 410, 942, 492), (1052, 405, 1270, 500)],
    "test4.jpg": [(812, 410, 940, 493), (1042, 402, 1250, 500)],
    "test6.jpg": [(810, 410, 942, 496), (1012, 405, 1200, 500)],
}


def test_real_dashcam_cruising_cars_are_off_and_their_lamp_pair_is_found(dashcam_dir):
    an = BrakeLightAnalyzer()
    pairs = 0
    for name, boxes in DASHCAM_CARS.items():
        img = cv2.imread(str(dashcam_dir / name))
        assert img is not None
        assert scene_value(img) > BrakeLightConfig().night_scene_value_u8  # daylight
        for b in boxes:
            state, obs = an.classify_image(img, b)
            assert state.state == "off", (name, b, state)
            assert 0.0 <= state.score < BrakeLightConfig().on_score, (name, b, state)
            assert obs.night is False
            pairs += obs.pair is not None
        whole, _ = an.classify_image(img)  # the whole frame: must not crash
        assert whole.state in ("on", "off")
    # both tail lamps are visible on these cars; the pair search finds most of them (the far
    # lamp of an oblique view is small)
    assert pairs >= 4


def test_real_dashcam_car_through_the_cli(dashcam_dir, capsys):
    rc = main(["brakelight", str(dashcam_dir / "test1.jpg"), "--box", "815,410,942,492", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"state", "score"} and out["state"] == "off"  # cruising, see above
    assert 0.0 <= out["score"] < BrakeLightConfig().on_score


# -- CLI -------------------------------------------------------------------------------------------
def _write(tmp_path, img, name="rear.png"):
    p = tmp_path / name
    cv2.imwrite(str(p), img)
    return p


def test_cli_json_lit_and_unlit(tmp_path, capsys):
    on_img, box = rear_view(True)
    off_img, _ = rear_view(False)
    box_arg = ",".join(str(v) for v in box)
    assert main(["brakelight", str(_write(tmp_path, on_img, "on.png")), "--box", box_arg, "--json"]) == 0
    on = json.loads(capsys.readouterr().out)
    assert on["state"] == "on" and on["score"] >= 0.9
    assert main(["brakelight", str(_write(tmp_path, off_img, "off.png")), "--box", box_arg, "--json"]) == 0
    off = json.loads(capsys.readouterr().out)
    assert off == {"state": "off", "score": pytest.approx(off["score"])} and off["score"] <= 0.1


def test_cli_default_box_is_the_whole_image_and_text_output(tmp_path, capsys):
    img, box = rear_view(True)
    path = _write(tmp_path, crop(img, box).copy())
    assert main(["brakelight", str(path)]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("on ") and "lamp pair: yes" in line and "CHMSL: yes" in line


@pytest.mark.parametrize("args,msg", [
    (["missing.png"], "no such file"),
    (["notimage.png"], "not an image"),
    (["rear.png", "--box", "1,2,3"], "four numbers"),
    (["rear.png", "--box", "a,b,c,d"], "four numbers"),
    (["rear.png", "--box", "50,50,10,10"], "x1 < x2"),
    (["rear.png", "--box", "1000,1000,1200,1200"], "outside"),
    (["rear.png", "--box", "nan,0,10,10"], "finite"),
])
def test_cli_user_errors_are_one_line(tmp_path, capsys, monkeypatch, args, msg):
    img, _ = rear_view(True)
    _write(tmp_path, img)
    (tmp_path / "notimage.png").write_bytes(b"this is not a png")
    monkeypatch.chdir(tmp_path)
    rc = main(["brakelight", *args])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("vcas brakelight: error:") and msg in err
    assert len(err.splitlines()) == 1


def test_cli_tiny_image_and_negative_box(tmp_path, capsys):
    tiny = _write(tmp_path, np.zeros((1, 1, 3), np.uint8), "tiny.png")
    assert main(["brakelight", str(tiny)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "too small to analyse" in err[0]
    rear = _write(tmp_path, np.full((80, 120, 3), 60, np.uint8))
    assert main(["brakelight", str(rear), "--box=-10,-10,100,70", "--json"]) == 0  # clipped
    assert json.loads(capsys.readouterr().out)["state"] in ("on", "off")


def test_a_lost_cameras_blank_tile_does_not_make_the_day_night():
    # three 640x360 tiles: a daylit centre camera (V 160) and two lost ones, blanked black
    frame = np.zeros((360, 1920, 3), np.uint8)
    frame[:, 640:1280] = (120, 140, 160)
    box = np.array([[900.0, 150.0, 1000.0, 230.0]])
    tiles = [(i * 640, 0, 640, 360) for i in range(3)]
    lost = BrakeLightAnalyzer(BrakeLightConfig(night_check_frames=1))  # checks every frame
    lost.update([1], box, [1], frame, tile_ok={0: False, 1: True, 2: False}, tiles=tiles)
    assert not lost.night
    # counted whole the frame is mostly black: night (what a lost camera did before)
    whole = BrakeLightAnalyzer()
    whole.update([1], box, [1], frame)
    assert whole.night
    # no camera ok: the last decision holds (all ok and all black: night)
    lost.update([1], box, [1], np.zeros_like(frame), tile_ok={0: False, 1: False, 2: False},
                tiles=tiles)
    assert not lost.night
    lost.update([1], box, [1], np.zeros_like(frame), tile_ok={0: True, 1: True, 2: True},
                tiles=tiles)
    assert lost.night
