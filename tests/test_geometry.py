"""vcas.geometry: pinhole projection, flat-road ground points, rescaling, horizon."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vcas.geometry import (CameraCalibration, RigCalibration, box_bottom_center, default_rig,
                           rear_box_px)

CAMS = [
    CameraCalibration(),
    CameraCalibration(name="pitched", pitch_deg=4.0, height_m=1.45, focal_length_px=700.0),
    CameraCalibration(name="yawed", yaw_deg=35.0, y_m=0.4, x_m=-1.0),
    *default_rig().cameras,
]


@pytest.mark.parametrize("cam", CAMS, ids=lambda c: c.name)
def test_project_then_ground_point_round_trip(cam):
    right, down, fwd = cam._axes()
    # road points in front of the camera, spread over the image
    pts = []
    for depth in (3.0, 8.0, 20.0, 60.0):
        for lat in (-4.0, -1.0, 0.0, 2.5):
            p = cam.position_m + depth * fwd + lat * right
            pts.append([p[0], p[1], 0.0])
    pts = np.array(pts)
    uv, front = cam.project(pts)
    assert front.all()
    for (u, v), p in zip(uv, pts):
        g = cam.ground_point(u, v)
        assert g is not None
        assert g == pytest.approx((p[0], p[1]), abs=1e-6 * (1 + abs(p[0])))
    # vectorised form gives the same points
    np.testing.assert_allclose(cam.ground_points(uv), pts[:, :2], rtol=1e-9, atol=1e-9)


def test_points_behind_camera_are_nan_and_flagged():
    cam = CameraCalibration()
    uv, front = cam.project(np.array([[-5.0, 0.0, 1.0], [10.0, 0.0, 1.0]]))
    assert front.tolist() == [False, True]
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_pixel_on_or_above_horizon_has_no_ground_point():
    cam = CameraCalibration(pitch_deg=3.0)
    hv = cam.horizon_v_px()
    assert cam.ground_point(320.0, hv - 1.0) is None
    assert cam.ground_point(320.0, hv) is None
    assert cam.ground_point(320.0, hv + 1.0) is not None
    assert cam.ground_point(float("nan"), 200.0) is None
    g = cam.ground_points(np.array([[320.0, hv - 5], [320.0, hv + 5], [np.nan, 300.0]]))
    assert np.isnan(g[0]).all() and np.isfinite(g[1]).all() and np.isnan(g[2]).all()


@pytest.mark.parametrize("pitch", [-5.0, 0.0, 2.0, 8.0])
def test_horizon_row_matches_far_road_points(pitch):
    cam = CameraCalibration(pitch_deg=pitch)
    far = np.array([[5000.0, 0.0, 0.0]])
    uv, _ = cam.project(far)
    assert uv[0, 1] == pytest.approx(cam.horizon_v_px(), abs=0.3)
    # pitching the camera down moves the horizon up in the image
    assert cam.horizon_v_px() == pytest.approx(cam.cy_px - cam.focal_length_px * math.tan(math.radians(pitch)))


def test_scaled_camera_projects_to_scaled_pixels():
    cam = CameraCalibration(width_px=1280, height_px=720, focal_length_px=1100.0, cx_px=642.0,
                            cy_px=355.0, pitch_deg=2.0, yaw_deg=-3.0)
    small = cam.scaled(640, 360)
    assert (small.width_px, small.height_px) == (640, 360)
    pts = np.array([[12.0, 1.0, 0.5], [30.0, -2.0, 1.2], [6.0, 0.3, 0.0]])
    big_uv, _ = cam.project(pts)
    small_uv, _ = small.project(pts)
    np.testing.assert_allclose(small_uv, big_uv / 2.0, rtol=1e-12)
    # the ground point of corresponding pixels is the same road point
    assert small.ground_point(*(big_uv[2] / 2)) == pytest.approx(cam.ground_point(*big_uv[2]))


def test_scaled_rejects_an_aspect_change():
    with pytest.raises(ValueError, match="aspect"):
        CameraCalibration().scaled(640, 480)


def test_points_at_depth_lie_on_the_pixel_ray_at_that_depth():
    cam = CameraCalibration(pitch_deg=3.0, yaw_deg=10.0)
    uv = np.array([[100.0, 250.0], [320.0, 180.0]])
    p = cam.points_at_depth(uv, np.array([7.0, 25.0]))
    back, front = cam.project(p)
    assert front.all()
    np.testing.assert_allclose(back, uv, atol=1e-9)
    np.testing.assert_allclose(cam.to_camera(p)[:, 2], [7.0, 25.0], rtol=1e-12)


def test_rear_box_of_a_centred_car_has_the_pinhole_width():
    cam = default_rig().camera("center")
    for x in (5.0, 20.0, 50.0):
        b = rear_box_px(cam, x, 0.0)
        assert b[2] - b[0] == pytest.approx(cam.focal_length_px * 1.8 / x, rel=1e-9)
        assert b[3] - b[1] == pytest.approx(cam.focal_length_px * 1.5 / x, rel=1e-9)
        # its bottom centre is the road point under the rear bumper
        (u, v), = box_bottom_center(b[None, :])
        assert cam.ground_point(u, v) == pytest.approx((x, 0.0), abs=1e-9)
    assert rear_box_px(cam, -3.0, 0.0) is None


def test_default_rig_layout_and_validation():
    rig = default_rig()
    assert [c.name for c in rig.cameras] == ["left", "center", "right"]
    assert rig.camera("left").yaw_deg > 0 > rig.camera("right").yaw_deg
    assert rig.camera(1) is rig.camera("center")
    assert rig.camera("center").horizontal_fov_deg == pytest.approx(60.0)
    assert rig.scaled(1280, 720).camera("center").focal_length_px == pytest.approx(
        2 * rig.camera("center").focal_length_px)
    with pytest.raises(ValueError, match="unique"):
        RigCalibration((CameraCalibration(name="a"), CameraCalibration(name="a")))
    with pytest.raises(ValueError, match="height_m"):
        CameraCalibration(height_m=0.0)
    with pytest.raises(KeyError):
        rig.camera("rear")


# -- implausible calibrations are refused, naming the key ---------------------------------------
@pytest.mark.parametrize("kw, key", [
    (dict(cx_px=99999.0), "cx_px"),  # these ran and gave a closing car 0.0 (an all-clear)
    (dict(cy_px=-5000.0), "cy_px"),
    (dict(cx_px=-0.5), "cx_px"),
    (dict(cy_px=360.5), "cy_px"),
    (dict(focal_length_px=1e-9), "focal_length_px"),
    (dict(focal_length_px=1e308), "focal_length_px"),  # printed numpy overflow warnings
    (dict(focal_length_px=27.0), "focal_length_px"),  # > 170 degrees at 640 px
    (dict(focal_length_px=3700.0), "focal_length_px"),  # < 10 degrees at 640 px
    (dict(height_m=0.1), "height_m"),
    (dict(height_m=40.0), "height_m"),
    (dict(pitch_deg=45.0), "pitch_deg"),
    (dict(yaw_deg=270.0), "yaw_deg"),
    (dict(x_m=100.0), "x_m"),
    (dict(y_m=-12.0), "y_m"),
    (dict(width_px=100000), "width_px"),
    (dict(width_px=640.5), "width_px"),
    (dict(cx_px=float("nan")), "cx_px"),
    (dict(focal_length_px=True), "focal_length_px"),
])
def test_implausible_calibration_is_refused_naming_the_key(kw, key):
    with pytest.raises(ValueError, match=key) as e:
        CameraCalibration(**kw)
    assert "\n" not in str(e.value) and "calibration center" in str(e.value)


def test_plausible_calibration_limits_are_accepted():
    from vcas.geometry import focal_length_range_px

    lo, hi = focal_length_range_px(640)
    assert lo == pytest.approx(320 / math.tan(math.radians(85)))
    assert hi == pytest.approx(320 / math.tan(math.radians(5)))
    for f in (lo * 1.001, hi * 0.999, 554.0):
        fov = CameraCalibration(focal_length_px=f).horizontal_fov_deg
        assert 10 < fov < 170
    for kw in (dict(cx_px=0.0, cy_px=0.0), dict(cx_px=640.0, cy_px=360.0), dict(height_m=0.2),
               dict(height_m=5.0), dict(yaw_deg=-180.0), dict(x_m=-30.0, y_m=5.0)):
        CameraCalibration(**kw)
    # a 4K camera and a tiny tile of it stay valid: scaling keeps the field of view
    big = CameraCalibration(width_px=3840, height_px=2160, focal_length_px=3325.0,
                            cx_px=1920.0, cy_px=1080.0)
    assert big.scaled(64, 36).horizontal_fov_deg == pytest.approx(big.horizontal_fov_deg)


def test_implausible_calibration_in_a_config_file_is_a_config_error(tmp_path):
    from vcas.config import load_app_config
    from vcas.errors import ConfigError

    p = tmp_path / "c.toml"
    p.write_text('[[calibration.cameras]]\nname = "center"\ncx_px = 99999\ncy_px = -5000\n')
    with pytest.raises(ConfigError, match=r"\[calibration\] cameras\[0\]: .*cx_px = 99999") as e:
        load_app_config(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)
