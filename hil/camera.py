"""The ``camera`` sensor: the target drawn photo-real, for a real detector in the loop.

Where this sits: ``--sensor camera``: :mod:`hil.world` ground truth -> **CameraSensor.render**
(one BGR image per rig camera) -> ``vcas.ingest.stitch`` -> the real detector
(``yolox:../shared/models/yolox_nano_416.onnx`` with its far-field input by default; no oracle)
-> the real perception back end. Beside ``objects`` (boxes from the sensor model) and ``render``
(flat-shaded car, oracle detector).

What a frame is made of, per camera tile:

* **Background.** Centre camera: a real empty-road still from the dashcam pictures
  (``background`` in :data:`TARGETS_JSON`), scaled to the tile width and shifted so its horizon
  row and ego-lane centre land on the calibration's horizon and optical centre (its ground plane
  measured by hand: lane 3.7 m wide spans 545 px 180 px below the horizon, a camera 1.22 m up,
  against the rig's 1.30 m); a real car far down the road in that still is inpainted away
  (``erase``). Side cameras (and ``camera.background=render``): the rendered road
  of :mod:`hil.render`.
* **The target**: a real vehicle rear cut out of the MIT-licensed dashcam stills
  (``../shared/data/dashcam/``; the boxes, silhouettes and lamp rectangles are annotated by hand
  in :data:`TARGETS_JSON`, coordinates into those files, which are read at run time and never
  copied). Its annotated box is mapped onto the pinhole projection of the target's rear face
  (:func:`hil.sensors.project_box`, the same geometry as the ground truth) by an axis-aligned
  affine warp, from a 2^-L area-averaged copy so a car 10 px wide is not aliased. The matte is
  the silhouette polygon, warped with the picture and feathered at the output scale (Gaussian,
  ``feather_px``), so the car has a soft edge, not a rectangle's. Lighting: the picture's gain
  follows the ratio of the road's brightness under the car in the frame to that under the car in
  its own photo. A soft contact shadow lies under the car.
* **Brake lamps** (``TargetState.brake_lamps``): inside the annotated lamp rectangles the pixels
  are brightened and saturated towards red, and a halo (the lamp mask blurred, added as red
  light) glows around them.
* **Camera**: optical blur (Gaussian, ``blur_sigma_px``) and sensor noise (Gaussian,
  ``noise_sigma``, seeded from ``sensor.seed``, new in every frame, so a still scene is never
  two identical frames for the freeze detector).
* **By night** (``night=True``, from ``Scenario.night``): the same frame in the ego's low beams
  (the render sensor's model, :meth:`hil.render.SceneRenderer.illumination`): each row of the
  road still times the beam's light at the distance it shows (the ambient above the horizon),
  the car times the light at its range, its lamp rectangles painted self-luminous (tail lamps
  lit in every frame, brake lamps over-exposed), the side cameras' night road and the oncoming
  headlights of the render sensor, and ``night_noise_sigma`` for the noise. A model built from
  day pictures: no night photograph of a car was available.

A missing ``../shared`` (``camera.shared_dir``) is one line naming what is missing.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from hil.sensors import SensorConfig, box_corners, camera_axes, project_box
from hil.world import TARGET_BODY, Body, EgoState, TargetState
from vcas.errors import UserError
from vcas.geometry import RigCalibration

__all__ = ["TARGETS_JSON", "CameraConfig", "CameraSensor", "Sprite", "load_sprites",
           "shared_problem"]

TARGETS_JSON = Path(__file__).parent / "data" / "camera_targets.json"
DEFAULT_SHARED = Path(__file__).resolve().parents[2] / "shared"  # ../shared beside the repo


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """``--bench camera.KEY=VALUE``. Units in the names; noise in 8-bit grey levels."""

    shared_dir: str = ""  # holds data/dashcam/ and models/; "" = ../shared beside the repository
    # the detector that reads the frames; "" = yolox:<shared_dir>/models/yolox_nano_416.onnx
    detector: str = ""
    far_field: bool = True  # yolox: the far-field input (horizon region at native scale)
    score_threshold: float = 0.3
    # [detector] role_nms_iou for the loop: one box per car (YOLOX reports one car as car,
    # truck and bus at once, three tracks); 0 = the detector's boxes as they come
    role_nms_iou: float = 0.7
    background: str = "dashcam"  # centre camera: "dashcam" (a real road still) | "render"
    sprite: int = -1  # which annotated car (index into the JSON); -1 = sensor.seed modulo count
    feather_px: float = 0.8  # matte edge softness at the output scale (Gaussian sigma)
    blur_sigma_px: float = 0.6  # camera optics (Gaussian sigma); 0 = none
    noise_sigma: float = 2.0  # sensor noise (Gaussian sigma, grey levels); 0 = none
    shadow: float = 0.45  # darkening of the road right under the car (0..1)
    lamp_gain: float = 1.7  # lit lamps: brightness factor of the red channel
    lamp_glow: float = 0.6  # lit lamps: strength of the halo
    # at night (Scenario.night): the sensor's noise then (a camera turns its gain up), and the
    # lamps' colours (self-luminous: the same at any range): tail lamps lit in every frame,
    # brake lamps over-exposed, as the render sensor draws them (hil.render.RenderConfig)
    night_noise_sigma: float = 4.0
    night_tail_bgr: tuple[int, int, int] = (30, 30, 170)
    night_brake_bgr: tuple[int, int, int] = (150, 150, 255)
    night_tail_glow: float = 0.35
    night_brake_glow: float = 0.85

    def __post_init__(self) -> None:
        if self.background not in ("dashcam", "render"):
            raise ValueError("background must be 'dashcam' or 'render'")
        for k in ("feather_px", "blur_sigma_px", "noise_sigma", "lamp_glow", "night_noise_sigma"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0 <= v <= 20):
                raise ValueError(f"{k} must lie in 0..20")
        if not 0 <= self.shadow <= 1:
            raise ValueError("shadow must lie in 0..1")
        if not 1 <= self.lamp_gain <= 5:
            raise ValueError("lamp_gain must lie in 1..5")
        if not 0 <= self.score_threshold <= 1:
            raise ValueError("score_threshold must lie in 0..1")
        if not 0 <= self.role_nms_iou <= 1:
            raise ValueError("role_nms_iou must lie in 0..1")
        if self.sprite < -1:
            raise ValueError("sprite must be -1 or an index")
        for k in ("night_tail_bgr", "night_brake_bgr"):
            v = getattr(self, k)
            if len(v) != 3 or not all(isinstance(c, int) and 0 <= c <= 255 for c in v):
                raise ValueError(f"{k} must be three integers 0..255 (B, G, R)")
        for k in ("night_tail_glow", "night_brake_glow"):
            if not 0 <= getattr(self, k) <= 1:
                raise ValueError(f"{k} must lie in 0..1")

    def shared(self) -> Path:
        return Path(self.shared_dir) if self.shared_dir else DEFAULT_SHARED

    def detector_spec(self) -> str:
        return self.detector or f"yolox:{self.shared() / 'models' / 'yolox_nano_416.onnx'}"


def shared_problem(shared_dir: str | Path = "", annotation: Path = TARGETS_JSON) -> str | None:
    """Why the camera sensor cannot run with this shared folder (one line), or None."""
    root = Path(shared_dir) if shared_dir else DEFAULT_SHARED
    data = json.loads(Path(annotation).read_text())
    files = [t["file"] for t in data["targets"]] + [data["background"]["file"]]
    missing = [f for f in dict.fromkeys(files) if not (root / f).is_file()]
    if missing:
        return (f"--sensor camera needs the dashcam pictures in {root}/data/dashcam/ "
                f"(missing: {', '.join(str(root / f) for f in missing)}); "
                f"set --bench camera.shared_dir=DIR")
    return None


@dataclass
class Sprite:
    """One annotated vehicle rear, cropped with a margin, at 2^-L scales (L = 0, 1, ...)."""

    name: str
    levels: list  # [(bgr float32, alpha float32, lamp mask float32)] per level L
    box: tuple[float, float, float, float]  # the box in crop pixels (level 0)
    road_luma: float  # brightness of the road just under the car in its photo


_MARGIN = 8  # crop margin around the box (source pixels); crops are padded to multiples of 2^L
_LEVELS = 5


def load_sprites(shared_dir: str | Path, annotation: Path = TARGETS_JSON) -> tuple[list, dict]:
    """The annotated cars and the background still (BGR) from the shared pictures."""
    problem = shared_problem(shared_dir, annotation)
    if problem:
        raise UserError(problem)
    root = Path(shared_dir) if shared_dir else DEFAULT_SHARED
    data = json.loads(Path(annotation).read_text())
    cache: dict[str, np.ndarray] = {}

    def picture(f):
        if f not in cache:
            img = cv2.imread(str(root / f), cv2.IMREAD_COLOR)
            if img is None:
                raise UserError(f"--sensor camera: {root / f} is not a readable picture")
            cache[f] = img
        return cache[f]

    sprites = []
    step = 1 << (_LEVELS - 1)
    for t in data["targets"]:
        img = picture(t["file"])
        x1, y1, x2, y2 = (float(v) for v in t["box"])
        cx0, cy0 = int(x1) - _MARGIN, int(y1) - _MARGIN
        w = int(math.ceil((x2 - cx0 + _MARGIN) / step) * step)
        h = int(math.ceil((y2 - cy0 + _MARGIN) / step) * step)
        crop = cv2.copyMakeBorder(img, _MARGIN + step, _MARGIN + step, _MARGIN + step,
                                  _MARGIN + step, cv2.BORDER_REPLICATE)
        crop = crop[cy0 + _MARGIN + step:cy0 + _MARGIN + step + h,
                    cx0 + _MARGIN + step:cx0 + _MARGIN + step + w].astype(np.float32)
        alpha = np.zeros((h, w), np.uint8)
        poly = np.round((np.asarray(t["matte"], float) - [cx0, cy0]) * 16).astype(np.int32)
        cv2.fillPoly(alpha, [poly], 255, lineType=cv2.LINE_AA, shift=4)
        lamps = np.zeros((h, w), np.float32)
        for lx1, ly1, lx2, ly2 in t["lamps"]:
            lamps[int(ly1 - cy0):int(ly2 - cy0), int(lx1 - cx0):int(lx2 - cx0)] = 1.0
        lamps = cv2.GaussianBlur(lamps, (0, 0), 0.8)
        a = alpha.astype(np.float32) / 255.0
        levels = [(crop, a, lamps)]
        for _ in range(1, _LEVELS):
            c, al, lm = levels[-1]
            levels.append(tuple(cv2.resize(z, (z.shape[1] // 2, z.shape[0] // 2),
                                           interpolation=cv2.INTER_AREA) for z in (c, al, lm)))
        bx = (x1 - cx0, y1 - cy0, x2 - cx0, y2 - cy0)
        under = img[int(y2) + 1:int(y2) + 7, int(x1):int(x2)]
        sprites.append(Sprite(t["name"], levels, bx, float(_luma(under).mean())))
    bg = data["background"]
    still = picture(bg["file"]).copy()
    if bg.get("erase"):  # real cars in the still that are not the target: inpainted away
        mask = np.zeros(still.shape[:2], np.uint8)
        for x1, y1, x2, y2 in bg["erase"]:
            mask[int(y1):int(y2), int(x1):int(x2)] = 255
        still = cv2.inpaint(still, mask, 5, cv2.INPAINT_TELEA)
    return sprites, {"image": still, "horizon_v_px": float(bg["horizon_v_px"]),
                     "lane_center_u_px": float(bg["lane_center_u_px"])}


def _luma(bgr: np.ndarray) -> np.ndarray:
    b = np.asarray(bgr, np.float32)
    return 0.114 * b[..., 0] + 0.587 * b[..., 1] + 0.299 * b[..., 2]


_LIT_BGR = np.array([0.35, 0.35, 1.0], np.float32)  # lit lamp: blue/green down, red up
_GLOW_BGR = np.array([40.0, 50.0, 255.0], np.float32)


class CameraSensor:
    """World state -> one photo-real BGR image per rig camera (see the module docstring)."""

    def __init__(self, rig: RigCalibration, config: CameraConfig = CameraConfig(),
                 sensor: SensorConfig = SensorConfig(), body: Body = TARGET_BODY,
                 night: bool = False) -> None:
        from hil.render import RenderConfig, SceneRenderer

        self.rig, self.config, self.sensor, self.body = rig, config, sensor, body
        self.night = bool(night)
        self.sprites, bg = load_sprites(config.shared_dir)
        k = config.sprite if config.sprite >= 0 else sensor.seed % len(self.sprites)
        if k >= len(self.sprites):
            raise UserError(f"--bench camera.sprite={config.sprite}: there are "
                            f"{len(self.sprites)} annotated cars (0..{len(self.sprites) - 1})")
        self.sprite = self.sprites[k]
        self._bg = bg
        self._render = SceneRenderer(rig, RenderConfig(night=self.night), body=body)
        self._axes = [camera_axes(c) for c in rig.cameras]
        self._static: dict[int, np.ndarray] = {}
        self.rng = np.random.default_rng(sensor.seed + 4242)
        self._noise = None
        sigma = config.night_noise_sigma if self.night else config.noise_sigma
        if sigma > 0:
            h, w = rig.cameras[0].height_px, rig.cameras[0].width_px
            self._noise = [np.clip(self.rng.normal(0, sigma, (h + 16, w + 16, 3)),
                                   -127, 127).astype(np.int16) for _ in range(3)]

    # -- backgrounds -------------------------------------------------------------------------
    def _dashcam(self, ci: int) -> np.ndarray:
        got = self._static.get(ci)
        if got is None:
            cam = self.rig.cameras[ci]
            img = self._bg["image"]
            s = cam.width_px / img.shape[1]
            # continuous coordinates: x_out = s x_src + shx (lane centre -> cx), y likewise
            shx = cam.cx_px - self._bg["lane_center_u_px"] * s
            shy = cam.horizon_v_px() - self._bg["horizon_v_px"] * s
            if s < 1:  # area-averaged first, then only shifted
                small = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
                m = np.array([[1, 0, shx], [0, 1, shy]], np.float64)
            else:
                small = img
                m = np.array([[s, 0, 0.5 * s + shx - 0.5], [0, s, 0.5 * s + shy - 0.5]])
            got = cv2.warpAffine(small, m, (cam.width_px, cam.height_px), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
            if self.night:
                got = self._night_still(cam, got)
            self._static[ci] = got
        return got.copy()

    def _night_still(self, cam, img: np.ndarray) -> np.ndarray:
        """The day still as the ego's low beams light it: each row below the horizon times the
        beam's light L(x) (``hil.render.SceneRenderer.illumination``) at the distance x of the
        road it shows (flat road: x = h f / (v - v_horizon)), never below the render's night
        ambient; above the horizon (sky, trees, buildings) the ambient alone."""
        rc = self._render.config
        v = np.arange(img.shape[0], dtype=np.float64) + 0.5
        below = v - cam.horizon_v_px()
        x = np.where(below > 0, cam.height_m * cam.focal_length_px / np.maximum(below, 1e-6),
                     np.inf)
        light = np.array([max(self._render.illumination(xi) if math.isfinite(xi) else 0.0,
                              rc.night_ambient) for xi in x], np.float32)
        return np.clip(img.astype(np.float32) * light[:, None, None] + 0.5, 0, 255) \
            .astype(np.uint8)

    def background(self, ci: int, ego: EgoState) -> np.ndarray:
        cam = self.rig.cameras[ci]
        if self.config.background == "dashcam" and abs(cam.yaw_deg) < 1e-6:
            return self._dashcam(ci)
        return self._render._background(cam, ci, ego.x_m)

    # -- the target --------------------------------------------------------------------------
    def rear_box(self, ci: int, ego: EgoState, tgt: TargetState):
        """The unclipped tile box of the target's image in camera ``ci`` (None: not in front)."""
        corners = box_corners(tgt.x_m - ego.x_m, tgt.y_m, self.body)
        return project_box(self.rig.cameras[ci], corners, self.sensor.near_m, self._axes[ci])

    def warp(self, box, shape: tuple[int, int]):
        """The sprite mapped onto ``box`` in an image of ``shape`` (h, w): the region
        ``(x0, y0, x1, y1)`` it touches and, over that region, the warped picture (float BGR),
        the feathered matte and the lamp mask (0..1); None when nothing is visible."""
        cfg, sp = self.config, self.sprite
        u1, v1, u2, v2 = box
        if min(u2 - u1, v2 - v1) < 2.0:
            return None
        bx1, by1, bx2, by2 = sp.box
        sx, sy = (u2 - u1) / (bx2 - bx1), (v2 - v1) / (by2 - by1)
        H, W = shape
        pad = int(math.ceil(3 * cfg.feather_px + 2 + 0.15 * (u2 - u1)))
        rx0, ry0 = max(int(math.floor(u1)) - pad, 0), max(int(math.floor(v1)) - pad, 0)
        rx1 = min(int(math.ceil(u2)) + pad, W)
        ry1 = min(int(math.ceil(v2 + 0.08 * (v2 - v1))) + pad, H)
        if rx1 <= rx0 or ry1 <= ry0:
            return None
        lv = int(min(max(math.floor(math.log2(1.0 / max(min(sx, sy), 1e-6))), 0), _LEVELS - 1))
        f = float(1 << lv)
        src, alpha, lamp = sp.levels[lv]
        # continuous coordinates (pixel i covers [i, i+1)): x_out = u1 + (x0 - bx1) sx with
        # x0 = f x_level; OpenCV maps pixel centres, hence the half-pixel terms
        a, c = sx * f, sy * f
        bx = u1 - rx0 - bx1 * sx
        by = v1 - ry0 - by1 * sy
        m = np.array([[a, 0, 0.5 * a + bx - 0.5], [0, c, 0.5 * c + by - 0.5]], np.float64)
        size = (rx1 - rx0, ry1 - ry0)
        wb = cv2.warpAffine(src, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        wa = cv2.warpAffine(alpha, m, size, flags=cv2.INTER_LINEAR, borderValue=0)
        if cfg.feather_px > 0:
            wa = cv2.GaussianBlur(wa, (0, 0), cfg.feather_px)
        wl = cv2.warpAffine(lamp, m, size, flags=cv2.INTER_LINEAR, borderValue=0)
        return (rx0, ry0, rx1, ry1), wb, wa, wl

    def composite(self, img: np.ndarray, box, lamps_on: bool, light: float = 1.0) -> None:
        """Draw the sprite into ``img`` (in place) with its box mapped onto ``box``; ``light``:
        the share of daylight on the car (by night the low beams' at its range)."""
        got = self.warp(box, img.shape[:2])
        if got is None:
            return
        cfg, sp = self.config, self.sprite
        (rx0, ry0, rx1, ry1), wb, wa, wl = got
        u1, v1, u2, v2 = box
        size = (rx1 - rx0, ry1 - ry0)
        roi = img[ry0:ry1, rx0:rx1].astype(np.float32)
        # lighting: the road under the car in this frame against the road under it in its photo
        vb0 = int(min(max(v2 - ry0 + 1, 0), size[1] - 1))
        band = roi[vb0:vb0 + max(2, int(0.1 * (v2 - v1))),
                   int(max(u1 - rx0, 0)):int(max(u2 - rx0, 1))]
        gain = 1.0
        if band.size:  # (by night the band is lit as the car is: the ratio as by day)
            gain = float(np.clip(_luma(band).mean() / max(light, 1e-3) / max(sp.road_luma, 1.0),
                                 0.7, 1.3))
        car = wb * (gain * light)
        if cfg.shadow > 0:  # a soft contact shadow: an ellipse under the bumper
            sh = np.zeros(size[::-1], np.float32)
            cxs, cys = (u1 + u2) / 2 - rx0, v2 - ry0
            axes = (max(1, int((u2 - u1) * 0.55)), max(1, int((v2 - v1) * 0.07)))
            cv2.ellipse(sh, (int(cxs), int(cys)), axes, 0, 0, 360, 1.0, -1, cv2.LINE_AA)
            sh = cv2.GaussianBlur(sh, (0, 0), max(0.7, (v2 - v1) * 0.03))
            roi *= (1.0 - cfg.shadow * sh)[..., None]
        glow = cfg.lamp_glow if lamps_on else 0.0
        if self.night:  # self-luminous lamps: tail lamps lit all night, brake lamps brighter
            col = np.array(cfg.night_brake_bgr if lamps_on else cfg.night_tail_bgr, np.float32)
            car = car + (col - car) * wl[..., None]
            glow = cfg.night_brake_glow if lamps_on else cfg.night_tail_glow
        elif lamps_on:
            lit = np.clip(car * _LIT_BGR * cfg.lamp_gain + np.array([0, 0, 60], np.float32), 0,
                          255)
            car = car + (lit - car) * wl[..., None]
        out = roi + (car - roi) * wa[..., None]
        if glow > 0:
            halo = cv2.GaussianBlur(wl, (0, 0), max(0.8, 0.04 * (u2 - u1)))
            out += _GLOW_BGR * (glow * halo)[..., None]
        img[ry0:ry1, rx0:rx1] = np.clip(out + 0.5, 0, 255).astype(np.uint8)  # rounded

    def _camera(self, img: np.ndarray) -> np.ndarray:
        cfg = self.config
        if cfg.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma_px)
        if self._noise is not None:
            h, w = img.shape[:2]
            n = self._noise[int(self.rng.integers(len(self._noise)))]
            dy, dx = (int(v) for v in self.rng.integers(0, 16, 2))
            img = np.clip(img.astype(np.int16) + n[dy:dy + h, dx:dx + w], 0, 255).astype(np.uint8)
        return img

    def render(self, ego: EgoState, tgt: TargetState | None) -> list[np.ndarray]:
        """One BGR image per camera (the rig's tile size)."""
        images = []
        xr = tgt.x_m - ego.x_m if tgt is not None else math.inf
        # by night the oncoming car's headlights (the render sensor's glare), in painter's order
        xg = self._render.glare_x_m(ego.x_m) if self.night and self._render.config.glare \
            else None
        light = max(self._render.illumination(xr), self._render.config.night_ambient) \
            if self.night and math.isfinite(xr) else 1.0
        for ci, cam in enumerate(self.rig.cameras):
            img = self.background(ci, ego)
            if xg is not None and xg >= xr:
                self._render._glare(img, ci, xg)
            if tgt is not None and cam.x_m < xr and xr <= self.sensor.max_range_m:
                box = self.rear_box(ci, ego, tgt)
                if box is not None and box[2] > 0 and box[0] < cam.width_px \
                        and box[3] > 0 and box[1] < cam.height_px:
                    self.composite(img, box, tgt.brake_lamps, light)
            if xg is not None and xg < xr:
                self._render._glare(img, ci, xg)
            images.append(self._camera(img))
        return images

    def make_detector(self, base=None):
        """The real detector of ``camera.detector`` (default: YOLOX-Nano with the far field),
        with the [detector] settings of the config and this sensor's score threshold."""
        from vcas.detect import DetectorConfig, make_detector

        base = base if base is not None else DetectorConfig()
        cfg = replace(base, far_field=self.config.far_field,
                      score_threshold=self.config.score_threshold,
                      role_nms_iou=self.config.role_nms_iou, detect_every_n_frames=1)
        return make_detector(self.config.detector_spec(), cfg)
