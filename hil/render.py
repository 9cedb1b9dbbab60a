"""Synthetic camera frames for the ``render`` sensor: road, lane markings, the target's rear.

Where this sits: :mod:`hil.world` ground truth -> one BGR image per camera of the rig ->
``vcas.ingest.stitch`` -> detector -> the real perception back end, whose brake-light analysis
then works on these pixels. Everything is drawn with OpenCV through the same pinhole calibration
(:mod:`vcas.geometry`) that perception uses, so the image a camera "sees" and the geometry
perception assumes agree exactly.

What is drawn, per camera tile (painter's order, far to near):

    sky above the horizon, grass below; a three-lane road (3.5 m lanes) with dashed lane lines
    (3 m dash, 9 m gap, fixed to the road so they stream past) and solid edge lines;
    the target box: its visible faces (rear, and a side when the camera is beside it), on the
    rear face a window, bumper, number plate, tyres, two tail lamps and a centre high-mounted
    stop lamp (CHMSL). The lamps are dim red when off and bright red with a glow when the target
    brakes (``TargetState.brake_lamps``); a lit turn indicator (``TargetState.indicator``, it
    blinks before and during a lane change) is amber, below the tail lamp of its side. With
    ``red_indicators`` (``Scenario.red_indicators``, as on many US cars) there is no amber lamp:
    the tail lamp of the indicated side (``TargetState.indicating``) flashes as a lit brake lamp
    and takes no part in braking while it blinks; the other lamp and the CHMSL still brake.

At night (``RenderConfig.night``, from ``Scenario.night``) the same scene is dark and lit by the
ego's low beams: the road, its markings and the target's body are the day colours scaled by the
beam's illumination ``L(x) = beam_peak min(1, (beam_full_m / x)^2)`` at their distance x ahead
(0 beyond ``beam_reach_m``, never below ``night_ambient`` on the body); the tail lamps are lit
in every frame (dim red with a small glow), the brake lamps brighter and over-exposed with a
larger glow, and the CHMSL, which has no tail-lamp function, is lit only while the target
brakes. An oncoming car's headlights (two white discs with a bloom, in the next lane to the
left, 0.7 m up) sweep from 150 m towards the ego as glare; nothing detects that car (the oracle
knows only the target), it is there to be ignored by the lamp analysis.

Polygons lying partly behind a camera are clipped against its near plane (Sutherland-Hodgman in
camera coordinates) before projection, so side cameras render cars beside the ego correctly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hil.scenarios import LANE_WIDTH_M
from hil.world import TARGET_BODY, Body, EgoState, TargetState
from vcas.geometry import CameraCalibration, RigCalibration

__all__ = ["RenderConfig", "SceneRenderer", "clip_polygon_near"]

_SHIFT = 4  # fixed-point bits for sub-pixel polygon vertices
_SCALE = 1 << _SHIFT


@dataclass(frozen=True, slots=True)
class RenderConfig:
    """Colours are BGR. Distances in metres."""

    sky_bgr: tuple[int, int, int] = (225, 195, 150)
    grass_bgr: tuple[int, int, int] = (70, 120, 80)
    road_bgr: tuple[int, int, int] = (95, 95, 95)
    marking_bgr: tuple[int, int, int] = (225, 225, 225)
    body_bgr: tuple[int, int, int] = (120, 70, 35)  # dark blue: no red that could pass for lamps
    side_bgr: tuple[int, int, int] = (95, 55, 28)
    window_bgr: tuple[int, int, int] = (45, 40, 35)
    bumper_bgr: tuple[int, int, int] = (40, 40, 40)
    lamp_off_bgr: tuple[int, int, int] = (35, 35, 105)
    lamp_on_bgr: tuple[int, int, int] = (70, 70, 255)
    lamp_glow: float = 0.6  # weight of the blurred halo around lit lamps
    lanes_each_side: int = 1
    draw_distance_m: float = 150.0
    dash_m: float = 3.0
    gap_m: float = 9.0
    near_m: float = 0.3
    # night (see the module docstring)
    night: bool = False
    night_sky_bgr: tuple[int, int, int] = (14, 9, 6)
    night_grass_bgr: tuple[int, int, int] = (8, 12, 8)
    night_road_bgr: tuple[int, int, int] = (18, 18, 18)
    beam_peak: float = 0.55  # the beams' light near the car, as a fraction of daylight ...
    beam_full_m: float = 12.0  # ... up to here ...
    beam_reach_m: float = 60.0  # ... falling as (beam_full_m / x)^2, and not beyond here
    night_ambient: float = 0.06  # the least light on the target's body (street, sky)
    tail_lamp_bgr: tuple[int, int, int] = (30, 30, 160)  # tail lamps, lit all night
    tail_lamp_glow: float = 0.35
    night_lamp_on_bgr: tuple[int, int, int] = (150, 150, 255)  # brake lamps: over-exposed
    night_lamp_glow: float = 0.85
    night_chmsl_off_bgr: tuple[int, int, int] = (12, 12, 30)
    indicator_bgr: tuple[int, int, int] = (0, 160, 255)  # a lit turn indicator: amber
    night_indicator_bgr: tuple[int, int, int] = (70, 200, 255)
    red_indicators: bool = False  # the indicator is the tail lamp of its side (see above)
    glare: bool = True  # the oncoming car's headlights
    glare_bgr: tuple[int, int, int] = (235, 245, 255)


def clip_polygon_near(pc: np.ndarray, near_m: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (N, 3) to the half space Z >= near_m."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= near_m, b[2] >= near_m
        if ina:
            out.append(a)
        if ina != inb:
            s = (near_m - a[2]) / (b[2] - a[2])
            out.append(a + (b - a) * s)
    return np.array(out, dtype=float).reshape(-1, 3)


class SceneRenderer:
    """Draws one image per rig camera for a world state."""

    def __init__(self, rig: RigCalibration, config: RenderConfig = RenderConfig(),
                 body: Body = TARGET_BODY) -> None:
        self.rig = rig
        self.config = config
        self.body = body
        self._axes = []
        self._static_cache: dict[int, np.ndarray] = {}
        self._bands: list | None = None  # night: the beam's bands (_beam_bands)
        for cam in rig.cameras:
            right, down, fwd = cam._axes()  # the calibration's own rotation
            self._axes.append((np.stack([right, down, fwd]), cam.position_m))

    # -- geometry --------------------------------------------------------------------------
    def _to_px(self, cam_index: int, pts_m: np.ndarray) -> np.ndarray | None:
        """Vehicle-frame polygon -> fixed-point pixel polygon (int32) or None if not in front."""
        rot, pos = self._axes[cam_index]
        pc = (np.asarray(pts_m, dtype=float) - pos) @ rot.T
        near = self.config.near_m
        if (pc[:, 2] < near).any():
            if (pc[:, 2] < near).all():
                return None
            pc = clip_polygon_near(pc, near)
            if len(pc) < 3:
                return None
        cam = self.rig.cameras[cam_index]
        u = cam.cx_px + cam.focal_length_px * pc[:, 0] / pc[:, 2]
        v = cam.cy_px + cam.focal_length_px * pc[:, 1] / pc[:, 2]
        lim = 1e5  # keep fixed-point coordinates inside int32
        uv = np.stack([np.clip(u, -lim, lim), np.clip(v, -lim, lim)], axis=1)
        return np.round(uv * _SCALE).astype(np.int32)

    def _fill(self, img, cam_index, pts_m, color) -> None:
        px = self._to_px(cam_index, pts_m)
        if px is not None:
            cv2.fillPoly(img, [px], color, lineType=cv2.LINE_AA, shift=_SHIFT)

    def _fill_many(self, img, ci, polys_m: np.ndarray, color) -> None:
        """Fill K polygons (K, N, 3) at once; those crossing the near plane are clipped one by one."""
        rot, pos = self._axes[ci]
        pc = (polys_m - pos) @ rot.T
        near = self.config.near_m
        front = (pc[..., 2] >= near).all(axis=1)
        cam = self.rig.cameras[ci]
        out = []
        if front.any():
            q = pc[front]
            u = cam.cx_px + cam.focal_length_px * q[..., 0] / q[..., 2]
            v = cam.cy_px + cam.focal_length_px * q[..., 1] / q[..., 2]
            uv = np.clip(np.stack([u, v], axis=-1), -1e5, 1e5)
            # keep only polygons that touch the image
            lo, hi = uv.min(axis=1), uv.max(axis=1)
            vis = (hi[:, 0] >= 0) & (lo[:, 0] < cam.width_px) & (hi[:, 1] >= 0) \
                & (lo[:, 1] < cam.height_px)
            out.extend(np.round(uv[vis] * _SCALE).astype(np.int32))
        for k in np.nonzero(~front & (pc[..., 2] >= near).any(axis=1))[0]:
            px = self._to_px(ci, polys_m[k])
            if px is not None:
                out.append(px)
        if out:
            cv2.fillPoly(img, out, color, lineType=cv2.LINE_AA, shift=_SHIFT)

    @staticmethod
    def _ground_quad(x0, x1, y0, y1) -> np.ndarray:
        return np.array([(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)])

    # -- drawing ---------------------------------------------------------------------------
    def _static(self, cam: CameraCalibration, ci: int) -> np.ndarray:
        """Sky, grass, road surface and solid edge lines: the same in every frame (the ego drives
        straight along the road), so drawn once per camera."""
        cached = self._static_cache.get(ci)
        if cached is not None:
            return cached
        cfg = self.config
        h, w = cam.height_px, cam.width_px
        img = np.empty((h, w, 3), np.uint8)
        hor = int(round(min(max(cam.horizon_v_px(), 0), h)))
        night = cfg.night
        img[:hor] = cfg.night_sky_bgr if night else cfg.sky_bgr
        img[hor:] = cfg.night_grass_bgr if night else cfg.grass_bgr
        half = LANE_WIDTH_M * (cfg.lanes_each_side + 0.5)
        far = cfg.draw_distance_m
        if not night:
            self._fill(img, ci, self._ground_quad(-8.0, far, -half - 0.5, half + 0.5),
                       cfg.road_bgr)
            for y in (-half, half):
                self._fill(img, ci, self._ground_quad(-8.0, far, y - 0.08, y + 0.08),
                           cfg.marking_bgr)
        else:  # the beam's pool of light on the road and its edge lines, in bands of distance
            for x0, x1, road, marking in self._beam_bands():
                self._fill(img, ci, self._ground_quad(x0, x1, -half - 0.5, half + 0.5), road)
                for y in (-half, half):
                    self._fill(img, ci, self._ground_quad(x0, x1, y - 0.08, y + 0.08), marking)
        self._static_cache[ci] = img
        return img

    # -- night light -----------------------------------------------------------------------
    def illumination(self, x_m: float) -> float:
        """Low-beam light at ``x_m`` ahead, 0..1 of daylight: beam_peak up to beam_full_m, then
        beam_peak (beam_full_m / x)^2, 0 beyond beam_reach_m (day: always 1)."""
        cfg = self.config
        if not cfg.night:
            return 1.0
        if x_m > cfg.beam_reach_m:
            return 0.0
        return cfg.beam_peak * min(1.0, (cfg.beam_full_m / max(x_m, 1e-6)) ** 2)

    def _lit(self, day_bgr, dark_bgr, x_m: float, floor: float = 0.0) -> tuple[int, int, int]:
        """A surface's colour at ``x_m`` ahead: dark + (day - dark) * max(L(x), floor)."""
        k = max(self.illumination(x_m), floor)
        return tuple(int(round(d + (c - d) * k)) for c, d in zip(day_bgr, dark_bgr))

    def _beam_bands(self) -> list[tuple[float, float, tuple, tuple]]:
        """``(x0, x1, road colour, marking colour)`` of the distance bands over which the beam's
        light is drawn as one colour (narrow where it changes fast), from 8 m behind to the
        draw distance; each band lit as at its middle (of its part ahead). Worked out once."""
        if self._bands is None:
            cfg = self.config
            edges = [-8.0, cfg.beam_full_m]
            x = cfg.beam_full_m
            while x < cfg.beam_reach_m:
                x *= 1.15
                edges.append(min(x, cfg.beam_reach_m))
            edges.append(cfg.draw_distance_m)
            self._bands = []
            for x0, x1 in zip(edges, edges[1:]):
                if x1 > x0:
                    xm = max(x0, 0.0) + (x1 - max(x0, 0.0)) / 2
                    self._bands.append((x0, x1, self._lit(cfg.road_bgr, cfg.night_road_bgr, xm),
                                        self._lit(cfg.marking_bgr, cfg.night_road_bgr, xm)))
        return self._bands

    def _background(self, cam: CameraCalibration, ci: int, ego_x_m: float) -> np.ndarray:
        cfg = self.config
        img = self._static(cam, ci).copy()
        # dashed lane lines, fixed in the road frame so that they stream past
        period = cfg.dash_m + cfg.gap_m
        first = math.floor((ego_x_m - 8.0) / period) * period - ego_x_m
        lines = [LANE_WIDTH_M * (k + 0.5) for k in range(cfg.lanes_each_side)]
        lines = [-y for y in lines] + lines
        xs = np.arange(first, cfg.draw_distance_m, period)
        if len(xs) and lines:
            ys = np.asarray(lines)
            x0 = np.repeat(xs, len(ys))
            yc = np.tile(ys, len(xs))
            quads = np.stack([np.stack([x0, yc - 0.07], 1), np.stack([x0 + cfg.dash_m, yc - 0.07], 1),
                              np.stack([x0 + cfg.dash_m, yc + 0.07], 1), np.stack([x0, yc + 0.07], 1)],
                             axis=1)
            quads = np.concatenate([quads, np.zeros(quads.shape[:2] + (1,))], axis=2)
            if not cfg.night:
                self._fill_many(img, ci, quads, cfg.marking_bgr)
            else:  # each dash in the colour of the beam's band its middle lies in
                mid = np.repeat(xs + cfg.dash_m / 2, len(ys))
                bands = self._beam_bands()
                which = np.searchsorted([band[1] for band in bands], mid)
                for k, band in enumerate(bands):
                    sel = which == k
                    if sel.any():
                        self._fill_many(img, ci, quads[sel], band[3])
        return img

    def _target(self, img, cam: CameraCalibration, ci: int, xr: float, yc: float,
                lamps_on: bool, indicator: str = "", indicating: str = "") -> None:
        cfg, b = self.config, self.body
        xf = xr + b.length_m
        yl, yr = yc + b.width_m / 2, yc - b.width_m / 2
        h = b.height_m
        cx, cy = cam.x_m, cam.y_m
        if cfg.night:  # the body in the low beams' light: dark beyond their reach
            dark = (0, 0, 0)
            paint = lambda c: self._lit(c, dark, xr, cfg.night_ambient)  # noqa: E731
        else:
            paint = lambda c: c  # noqa: E731
        # side faces first: they never overlap the rear face in the image (convex box)
        if cy > yl:
            self._fill(img, ci, np.array([(xr, yl, 0), (xf, yl, 0), (xf, yl, h), (xr, yl, h)]),
                       paint(cfg.side_bgr))
        if cy < yr:
            self._fill(img, ci, np.array([(xr, yr, 0), (xf, yr, 0), (xf, yr, h), (xr, yr, h)]),
                       paint(cfg.side_bgr))
        if cx >= xr:
            return  # the rear face is not visible (we are beside or ahead of it)

        def rear(y0, y1, z0, z1):  # a rectangle on the rear face (y0 > y1 is fine)
            return np.array([(xr, y0, z0), (xr, y1, z0), (xr, y1, z1), (xr, y0, z1)])

        self._fill(img, ci, rear(yl, yr, 0.3, h), paint(cfg.body_bgr))
        self._fill(img, ci, rear(yl - 0.18, yr + 0.18, 0.98, h - 0.08), paint(cfg.window_bgr))
        self._fill(img, ci, rear(yl, yr, 0.3, 0.5), paint(cfg.bumper_bgr))
        self._fill(img, ci, rear(yc + 0.26, yc - 0.26, 0.52, 0.64), paint((210, 210, 210)))
        for y0 in (yl, yr + 0.3):  # tyres under the bumper
            self._fill(img, ci, rear(y0 - 0.05, y0 - 0.3, 0.0, 0.32), paint((25, 25, 25)))
        tails = [rear(yl - 0.04, yl - 0.36, 0.74, 0.94), rear(yr + 0.36, yr + 0.04, 0.74, 0.94)]
        chmsl = rear(yc + 0.22, yc - 0.22, h - 0.07, h - 0.02)
        bright = [lamps_on, lamps_on]  # each tail lamp lit as a brake lamp, left and right
        if cfg.red_indicators and indicating:  # the tail lamp of that side is the indicator
            bright[0 if indicating == "left" else 1] = indicator == indicating
        elif indicator:  # the lit turn indicator, below the tail lamp of its side
            y0 = yl - 0.04 if indicator == "left" else yr + 0.30
            self._glow(img, ci, [rear(y0, y0 - 0.26, 0.56, 0.68)],
                       cfg.night_indicator_bgr if cfg.night else cfg.indicator_bgr,
                       cfg.night_lamp_glow if cfg.night else cfg.tail_lamp_glow)
        self._lamps(img, ci, tails, chmsl, bright, lamps_on)

    def _lamps(self, img, ci: int, tails, chmsl, bright: list, brakes: bool) -> None:
        """The tail lamps, each lit as a brake lamp or not (``bright``, left and right), and the
        CHMSL, lit by ``brakes``: by day unlit lamps dim red; by night unlit tail lamps lit as
        tail lamps and an unlit CHMSL (no tail function) dark; lit ones bright with a glow."""
        cfg = self.config
        lit = [p for p, b in zip(tails, bright) if b] + ([chmsl] if brakes else [])
        dim = [p for p, b in zip(tails, bright) if not b]
        if cfg.night:
            if not brakes:
                self._fill(img, ci, chmsl, cfg.night_chmsl_off_bgr)
            self._glow(img, ci, dim, cfg.tail_lamp_bgr, cfg.tail_lamp_glow)
            self._glow(img, ci, lit, cfg.night_lamp_on_bgr, cfg.night_lamp_glow)
            return
        for p in dim + ([] if brakes else [chmsl]):
            self._fill(img, ci, p, cfg.lamp_off_bgr)
        self._glow(img, ci, lit, cfg.lamp_on_bgr, cfg.lamp_glow)

    def _glow(self, img, ci: int, lamps_m, color, glow: float) -> None:
        """Lit lamps: a blurred halo of weight ``glow`` under the crisp lamps, limited to the
        lamps' neighbourhood."""
        polys = [self._to_px(ci, p) for p in lamps_m]
        polys = [p for p in polys if p is not None]
        if not polys:
            return
        pts = np.concatenate(polys) >> _SHIFT
        bx0, by0 = pts.min(axis=0)
        bx1, by1 = pts.max(axis=0)
        # the halo grows with the lamps' size, bounded so that the blur stays cheap up close
        pad = int(min(12, max(3, (bx1 - bx0) * 0.08)))
        hh, ww = img.shape[:2]
        x0, x1 = int(max(bx0 - pad, 0)), int(min(bx1 + pad + 1, ww))
        y0, y1 = int(max(by0 - pad, 0)), int(min(by1 + pad + 1, hh))
        if x1 > x0 and y1 > y0:
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            off = np.array([x0, y0], np.int32) * _SCALE
            cv2.fillPoly(mask, [p - off for p in polys], 255, lineType=cv2.LINE_AA, shift=_SHIFT)
            k = 2 * pad + 1
            halo = cv2.GaussianBlur(mask, (k, k), 0).astype(np.float32) / 255.0
            roi = img[y0:y1, x0:x1].astype(np.float32)
            col = np.array(color, np.float32)
            a = (halo * glow)[..., None]
            img[y0:y1, x0:x1] = (roi * (1 - a) + col * a).astype(np.uint8)
        cv2.fillPoly(img, polys, color, lineType=cv2.LINE_AA, shift=_SHIFT)

    def glare_x_m(self, ego_x_m: float) -> float:
        """Where the oncoming car's headlights are (m ahead): it drives towards us as fast as we
        drive, from 150 m to 5 m, then the next one comes."""
        return 150.0 - (2.0 * ego_x_m) % 145.0

    def _glare(self, img, ci: int, x_m: float) -> None:
        a = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
        discs = [np.stack([np.full(12, x_m), y + 0.1 * np.cos(a), 0.7 + 0.1 * np.sin(a)], axis=1)
                 for y in (LANE_WIDTH_M - 0.75, LANE_WIDTH_M + 0.75)]
        self._glow(img, ci, discs, self.config.glare_bgr, 0.9)

    def render(self, ego: EgoState, tgt: TargetState | None) -> list[np.ndarray]:
        """One BGR image per camera (tile size of the rig's calibration)."""
        images = []
        for ci, cam in enumerate(self.rig.cameras):
            img = self._background(cam, ci, ego.x_m)
            xr = tgt.x_m - ego.x_m if tgt is not None else math.inf
            xg = self.glare_x_m(ego.x_m) if self.config.night and self.config.glare else None
            if xg is not None and xg >= xr:  # painter's order: the farther first
                self._glare(img, ci, xg)
            if xr < self.config.draw_distance_m:
                self._target(img, cam, ci, xr, tgt.y_m, tgt.brake_lamps, tgt.indicator,
                             tgt.indicating)
            if xg is not None and xg < xr:
                self._glare(img, ci, xg)
            images.append(img)
        return images
