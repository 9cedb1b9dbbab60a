"""Brake lights of tracked vehicles: on / off with a score 0..1, debounced per track.

Where this sits: tracks (vcas.track) + motion -> **brake light** -> risk (vcas.risk). The paper
brakes at once for a vehicle close ahead whose brake lights are on; this module says which
vehicles those are.

Two sources, per track and frame (``BrakeLightConfig.source``, default "auto"):

* **detector**: when the model has ``brake_on`` / ``brake_off`` classes (the paper fine-tunes
  RT-DETR on exactly that), such a box is matched to the vehicle track it overlaps most
  (intersection / lamp-box area >= ``detector_min_overlap``); raw score = the box score for
  ``brake_on``, 1 - score for ``brake_off``.
* **classical** (no such box, the frame image is there): an analysis of the track's rear crop.

Classical analysis of one crop (shrunk by an integer factor to about ``analysis_width_px``,
OpenCV 8-bit HSV / Lab):

1. Red-lamp mask: hue within ``red_hue_max_deg`` of 0 deg, S >= ``red_min_saturation_u8``,
   Lab a* >= ``red_min_a_star_u8`` (128 = neutral), V >= ``lamp_min_value_u8``; plus the
   over-exposed core of a lit lamp (V >= ``core_min_value_u8``, any saturation) where a 5x5
   closing of the red mask covers it (enclosed by red; a white body beside a lamp is not).
   Connected components of the mask are lamp candidates.
2. The left / right pair: two blobs with similar height (|dy| <= ``pair_max_dy_frac`` * H),
   similar area (ratio >= ``pair_min_area_ratio``), mirrored about an axis near the box centre
   (|mean x - W/2| <= ``pair_max_mirror_frac`` * W: a car in the next lane is seen obliquely,
   its box includes a flank, so the axis is allowed off-centre) and apart by at least
   ``pair_min_separation_frac`` * W; the best-balanced, largest pair wins. A blob's brightness
   is mean + 0.67 std of its V, about its 75th percentile (robust to a blurred rim and a glint).
3. The centre high-mounted stop lamp (CHMSL): a blob within ``chmsl_max_dx_frac`` * W of the
   pair's axis (the box centre without a pair), above the pair (without one: in the top
   ``chmsl_max_y_frac`` * H), wider than tall. It has no tail-lamp function, so lit it is the
   strongest single cue (visible day and night).
4. Cues in 0..1: ``pair`` = (V of the pair - ``unlit_value_u8``) / (``lit_value_u8`` -
   ``unlit_value_u8``), clipped; ``chmsl`` = the same for the CHMSL (0 when none is seen, since
   a lit one would be); ``rise`` = (E / E_base - 1) / (``rise_ratio_on`` - 1), clipped, where
   E = sum of V / 255 over lamp pixels / crop area (brightness and bloom) and E_base the track's
   own slow average while its lamps are off.
5. Score = weighted mean of the available cues: day ``weight_pair_day``, ``weight_chmsl``,
   ``weight_rise``; at night (scene mean V < ``night_scene_value_u8``, checked every
   ``night_check_frames`` frames) the tail lamps are always lit, so the pair's absolute
   brightness gets only ``weight_pair_night`` and the CHMSL and the rise against the baseline
   decide.

Per track: the state switches to "on" when ``debounce_frames`` consecutive scores are >=
``on_score``, back to "off" after as many scores <= ``off_score``; "unknown" until a first score.
By night (``lamp_rate = "night"``, the default; ``"always"``: by day too) the analyser also
measures, in each crop it analyses, the separation of the tail-lamp pair's weighted centres
(:attr:`BrakeLightAnalyzer.separations`), from which :mod:`vcas.lamp_scale` derives a closing
rate and acceleration. With the frame's timestamp the amber lamps of each crop also feed the
track's turn-indicator detection (:func:`blinking`: left, right, hazard). Red indicators (the
tail lamp itself flashing on one side, as on many US cars): a pair whose lamps differ by
``red_indicator_min_dv_u8`` is one lamp lit alone and reads as the other (step 4b,
:func:`steady_side`); over time each lamp's lit state goes through :func:`blinking` too, the
lamp that blinks while the other does not is the indicator and the steady one decides the
brake, both blinking are hazard lights and the CHMSL alone decides.
The analysis is capped at ``max_analyses_per_frame`` crops per frame: the tracks in the ego
corridor first, nearest first; what is left of the budget goes to the other tracks in turn, frame
after frame. A track not analysed in a frame keeps its last state.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from vcas.lamp_scale import pair_separation_px
from vcas.types import INDICATORS, Detections

__all__ = [
    "INDICATORS",
    "BrakeLightAnalyzer",
    "BrakeLightConfig",
    "BrakeLightState",
    "RearLampObservation",
    "analyze_rear",
    "blinking",
    "match_lamp_boxes",
    "observation_score",
    "scene_value",
    "steady_side",
]


@dataclass(frozen=True, slots=True)
class BrakeLightConfig:
    """Numbers of the brake-light stage ([brakelight] in the config file). ``_u8``: OpenCV 8-bit
    channel values 0..255; ``_frac``: fractions of the crop's width W or height H."""

    source: str = "auto"  # "auto" (detector boxes, else classical) | "detector" | "classical" | "off"
    brake_on_class: str = "brake_on"  # detector class names
    brake_off_class: str = "brake_off"
    detector_min_overlap: float = 0.5  # intersection / lamp-box area for a match
    red_hue_max_deg: float = 20.0  # red = hue within this of 0 deg (OpenCV hue = deg / 2)
    red_min_saturation_u8: int = 60
    red_min_a_star_u8: int = 140
    lamp_min_value_u8: int = 50
    core_min_value_u8: int = 235
    unlit_value_u8: int = 130  # pair / CHMSL V at or below: unlit
    lit_value_u8: int = 210  # at or above: fully lit
    night_scene_value_u8: int = 70  # scene mean V below this: night
    night_check_frames: int = 15  # frames between two scene-brightness (day / night) checks
    pair_max_dy_frac: float = 0.12
    pair_min_area_ratio: float = 0.25  # the far lamp of an oblique view is smaller
    pair_max_mirror_frac: float = 0.3  # mirror axis off the box centre (oblique views)
    pair_min_separation_frac: float = 0.25
    chmsl_max_dx_frac: float = 0.12
    chmsl_max_y_frac: float = 0.35  # without a pair, a CHMSL must lie in the top 35 % of the box
    weight_pair_day: float = 0.6
    weight_pair_night: float = 0.15
    weight_chmsl: float = 0.4
    weight_rise: float = 0.5
    rise_ratio_on: float = 1.3  # lamp energy / baseline at which the rise cue is full
    baseline_alpha: float = 0.1  # EMA weight of a new "off" observation in the baseline
    on_score: float = 0.55
    off_score: float = 0.45
    debounce_frames: int = 3
    analysis_width_px: int = 48  # crops are shrunk by an integer factor to about this width
    min_box_height_px: float = 12.0  # smaller vehicles are not analysed
    max_analyses_per_frame: int = 1  # crops per frame: in-path tracks first, then in turn
    # turn indicators: amber (hue in degrees), lit on a side when amber covers at least
    # indicator_min_frac of the crop there; blinking = at least indicator_min_flashes flashes
    # in indicator_window_s, each flash and each pause between lasting indicator_min_phase_s
    # .. indicator_max_phase_s (1-2 Hz at about half on), the last one ending at most
    # indicator_max_phase_s ago
    amber_hue_min_deg: float = 25.0
    amber_hue_max_deg: float = 50.0
    amber_min_saturation_u8: int = 120
    amber_min_value_u8: int = 130
    indicator_min_frac: float = 0.003
    indicator_window_s: float = 2.5  # two flashes at the slowest legal 1 Hz, with slack
    indicator_min_flashes: int = 2
    indicator_min_phase_s: float = 0.12
    indicator_max_phase_s: float = 0.8
    # red indicators (the tail lamp flashes, as on many US cars): a pair whose two lamps differ
    # in brightness V by at least this is one lamp lit alone. Without a lit CHMSL the brighter
    # one is an indicator (and the pair reads as the dimmer lamp); with a lit CHMSL the car
    # brakes and the dimmer one is an indicator between flashes (the pair reads as the brighter)
    red_indicator_min_dv_u8: int = 50
    # the closing rate from the growth of the tail-lamp pair's separation (vcas.lamp_scale),
    # fused into the track's rate where the pair is seen: "night" (default), "always", "off"
    lamp_rate: str = "night"
    lamp_rate_window_s: float = 0.3
    lamp_rate_min_points: int = 5
    lamp_rate_noise_rel: float = 0.004  # floor of the residual of the inverse separation
    # and the closing acceleration from its parabola, where that is this precise (its sigma
    # grows with the range: far away the lamps say little about an acceleration)
    lamp_accel_window_s: float = 0.5
    lamp_accel_min_points: int = 9
    lamp_accel_max_std_mps2: float = 1.5

    def __post_init__(self) -> None:
        if self.source not in ("auto", "detector", "classical", "off"):
            raise ValueError(f"source must be 'auto', 'detector', 'classical' or 'off', got {self.source!r}")
        if self.lamp_rate not in ("night", "always", "off"):
            raise ValueError(f"lamp_rate must be 'night', 'always' or 'off', "
                             f"got {self.lamp_rate!r}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, str):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
            if f.name.endswith("_u8") and not 0 <= v <= 255:
                raise ValueError(f"{f.name} must lie in 0..255, got {v}")
            if (f.name.endswith("_frac") or f.name.startswith("weight_") or f.name in (
                    "detector_min_overlap", "pair_min_area_ratio", "baseline_alpha", "on_score",
                    "off_score")) and not 0 <= v <= 1:
                raise ValueError(f"{f.name} must lie in 0..1, got {v}")
        if not self.unlit_value_u8 < self.lit_value_u8:
            raise ValueError("unlit_value_u8 must be below lit_value_u8")
        if not self.off_score <= self.on_score:
            raise ValueError("off_score must not exceed on_score")
        if not 0 < self.red_hue_max_deg < 90:
            raise ValueError("red_hue_max_deg must lie in (0, 90)")
        if self.rise_ratio_on <= 1:
            raise ValueError("rise_ratio_on must be > 1")
        if not self.lamp_rate_window_s > 0 or self.lamp_rate_noise_rel <= 0:
            raise ValueError("lamp_rate_window_s and lamp_rate_noise_rel must be > 0")
        if not isinstance(self.lamp_rate_min_points, int) or self.lamp_rate_min_points < 3:
            raise ValueError("lamp_rate_min_points must be an integer >= 3")
        if not isinstance(self.lamp_accel_min_points, int) or self.lamp_accel_min_points < 4:
            raise ValueError("lamp_accel_min_points must be an integer >= 4")
        if not self.lamp_accel_window_s > 0 or not self.lamp_accel_max_std_mps2 > 0:
            raise ValueError("lamp_accel_window_s and lamp_accel_max_std_mps2 must be > 0")
        for k in ("debounce_frames", "analysis_width_px", "max_analyses_per_frame",
                  "night_check_frames"):
            if not isinstance(getattr(self, k), int) or getattr(self, k) < 1:
                raise ValueError(f"{k} must be an integer >= 1")
        if self.analysis_width_px < 16:
            raise ValueError("analysis_width_px must be >= 16")
        if not 0 <= self.amber_hue_min_deg < self.amber_hue_max_deg <= 90:
            raise ValueError("amber hue must be 0 <= amber_hue_min_deg < amber_hue_max_deg <= 90")
        if not self.amber_hue_min_deg > self.red_hue_max_deg:
            raise ValueError("amber_hue_min_deg must lie above red_hue_max_deg (amber is not red)")
        if not 0 < self.indicator_min_phase_s < self.indicator_max_phase_s:
            raise ValueError("indicator phases must be 0 < indicator_min_phase_s < "
                             "indicator_max_phase_s")
        if not isinstance(self.indicator_min_flashes, int) or self.indicator_min_flashes < 1:
            raise ValueError("indicator_min_flashes must be an integer >= 1")
        if self.red_indicator_min_dv_u8 < 1:
            raise ValueError("red_indicator_min_dv_u8 must be >= 1")
        if not self.indicator_window_s > self.indicator_min_phase_s:
            raise ValueError("indicator_window_s must exceed indicator_min_phase_s")


@dataclass(frozen=True, slots=True)
class RearLampObservation:
    """What one crop shows. Boxes are (x1, y1, x2, y2) in the crop's own pixels."""

    score: float  # 0..1 from the cues available without history (pair, CHMSL)
    energy: float  # lamp brightness x area, for the track's baseline
    night: bool
    pair: tuple[tuple[float, float, float, float], tuple[float, float, float, float]] | None
    chmsl: tuple[float, float, float, float] | None
    pair_value_u8: float  # V (about the 75th percentile) of the pair, 0 without a pair
    chmsl_value_u8: float
    n_blobs: int
    # amber (turn indicator) pixels left and right of the pair's axis (the crop's centre
    # without a pair), as fractions of the crop's area
    amber_left_frac: float = 0.0
    amber_right_frac: float = 0.0
    # the pair's lamps one by one (left, right as seen: the car's left and right): V (about
    # the 75th percentile) and energy (as ``energy``), 0 without a pair; ``other_energy`` that
    # of the lamp pixels outside the pair
    pair_left_value_u8: float = 0.0
    pair_right_value_u8: float = 0.0
    pair_left_energy: float = 0.0
    pair_right_energy: float = 0.0
    other_energy: float = 0.0
    # the side whose red lamp looks like a lit indicator in this crop alone ("left", "right",
    # "" when the pair is even or there is none; see BrakeLightConfig.red_indicator_min_dv_u8)
    red_side: str = ""


@dataclass(frozen=True, slots=True)
class BrakeLightState:
    state: str  # "on" | "off" | "unknown"
    score: float  # latest score 0..1
    source: str = ""  # "detector" | "classical" | ""
    indicator: str = "none"  # a blinking turn indicator: "left" | "right" | "hazard" | "none"

    def __post_init__(self) -> None:
        if self.state not in ("on", "off", "unknown"):
            raise ValueError(f"state must be on/off/unknown, got {self.state!r}")
        if self.indicator not in INDICATORS:
            raise ValueError(f"indicator must be one of {', '.join(INDICATORS)}, got "
                             f"{self.indicator!r}")
        if not (math.isfinite(self.score) and 0 <= self.score <= 1):
            raise ValueError(f"score must lie in [0, 1], got {self.score!r}")


_UNKNOWN = BrakeLightState("unknown", 0.0)
_KERNEL5 = np.ones((5, 5), np.uint8)


def scene_value(image: np.ndarray, step: int | None = None) -> float:
    """Mean brightness V (= max of B, G, R) of a subsampled image, 0..255: night below
    ``night_scene_value_u8``. ``step`` defaults to about 2000 samples: each sample of a large
    frame is a cache miss, so a dense grid costs more than the whole brake-light analysis."""
    if image is None or image.size == 0:
        return 0.0
    if step is None:
        step = max(1, int(math.sqrt(image.shape[0] * image.shape[1] / 2000)))
    sub = image[::step, ::step]
    if sub.ndim != 3:
        return float(sub.mean())
    # max over the channels as two elementwise maxima: a reduction over the last, strided axis
    # of a uint8 image is several times slower
    v = np.maximum(np.maximum(sub[..., 0], sub[..., 1]), sub[..., 2])
    return float(v.mean())


def _scene_value_ok(image: np.ndarray, tiles, tile_ok) -> float | None:
    """:func:`scene_value` of the whole image, or with ``tiles`` and some camera not ok the mean
    over the tiles of the cameras that are (None when none is)."""
    if tiles is None or tile_ok is None or all(tile_ok.get(i, True) for i in range(len(tiles))):
        return scene_value(image)
    vals = [scene_value(image[y:y + h, x:x + w]) for i, (x, y, w, h) in enumerate(tiles)
            if tile_ok.get(i, True) and w > 0 and h > 0]
    return sum(vals) / len(vals) if vals else None


def _lin(v: float, lo: float, hi: float) -> float:
    return float(min(1.0, max(0.0, (v - lo) / (hi - lo))))


def _lit(value_u8: float, cfg: BrakeLightConfig) -> bool:
    """A lamp of this brightness V is lit as a brake lamp: half way from unlit to lit."""
    return _lin(value_u8, cfg.unlit_value_u8, cfg.lit_value_u8) >= 0.5


def _static_score(pair_v: float | None, chmsl_v: float | None, night: bool,
                  cfg: BrakeLightConfig) -> float:
    """Step 5 without history: the pair's and the CHMSL's cues (None: not seen)."""
    lo, hi = cfg.unlit_value_u8, cfg.lit_value_u8
    w_pair = cfg.weight_pair_night if night else cfg.weight_pair_day
    pair_cue = _lin(pair_v, lo, hi) if pair_v is not None else 0.0
    chmsl_cue = _lin(chmsl_v, lo, hi) if chmsl_v is not None else 0.0
    wsum = w_pair + cfg.weight_chmsl
    score = (w_pair * pair_cue + cfg.weight_chmsl * chmsl_cue) / wsum if wsum > 0 else 0.0
    return float(min(1.0, max(0.0, score)))


def steady_side(obs: RearLampObservation, blinking_side: str,
                config: BrakeLightConfig = BrakeLightConfig()) -> RearLampObservation:
    """``obs`` as if its pair were twice the lamp that does not blink: what the brake lamps say
    while a red indicator flashes on ``blinking_side`` ("left" / "right"); its score and energy
    (for the rise against the baseline) from that lamp. Unchanged without a pair or for another
    side; the same whether or not ``obs`` was already made so for a side."""
    if obs.pair is None or blinking_side not in ("left", "right"):
        return obs
    keep_v, keep_e = ((obs.pair_right_value_u8, obs.pair_right_energy) if blinking_side == "left"
                      else (obs.pair_left_value_u8, obs.pair_left_energy))
    return dataclasses.replace(
        obs, pair_value_u8=keep_v, energy=obs.other_energy + 2.0 * keep_e,
        score=_static_score(keep_v, obs.chmsl_value_u8 if obs.chmsl else None, obs.night,
                            config))


def analyze_rear(crop_bgr: np.ndarray, config: BrakeLightConfig = BrakeLightConfig(),
                 night: bool | None = None) -> RearLampObservation:
    """Steps 1-5 (without the baseline) on one vehicle rear crop (BGR uint8). ``night`` None:
    decided from the crop itself (use :func:`scene_value` of the whole frame when you have it)."""
    import cv2

    cfg = config
    empty = RearLampObservation(0.0, 0.0, bool(night), None, None, 0.0, 0.0, 0)
    if crop_bgr is None or crop_bgr.ndim != 3 or crop_bgr.shape[0] < 2 or crop_bgr.shape[1] < 2:
        return empty
    h0, w0 = crop_bgr.shape[:2]
    # shrink by an integer factor to about analysis_width_px: OpenCV's area average is several
    # times faster for integer factors, and the cues below are all relative to the crop size
    f = max(1, int(round(w0 / cfg.analysis_width_px)))
    if f > 1:
        hc, wc = (h0 // f) * f, (w0 // f) * f
        crop = cv2.resize(np.ascontiguousarray(crop_bgr[:hc, :wc]), (wc // f, hc // f),
                          interpolation=cv2.INTER_AREA)
    else:
        crop = np.ascontiguousarray(crop_bgr)
    H, W = crop.shape[:2]
    if night is None:
        night = scene_value(crop, 1) < cfg.night_scene_value_u8
    hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
    val = np.ascontiguousarray(hsv[..., 2])
    amber = cv2.inRange(hsv, (int(cfg.amber_hue_min_deg / 2), cfg.amber_min_saturation_u8,
                              cfg.amber_min_value_u8), (int(cfg.amber_hue_max_deg / 2), 255, 255))
    n_amber = cv2.countNonZero(amber)

    def sides(axis: float) -> tuple[float, float]:
        if not n_amber:
            return 0.0, 0.0
        k = min(max(int(round(axis)), 0), W)
        left = cv2.countNonZero(amber[:, :k]) if k > 0 else 0
        return left / (W * H), (n_amber - left) / (W * H)

    def plain(energy: float = 0.0, n_found: int = 0) -> RearLampObservation:
        return RearLampObservation(0.0, energy, bool(night), None, None, 0.0, 0.0, n_found,
                                   *sides(W / 2.0))
    hmax = int(cfg.red_hue_max_deg / 2.0)
    lo_s, lo_v = cfg.red_min_saturation_u8, cfg.lamp_min_value_u8
    # masks stay OpenCV uint8 (0 / 255): its mask operations cost far less than numpy's here
    red = cv2.bitwise_or(cv2.inRange(hsv, (0, lo_s, lo_v), (hmax, 255, 255)),
                         cv2.inRange(hsv, (180 - hmax, lo_s, lo_v), (180, 255, 255)))
    if not cv2.countNonZero(red):
        return plain()
    # Lab a* only where HSV already says red, through OpenCV's float path (its 8-bit Lab is
    # several times slower on a pixel list); 8-bit a* = float a* + 128
    red_flat = red.reshape(-1)
    idx = np.flatnonzero(red_flat)
    cand = crop.reshape(-1, 3)[idx].reshape(1, -1, 3).astype(np.float32) * np.float32(1 / 255)
    a_star = cv2.cvtColor(cand, cv2.COLOR_BGR2Lab)[0, :, 1] + 128.0
    red_flat[idx[a_star < cfg.red_min_a_star_u8]] = 0
    if not cv2.countNonZero(red):
        return plain()
    # the over-exposed core of a lit lamp is white but enclosed by red: a closing of the red mask
    # fills it, while a white body next to the lamp stays outside (zero border: the closing must
    # not bridge a lamp to the crop's edge)
    closed = cv2.morphologyEx(red, cv2.MORPH_CLOSE, _KERNEL5, borderType=cv2.BORDER_CONSTANT,
                              borderValue=0)
    core = cv2.bitwise_and(cv2.inRange(val, cfg.core_min_value_u8, 255), closed)
    lamp_u8 = cv2.bitwise_or(red, core)
    n, labels, stats_np, cents_np = cv2.connectedComponentsWithStats(lamp_u8, connectivity=8)
    # per-blob sums of V and V^2 in one pass each (label 0 is the background)
    lab = labels.ravel()
    v = val.ravel().astype(np.float64)
    v_sum = np.bincount(lab, weights=v, minlength=n)
    v_sq = np.bincount(lab, weights=v * v, minlength=n)
    energy = float(v_sum[1:].sum() / 255.0 / (W * H))
    min_area = max(3, int(0.002 * W * H))
    # plain lists from here on: the pair search indexes single elements many times
    stats = stats_np.tolist()
    cents = cents_np.tolist()
    area = [float(r[cv2.CC_STAT_AREA]) for r in stats]
    blobs = [i for i in range(1, n) if area[i] >= min_area]
    if not blobs:
        return plain(energy, n - 1)
    # a blob's brightness = mean + 0.67 std of its V (the 75th percentile of a normal spread):
    # robust to its blurred rim (a thin CHMSL is mostly rim after resizing) and to a glint
    cnt = np.maximum(np.asarray(area), 1.0)
    mean = v_sum / cnt
    std = np.sqrt(np.maximum(v_sq / cnt - mean * mean, 0.0))
    p75 = np.minimum(mean + 0.67 * std, 255.0).tolist()

    def box(i):
        x, y, w, h = (float(v) for v in stats[i][:4])  # left, top, width, height
        return (x, y, x + w, y + h)

    # 2. the symmetric pair. The mirror axis may sit off the box centre: a car in the next lane
    # is seen obliquely and its box includes a flank.
    best, best_q = None, 0.0
    cx_mid = W / 2.0
    order_x = sorted(blobs, key=lambda k: cents[k][0])
    for a_i, i in enumerate(order_x):
        for j in order_x[a_i + 1:]:
            dy = abs(cents[i][1] - cents[j][1]) / H
            ratio = min(area[i], area[j]) / max(area[i], area[j])
            mirror = abs((cents[i][0] + cents[j][0]) / 2 - cx_mid) / W
            sep = (cents[j][0] - cents[i][0]) / W
            if (dy > cfg.pair_max_dy_frac or ratio < cfg.pair_min_area_ratio
                    or mirror > cfg.pair_max_mirror_frac or sep < cfg.pair_min_separation_frac):
                continue
            q = ratio * (1 - dy / cfg.pair_max_dy_frac) * (1 - 0.5 * mirror / cfg.pair_max_mirror_frac) \
                * math.sqrt(area[i] + area[j])
            if q > best_q:
                best, best_q = (i, j), q
    pair_v = 0.0
    axis = cx_mid
    if best is not None:
        i, j = best
        pair_v = float((p75[i] * area[i] + p75[j] * area[j]) / (area[i] + area[j]))
        axis = (cents[i][0] + cents[j][0]) / 2

    # 3. the CHMSL: on the pair's axis (the box centre without a pair), above the pair, wider
    # than tall
    top_limit = (min(cents[best[0]][1], cents[best[1]][1]) - 0.05 * H if best
                 else cfg.chmsl_max_y_frac * H)
    chmsl, chmsl_v = None, 0.0
    cands = [k for k in blobs if (best is None or k not in best)
             and abs(cents[k][0] - axis) <= cfg.chmsl_max_dx_frac * W
             and cents[k][1] < top_limit
             and stats[k][cv2.CC_STAT_WIDTH] >= 1.2 * stats[k][cv2.CC_STAT_HEIGHT]]
    if cands:
        k = max(cands, key=lambda k: p75[k] * area[k])
        chmsl, chmsl_v = box(k), float(p75[k])

    # 4b. one lamp of the pair lit alone: a red indicator (a brake lamp lights both). Without a
    # lit CHMSL the brighter lamp flashes and the pair is what the dimmer one says; with it the
    # car brakes and the dimmer lamp is an indicator between two flashes
    vl = vr = el = er = 0.0
    red_side = ""
    if best is not None:
        i, j = best  # i left of j (order_x)
        vl, vr = float(p75[i]), float(p75[j])
        el, er = float(v_sum[i] / 255.0 / (W * H)), float(v_sum[j] / 255.0 / (W * H))
        if abs(vl - vr) >= cfg.red_indicator_min_dv_u8:
            braking = chmsl is not None and _lit(chmsl_v, cfg)
            left_bright = vl > vr
            red_side = "left" if left_bright != braking else "right"

    # 5. score without history
    amber_l, amber_r = sides(axis)
    obs = RearLampObservation(
        score=_static_score(pair_v if best is not None else None,
                            chmsl_v if chmsl is not None else None, bool(night), cfg),
        energy=energy, night=bool(night),
        pair=(box(best[0]), box(best[1])) if best else None, chmsl=chmsl,
        pair_value_u8=pair_v, chmsl_value_u8=chmsl_v, n_blobs=len(blobs),
        amber_left_frac=amber_l, amber_right_frac=amber_r, pair_left_value_u8=vl,
        pair_right_value_u8=vr, pair_left_energy=el, pair_right_energy=er,
        other_energy=max(energy - el - er, 0.0), red_side=red_side)
    return steady_side(obs, red_side, cfg) if red_side else obs


def observation_score(obs: RearLampObservation, baseline_energy: float | None,
                      config: BrakeLightConfig = BrakeLightConfig()) -> float:
    """Step 5 with the rise cue: the observation's score combined with the brightness rise
    against the track's own baseline (when there is one)."""
    cfg = config
    if baseline_energy is None or not baseline_energy > 0 or (obs.pair is None and obs.chmsl is None):
        return obs.score
    w_pair = cfg.weight_pair_night if obs.night else cfg.weight_pair_day
    w_static = w_pair + cfg.weight_chmsl
    rise = _lin(obs.energy / baseline_energy - 1.0, 0.0, cfg.rise_ratio_on - 1.0)
    total = w_static + cfg.weight_rise
    return float(min(1.0, max(0.0, (obs.score * w_static + cfg.weight_rise * rise) / total)))


def match_lamp_boxes(vehicle_xyxy: np.ndarray, vehicle_cam: np.ndarray, lamps: Detections,
                     config: BrakeLightConfig = BrakeLightConfig()) -> dict[int, float]:
    """Detector route: vehicle index -> raw score from the best-overlapping brake_on / brake_off
    box of the same camera (intersection / lamp area >= ``detector_min_overlap``)."""
    cfg = config
    out: dict[int, float] = {}
    if len(lamps) == 0 or len(vehicle_xyxy) == 0:
        return out
    names = np.array([str(n) for n in lamps.class_name.tolist()], dtype=object)
    is_on = names == cfg.brake_on_class
    is_off = names == cfg.brake_off_class
    keep = is_on | is_off
    if not keep.any():
        return out
    lb = lamps.xyxy[keep]
    lscore = np.where(is_on[keep], lamps.score[keep], 1.0 - lamps.score[keep])
    lcam = lamps.camera_id[keep]
    v = np.asarray(vehicle_xyxy, dtype=float).reshape(-1, 4)
    iw = np.clip(np.minimum(v[:, None, 2], lb[None, :, 2]) - np.maximum(v[:, None, 0], lb[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(v[:, None, 3], lb[None, :, 3]) - np.maximum(v[:, None, 1], lb[None, :, 1]), 0, None)
    larea = np.maximum((lb[:, 2] - lb[:, 0]) * (lb[:, 3] - lb[:, 1]), 1e-9)
    frac = iw * ih / larea[None, :]
    frac[np.asarray(vehicle_cam)[:, None] != lcam[None, :]] = 0.0
    # each lamp box goes to the vehicle it overlaps most; a vehicle keeps its best lamp box
    best_frac: dict[int, float] = {}
    for j in range(len(lb)):
        i = int(np.argmax(frac[:, j]))
        f = float(frac[i, j])
        if f >= cfg.detector_min_overlap and f > best_frac.get(i, 0.0):
            best_frac[i] = f
            out[i] = float(lscore[j])
    return out


def blinking(samples: Iterable[tuple[float, bool]], now_s: float,
             config: BrakeLightConfig = BrakeLightConfig()) -> bool:
    """Whether a lamp seen lit / unlit at the times of ``samples`` (``(t_s, lit)``, in time
    order) blinks as a turn indicator does, now: within the last ``indicator_window_s`` at
    least ``indicator_min_flashes`` flashes whose start was seen, every flash and pause seen
    whole lasting ``indicator_min_phase_s`` .. ``indicator_max_phase_s``, and the phase going
    on now no longer than that (a lamp that stays lit or dark has stopped blinking). A phase
    lasts from its first sample to the first sample of the next one."""
    cfg = config
    runs: list[list] = []  # [lit, t_first, t_next]
    for t, lit in samples:
        if now_s - t > cfg.indicator_window_s + 1e-9:
            continue
        if runs and runs[-1][0] == lit:
            continue
        if runs:
            runs[-1][2] = t
        runs.append([bool(lit), t, None])
    lo, hi = cfg.indicator_min_phase_s, cfg.indicator_max_phase_s
    if sum(1 for r in runs[1:] if r[0]) < cfg.indicator_min_flashes:
        return False
    # the first phase may have begun before the window, the last is still going
    if any(not lo <= r[2] - r[1] <= hi for r in runs[1:-1]):
        return False
    return now_s - runs[-1][1] <= hi


def _blinking_sides(samples: deque, now_s: float, last_event_s: float | None,
                    config: BrakeLightConfig) -> tuple[bool, bool]:
    """Whether the left and the right lamp of ``samples`` (``(t_s, left lit, right lit)``, in
    time order; trimmed here to the indicator window) blink now (:func:`blinking`). Nothing
    blinks where ``last_event_s`` (the last sample that could start a phase) lies before the
    window."""
    cfg = config
    while samples and now_s - samples[0][0] > cfg.indicator_window_s + 1e-9:
        samples.popleft()
    if last_event_s is None or now_s - last_event_s > cfg.indicator_window_s:
        return False, False
    return (blinking(((t, lf) for t, lf, _ in samples), now_s, cfg),
            blinking(((t, rt) for t, _, rt in samples), now_s, cfg))


class _TrackLamp:
    __slots__ = ("state", "score", "streak", "baseline", "source", "public", "amber",
                 "amber_seen_s", "indicator", "red", "red_change_s", "red_blink")

    def __init__(self) -> None:
        self.state = "unknown"
        self.score = 0.0
        self.streak = 0
        self.baseline: float | None = None
        self.source = ""
        self.public = _UNKNOWN  # the last BrakeLightState handed out
        self.amber: deque = deque(maxlen=256)  # (t_s, left lit, right lit), the classical route
        self.amber_seen_s: float | None = None  # the last analysis that saw amber lit
        self.indicator = "none"
        # the pair's lamps one by one, lit as brake lamps or not: (t_s, left lit, right lit)
        self.red: deque = deque(maxlen=256)
        self.red_change_s: float | None = None  # the last analysis in which one of them changed
        self.red_blink = (False, False)  # the red lamps that blink now, left and right


class BrakeLightAnalyzer:
    """Per-track brake-light state with debounce (see the module docstring)."""

    def __init__(self, config: BrakeLightConfig = BrakeLightConfig()) -> None:
        self.config = config
        self._tracks: dict[int, _TrackLamp] = {}
        self._rotation = 0
        self._night: bool | None = None
        self._frames_since_scene = 0
        #: by night (or always, ``lamp_rate``): track id -> its tail-lamp pair's separation
        #: (frame px, None: no pair) in the crops analysed by the last update (vcas.lamp_scale)
        self.separations: dict[int, float | None] = {}

    @property
    def night(self) -> bool:
        """What the last scene check said (False before the first frame with an image)."""
        return bool(self._night)

    def reset(self) -> None:
        self._tracks.clear()
        self._rotation = 0
        self._night = None
        self._frames_since_scene = 0
        self.separations = {}

    def forget_except(self, keep_ids: Iterable[int]) -> None:
        keep = set(int(k) for k in keep_ids)
        for k in [k for k in self._tracks if k not in keep]:
            del self._tracks[k]

    def state(self, track_id: int) -> BrakeLightState:
        s = self._tracks.get(int(track_id))
        return _UNKNOWN if s is None else s.public

    def observe(self, track_id: int, raw_score: float, source: str = "classical",
                energy: float | None = None) -> BrakeLightState:
        """Feed one raw score (0..1) of a track; returns the debounced state."""
        cfg = self.config
        s = self._tracks.setdefault(int(track_id), _TrackLamp())
        score = float(raw_score) if math.isfinite(raw_score) else 0.0
        score = min(1.0, max(0.0, score))
        s.score, s.source = score, source
        if s.state == "unknown":
            s.state = "on" if score >= cfg.on_score else "off"
            s.streak = 0
        else:
            want_switch = score >= cfg.on_score if s.state == "off" else score <= cfg.off_score
            s.streak = s.streak + 1 if want_switch else 0
            if s.streak >= cfg.debounce_frames:
                s.state = "on" if s.state == "off" else "off"
                s.streak = 0
        if energy is not None and energy > 0 and s.state == "off" and score <= cfg.off_score:
            s.baseline = energy if s.baseline is None else \
                (1 - cfg.baseline_alpha) * s.baseline + cfg.baseline_alpha * energy
        s.public = BrakeLightState(s.state, s.score, s.source, s.indicator)
        return s.public

    def observe_crop(self, track_id: int, crop_bgr: np.ndarray, night: bool | None = None,
                     timestamp_s: float | None = None
                     ) -> tuple[BrakeLightState, RearLampObservation]:
        """One crop of the track: its score into the debounce; with ``timestamp_s`` its amber
        lamps into the indicator detection too."""
        cfg = self.config
        obs = analyze_rear(crop_bgr, cfg, night)
        if timestamp_s is not None:
            self._indicate(track_id, timestamp_s, obs)
        s = self._tracks.get(int(track_id))
        blink_l, blink_r = s.red_blink if s else (False, False)
        if blink_l and blink_r:  # red hazard lights: the pair says nothing, the CHMSL decides
            v = obs.chmsl_value_u8 if obs.chmsl else None
            obs = dataclasses.replace(obs, pair_value_u8=v or 0.0,
                                      score=_static_score(v, v, obs.night, cfg))
            return self.observe(track_id, obs.score, "classical"), obs
        if blink_l or blink_r:  # a red indicator: the brake lamps are the other lamp and CHMSL
            obs = steady_side(obs, "left" if blink_l else "right", cfg)
        score = observation_score(obs, s.baseline if s else None, cfg)
        return self.observe(track_id, score, "classical", obs.energy), obs

    def update(self, track_ids: Sequence[int], xyxy: np.ndarray, camera_ids: Sequence[int],
               image: np.ndarray | None = None, lamps: Detections | None = None,
               tile_ok: Mapping[int, bool] | None = None, n_priority: int | None = None,
               timestamp_s: float | None = None,
               tiles: Sequence[tuple[int, int, int, int]] | None = None
               ) -> dict[int, BrakeLightState]:
        """One frame. ``track_ids`` / ``xyxy`` (frame pixels) / ``camera_ids`` in priority order;
        ``image`` the stitched frame (for the classical route), ``lamps`` brake_on/off boxes.
        The crop budget goes to the tracks in order; with ``n_priority`` given, the first
        ``n_priority`` tracks come first every frame and the budget left over rotates over the
        others from frame to frame (so every track is looked at now and then).
        With ``timestamp_s`` (the frame's) the amber lamps seen in each crop analysed feed the
        track's turn-indicator detection (:func:`blinking`). ``tiles`` (``(x_off, y_off, w, h)``
        per camera id) lets the day / night check leave out the tiles ``tile_ok`` says are not
        ok.
        Returns the state of every track passed (tracks not analysed keep their last state)."""
        cfg = self.config
        ids = [int(t) for t in track_ids]
        out = {t: self.state(t) for t in ids}
        if self.separations:
            self.separations = {}
        if cfg.source == "off" or not ids:
            return out
        boxes = np.asarray(xyxy, dtype=float).reshape(-1, 4)
        cams = np.asarray(camera_ids, dtype=np.int64).reshape(-1)
        matched = {}
        if lamps is not None and cfg.source in ("auto", "detector"):
            matched = match_lamp_boxes(boxes, cams, lamps, cfg)
        for i, score in matched.items():
            out[ids[i]] = self.observe(ids[i], score, "detector")
        if cfg.source == "detector" or image is None:
            return out
        # day or night: the scene brightness, refreshed every night_check_frames frames (it
        # changes over seconds, and sampling a whole frame costs more than a crop analysis);
        # with ``tiles`` only the tiles of cameras that are ok (a lost camera's blank tile is
        # no night), none ok: the last decision holds
        if self._frames_since_scene >= cfg.night_check_frames or self._night is None:
            v = _scene_value_ok(image, tiles, tile_ok)
            if v is not None:
                self._night = v < cfg.night_scene_value_u8
            self._frames_since_scene = 0
        self._frames_since_scene += 1
        night = self._night
        ih, iw = image.shape[:2]
        budget = cfg.max_analyses_per_frame
        order = list(range(len(ids)))
        n_first = len(ids) if n_priority is None else max(0, min(int(n_priority), len(ids)))
        rest = order[n_first:]
        if rest:
            r = self._rotation % len(rest)
            order = order[:n_first] + rest[r:] + rest[:r]
        for i in order:
            tid = ids[i]
            if budget <= 0:
                break
            if i in matched:
                continue
            if tile_ok is not None and not tile_ok.get(int(cams[i]), True):
                continue
            x1, y1, x2, y2 = boxes[i]
            if not np.isfinite(boxes[i]).all() or y2 - y1 < cfg.min_box_height_px:
                continue
            xa, ya = max(0, int(x1)), max(0, int(y1))
            xb, yb = min(iw, int(math.ceil(x2))), min(ih, int(math.ceil(y2)))
            if xb - xa < 4 or yb - ya < 4:
                continue
            crop = image[ya:yb, xa:xb]
            out[tid], obs = self.observe_crop(tid, crop, night, timestamp_s)
            if cfg.lamp_rate == "always" or (night and cfg.lamp_rate == "night"):
                shrink = max(1, int(round(crop.shape[1] / cfg.analysis_width_px)))
                self.separations[tid] = None if obs.pair is None else pair_separation_px(
                    image, (xa, ya), obs.pair, shrink)
            budget -= 1
            if i >= n_first:
                self._rotation += 1
        return out

    def _indicate(self, track_id: int, t_s: float, obs: RearLampObservation) -> None:
        """The track's indicator from the amber lamps of its crops over time, and from its red
        lamps (red indicators: :meth:`_red_lamps`)."""
        cfg = self.config
        s = self._tracks.setdefault(int(track_id), _TrackLamp())
        lit_l = obs.amber_left_frac >= cfg.indicator_min_frac
        lit_r = obs.amber_right_frac >= cfg.indicator_min_frac
        s.amber.append((float(t_s), lit_l, lit_r))
        if lit_l or lit_r:
            s.amber_seen_s = float(t_s)
        # no amber in the window (the common case): nothing blinks
        amber_l, amber_r = _blinking_sides(s.amber, t_s, s.amber_seen_s, cfg)
        self._red_lamps(s, t_s, obs)
        left, right = amber_l or s.red_blink[0], amber_r or s.red_blink[1]
        s.indicator = "hazard" if left and right else "left" if left else \
            "right" if right else "none"

    def _red_lamps(self, s: _TrackLamp, t_s: float, obs: RearLampObservation) -> None:
        """Red indicators: each lamp of the pair lit as a brake lamp or not, over time; a lamp
        that blinks (:func:`blinking`) while the other does not is an indicator, both blinking
        together hazard lights (``s.red_blink``). A brake lamp lights both and stays lit."""
        if obs.pair is not None:
            lit = (_lit(obs.pair_left_value_u8, self.config),
                   _lit(obs.pair_right_value_u8, self.config))
            if s.red and s.red[-1][1:] != lit:
                s.red_change_s = float(t_s)
            s.red.append((float(t_s), *lit))
        # the lamps have not changed in the window: nothing blinks
        s.red_blink = _blinking_sides(s.red, t_s, s.red_change_s, self.config)

    def classify_image(self, image: np.ndarray, box: Sequence[float] | None = None
                       ) -> tuple[BrakeLightState, RearLampObservation]:
        """One picture, no history: the state from the score alone (no debounce)."""
        h, w = image.shape[:2]
        x1, y1, x2, y2 = (0, 0, w, h) if box is None else box
        crop = image[int(y1):int(math.ceil(y2)), int(x1):int(math.ceil(x2))]
        night = scene_value(image) < self.config.night_scene_value_u8
        obs = analyze_rear(crop, self.config, night)
        state = "on" if obs.score >= self.config.on_score else "off"
        return BrakeLightState(state, obs.score, "classical"), obs
