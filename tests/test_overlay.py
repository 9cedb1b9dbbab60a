"""vcas.overlay: the driver display drawn on the stitched frame, and the video sink."""
from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from vcas.errors import UserError
from vcas.ingest import stitch
from vcas.overlay import BANNER_BRAKE_CONFIDENCE, VideoSink, banner_for, draw_overlay
from vcas.types import Detections, RiskAssessment, RiskReason, Track, Tracks


def grey_frame(ok=(True, True, True), value=60):
    imgs = [np.full((360, 640, 3), value, np.uint8) if good else None for good in ok]
    return stitch(imgs, (640, 360), 1.0, 4)


def risk(conf, valid=True, target=None, ttc=1.8):
    if not valid:
        return RiskAssessment.invalid(1.0, 4, why="stale camera")
    return RiskAssessment(conf, ttc, target, RiskReason.TTC, True, 1.0, 4)


def changed(a, b):
    return (a != b).any(axis=-1)


def test_draw_returns_a_new_image_and_leaves_the_frame_alone():
    f = grey_frame()
    before = f.image.copy()
    out = draw_overlay(f)
    assert out.shape == f.image.shape and out.dtype == np.uint8 and out is not f.image
    np.testing.assert_array_equal(f.image, before)
    # tile names and seams are drawn, the rest of the picture is untouched
    assert changed(out, before)[:30].any()
    assert (out[:, 640] != 60).any() and (out[:, 1280] != 60).any()
    assert not changed(out, before)[100:300, 100:600].any()


def test_detection_boxes_are_drawn_where_they_are():
    f = grey_frame()
    d = Detections([[700, 100, 800, 200]], [0.87], [0], ["car"], [1], 1.0, 4)
    out = draw_overlay(f, d, roles={"car": "vehicle"})
    diff = changed(out, f.image)
    assert diff[150, 700] and diff[150, 800] and diff[100, 750] and diff[200, 750]  # edges
    assert not diff[150, 750]  # inside stays the picture
    assert diff[85:100, 700:760].any()  # the label above the box
    assert not diff[150:300, 100:500].any()  # nothing in the left camera


def test_tracks_with_info_and_the_target_in_red():
    f = grey_frame()
    tracks = Tracks((Track(3, (100, 150, 200, 250), 0, "car", 0.9, 10, 10, 0, True),
                     Track(7, (900, 150, 1000, 250), 1, "truck", 0.8, 10, 10, 0, True)), 1.0, 4)
    info = {3: SimpleNamespace(speed_kmh=42.0, ttc_s=2.1, range_m=18.0, brake_light="on"),
            7: SimpleNamespace(speed_kmh=math.nan)}  # missing / non-finite fields are skipped
    out = draw_overlay(f, None, tracks, info, risk(0.2, target=7))
    tgt = out[200, 898:903]
    assert (tgt[:, 2] > 200).any() and (tgt[:, 0] < 30).all()  # thick red box of the target
    assert changed(out, f.image)[130:150, 100:400].any()  # "#3 car 42 km/h ..." label


def _label_width(img_a, img_b, rows):
    cols = np.where(changed(img_a, img_b)[rows, 1:639].any(axis=0))[0]  # left tile, no seam
    return cols.max() - cols.min() if len(cols) else 0


def test_track_label_grows_with_the_info_it_shows():
    f = grey_frame()
    tr = Tracks((Track(3, (100, 150, 200, 250), 0, "car", 0.9, 10, 10, 0, True),), 1.0)
    plain = draw_overlay(f, None, tr)
    full = draw_overlay(f, None, tr, {3: SimpleNamespace(speed_kmh=42.0, ttc_s=2.1,
                                                         range_m=18.0)})
    rows = slice(128, 149)
    assert _label_width(full, f.image, rows) > _label_width(plain, f.image, rows) + 50


@pytest.mark.parametrize("indicator", ["left", "right", "hazard"])
def test_a_blinking_indicator_is_on_the_label_and_none_is_not(indicator):
    f = grey_frame()
    tr = Tracks((Track(3, (100, 150, 200, 250), 0, "car", 0.9, 10, 10, 0, True),), 1.0)
    none = draw_overlay(f, None, tr, {3: SimpleNamespace(speed_kmh=42.0, indicator="none")})
    bare = draw_overlay(f, None, tr, {3: SimpleNamespace(speed_kmh=42.0)})
    ind = draw_overlay(f, None, tr, {3: SimpleNamespace(speed_kmh=42.0, indicator=indicator)})
    rows = slice(128, 149)
    assert np.array_equal(none, bare)
    assert _label_width(ind, f.image, rows) > _label_width(none, f.image, rows) + 40


def test_no_signal_on_a_dropped_camera():
    f = grey_frame(ok=(True, False, True))
    out = draw_overlay(f)
    assert changed(out, f.image)[150:200, 640:1280].any()  # the text on the black tile
    assert not changed(out, f.image)[150:200, 100:600].any()


@pytest.mark.parametrize("conf, kind", [
    (0.0, None), (0.3, None), (0.3001, "WARNING"), (0.6, "WARNING"),
    (BANNER_BRAKE_CONFIDENCE + 1e-6, "BRAKE"), (1.0, "BRAKE")])
def test_banner_thresholds(conf, kind):
    b = banner_for(risk(conf))
    assert (b is None) if kind is None else b[0].startswith(kind)
    if kind:
        assert f"{conf * 100:.0f} %" in b[0] and "TTC 1.8 s" in b[0]


def test_banner_for_invalid_and_missing_risk():
    assert banner_for(None) is None
    text, _ = banner_for(risk(0, valid=False))
    assert text.startswith("PERCEPTION INVALID") and "stale camera" in text


def test_banner_is_drawn_across_the_top():
    f = grey_frame()
    brake = draw_overlay(f, risk=risk(0.9))
    top = brake[5:30, 700:1200].reshape(-1, 3)
    red = (top[:, 2] > 200) & (top[:, 0] < 50)
    assert red.mean() > 0.6
    quiet = draw_overlay(f, risk=risk(0.1))
    assert not changed(quiet, f.image)[5:30, 700:1200].any()
    forced = draw_overlay(f, banner="TEST BANNER")
    assert changed(forced, f.image)[5:30, 700:1200].mean() > 0.5


def test_boxes_outside_the_frame_do_not_crash():
    f = grey_frame()
    d = Detections([[-50, -50, 10, 10], [1900, 350, 2500, 900]], [0.5, 0.5], [0, 0],
                   ["car", "car"], [0, 2], 1.0)
    tr = Tracks((Track(1, (-10, 340, 30, 400), 0, "car", 0.5, 1, 1, 0, False),), 1.0)
    for out in (draw_overlay(f, d), draw_overlay(f, None, tr), draw_overlay(f, d, status="x")):
        assert out.shape == (360, 1920, 3)


# -- VideoSink --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["out.mp4", "out.avi"])
def test_video_sink_writes_every_frame(tmp_path, name):
    path = tmp_path / name
    with VideoSink(path, 25, (320, 120)) as sink:
        for i in range(9):
            sink.write(np.full((120, 320, 3), i * 20, np.uint8))
        with pytest.raises(ValueError, match="does not match"):
            sink.write(np.zeros((120, 321, 3), np.uint8))
    assert sink.frames == 9
    cap = cv2.VideoCapture(str(path))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        assert img.shape == (120, 320, 3)
        n += 1
    assert n == 9


def test_video_sink_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        VideoSink(tmp_path / "no" / "x.mp4", 25, (64, 64))
    with pytest.raises(UserError, match="use an .mp4"):
        VideoSink(tmp_path / "x.gif", 25, (64, 64))
    with pytest.raises(UserError, match="is a directory"):
        VideoSink(tmp_path, 25, (64, 64))
