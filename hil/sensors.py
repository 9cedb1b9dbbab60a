"""Sensor models: the world's ground truth -> ``Detections`` in stitched-frame pixels.

Where this sits: between :mod:`hil.world` and the real perception back end
(:class:`vcas.backend.PerceptionBackend`). The ``objects`` sensor projects the target's 3D box
through the same calibrated three-camera rig that perception uses (:func:`vcas.geometry.default_rig`)
into every camera tile, and returns one detection per tile that sees it, in stitched
coordinates (tile i at x offset i * W, ``camera_id`` = i), exactly as a detector on the stitched
frame would.

Projection of a box (8 corners, vehicle frame) into one camera:

    1. corners -> camera frame (X right, Y down, Z forward);
    2. clip the box against the near plane Z >= near_m: keep corners in front, add the points
       where the 12 edges cross the plane (the clipped box is convex, so the bounding box of
       these points is the bounding box of its image);
    3. pinhole: u = cx + f X / Z, v = cy + f Y / Z; bounding box; clip to the tile;
    4. keep it when at least ``min_box_px`` wide and high and nearer than ``max_range_m``.

Detector imperfections, all configurable (``SensorConfig``) and seeded for reproducibility:
box-edge noise sigma = noise_px + noise_rel_pct/100 * box size, random dropouts of a detection
(``dropout_pct``; at night, ``night=True`` from ``Scenario.night``, the relative noise grows by
``night_noise_rel_pct`` and the dropouts by ``night_dropout_pct``), and a latency: a frame
captured at t is delivered to perception at t + latency_s carrying ``timestamp_s = t`` (the
capture time, as a real camera pipeline does).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from hil.world import TARGET_BODY, Body, EgoState, TargetState
from vcas.geometry import CameraCalibration, RigCalibration, default_rig
from vcas.types import Detections

__all__ = [
    "BOX_EDGES",
    "LatencyLine",
    "ObjectsSensor",
    "SensorConfig",
    "Truth",
    "box_corners",
    "camera_axes",
    "project_box",
    "truth_boxes",
]


@dataclass(frozen=True, slots=True)
class SensorConfig:
    """Camera and detector model. Units in the names."""

    fps_hz: float = 30.0
    latency_s: float = 0.05  # capture -> detections available (Orin Nano pipeline order)
    noise_px: float = 0.5  # constant part of the box-edge noise (1 sigma)
    noise_rel_pct: float = 0.5  # part proportional to the box size (1 sigma)
    dropout_pct: float = 2.0  # chance that a visible target is missed in a frame
    score: float = 0.9
    min_box_px: float = 6.0
    max_range_m: float = 150.0
    near_m: float = 0.3
    tile_width_px: int = 640
    tile_height_px: int = 360
    class_name: str = "car"
    class_id: int = 2  # COCO "car"
    # the detector also classifies the target's rear lamps, as the paper's fine-tuned RT-DETR
    # does: one brake_on / brake_off box (over the target's box) per detected target, reported
    # in lamp_box_recall_pct of the frames with score lamp_box_score (off: no lamp boxes)
    lamp_boxes: bool = False
    lamp_box_recall_pct: float = 90.0
    lamp_box_score: float = 0.8
    # at night (Scenario.night) the car's body is dark and its edges are guessed from the lamps
    # and what the low beams light: the box noise and the dropouts grow by these (a model
    # assumption, not a measurement: no night detector data exist here)
    night_noise_rel_pct: float = 1.5
    night_dropout_pct: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1.0 <= self.fps_hz <= 240.0:
            raise ValueError("fps_hz must lie in 1..240")
        for k in ("latency_s", "noise_px", "noise_rel_pct", "min_box_px", "near_m",
                  "night_noise_rel_pct"):
            if not (math.isfinite(getattr(self, k)) and getattr(self, k) >= 0):
                raise ValueError(f"{k} must be finite and >= 0")
        if not 0 <= self.dropout_pct <= 100:
            raise ValueError("dropout_pct must lie in 0..100")
        if not 0 <= self.night_dropout_pct <= 100:
            raise ValueError("night_dropout_pct must lie in 0..100")
        if not 0 < self.score <= 1:
            raise ValueError("score must lie in (0, 1]")
        if not 0 <= self.lamp_box_recall_pct <= 100:
            raise ValueError("lamp_box_recall_pct must lie in 0..100")
        if not 0.5 < self.lamp_box_score <= 1:
            raise ValueError("lamp_box_score must lie in (0.5, 1]")
        if self.tile_width_px <= 0 or self.tile_height_px <= 0:
            raise ValueError("tile size must be positive")


# The 12 edges of a box whose corners are indexed by bits (x, y, z) -> 4x + 2y + z.
BOX_EDGES = np.array([(i, i | b) for i in range(8) for b in (1, 2, 4) if not i & b], dtype=int)


def box_corners(x_rear_m: float, y_center_m: float, body: Body) -> np.ndarray:
    """(8, 3) corners of a vehicle box in the vehicle frame (rear bumper at ``x_rear_m``)."""
    xs = (x_rear_m, x_rear_m + body.length_m)
    ys = (y_center_m - body.width_m / 2, y_center_m + body.width_m / 2)
    zs = (0.0, body.height_m)
    return np.array([(xs[i >> 2 & 1], ys[i >> 1 & 1], zs[i & 1]) for i in range(8)], dtype=float)


def camera_axes(cam: CameraCalibration) -> tuple[np.ndarray, np.ndarray]:
    """(rotation rows right/down/forward, position) of a camera: the calibration's own axes."""
    right, down, fwd = cam._axes()
    return np.stack([right, down, fwd]), cam.position_m


def project_box(cam: CameraCalibration, corners_m: np.ndarray, near_m: float = 0.3,
                axes: tuple[np.ndarray, np.ndarray] | None = None,
                ) -> tuple[float, float, float, float] | None:
    """Bounding box (tile pixels, unclipped) of a box's image, or None if it is behind the camera.

    ``axes`` (from :func:`camera_axes`) saves recomputing the rotation for every frame."""
    if axes is None:
        pc = cam.to_camera(corners_m)
    else:
        rot, pos = axes
        pc = (corners_m - pos) @ rot.T
    z = pc[:, 2]
    front = z >= near_m
    if not front.any():
        return None
    pts = [pc[front]]
    if not front.all():
        a, b = pc[BOX_EDGES[:, 0]], pc[BOX_EDGES[:, 1]]
        za, zb = a[:, 2], b[:, 2]
        cross = (za >= near_m) != (zb >= near_m)
        if cross.any():
            a, b, za, zb = a[cross], b[cross], za[cross], zb[cross]
            s = (near_m - za) / (zb - za)
            pts.append(a + (b - a) * s[:, None])
    p = np.concatenate(pts)
    u = cam.cx_px + cam.focal_length_px * p[:, 0] / p[:, 2]
    v = cam.cy_px + cam.focal_length_px * p[:, 1] / p[:, 2]
    return float(u.min()), float(v.min()), float(u.max()), float(v.max())


@dataclass(frozen=True, slots=True)
class Truth:
    """The exact image box of the target in one tile (tile pixels) at capture time."""

    camera_id: int
    xyxy: tuple[float, float, float, float]
    range_m: float
    brake_lamps: bool


def truth_boxes(rig: RigCalibration, ego: EgoState, tgt: TargetState, cfg: SensorConfig,
                body: Body = TARGET_BODY, axes=None) -> list[Truth]:
    """Where the target is visible: one exact, tile-clipped box per camera that sees it."""
    x_rel = tgt.x_m - ego.x_m
    rng = math.hypot(max(x_rel, 0.0), tgt.y_m)
    if x_rel > cfg.max_range_m:
        return []
    corners = box_corners(x_rel, tgt.y_m, body)
    out = []
    w, h = cfg.tile_width_px, cfg.tile_height_px
    for i, cam in enumerate(rig.cameras):
        box = project_box(cam, corners, cfg.near_m, axes[i] if axes is not None else None)
        if box is None:
            continue
        x1, y1 = max(box[0], 0.0), max(box[1], 0.0)
        x2, y2 = min(box[2], float(w)), min(box[3], float(h))
        if x2 - x1 < cfg.min_box_px or y2 - y1 < cfg.min_box_px:
            continue
        out.append(Truth(i, (x1, y1, x2, y2), rng, tgt.brake_lamps))
    return out


class ObjectsSensor:
    """Ground truth -> noisy Detections in stitched-frame pixels.

    ``capture(ego, target, t_s)`` samples the world; ``detections(truths, t_s, frame_index)``
    applies the detector model. Blank (not ok) tiles yield no detections.
    """

    def __init__(self, config: SensorConfig = SensorConfig(), rig: RigCalibration | None = None,
                 body: Body = TARGET_BODY, night: bool = False) -> None:
        self.config = config
        self.noise_rel_pct = config.noise_rel_pct + (config.night_noise_rel_pct if night else 0)
        self.dropout_pct = min(config.dropout_pct + (config.night_dropout_pct if night else 0),
                               100.0)
        self.rig = rig if rig is not None else default_rig(config.tile_width_px,
                                                           config.tile_height_px)
        self.body = body
        self._axes = [camera_axes(c) for c in self.rig.cameras]
        self.rng = np.random.default_rng(config.seed)
        # the lamp classifier's own stream: turning lamp boxes on keeps every box's noise
        self._lamp_rng = np.random.default_rng([config.seed, 1])
        self.detected = 0
        self.dropped = 0

    def truth(self, ego: EgoState, tgt: TargetState) -> list[Truth]:
        return truth_boxes(self.rig, ego, tgt, self.config, self.body, self._axes)

    def detections(self, truths: list[Truth], t_s: float, frame_index: int,
                   tiles_ok: tuple[bool, ...] | None = None) -> Detections:
        cfg = self.config
        w, h = cfg.tile_width_px, cfg.tile_height_px
        rows, cams, lamps = [], [], []
        for tr in truths:
            if tiles_ok is not None and not tiles_ok[tr.camera_id]:
                continue
            if self.dropout_pct and self.rng.random() * 100.0 < self.dropout_pct:
                self.dropped += 1
                continue
            x1, y1, x2, y2 = tr.xyxy
            size = max(x2 - x1, y2 - y1)
            sigma = cfg.noise_px + self.noise_rel_pct / 100.0 * size
            if sigma > 0:
                n = self.rng.normal(0.0, sigma, 4)
                x1, y1, x2, y2 = x1 + n[0], y1 + n[1], x2 + n[2], y2 + n[3]
            x1, x2 = min(max(x1, 0.0), w), min(max(x2, 0.0), w)
            y1, y2 = min(max(y1, 0.0), h), min(max(y2, 0.0), h)
            if x2 - x1 < 1.0 or y2 - y1 < 1.0:
                continue
            off = tr.camera_id * w
            rows.append((x1 + off, y1, x2 + off, y2))
            cams.append(tr.camera_id)
            self.detected += 1
            if cfg.lamp_boxes and self._lamp_rng.random() * 100.0 < cfg.lamp_box_recall_pct:
                lamps.append(("brake_on" if tr.brake_lamps else "brake_off", len(rows) - 1))
        n = len(rows)
        if not n:
            return Detections.empty(t_s, frame_index)
        names = [cfg.class_name] * n + [name for name, _ in lamps]
        boxes = rows + [rows[i] for _, i in lamps]
        return Detections(np.array(boxes, dtype=float),
                          np.array([cfg.score] * n + [cfg.lamp_box_score] * len(lamps)),
                          np.array([cfg.class_id] * n + [-1] * len(lamps), dtype=np.int64),
                          np.array(names, dtype=object),
                          np.array(cams + [cams[i] for _, i in lamps], dtype=np.int64),
                          t_s, frame_index)


class LatencyLine:
    """Holds items until ``ready_at_s``: the camera-to-perception delay (FIFO, simulated clock)."""

    def __init__(self) -> None:
        self._q: deque = deque()

    def put(self, ready_at_s: float, item) -> None:
        self._q.append((ready_at_s, item))

    def pop_ready(self, now_s: float) -> list:
        out = []
        q = self._q
        while q and q[0][0] <= now_s + 1e-9:
            out.append(q.popleft()[1])
        return out

    def __len__(self) -> int:
        return len(self._q)
