"""The physics of vcas.motion as pure functions, one equation each, units in their names: the
paper's pixel speed and relative acceleration (Eq. 1-3), time to collision from image scale change
and from range kinematics, the required deceleration, and range in metres from one calibrated
camera (flat road, known width) with inverse-variance fusion. The stateful per-track filters that
use them are :class:`vcas.motion.MotionEstimator`; every name here is importable from
``vcas.motion`` as well.

    Eq. 1   d  = sqrt((x[i+1] - x[i])^2 + (y[i+1] - y[i])^2)                 [px]
    Eq. 2   v  = d / ppm * time_const * 3.6                                  [km/h]
            ppm = 20 px/m, time_const = the frame rate [frames/s]
    Eq. 3   a  = (mean(v[10:20]) - mean(v[0:10])) / (20 * beta),  beta = 0.0625
            over a queue of the last 20 speeds of a track.

    TTC from scale   s = size(t) / size(t - dt),  TTC = dt / (s - 1)            [s]
    constant accel   C = dTTC/dt + 1,  TTC_acc = TTC * (1 - sqrt(1 - 2C)) / C     [s]
    kinematic TTC    smallest t > 0 with  r - v_c t - a_c t^2 / 2 = 0             [s]
    required decel   a_req = max(a_c, 0) + v_c^2 / (2 (r - v_c t_delay - margin))  [m/s^2]
    flat road        the box bottom centre's ray meets the road; sigma_r = |dr/dv| * row std
    known width      Z = f * W / w;  sigma_Z / Z = hypot(width std / w, relative width std)
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from vcas.errors import UserError
from vcas.geometry import CameraCalibration, box_bottom_center

__all__ = [
    "InvalidFrameRate",
    "check_frame_rate",
    "fuse_inverse_variance",
    "ground_range_m",
    "paper_relative_acceleration",
    "paper_speed_kmh",
    "pixel_displacement_px",
    "required_decel_mps2",
    "ttc_constant_accel",
    "ttc_from_scale",
    "ttc_kinematic_s",
    "width_range_m",
]


class InvalidFrameRate(UserError, ValueError):
    """A frame rate of 0, negative or not finite. A ValueError for callers of the pure functions,
    a UserError so that the CLI prints it as one line (it comes from a config or an argument)."""


def check_frame_rate(fps: float, what: str = "frame rate") -> float:
    """Return ``fps`` as float, or raise :class:`InvalidFrameRate` naming the bad value."""
    try:
        value = float(fps)
    except (TypeError, ValueError):
        raise InvalidFrameRate(f"{what} must be a number of frames per second, got {fps!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise InvalidFrameRate(f"{what} must be a finite number of frames per second > 0, got {fps!r}"
                               " (speeds and times are undefined without it)")
    return value


# -- the paper, Eq. 1-3 ------------------------------------------------------------------------
def pixel_displacement_px(x0, y0, x1, y1):
    """Eq. 1: Euclidean displacement d [px] of a box centre from (x0, y0) in frame i to (x1, y1)
    in frame i+1. Scalars give a float, arrays an array."""
    d = np.hypot(np.subtract(x1, x0, dtype=float), np.subtract(y1, y0, dtype=float))
    return float(d) if np.ndim(d) == 0 else d


def paper_speed_kmh(d_px, ppm: float = 20.0, *, time_const_fps: float):
    """Eq. 2: v [km/h] = d [px/frame] / ppm [px/m] * time_const [frame/s] * 3.6 [(km/h)/(m/s)].

    ``ppm`` is the paper's fixed 20 pixels per metre, ``time_const_fps`` the frame rate. A frame
    rate <= 0 raises :class:`InvalidFrameRate` (a ValueError): no speed without it.
    """
    fps = check_frame_rate(time_const_fps, "time_const_fps")
    if not (math.isfinite(ppm) and ppm > 0):
        raise ValueError(f"ppm must be a finite number of pixels per metre > 0, got {ppm!r}")
    v = np.asarray(d_px, dtype=float) / ppm * fps * 3.6
    return float(v) if v.ndim == 0 else v


def paper_relative_acceleration(speeds_queue: Sequence[float], beta: float = 0.0625,
                                queue_len: int = 20) -> float | None:
    """Eq. 3: a = (mean(final half) - mean(initial half)) / (20 * beta) over the last
    ``queue_len`` (20) Eq. 2 speeds [km/h] of one track, oldest first, split 10 / 10.

    Unit, exactly: the numerator is a speed difference in km/h and 20 * beta = 1.25 is a pure
    number in the paper, so ``a`` is in km/h (0.8 x the change of the mean pixel speed between
    the two halves). The paper calls it an acceleration; read 20 * beta as 1.25 s it is km/h per
    second. The two half-means are ``queue_len / 2`` frames apart, so the physical rate of change
    would be ``delta_mean / (queue_len / 2 / fps)``; that is not what the paper computes and not
    what this returns. Returns None until the queue is full or when it holds a non-finite value.
    """
    if queue_len < 2 or queue_len % 2:
        raise ValueError(f"queue_len must be an even number >= 2, got {queue_len}")
    if not (math.isfinite(beta) and beta > 0):
        raise ValueError(f"beta must be > 0, got {beta!r}")
    q = np.asarray(speeds_queue, dtype=float).reshape(-1)
    if len(q) < queue_len:
        return None
    q = q[-queue_len:]
    if not np.isfinite(q).all():
        return None
    half = queue_len // 2
    return float((q[half:].mean() - q[:half].mean()) / (20.0 * beta))


# -- time to collision ---------------------------------------------------------------------------
def ttc_from_scale(s: float, dt_s: float) -> float | None:
    """TTC [s] = dt / (s - 1) from the size ratio ``s = size(t) / size(t - dt)`` of an object's
    image over ``dt_s`` seconds (Mobileye). Exact for a constant closing speed. None when the
    object is not closing (s <= 1) or ``s`` is not finite. ``dt_s`` must be > 0."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be a finite time > 0 s, got {dt_s!r}")
    if not math.isfinite(s) or s <= 1.0:
        return None
    return dt_s / (s - 1.0)


def ttc_constant_accel(ttc_s: float, dttc_dt: float) -> float | None:
    """Constant-acceleration TTC [s] from the constant-velocity TTC and its time derivative:
    C = dTTC/dt + 1, TTC_acc = TTC * (1 - sqrt(1 - 2C)) / C.

    C = r * A / V^2 (relative acceleration A, velocity V < 0 when closing). C -> 0 (constant
    speed) gives TTC_acc -> TTC (series 1 + C/2 used for |C| < 1e-6). 1 - 2C < 0 means the
    closing speed reaches zero before contact: no collision, None. None also for a TTC that is
    None, negative or not finite."""
    if ttc_s is None or not math.isfinite(ttc_s) or ttc_s < 0 or not math.isfinite(dttc_dt):
        return None
    c = dttc_dt + 1.0
    disc = 1.0 - 2.0 * c
    if disc < 0:
        return None
    if abs(c) < 1e-6:
        return ttc_s * (1.0 + c / 2.0)
    return ttc_s * (1.0 - math.sqrt(disc)) / c


_SCALARS = (int, float)


def ttc_kinematic_s(range_m, closing_speed_mps, closing_accel_mps2=0.0):
    """Smallest t > 0 [s] with r - v_c t - a_c t^2 / 2 = 0 (range r >= 0 m, closing speed v_c m/s
    positive when approaching, closing acceleration a_c m/s^2 positive when v_c grows), written as
    t = 2r / (v_c + sqrt(v_c^2 + 2 a_c r)) so that a_c = 0 gives r / v_c without a special case.
    NaN where no contact is predicted. Vectorised; scalars give a float (NaN = no contact)."""
    if type(range_m) in _SCALARS and type(closing_speed_mps) in _SCALARS \
            and type(closing_accel_mps2) in _SCALARS:
        # scalar path (the risk scorer, once per candidate and frame): plain math, no numpy
        r, v, a = max(float(range_m), 0.0), float(closing_speed_mps), float(closing_accel_mps2)
        disc = v * v + 2.0 * a * r
        if not (math.isfinite(disc) and disc >= 0):
            return math.nan
        den = v + math.sqrt(disc)
        t = 2.0 * r / den if den > 0 else math.nan
        return t if math.isfinite(t) and t >= 0 else math.nan
    r = np.maximum(np.asarray(range_m, dtype=float), 0.0)
    v = np.asarray(closing_speed_mps, dtype=float)
    a = np.asarray(closing_accel_mps2, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = v * v + 2.0 * a * r
        den = v + np.sqrt(np.where(disc >= 0, disc, np.nan))
        t = np.where((disc >= 0) & (den > 0), 2.0 * r / den, np.nan)
    t = np.where(np.isfinite(t) & (t >= 0), t, np.nan)
    return float(t) if t.ndim == 0 else t


def required_decel_mps2(range_m, closing_speed_mps, closing_accel_mps2=0.0, delay_s=0.0,
                        margin_m=0.0):
    """Deceleration [m/s^2] the ego needs to bring the closing speed to zero before the gap is
    gone: a_req = max(a_c, 0) + v_c^2 / (2 d_eff), d_eff = r - v_c * delay_s - margin_m (at least
    0.1 m). 0 when not closing and a_c <= 0. The relative model is conservative for a braking lead:
    it assumes the lead keeps decelerating, not that it stops. Vectorised."""
    if type(range_m) in _SCALARS and type(closing_speed_mps) in _SCALARS \
            and type(closing_accel_mps2) in _SCALARS:
        v = max(float(closing_speed_mps), 0.0)
        d_eff = max(float(range_m) - v * delay_s - margin_m, 0.1)
        return max(float(closing_accel_mps2), 0.0) + v * v / (2.0 * d_eff)
    r = np.asarray(range_m, dtype=float)
    v = np.maximum(np.asarray(closing_speed_mps, dtype=float), 0.0)
    a = np.maximum(np.asarray(closing_accel_mps2, dtype=float), 0.0)
    d_eff = np.maximum(r - v * delay_s - margin_m, 0.1)
    out = a + v * v / (2.0 * d_eff)
    return float(out) if out.ndim == 0 else out


# -- range cues ----------------------------------------------------------------------------------
def ground_range_m(cam: CameraCalibration, xyxy_tile: np.ndarray, row_std_px: float = 1.0):
    """Flat-road range of boxes in one camera's tile pixels.

    Returns (x_m, y_m, sigma_x_m), each (N,): the vehicle-frame road point under the box bottom
    centre (x forward from the front bumper, y left) and the range standard deviation for a
    bottom-row error of ``row_std_px`` pixels (|dx/dv| by a central difference; NaN where the
    bottom lies on or within half a row of the horizon)."""
    b = np.asarray(xyxy_tile, dtype=float).reshape(-1, 4)
    bc = box_bottom_center(b)
    p0 = cam.ground_points(bc)
    # |dx/dv| by a central difference over one row
    up = cam.ground_points(bc - np.array([0.0, 0.5]))
    down = cam.ground_points(bc + np.array([0.0, 0.5]))
    sigma = np.abs(up[:, 0] - down[:, 0]) * row_std_px
    return p0[:, 0], p0[:, 1], sigma


def width_range_m(cam: CameraCalibration, xyxy_tile: np.ndarray, width_m: np.ndarray,
                  width_std_px: float = 1.0, width_rel_std: float = 0.1):
    """Range of boxes from a known object width W [m]: camera depth Z = f * W / w_px, the point on
    the bottom-centre ray at that depth. Returns (x_m, y_m, sigma_x_m), each (N,), NaN where the
    width is unknown (NaN) or the box is degenerate. sigma_Z / Z = hypot(width_std_px / w,
    width_rel_std), the second term the spread of real widths around W."""
    b = np.asarray(xyxy_tile, dtype=float).reshape(-1, 4)
    w_px = b[:, 2] - b[:, 0]
    W = np.asarray(width_m, dtype=float).reshape(-1)
    ok = w_px > 0.5
    w_safe = np.where(ok, w_px, 1.0)  # no division by zero, so no numpy error state needed
    z = np.where(ok, cam.focal_length_px * W / w_safe, np.nan)
    rel = np.hypot(width_std_px / w_safe, width_rel_std)
    p = cam.points_at_depth(box_bottom_center(b), z)
    return p[:, 0], p[:, 1], np.abs(z * rel)


def fuse_inverse_variance(values: Sequence[np.ndarray], sigmas: Sequence[np.ndarray]):
    """Inverse-variance fusion of aligned estimates, ignoring NaN ones. Returns (value, sigma),
    NaN where no estimate is finite."""
    vals = np.stack([np.asarray(v, dtype=float) for v in values])
    sig = np.stack([np.asarray(s, dtype=float) for s in sigmas])
    ok = np.isfinite(vals) & np.isfinite(sig) & (sig > 0)
    w = np.where(ok, 1.0 / np.where(ok, sig, 1.0) ** 2, 0.0)
    wsum = w.sum(axis=0)
    has = wsum > 0
    ws = np.where(has, wsum, 1.0)
    val = np.where(has, (w * np.where(ok, vals, 0.0)).sum(axis=0) / ws, np.nan)
    sigma = np.where(has, 1.0 / np.sqrt(ws), np.nan)
    return val, sigma
