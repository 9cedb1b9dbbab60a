"""Motion of tracked objects: the paper's pixel speed and relative acceleration (Eq. 1-3), time to
collision from image scale change, and range / closing speed in metres from the calibrated camera.

Where this sits: ``Tracks`` (vcas.track) -> **motion** -> brake light -> risk (vcas.risk). The pure
functions are the physics, one equation each, with units in their names (in vcas.motion_physics,
importable from here); the stateful :class:`MotionEstimator` keeps one small filter per track and
is vectorised over all tracks of a frame (one numpy call per step, not one per object).

Symbols (the paper's where it has them):

    Eq. 1   d  = sqrt((x[i+1] - x[i])^2 + (y[i+1] - y[i])^2)                 [px]
    Eq. 2   v  = d / ppm * time_const * 3.6                                  [km/h]
            ppm = 20 px/m, time_const = the frame rate [frames/s]
    Eq. 3   a  = (mean(v[10:20]) - mean(v[0:10])) / (20 * beta),  beta = 0.0625
            over a queue of the last 20 speeds of a track.

    TTC from scale   s = size(t) / size(t - dt),  TTC = dt / (s - 1)            [s]
    constant accel   C = dTTC/dt + 1,  TTC_acc = TTC * (1 - sqrt(1 - 2C)) / C     [s]
    kinematic TTC    smallest t > 0 with  r - v_c t - a_c t^2 / 2 = 0             [s]
    required decel   a_req = max(a_c, 0) + v_c^2 / (2 (r - v_c t_delay - margin))  [m/s^2]

Range, beyond the paper (which rests on one pixels-per-metre number): two cues per box, fused by
inverse variance, then smoothed per track by a constant-acceleration Kalman filter on range:

* flat road: the box bottom centre's ray meets the road (``CameraCalibration.ground_points``);
  sigma_r = |dr/dv| * ground_row_std_px (worse with range squared);
* known width: camera depth Z = f * W / w for the class width W (car 1.8 m); sigma_r / r =
  hypot(box_width_std_px / w, object_width_rel_std) (worse with range, linearly).

The scale cue needs no calibration at all: eta = size_0 / size is proportional to range, so a
constant-velocity filter on eta gives the rate rho_s = -eta_dot / eta = 1 / TTC (the filtered
form of dt / (s - 1)). There are two, on the box width and on its height, each fed only while
that dimension is not cut by the tile edge. The range filter gives rho_r = v_c / r. The rates
are fused by inverse variance; TTC = 1 / rho when rho > min_closing_rate_per_s (closing), else
None. The filters measure the detection box a track matched, not the tracker's Kalman box.

Measured noise (``MotionEstimates.noise_scale``): per filter, lambda = mean(d2^2) / (6 R_model)
over noise_window_s (exponential mean), d2 = z_k - 2 z_k-1 + z_k-2 the second difference of
three measurements (range, or eta) in consecutive frames, R_model the variance the filter
assumes for them: 1 when the boxes are as noisy as modelled, ~ (jitter / modelled jitter)^2 when
noisier. White noise gives E[d2^2] = 6 R; a target's motion adds only a dt^2 (7 mm at 6 m/s^2,
30 fps), so a lead that brakes does not read as noise (the innovations would). Clipped to
[noise_scale_min, noise_scale_max]; a track reports the largest of its three filters. It
changes no filter (gain and stds stay the model's); vcas.risk asks its decisions to persist
longer and its warning's evidence to be stronger by it.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vcas.geometry import RigCalibration
from vcas.motion_filters import BatchKalman
from vcas.motion_physics import (InvalidFrameRate, check_frame_rate, fuse_inverse_variance,
                                 ground_range_m, paper_relative_acceleration, paper_speed_kmh,
                                 pixel_displacement_px, required_decel_mps2, ttc_constant_accel,
                                 ttc_from_scale, ttc_kinematic_s, width_range_m)

__all__ = [
    "InvalidFrameRate",
    "MotionConfig",
    "MotionEstimates",
    "MotionEstimator",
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


# -- configuration -------------------------------------------------------------------------------
def _default_widths() -> dict[str, float]:
    # Typical rear widths; the width cue is skipped for classes not listed here.
    return {"car": 1.8, "vehicle": 1.8, "van": 1.9, "suv": 1.9, "truck": 2.5, "bus": 2.55,
            "motorcycle": 0.8, "motorbike": 0.8, "bicycle": 0.6, "person": 0.5, "pedestrian": 0.5}


@dataclass(frozen=True, slots=True)
class MotionConfig:
    """Numbers of the motion stage ([motion] in the config file)."""

    paper_ppm_px_per_m: float = 20.0  # Eq. 2 pixels per metre
    paper_queue_len: int = 20  # Eq. 3 speed queue length, split in two halves
    paper_beta: float = 0.0625  # Eq. 3 beta
    object_widths_m: dict[str, float] = field(default_factory=_default_widths)
    object_width_rel_std: float = 0.10  # spread of real widths around the class width
    box_width_std_px: float = 1.5  # detector jitter of a box width
    ground_row_std_px: float = 1.5  # box-bottom jitter + road pitch / camera pitch error, as rows
    edge_margin_px: float = 2.0  # a box this close to a tile edge is cut off: that cue is skipped
    # ... or this fraction of its own size (height for top / bottom, width for the sides): a
    # real detector's box of a car cut by the frame ends short of the edge (YOLOX on the camera
    # bench, 1280x720: 5-13 px above the bottom row, 1-3 % of the box height), and a ground
    # cue read from that bottom freezes the range at the edge's range (about 4.1 m)
    edge_margin_rel: float = 0.04
    max_range_m: float = 150.0  # range estimates beyond this are dropped
    min_box_height_px: float = 6.0  # smaller boxes get no range / TTC
    range_jerk_psd_m2ps5: float = 20.0  # range filter: white-jerk spectral density [m^2/s^5]
    range_init_speed_std_mps: float = 15.0  # range filter: initial closing-speed std
    range_init_accel_std_mps2: float = 3.0  # range filter: initial closing-acceleration std
    scale_accel_psd_per_s3: float = 0.02  # scale filter: relative white-acceleration PSD [1/s^3]
    scale_init_rate_std_per_s: float = 1.0  # scale filter: initial eta_dot std (rho = 1/TTC)
    min_updates: int = 6  # measurements before a track reports TTC / closing speed
    min_closing_rate_per_s: float = 0.02  # fused 1/TTC below this is "not closing" (TTC > 50 s)
    max_coast_s: float = 0.3  # no rates / TTC for a track not measured for longer than this
    # measured noise of each filter: lambda = mean(d2^2) / (6 R_model), d2 the second difference
    # of three measurements in consecutive frames, exponentially averaged over this time
    noise_window_s: float = 1.0
    noise_scale_min: float = 1.0  # lambda is clipped to [min, max]: never below the model
    noise_scale_max: float = 25.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "object_widths_m":
                if not isinstance(v, dict) or not all(
                        isinstance(k, str) and isinstance(w, (int, float)) and not isinstance(w, bool)
                        and math.isfinite(w) and w > 0 for k, w in v.items()):
                    raise ValueError("object_widths_m must map class names to widths > 0 m")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
        if self.paper_ppm_px_per_m <= 0 or self.paper_beta <= 0:
            raise ValueError("paper_ppm_px_per_m and paper_beta must be > 0")
        if self.paper_queue_len < 2 or self.paper_queue_len % 2:
            raise ValueError(f"paper_queue_len must be an even number >= 2, got {self.paper_queue_len}")
        for k in ("object_width_rel_std", "box_width_std_px", "ground_row_std_px", "max_range_m",
                  "range_jerk_psd_m2ps5", "range_init_speed_std_mps", "range_init_accel_std_mps2",
                  "scale_accel_psd_per_s3", "scale_init_rate_std_per_s", "max_coast_s",
                  "noise_window_s", "noise_scale_min"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if self.min_updates < 2:
            raise ValueError(f"min_updates must be >= 2, got {self.min_updates}")
        if self.edge_margin_px < 0 or not 0 <= self.edge_margin_rel < 0.5:
            raise ValueError(f"need edge_margin_px >= 0 and 0 <= edge_margin_rel < 0.5, got "
                             f"{self.edge_margin_px}, {self.edge_margin_rel}")
        if self.noise_scale_max < self.noise_scale_min:
            raise ValueError("need noise_scale_min <= noise_scale_max")


@dataclass(frozen=True, slots=True)
class MotionEstimates:
    """Per-track motion of one frame, aligned with the ``track_ids`` passed in. NaN = unknown."""

    track_ids: np.ndarray  # (N,) int64
    speed_kmh: np.ndarray  # Eq. 2 (latest sample)
    rel_accel: np.ndarray  # Eq. 3 (km/h, see paper_relative_acceleration); NaN until queue full
    range_m: np.ndarray  # filtered longitudinal range, front bumper to the object's rear
    range_std_m: np.ndarray
    lateral_m: np.ndarray  # object's bottom centre, + left
    closing_speed_mps: np.ndarray  # -d(range)/dt, + approaching
    closing_accel_mps2: np.ndarray  # d(closing speed)/dt
    closing_accel_std_mps2: np.ndarray
    rate_per_s: np.ndarray  # fused 1/TTC (constant velocity), + closing
    rate_std_per_s: np.ndarray
    ttc_s: np.ndarray  # 1 / rate where closing, else NaN
    ttc_scale_s: np.ndarray  # scale-change cue alone
    ttc_range_s: np.ndarray  # range cue alone
    # lambda: the measured / modelled noise of the track's boxes, the largest of its range and
    # two scale filters (second differences, clipped); the stds above stay the model's.
    # None: 1 for every track
    noise_scale: np.ndarray | None = None

    def __post_init__(self) -> None:
        # frozen includes the arrays (as vcas.types): read-only copies, never the caller's
        n = None
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None:  # noise_scale left out
                v = np.ones(0 if n is None else n)
            arr = np.array(v, dtype=np.int64 if f.name == "track_ids"
                           else np.float64, copy=True).reshape(-1)
            if n is None:
                n = len(arr)
            elif len(arr) != n:
                raise ValueError(f"{f.name} has {len(arr)} entries for {n} tracks")
            arr.flags.writeable = False
            object.__setattr__(self, f.name, arr)

    @classmethod
    def _of_own_arrays(cls, *arrays: np.ndarray) -> "MotionEstimates":
        """The estimator's constructor: ``arrays`` (every field, in order) were made for this
        result and are referenced nowhere else (1-D, float64, track_ids int64, one length), so
        they are made read-only in place instead of copied."""
        obj = object.__new__(cls)
        for name, arr in zip(_ESTIMATE_FIELDS, arrays):
            arr.flags.writeable = False
            object.__setattr__(obj, name, arr)
        return obj

    def __len__(self) -> int:
        return len(self.track_ids)


_ESTIMATE_FIELDS = tuple(f.name for f in dataclasses.fields(MotionEstimates))


def _nan(n: int) -> np.ndarray:
    return np.full(n, np.nan)


def _rows(mask: np.ndarray):
    """The rows where ``mask`` holds: a slice when that is all of them (in-place views)."""
    return slice(0, len(mask)) if mask.all() else np.flatnonzero(mask)


#: per-track state arrays: name, fill of a fresh row, trailing shape, dtype
_STATE = (("_n_range", 0, (), np.int64), ("_n_scale", 0, (2,), np.int64),
          ("_size0", np.nan, (2,), float), ("_lateral", np.nan, (), float),
          ("_t_meas", -np.inf, (), float), ("_t_meas_r", -np.inf, (), float),
          ("_last_c", np.nan, (2,), float), ("_last_frame", -1, (), np.int64),
          ("_speed_last", np.nan, (), float), ("_speeds", np.nan, ("q",), float),
          ("_n_speeds", 0, (), np.int64),
          ("_lam_r", 1.0, (), float),  # range filter: measured / modelled noise (lambda)
          # the last two range measurements and their frames (second differences, lambda)
          ("_z_hist", np.nan, (2,), float), ("_f_hist", -9, (2,), np.int64),
          # the same for the two scale filters of a track (eta of the width, of the height)
          ("_lam_s", 1.0, (2,), float), ("_eta_hist", np.nan, (2, 2), float),
          ("_f_hist_s", -9, (2, 2), np.int64))


class MotionEstimator:
    """Per-track motion state (vectorised over tracks). Call :meth:`update` once per frame with the
    tracks of that frame; tracks that are not passed any more are forgotten.

    ``fps_hz`` is the paper's time_const (Eq. 2); filters use the real timestamps.

    State row i belongs to the i-th track id of the last update (the rows are kept in the order
    the ids come in, so that a frame with the same tracks as the last one, the common case, works
    on whole-array views); the two scale filters of row i are rows 2 i (width) and 2 i + 1
    (height) of their batch.
    """

    def __init__(self, rig: RigCalibration, fps_hz: float, config: MotionConfig = MotionConfig()):
        self.rig = rig
        self.fps_hz = check_frame_rate(fps_hz, "fps_hz")
        self.config = config
        self._ids = np.zeros(0, np.int64)  # track id of each row in use
        self._ids_key = self._ids.tobytes()
        self._cap = 0
        self._range = BatchKalman(3)
        # the two scale filters (eta of the box width, of its height) share one batch:
        # filter row 2 r + j is track row r, dimension j (0 width, 1 height)
        self._scale = BatchKalman(2)
        self._alloc(16)
        self._t_last: float | None = None
        self._params: dict = {}
        self._width_cache: dict[str, float] = {}

    # -- row bookkeeping -------------------------------------------------------------------
    @property
    def _row(self) -> dict[int, int]:
        """Track id -> state row."""
        return {tid: r for r, tid in enumerate(self._ids.tolist())}

    def _alloc(self, cap: int) -> None:
        old = self._cap
        if cap <= old:
            return
        for name, fill, tail, dtype in _STATE:
            tail = tuple(self.config.paper_queue_len if t == "q" else t for t in tail)
            new = np.full((cap, *tail), fill, dtype=dtype)
            if old:
                new[:old] = getattr(self, name)
            setattr(self, name, new)
        self._range.resize(cap)
        self._scale.resize(2 * cap)
        self._cap = cap

    def _reorder(self, src: np.ndarray) -> None:
        """Row i becomes the old row ``src[i]``; ``src[i] < 0``: a new track, its row reset. Rows
        from ``len(src)`` on are free."""
        n = len(src)
        if n > self._cap:
            self._alloc(max(n, 2 * self._cap))
        new = src < 0
        k = n - int(new.sum())
        if not (src[:k] == np.arange(k)).all():  # not just tracks appended: move the kept rows
            take = np.where(new, 0, src)  # any row for a new track: it is reset below
            for name, _, _, _ in _STATE:
                a = getattr(self, name)
                a[:n] = a[take]
            take2 = (2 * take[:, None] + _J2).ravel()
            for kf, t in ((self._range, take), (self._scale, take2)):
                kf.x[:len(t)] = kf.x[t]
                kf.P[:len(t)] = kf.P[t]
        rows = np.flatnonzero(new)
        if len(rows):
            for name, fill, _, _ in _STATE:
                getattr(self, name)[rows] = fill
            rows2 = (2 * rows[:, None] + _J2).ravel()
            for kf, r in ((self._range, rows), (self._scale, rows2)):
                kf.x[r] = 0.0
                kf.P[r] = np.eye(kf.dim)

    def _align(self, ids: np.ndarray) -> None:
        """Rows in the order of ``ids``: old tracks keep their state, new ones start afresh,
        the others are forgotten."""
        key = ids.tobytes()
        if key == self._ids_key:
            return
        lst = ids.tolist()
        if len(set(lst)) != len(lst):
            raise ValueError("motion update: track ids must be unique within a frame")
        pos = {tid: r for r, tid in enumerate(self._ids.tolist())}
        self._reorder(np.array([pos.get(tid, -1) for tid in lst], dtype=np.int64))
        self._ids = ids.copy()
        self._ids_key = key

    def forget_except(self, keep_ids) -> None:
        keep = set(int(i) for i in keep_ids)
        old = self._ids.tolist()
        if all(tid in keep for tid in old):
            return
        src = np.array([r for r, tid in enumerate(old) if tid in keep], dtype=np.int64)
        self._reorder(src)
        self._ids = self._ids[src]
        self._ids_key = self._ids.tobytes()

    def reset(self) -> None:
        self.forget_except(())
        self._t_last = None

    def _class_width(self, name) -> float:
        w = float(self.config.object_widths_m.get(str(name).lower(), np.nan))
        self._width_cache[name] = w
        return w

    def _rig_params(self, rig: RigCalibration, tile_sizes_wh) -> dict[str, np.ndarray]:
        """Per-camera parameters as arrays indexed by camera id (cached per rig and tiles)."""
        key = (id(rig), None if tile_sizes_wh is None else tuple(map(tuple, tile_sizes_wh)))
        got = self._params.get(key)
        if got is None:
            cams = rig.cameras
            axes = [c._axes() for c in cams]
            sizes = (list(tile_sizes_wh) if tile_sizes_wh is not None
                     else [(c.width_px, c.height_px) for c in cams])
            # one row per camera: f, cx, cy, right(3), down(3), fwd(3), pos(3), tile w, tile h
            mat = np.array([[c.focal_length_px, c.cx_px, c.cy_px, *a[0], *a[1], *a[2],
                             *c.position_m, float(w), float(h)]
                            for c, a, (w, h) in zip(cams, axes, sizes)])
            got = {"mat": mat, "n": len(cams), "_rig": rig}
            if len(self._params) > 8:
                self._params.clear()
            self._params[key] = got
        return got

    def _second_diff(self, z_hist: np.ndarray, f_hist: np.ndarray, lam: np.ndarray,
                     idx: np.ndarray, z: np.ndarray, var_model: np.ndarray, frame_index: int,
                     dt: float | None) -> None:
        """lambda of the filters ``idx`` (in place) from this frame's measurements ``z``: where
        the last two came in the two frames before, d2 = z - 2 z_-1 + z_-2 (variance 6 R for
        white noise, nearly blind to the motion) and lambda moves toward d2^2 / (6 R_model)
        with the time constant noise_window_s, clipped; then the history moves on."""
        cfg = self.config
        seq = (f_hist[idx, 1] == frame_index - 1) & (f_hist[idx, 0] == frame_index - 2)
        if seq.any():
            i = idx[seq]
            d2 = z[seq] - 2.0 * z_hist[i, 1] + z_hist[i, 0]
            k_a = 1.0 - math.exp(-(dt or 0.0) / cfg.noise_window_s)
            lam[i] = np.clip(lam[i] + k_a * (d2 * d2 / (6.0 * var_model[seq]) - lam[i]),
                             cfg.noise_scale_min, cfg.noise_scale_max)
        z_hist[idx, 0], f_hist[idx, 0] = z_hist[idx, 1], f_hist[idx, 1]
        z_hist[idx, 1], f_hist[idx, 1] = z, frame_index

    # -- per frame -------------------------------------------------------------------------
    def update(self, timestamp_s: float, frame_index: int, track_ids, camera_ids, xyxy_tile,
               measured, class_names, tile_sizes_wh: Sequence[tuple[int, int]] | None = None,
               rig: RigCalibration | None = None) -> MotionEstimates:
        """One frame. ``xyxy_tile`` are boxes in their camera's TILE pixels; ``measured[i]`` says
        whether track i was matched to a detection this frame (coasting tracks only predict).
        ``tile_sizes_wh[c]`` is camera c's tile size (defaults to the calibration's); ``rig``
        overrides the calibration for this frame (the same cameras rescaled to the tiles).
        Track ids must be unique within a frame (ValueError)."""
        cfg = self.config
        rig = self.rig if rig is None else rig
        ids = np.asarray(track_ids, dtype=np.int64).reshape(-1)
        n = len(ids)
        cams = np.asarray(camera_ids, dtype=np.int64).reshape(-1)
        boxes = np.asarray(xyxy_tile, dtype=float).reshape(-1, 4)
        meas = np.asarray(measured, dtype=bool).reshape(-1)
        names = np.asarray(class_names, dtype=object).reshape(-1)
        if not (len(cams) == len(boxes) == len(meas) == len(names) == n):
            raise ValueError("motion update: arrays have different lengths")
        if not math.isfinite(timestamp_s):
            raise ValueError("timestamp_s must be finite")
        dt = None if self._t_last is None else timestamp_s - self._t_last
        if dt is not None and dt <= 0:
            raise ValueError(f"timestamps must increase (got dt = {dt:.6g} s)")
        self._align(ids)  # row i is track i from here on
        self._t_last = timestamp_s
        if n == 0:
            return MotionEstimates(*([ids] + [_nan(0)] * 14))
        n_scale = self._n_scale[:n].reshape(-1)  # (2 n,) view: scale filter row 2 i + j

        # 1. predict every filter that already holds a state
        if dt is not None:
            live = self._n_range[:n] > 0
            if live.any():
                self._range.predict(_rows(live), dt, cfg.range_jerk_psd_m2ps5)
            live = n_scale > 0
            if live.any():
                rows = _rows(live)
                eta = self._scale.x[rows, 0]
                self._scale.predict(rows, dt, (cfg.scale_accel_psd_per_s3 * eta * eta)[:, None, None])

        # 2. measurements of the matched tracks
        h = boxes[:, 3] - boxes[:, 1]
        w = boxes[:, 2] - boxes[:, 0]
        good = meas & (h >= cfg.min_box_height_px) & (w > 0) & np.isfinite(boxes).all(axis=1)
        r_meas = _nan(n)
        r_sig = _nan(n)
        y_meas = _nan(n)
        # a box cut by its tile's edge has lost that dimension: width when a side is cut, height
        # when the top or bottom is (a close car's bottom leaves the image first)
        width_ok = good.copy()
        height_ok = good.copy()
        wc = self._width_cache
        widths = np.array([wc[c] if c in wc else self._class_width(c) for c in names.tolist()],
                          dtype=float)
        P = self._rig_params(rig, tile_sizes_wh)
        good &= (cams >= 0) & (cams < P["n"])
        if good.any():
            # all cameras at once: per-row camera parameters, one vectorised pass
            sel = np.flatnonzero(good)
            b = boxes[sel]
            pm = P["mat"][cams[sel]]
            f, cx, cy = pm[:, 0], pm[:, 1], pm[:, 2]
            right, down, fwd, pos = pm[:, 3:6], pm[:, 6:9], pm[:, 9:12], pm[:, 12:15]
            tw, th = pm[:, 15], pm[:, 16]
            u = (b[:, 0] + b[:, 2]) / 2
            v = b[:, 3]
            a_ = ((u - cx) / f)[:, None]
            b_ = ((v - cy) / f)[:, None]
            ray = fwd + a_ * right + b_ * down  # unit depth along the optical axis
            # flat road: t = -h / ray_z; |dx/dv| analytically (ray' = down / f)
            below = ray[:, 2] < -1e-6  # |ray| >= 1 (unit optical-axis part)
            rz = np.where(below, ray[:, 2], -1.0)
            t = -pos[:, 2] / rz
            # road point (x forward, y left) of the ground cue; x NaN where the cue is void
            gp = np.where(below[:, None], pos[:, :2] + t[:, None] * ray[:, :2], np.nan)
            dxdv = -pos[:, 2] * (down[:, 0] * rz - ray[:, 0] * down[:, 2]) / (rz * rz) / f
            sg = np.abs(dxdv) * cfg.ground_row_std_px
            # the edge margins: absolute, or relative to the box's size in that direction
            mh = np.maximum(cfg.edge_margin_px, cfg.edge_margin_rel * (b[:, 3] - b[:, 1]))
            mw = np.maximum(cfg.edge_margin_px, cfg.edge_margin_rel * (b[:, 2] - b[:, 0]))
            cut_bottom = v >= th - mh
            height_ok[sel] &= ~cut_bottom & (b[:, 1] > mh)
            gp[:, 0] = np.where(cut_bottom | ~(gp[:, 0] > 0), np.nan, gp[:, 0])
            # known width: camera depth Z = f W / w
            wpx = b[:, 2] - b[:, 0]
            z = f * widths[sel] / wpx  # wpx > 0 (good)
            wp = pos[:, :2] + z[:, None] * ray[:, :2]
            sw = np.abs(z) * np.hypot(cfg.box_width_std_px / wpx, cfg.object_width_rel_std)
            cut_side = (b[:, 0] <= mw) | (b[:, 2] >= tw - mw)
            width_ok[sel] &= ~cut_side
            wp[:, 0] = np.where(cut_side | ~(wp[:, 0] > 0), np.nan, wp[:, 0])
            # inverse-variance fusion of the two cues (fuse_inverse_variance, inlined: it runs
            # every frame and the generic form costs several times more), x and y at once
            okg = np.isfinite(gp[:, 0]) & (sg > 0)
            okw = np.isfinite(wp[:, 0]) & (sw > 0)
            wg = np.where(okg, 1.0 / np.where(okg, sg, 1.0) ** 2, 0.0)
            ww = np.where(okw, 1.0 / np.where(okw, sw, 1.0) ** 2, 0.0)
            wsum = wg + ww
            has = (wsum > 0) & (wsum < np.inf)
            inv = np.where(has, 1.0 / np.where(has, wsum, 1.0), np.nan)
            xy = (wg[:, None] * np.where(okg[:, None], gp, 0.0)
                  + ww[:, None] * np.where(okw[:, None], wp, 0.0)) * inv[:, None]
            x = np.where(xy[:, 0] <= cfg.max_range_m, xy[:, 0], np.nan)
            r_meas[sel], r_sig[sel], y_meas[sel] = x, np.sqrt(inv), xy[:, 1]

        # 3. range filter (3-state) update / init
        has_r = np.isfinite(r_meas) & np.isfinite(r_sig)
        n_range = self._n_range[:n]
        new = has_r & (n_range == 0)
        old = has_r & ~new
        if new.any():
            self._range.init(np.flatnonzero(new), r_meas[new], r_sig[new] ** 2,
                             (cfg.range_init_speed_std_mps, cfg.range_init_accel_std_mps2))
        if old.any():
            rows = _rows(old)
            self._range.update(rows, r_meas[rows], r_sig[rows] ** 2)
        if has_r.any():
            # lambda from the second differences of three range measurements in consecutive
            # frames: d2 = z_k - 2 z_k-1 + z_k-2 has variance 6 R (white noise) plus a_c dt^2
            # (7 mm at 6 m/s^2, 30 fps): the noise, blind to the target's manoeuvres
            # (the innovations are not: a lead that brakes would look like noise)
            idx = np.flatnonzero(has_r)
            self._second_diff(self._z_hist[:n], self._f_hist[:n], self._lam_r[:n], idx,
                              r_meas[idx], r_sig[idx] ** 2, frame_index, dt)
        n_range[has_r] += 1
        self._lateral[:n][has_r] = y_meas[has_r]
        self._t_meas_r[:n][has_r] = timestamp_s

        # 4. scale filters on eta = size_0 / size (proportional to range, no calibration needed),
        # one on the box width and one on its height, each fed only while that side is whole
        sizes = np.stack([w, h], axis=1).ravel()  # (2 n,): width, height of each track
        ok = np.stack([width_ok, height_ok], axis=1).ravel() & (sizes > 0)
        if ok.any():
            s0 = self._size0[:n].reshape(-1)  # (2 n,) view
            r_s = _rows(ok)
            size = sizes[r_s]
            first = n_scale[r_s] == 0
            if first.any():  # filters to start: on row indices
                r_s = np.flatnonzero(ok)
                s0[r_s[first]] = size[first]
            eta = s0[r_s] / size
            # relative size error from box jitter: sigma_eta / eta = sigma_size / size
            var_eta = (eta * cfg.box_width_std_px / size) ** 2
            if first.any():
                self._scale.init(r_s[first], eta[first], var_eta[first],
                                 (cfg.scale_init_rate_std_per_s,))
                rest = ~first
                if rest.any():
                    self._scale.update(r_s[rest], eta[rest], var_eta[rest])
            else:
                self._scale.update(r_s, eta, var_eta)
            # the boxes' noise against the model's, as for the range (second differences)
            i_s = np.flatnonzero(ok)
            self._second_diff(self._eta_hist[:n].reshape(-1, 2), self._f_hist_s[:n].reshape(-1, 2),
                              self._lam_s[:n].reshape(-1), i_s, s0[i_s] / sizes[i_s],
                              (s0[i_s] / sizes[i_s] * cfg.box_width_std_px / sizes[i_s]) ** 2,
                              frame_index, dt)
            n_scale[r_s] += 1
        self._t_meas[:n][good] = timestamp_s

        # 5. the paper's speed (Eq. 1, 2) from the track box centre, per frame elapsed
        m_rows = _rows(meas)
        bm = boxes[m_rows]
        cx = (bm[:, 0] + bm[:, 2]) / 2
        cy = (bm[:, 1] + bm[:, 3]) / 2
        last = self._last_c[m_rows]
        has_last = np.isfinite(last).all(axis=1)
        frames = np.maximum(frame_index - self._last_frame[m_rows], 1)
        # Eq. 1 (pixel_displacement_px) per frame elapsed, Eq. 2 (paper_speed_kmh), inlined
        d = np.hypot(cx - last[:, 0], cy - last[:, 1]) / frames
        v = d / cfg.paper_ppm_px_per_m * self.fps_hz * 3.6
        if has_last.any():
            if has_last.all():
                vr, vv = m_rows, v
            else:
                vr, vv = np.flatnonzero(meas)[has_last], v[has_last]
            sp = self._speeds
            sp[vr, :-1] = sp[vr, 1:]  # the queue moves on by one
            sp[vr, -1] = vv
            self._n_speeds[vr] += 1
            self._speed_last[vr] = vv
        self._last_c[m_rows, 0] = cx
        self._last_c[m_rows, 1] = cy
        self._last_frame[m_rows] = frame_index
        return self._estimates(ids)

    def _estimates(self, ids: np.ndarray) -> MotionEstimates:
        cfg = self.config
        n = len(ids)
        q = cfg.paper_queue_len
        half = q // 2
        means = np.add.reduce(self._speeds[:n].reshape(n, 2, half), axis=2) / half
        rel = ((means[:, 1] - means[:, 0]) / (20.0 * cfg.paper_beta)
               * np.where(self._n_speeds[:n] >= q, 1.0, np.nan))

        # NaN masks (multiplying by them is cheaper than np.where per quantity). A track not
        # measured for max_coast_s reports no rates: its filters only extrapolate.
        t_now = self._t_last
        fresh_r = (t_now - self._t_meas_r[:n]) <= cfg.max_coast_s
        n_r = self._n_range[:n]
        m_r = np.where((n_r > 0) & fresh_r, 1.0, np.nan)
        m_rr = np.where((n_r >= cfg.min_updates) & fresh_r, 1.0, np.nan)
        xr = self._range.x[:n]
        dr = np.abs(np.diagonal(self._range.P[:n], axis1=1, axis2=2))  # (n, 3) variances
        # the measured noise is reported (noise_scale), the variances stay the model's: scaled by
        # lambda, a real lead deceleration of 2 m/s^2 at 20 m reads insignificant under 5 % box
        # jitter and the brake came too late (measured); the gain stays the model's too (a
        # filter that smoothed more saw a lead that brakes later)
        lam = self._lam_r[:n]
        sd = np.sqrt(dr[:, 0::2])
        r = xr[:, 0] * m_r
        r_std = sd[:, 0] * m_r
        vc_ac = -xr[:, 1:] * m_rr[:, None]
        vc = vc_ac[:, 0]
        ac_std = sd[:, 1] * m_rr
        rpos = np.maximum(r, 0.5)  # >= 0.5 m or NaN: no division by zero
        # fused rates, rows: range, width scale, height scale
        vals = np.empty((3, n))
        var = np.empty((3, n))
        np.divide(vc, rpos, out=vals[0])
        var[0] = dr[:, 1] / rpos ** 2 + vc * vc * dr[:, 0] / rpos ** 4

        # both scale filters at once: (2, n)
        fresh = (t_now - self._t_meas[:n]) <= cfg.max_coast_s
        m_s = np.where((self._n_scale[:n].T >= cfg.min_updates) & fresh[None, :], 1.0, np.nan)
        xs = self._scale.x[:2 * n].reshape(n, 2, 2).transpose(1, 0, 2)
        ds = np.abs(np.diagonal(self._scale.P[:2 * n], axis1=1, axis2=2)).reshape(n, 2, 2) \
            .transpose(1, 0, 2)
        # the scale filters' lambda says how noisy the boxes are (the persistence it asks of a
        # decision, vcas.risk step 7c); their stds stay the model's: the closing rate's margin
        # rho - sigma (vcas.risk step 3) would otherwise brake late where the boxes are noisy
        lam_s = self._lam_s[:n].T  # (2, n)
        eta = np.maximum(xs[..., 0], 1e-3)
        np.multiply(-xs[..., 1] / eta, m_s, out=vals[1:])
        var[1:] = ds[..., 1] / eta ** 2 + xs[..., 1] ** 2 * ds[..., 0] / eta ** 4

        # inverse-variance fusion (ignoring NaN rates; the variances are finite): the scale
        # cues alone and all three, each sum in the order of a sum over the rows
        okv = np.isfinite(vals) & (var > 0)
        wt = np.where(okv, 1.0 / np.where(okv, var, 1.0), 0.0)
        wv = wt * np.where(okv, vals, 0.0)
        wsum = np.empty((2, n))  # all three, scale alone
        num = np.empty((2, n))
        np.add(wt[0] + wt[1], wt[2], out=wsum[0])
        np.add(wt[1], wt[2], out=wsum[1])
        np.add(wv[0] + wv[1], wv[2], out=num[0])
        np.add(wv[1], wv[2], out=num[1])
        pos_w = wsum > 0
        inv = np.where(pos_w, 1.0 / np.where(pos_w, wsum, 1.0), np.nan)
        rates = np.empty((3, n))  # fused, scale alone, range alone
        np.multiply(num, inv, out=rates[:2])
        rates[2] = vals[0]
        closing = rates > cfg.min_closing_rate_per_s
        ttc = np.where(closing, 1.0 / np.where(closing, rates, 1.0), np.nan)
        return MotionEstimates._of_own_arrays(
            ids.copy(), self._speed_last[:n].copy(), rel, r, r_std, self._lateral[:n].copy(),
            vc_ac[:, 0].copy(), vc_ac[:, 1].copy(), ac_std, rates[0], np.sqrt(inv[0]),
            ttc[0], ttc[1], ttc[2], np.maximum(lam, np.max(lam_s, axis=0)))


_J2 = np.arange(2)
