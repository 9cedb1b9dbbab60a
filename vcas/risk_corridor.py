"""The ego corridor of the risk stage (the paper's "invisible grid"): the road rectangle ahead of
the ego projected into each camera's tile, and the overlap of a box's bottom edge with it
(:mod:`vcas.risk`, "Ego corridor")."""
from __future__ import annotations

import numpy as np

from vcas.geometry import CameraCalibration, RigCalibration
from vcas.risk_config import RiskConfig

__all__ = ["EgoCorridor"]


def _clip_halfplane(poly: list[np.ndarray], keep) -> list[np.ndarray]:
    """Sutherland-Hodgman against one half-plane; ``keep(p) -> signed value, >= 0 inside``."""
    out: list[np.ndarray] = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        fa, fb = keep(a), keep(b)
        if fa >= 0:
            out.append(a)
        if (fa >= 0) != (fb >= 0):
            t = fa / (fa - fb)
            out.append(a + t * (b - a))
    return out


class EgoCorridor:
    """The ego corridor projected into each camera's tile (see the module docstring)."""

    def __init__(self, rig: RigCalibration, config: RiskConfig = RiskConfig(), near_m: float = 0.5):
        self.rig = rig
        self.config = config
        self.polygons: tuple[np.ndarray, ...] = tuple(self._polygon(c, near_m) for c in rig.cameras)

    def _polygon(self, cam: CameraCalibration, near_m: float) -> np.ndarray:
        cfg = self.config
        hw = cfg.ego_width_m / 2 + cfg.corridor_margin_m
        x0, x1 = cfg.corridor_min_range_m, cfg.corridor_max_range_m
        ground = [np.array(p, float) for p in ((x0, -hw, 0), (x1, -hw, 0), (x1, hw, 0), (x0, hw, 0))]
        fwd = cam._axes()[2]
        pos = cam.position_m
        clipped = _clip_halfplane(ground, lambda p: float((p - pos) @ fwd) - near_m)
        if len(clipped) < 3:
            return np.zeros((0, 2))
        uv, front = cam.project(np.array(clipped))
        return uv[front]

    def overlap(self, camera_ids: np.ndarray, xyxy_tile: np.ndarray) -> np.ndarray:
        """(N,) fraction of each box's bottom edge inside its camera's corridor polygon."""
        cams = np.asarray(camera_ids, dtype=np.int64).reshape(-1)
        b = np.asarray(xyxy_tile, dtype=float).reshape(-1, 4)
        out = np.zeros(len(b))
        for c in np.unique(cams).tolist():
            if not 0 <= c < len(self.polygons) or len(self.polygons[c]) < 3:
                continue
            sel = np.flatnonzero(cams == c)
            lo, hi = self.row_interval(c, b[sel, 3])
            w = b[sel, 2] - b[sel, 0]
            inter = np.clip(np.minimum(b[sel, 2], hi) - np.maximum(b[sel, 0], lo), 0, None)
            out[sel] = np.where((w > 0) & np.isfinite(inter), inter / np.where(w > 0, w, 1), 0.0)
        return np.clip(np.nan_to_num(out, nan=0.0), 0.0, 1.0)

    def row_interval(self, camera_id: int, v_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left and right corridor edge (u, tile px) at image rows ``v_px``; NaN outside."""
        poly = self.polygons[camera_id]
        v = np.asarray(v_px, dtype=float).reshape(-1, 1)
        a, b = poly, np.roll(poly, -1, axis=0)
        va, vb = a[None, :, 1], b[None, :, 1]
        crosses = ((va <= v) & (v <= vb)) | ((vb <= v) & (v <= va))
        dv = vb - va
        t = np.where(dv != 0, (v - va) / np.where(dv != 0, dv, 1.0), 0.0)
        u = a[None, :, 0] + t * (b[None, :, 0] - a[None, :, 0])
        lo = np.where(crosses, u, np.inf).min(axis=1)
        hi = np.where(crosses, u, -np.inf).max(axis=1)
        lo = np.where(np.isfinite(lo), lo, np.nan)
        hi = np.where(np.isfinite(hi), hi, np.nan)
        return lo, hi
