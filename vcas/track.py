"""DeepSORT multi-object tracking: ``Detections`` of one stitched frame -> ``Tracks``.

Where this sits: detector (vcas.detect) -> **tracker** -> motion (vcas.motion) -> brake light ->
risk. One :class:`DeepSortTracker` serves all cameras of the rig; a track only ever matches
detections of its own camera (``camera_id``), so a car crossing from one tile into the next gets
a new id there.

Algorithm (Wojke et al. 2017, "Simple online and realtime tracking with a deep association
metric"; numbers are fields of :class:`TrackerConfig`):

1. **State.** Per track a ``filterpy.kalman.KalmanFilter`` with the constant-velocity state
   ``[cx, cy, a, h, vx, vy, va, vh]`` (box centre px, aspect w/h, height px; rates per second).
   Noise is proportional to the box height h, DeepSORT's weights ``std_weight_position`` (1/20)
   and ``std_weight_velocity`` (1/160) per frame at ``reference_fps_hz``: Q grows linearly with
   the real time step dt (rate units per second, so a skipped frame is just a longer predict).
2. **Predict** every track to the frame's timestamp; ``time_since_update += 1``. The predict
   equations (filterpy's) run for all tracks in one batched numpy step written into each
   track's filter; the update is ``KalmanFilter.update`` per matched track.
3. **Gate.** Squared Mahalanobis distance of each detection to each track's predicted
   measurement ``(H x, H P H^T + R)``; above the chi-square 0.95 quantile for 4 dof (9.4877) the
   pair is impossible. Pairs across cameras are impossible.
4. **Matching cascade** over confirmed tracks, most recently updated first (``time_since_update``
   = 1, 2, ... ``max_age_frames`` + 1): Hungarian assignment (``scipy.optimize.linear_sum_assignment``)
   on the cost
   * appearance available: cosine distance ``1 - max_k <f_k, f_det>`` to the track's gallery of
     its last ``gallery_budget`` features, accepted below ``max_cosine_distance``;
   * motion only (embedder "none", or no image this frame): ``d_mahalanobis^2 / 9.4877``,
     accepted below 1 (i.e. anything inside the gate; closest first).
5. **IoU matching** of the rest (unconfirmed tracks and confirmed tracks missed for exactly one
   frame) on ``1 - IoU``, accepted below ``max_iou_distance``.
6. **Lifecycle.** A matched track updates its filter and gallery. An unmatched detection starts a
   tentative track; ``n_init_frames`` consecutive hits confirm it; a tentative track that misses is
   deleted; a confirmed one can still be matched after ``max_age_frames`` missed frames and is
   deleted on the next miss (the original's cascade stops one level earlier, so there a track
   listed after ``max_age`` misses could no longer be matched).

Embedders (``TrackerConfig.embedder``): ``"none"`` (motion only, the CPU default), ``"hist"``
(HSV colour histogram of the crop, needs the frame image) and ``"torch:PATH"`` (a ReID CNN from a
TorchScript file or a state dict of :func:`reid_net`; torch is imported only then).

Bad input never raises: boxes with a non-positive size, a height under ``min_box_height_px``, a
score under ``min_score`` or a camera id outside the frame are dropped; with a frame given, boxes
are clipped to their camera's tile first.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from vcas.errors import UserError
from vcas.types import Detections, StitchedFrame, Track, Tracks

__all__ = [
    "CHI2_95_4DOF",
    "DeepSortTracker",
    "Embedder",
    "HistogramEmbedder",
    "TorchEmbedder",
    "TrackerConfig",
    "iou_matrix",
    "make_embedder",
    "reid_net",
]

#: chi-square 0.95 quantile, 4 degrees of freedom (cx, cy, a, h): DeepSORT's gate.
CHI2_95_4DOF = 9.4877
_INFTY = 1e5


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Numbers of the tracker ([tracker] in the config file)."""

    embedder: str = "none"  # "none" | "hist" | "torch:PATH"
    max_age_frames: int = 30  # a confirmed track survives this many frames without a match
    n_init_frames: int = 3  # consecutive hits that confirm a tentative track
    max_iou_distance: float = 0.7  # IoU stage accepts 1 - IoU below this
    max_cosine_distance: float = 0.2  # appearance stage accepts a cosine distance below this
    gallery_budget: int = 50  # features kept per track
    std_weight_position: float = 1.0 / 20  # DeepSORT position noise per frame, x box height
    std_weight_velocity: float = 1.0 / 160  # DeepSORT velocity noise per frame, x box height
    reference_fps_hz: float = 30.0  # the frame rate the two weights above are meant for
    history_length: int = 30  # (t, x1, y1, x2, y2) entries kept per track
    min_score: float = 0.0  # detections below this score are not tracked
    min_box_height_px: float = 4.0  # smaller boxes are dropped
    hist_bins_hue: int = 16  # "hist" embedder: hue bins
    hist_bins_saturation: int = 4  # "hist" embedder: saturation bins
    torch_input_width_px: int = 64  # "torch:" embedder: crop size fed to the network
    torch_input_height_px: int = 128

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "embedder":
                if not isinstance(v, str) or not (v in ("none", "hist") or v.startswith("torch:")):
                    raise ValueError(f"embedder must be 'none', 'hist' or 'torch:PATH', got {v!r}")
                if v.startswith("torch:") and not v[6:]:
                    raise ValueError("embedder 'torch:' needs a file: 'torch:PATH'")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
        for k in ("max_age_frames", "n_init_frames", "gallery_budget", "history_length",
                  "hist_bins_hue", "hist_bins_saturation", "torch_input_width_px",
                  "torch_input_height_px"):
            if not isinstance(getattr(self, k), int) or getattr(self, k) < 1:
                raise ValueError(f"{k} must be an integer >= 1, got {getattr(self, k)!r}")
        if not 0 < self.max_iou_distance <= 1:
            raise ValueError(f"max_iou_distance must lie in (0, 1], got {self.max_iou_distance}")
        if not 0 < self.max_cosine_distance <= 2:
            raise ValueError(f"max_cosine_distance must lie in (0, 2], got {self.max_cosine_distance}")
        for k in ("std_weight_position", "std_weight_velocity", "reference_fps_hz"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if not 0 <= self.min_score <= 1:
            raise ValueError(f"min_score must lie in [0, 1], got {self.min_score}")
        if self.min_box_height_px < 1:
            raise ValueError(f"min_box_height_px must be >= 1, got {self.min_box_height_px}")


# -- geometry helpers ----------------------------------------------------------------------------
def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) boxes -> (N, M) intersection over union."""
    a = np.asarray(a_xyxy, dtype=float).reshape(-1, 4)
    b = np.asarray(b_xyxy, dtype=float).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def _xyxy_to_xyah(b: np.ndarray) -> np.ndarray:
    w = b[:, 2] - b[:, 0]
    h = b[:, 3] - b[:, 1]
    return np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2, w / h, h], axis=1)


def _xyah_to_xyxy(m: np.ndarray) -> tuple[float, float, float, float]:
    cx, cy, a, h = (float(v) for v in m[:4])
    h = max(h, 1.0)  # a filter can extrapolate a shrinking box below zero while coasting
    w = max(a, 1e-3) * h
    return (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)


# -- embedders -----------------------------------------------------------------------------------
class Embedder:
    """Appearance features of boxes: ``embed(image_bgr, boxes_xyxy) -> (N, D)`` L2-normalised
    float32 rows (a zero row where a crop is empty). ``needs_image``: without the frame image
    the tracker falls back to motion-only matching for that frame."""

    needs_image = True
    name = "embedder"

    def embed(self, image: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError


def _crops(image: np.ndarray, boxes: np.ndarray):
    h, w = image.shape[:2]
    for x1, y1, x2, y2 in np.asarray(boxes, dtype=float).reshape(-1, 4):
        xa, ya = int(max(0, math.floor(x1))), int(max(0, math.floor(y1)))
        xb, yb = int(min(w, math.ceil(x2))), int(min(h, math.ceil(y2)))
        yield image[ya:yb, xa:xb] if xb > xa and yb > ya else None


def _l2(rows: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(rows, axis=1, keepdims=True)
    return np.where(n > 0, rows / np.where(n > 0, n, 1), 0).astype(np.float32)


class HistogramEmbedder(Embedder):
    """HSV hue x saturation histogram of the crop's central part (the box border is mostly
    background); square-rooted so that the cosine of two features is the Bhattacharyya
    coefficient of the histograms. Dark or grey pixels (V < 40 or S < 30) carry no hue and are
    counted in one extra "achromatic" bin split by brightness."""

    name = "hist"

    def __init__(self, bins_hue: int = 16, bins_saturation: int = 4) -> None:
        import cv2  # opencv-python-headless, a project dependency

        self._cv2 = cv2
        self.bins_h = bins_hue
        self.bins_s = bins_saturation

    def embed(self, image: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:
        cv2 = self._cv2
        dim = self.bins_h * self.bins_s + 4
        out = np.zeros((len(boxes_xyxy), dim), np.float32)
        for i, crop in enumerate(_crops(image, boxes_xyxy)):
            if crop is None:
                continue
            ch, cw = crop.shape[:2]
            core = crop[ch // 8: ch - ch // 8 or ch, cw // 8: cw - cw // 8 or cw]
            if core.size == 0:
                core = crop
            step = max(1, int(math.ceil(max(core.shape[:2]) / 32)))
            if step > 1:  # a histogram needs no resolution: every step-th pixel, no resampling
                core = core[::step, ::step]
            hsv = cv2.cvtColor(np.ascontiguousarray(core), cv2.COLOR_BGR2HSV)
            hh, ss, vv = hsv[..., 0], hsv[..., 1], hsv[..., 2]
            chrom = (vv >= 40) & (ss >= 30)
            hi = (hh[chrom].astype(np.int32) * self.bins_h) // 180
            si = (ss[chrom].astype(np.int32) * self.bins_s) // 256
            hist = np.bincount(hi * self.bins_s + si, minlength=self.bins_h * self.bins_s)
            achrom = np.bincount(np.minimum(vv[~chrom].astype(np.int32) // 64, 3), minlength=4)
            out[i] = np.sqrt(np.concatenate([hist, achrom]).astype(np.float32))
        return _l2(out)


def reid_net(feature_dim: int = 128, width: int = 32):
    """The small ReID CNN that ``torch:PATH`` state dicts are loaded into (imports torch).

    Input (N, 3, H, W) RGB in [0, 1] normalised with ImageNet mean/std (default 128 x 64);
    ``features``: 3 x [conv 3x3 -> BatchNorm -> ReLU] with ``width``, 2*width, 4*width channels,
    max-pool 2 after the first two; global average pool; ``head``: Linear(4*width, feature_dim).
    Output (N, feature_dim), not normalised (the tracker L2-normalises). State-dict keys:
    ``features.{0,1,4,5,8,9}.*`` and ``head.*``; ``width`` and ``feature_dim`` are read from the
    shapes of ``features.0.weight`` and ``head.weight`` when loading.
    """
    import torch
    from torch import nn

    class ReIdNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            w = width
            self.features = nn.Sequential(
                nn.Conv2d(3, w, 3, padding=1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True),
                nn.MaxPool2d(2),
                nn.Conv2d(w, 2 * w, 3, padding=1, bias=False), nn.BatchNorm2d(2 * w),
                nn.ReLU(inplace=True), nn.MaxPool2d(2),
                nn.Conv2d(2 * w, 4 * w, 3, padding=1, bias=False), nn.BatchNorm2d(4 * w),
                nn.ReLU(inplace=True),
            )
            self.head = nn.Linear(4 * w, feature_dim)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            x = self.features(x)
            return self.head(torch.flatten(nn.functional.adaptive_avg_pool2d(x, 1), 1))

    return ReIdNet()


class TorchEmbedder(Embedder):
    """A ReID CNN loaded from ``path``: a TorchScript archive (``torch.jit.save``) taking
    (N, 3, H, W) and returning (N, D), or a state dict (``torch.save(model.state_dict())``,
    optionally under a ``"state_dict"`` key) of :func:`reid_net`. Runs on the CPU unless
    ``device`` says otherwise. Any problem with the file is a one-line UserError."""

    name = "torch"

    def __init__(self, path: str | Path, input_size_wh: tuple[int, int] = (64, 128),
                 device: str = "cpu") -> None:
        try:
            import torch
        except ImportError:
            raise UserError("embedder torch:PATH needs PyTorch (pip install -e '.[perception]' in "
                            "the V-CAS checkout, or make venv)") from None
        import cv2

        self._torch, self._cv2 = torch, cv2
        self.path = Path(path)
        self.input_size_wh = input_size_wh
        self.device = device
        if not self.path.is_file():
            raise UserError(f"embedder torch:{path}: no such file")
        self.model = self._load()
        self.model.eval()
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        self._mean, self._std = mean.to(device), std.to(device)

    def _load(self):
        import warnings

        torch = self._torch
        try:
            with warnings.catch_warnings():  # TorchScript is deprecated in torch 2.x, still loads
                warnings.simplefilter("ignore", DeprecationWarning)
                return torch.jit.load(str(self.path), map_location=self.device)
        except Exception:  # noqa: BLE001 - not TorchScript: try a state dict below
            pass
        try:
            sd = torch.load(str(self.path), map_location=self.device, weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unpickling problem is the user's file
            raise UserError(f"embedder torch:{self.path}: neither a TorchScript file nor a "
                            f"state dict ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
        if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
            sd = sd["state_dict"]
        if not isinstance(sd, dict) or "features.0.weight" not in sd or "head.weight" not in sd:
            raise UserError(f"embedder torch:{self.path}: a state dict must be one of "
                            "vcas.track.reid_net (keys features.0.weight ... head.weight)")
        width = int(sd["features.0.weight"].shape[0])
        feature_dim = int(sd["head.weight"].shape[0])
        model = reid_net(feature_dim=feature_dim, width=width)
        try:
            model.load_state_dict(sd, strict=True)
        except RuntimeError as exc:
            raise UserError(f"embedder torch:{self.path}: state dict does not fit reid_net("
                            f"feature_dim={feature_dim}, width={width}): "
                            f"{str(exc).splitlines()[0]}") from None
        return model.to(self.device)

    def embed(self, image: np.ndarray, boxes_xyxy: np.ndarray) -> np.ndarray:
        torch, cv2 = self._torch, self._cv2
        n = len(boxes_xyxy)
        w, h = self.input_size_wh
        batch = np.zeros((n, h, w, 3), np.float32)
        ok = np.zeros(n, bool)
        for i, crop in enumerate(_crops(image, boxes_xyxy)):
            if crop is None:
                continue
            batch[i] = cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)[..., ::-1] / 255.0
            ok[i] = True
        if not ok.any():
            return np.zeros((n, 1), np.float32)
        with torch.inference_mode():
            x = torch.from_numpy(batch[ok]).permute(0, 3, 1, 2).to(self.device)
            feats = self.model((x - self._mean) / self._std)
            feats = feats.reshape(len(x), -1).float().cpu().numpy()
        out = np.zeros((n, feats.shape[1]), np.float32)
        out[ok] = feats
        return _l2(out)


def make_embedder(spec: str, config: "TrackerConfig | None" = None) -> Embedder | None:
    """``"none"`` -> None (motion only), ``"hist"`` -> HistogramEmbedder, ``"torch:PATH"`` ->
    TorchEmbedder. Anything else is a UserError."""
    cfg = config or TrackerConfig()
    if spec == "none":
        return None
    if spec == "hist":
        return HistogramEmbedder(cfg.hist_bins_hue, cfg.hist_bins_saturation)
    if isinstance(spec, str) and spec.startswith("torch:") and spec[6:]:
        return TorchEmbedder(spec[6:], (cfg.torch_input_width_px, cfg.torch_input_height_px))
    raise UserError(f"unknown embedder {spec!r}: use 'none', 'hist' or 'torch:PATH'")


# -- tracks --------------------------------------------------------------------------------------
_TENTATIVE, _CONFIRMED, _DELETED = 1, 2, 3
_NOISE_CACHE: dict = {}


def _noise_bases(cfg: TrackerConfig) -> tuple[np.ndarray, ...]:
    """DeepSORT's noise as ``base_h2 * h^2 + base_c`` (diagonal matrices), for Q (per reference
    frame), R and the initial P; rates are per second, hence the factor ``fr``. Cached per config
    because building diagonals per track per frame costs more than the filter step itself."""
    key = (cfg.std_weight_position, cfg.std_weight_velocity, cfg.reference_fps_hz)
    got = _NOISE_CACHE.get(key)
    if got is None:
        wp, wv, fr = key
        q_std_h = np.array([wp, wp, 0, wp, wv * fr, wv * fr, 0, wv * fr])
        q_std_c = np.array([0, 0, 1e-2, 0, 0, 0, 1e-5 * fr, 0])
        r_std_h = np.array([wp, wp, 0, wp])
        r_std_c = np.array([0, 0, 1e-1, 0])
        p_std_h = np.array([2 * wp, 2 * wp, 0, 2 * wp, 10 * wv * fr, 10 * wv * fr, 0, 10 * wv * fr])
        p_std_c = np.array([0, 0, 1e-2, 0, 0, 0, 1e-5 * fr, 0])
        got = tuple(np.diag(v ** 2) for v in (q_std_h, q_std_c, r_std_h, r_std_c, p_std_h, p_std_c))
        _NOISE_CACHE[key] = got
    return got


class _KalmanTrack:
    """One DeepSORT track: a filterpy KalmanFilter on [cx, cy, a, h, vx, vy, va, vh]."""

    __slots__ = ("track_id", "camera_id", "class_name", "score", "kf", "hits", "age",
                 "time_since_update", "state", "features", "history", "_cfg", "_noise", "_R",
                 "_hist_tuple")

    def __init__(self, track_id: int, xyah: np.ndarray, camera_id: int, class_name: str,
                 score: float, t: float, xyxy: np.ndarray, feature, cfg: TrackerConfig) -> None:
        self.track_id = track_id
        self.camera_id = camera_id
        self.class_name = class_name
        self.score = score
        self._cfg = cfg
        self._noise = _noise_bases(cfg)
        kf = KalmanFilter(dim_x=8, dim_z=4)
        kf.H = np.eye(4, 8)
        kf.x = np.concatenate([xyah, np.zeros(4)]).reshape(8, 1)
        h = float(xyah[3])
        p_h2, p_c = self._noise[4:6]
        kf.P = p_h2 * (h * h) + p_c
        self.kf = kf
        self._R = self._measurement_noise()
        self.hits = 1
        self.age = 1
        self.time_since_update = 0
        self.state = _TENTATIVE if cfg.n_init_frames > 1 else _CONFIRMED
        self.features: deque = deque(maxlen=cfg.gallery_budget)
        if feature is not None:
            self.features.append(feature)
        self.history: deque = deque(maxlen=cfg.history_length)
        self.history.append((t, *map(float, xyxy)))
        self._hist_tuple: tuple | None = None

    def _measurement_noise(self) -> np.ndarray:
        h = max(float(self.kf.x[3, 0]), 1.0)
        r_h2, r_c = self._noise[2:4]
        return r_h2 * (h * h) + r_c

    def update(self, xyah: np.ndarray, t: float, xyxy: np.ndarray, class_name: str, score: float,
               feature) -> None:
        self.kf.update(xyah.reshape(4, 1), R=self._R)
        if feature is not None:
            self.features.append(feature)
        self.history.append((t, *map(float, xyxy)))
        self._hist_tuple = None
        self.class_name = class_name
        self.score = score
        self.hits += 1
        self.time_since_update = 0
        if self.state == _TENTATIVE and self.hits >= self._cfg.n_init_frames:
            self.state = _CONFIRMED

    def mark_missed(self) -> None:
        if self.state == _TENTATIVE or self.time_since_update > self._cfg.max_age_frames:
            self.state = _DELETED

    def to_track(self) -> Track:
        x = self.kf.x[:, 0]
        if self._hist_tuple is None:  # rebuilt only when the history changed
            self._hist_tuple = tuple(self.history)
        return Track(
            track_id=self.track_id, xyxy=_xyah_to_xyxy(x), camera_id=self.camera_id,
            class_name=self.class_name, score=self.score, age_frames=self.age, hits=self.hits,
            time_since_update=self.time_since_update, confirmed=self.state == _CONFIRMED,
            velocity_px_s=(float(x[4]), float(x[5])), history=self._hist_tuple)


# -- the tracker ---------------------------------------------------------------------------------
class DeepSortTracker:
    """``update(dets, frame=None) -> Tracks`` once per stitched frame, timestamps increasing.

    ``frame`` (a StitchedFrame, or a plain BGR image) is needed by image embedders and lets boxes
    be clipped to their camera's tile. ``embedder`` overrides ``config.embedder`` with a ready
    :class:`Embedder` (tests, or sharing one network between trackers).
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(), embedder: Embedder | None | str = "config"):
        self.config = config
        self.embedder = make_embedder(config.embedder, config) if embedder == "config" else embedder
        self._tracks: list[_KalmanTrack] = []
        self._proj = (np.zeros((0, 4)), np.zeros((0, 4, 4)))  # H x, H P H^T + R after predict
        self._next_id = 1
        self._t_last: float | None = None
        self.dropped_detections = 0  # garbage rows dropped so far (for logs and tests)

    @property
    def gate(self) -> float:
        return CHI2_95_4DOF

    def reset(self) -> None:
        self._tracks.clear()
        self._t_last = None

    # -- input hygiene ---------------------------------------------------------------------
    def _clean(self, dets: Detections, frame) -> Detections:
        if len(dets) == 0:
            return dets
        xyxy = dets.xyxy.copy()
        cam = dets.camera_id.copy()
        keep = np.isfinite(xyxy).all(axis=1) & (dets.score >= self.config.min_score)
        if isinstance(frame, StitchedFrame):
            tiles = {t.camera_id: t for t in frame.tiles}
            for c in np.unique(cam).tolist():
                sel = cam == c
                t = tiles.get(c)
                if t is None:
                    if c == -1:  # unknown camera: take the tile under the box centre
                        for j in np.flatnonzero(sel):
                            tt = frame.tile_of_x((xyxy[j, 0] + xyxy[j, 2]) / 2)
                            if tt is None:
                                keep[j] = False
                            else:
                                cam[j] = tt.camera_id
                                xyxy[j, [0, 2]] = np.clip(xyxy[j, [0, 2]], tt.x_offset_px,
                                                          tt.x_offset_px + tt.width_px)
                                xyxy[j, [1, 3]] = np.clip(xyxy[j, [1, 3]], tt.y_offset_px,
                                                          tt.y_offset_px + tt.height_px)
                    else:
                        keep &= ~sel
                    continue
                xyxy[sel, 0::2] = np.clip(xyxy[sel, 0::2], t.x_offset_px, t.x_offset_px + t.width_px)
                xyxy[sel, 1::2] = np.clip(xyxy[sel, 1::2], t.y_offset_px, t.y_offset_px + t.height_px)
        elif isinstance(frame, np.ndarray) and frame.ndim >= 2:  # a plain image: clip to it
            h, w = frame.shape[:2]
            xyxy[:, 0::2] = np.clip(xyxy[:, 0::2], 0, w)
            xyxy[:, 1::2] = np.clip(xyxy[:, 1::2], 0, h)
        keep &= (xyxy[:, 2] - xyxy[:, 0] > 0.5) & (xyxy[:, 3] - xyxy[:, 1] >= self.config.min_box_height_px)
        self.dropped_detections += int((~keep).sum())
        return Detections(xyxy[keep], dets.score[keep], dets.class_id[keep], dets.class_name[keep],
                          cam[keep], dets.timestamp_s, dets.frame_index)

    # -- one frame -------------------------------------------------------------------------
    def update(self, dets: Detections, frame: StitchedFrame | np.ndarray | None = None,
               timestamp_s: float | None = None, assume_clean: bool = False) -> Tracks:
        """One frame: predict every track to ``timestamp_s`` (default: the detections'), match,
        update, start and delete tracks. Returns every live track, tentative ones included
        (``Track.confirmed`` tells), coasting ones with their predicted box.

        ``assume_clean``: the caller has already clipped the boxes to their tiles and dropped bad
        camera ids (PerceptionBackend does), so only the score and size limits are applied."""
        t = dets.timestamp_s if timestamp_s is None else float(timestamp_s)
        if not math.isfinite(t):
            raise ValueError("timestamp_s must be finite")
        fr = self.config.reference_fps_hz
        if self._t_last is None or not (t > self._t_last):
            # no usable time step (first frame, or a timestamp that did not advance): one
            # nominal frame, so a replay with constant timestamps still tracks
            dt = 1.0 / fr
        else:
            dt = t - self._t_last
        self._t_last = t if self._t_last is None else max(t, self._t_last)

        dets = self._clean(dets, None if assume_clean else frame)
        self._predict_all(dt, count=True)

        image = frame.image if isinstance(frame, StitchedFrame) else frame
        feats = None
        if self.embedder is not None and len(dets) and image is not None:
            feats = self.embedder.embed(image, dets.xyxy)

        matches, unmatched_tracks, unmatched_dets = self._match(dets, feats)
        xyah = _xyxy_to_xyah(dets.xyxy) if len(dets) else np.zeros((0, 4))
        for ti, di in matches:
            self._tracks[ti].update(xyah[di], t, dets.xyxy[di], str(dets.class_name[di]),
                                    float(dets.score[di]), None if feats is None else feats[di])
        for ti in unmatched_tracks:
            self._tracks[ti].mark_missed()
        for di in unmatched_dets:
            self._tracks.append(_KalmanTrack(
                self._next_id, xyah[di], int(dets.camera_id[di]), str(dets.class_name[di]),
                float(dets.score[di]), t, dets.xyxy[di], None if feats is None else feats[di],
                self.config))
            self._next_id += 1
        self._tracks = [trk for trk in self._tracks if trk.state != _DELETED]
        return Tracks(tuple(trk.to_track() for trk in self._tracks), t, dets.frame_index)

    def predict(self, timestamp_s: float, frame_index: int = 0) -> Tracks:
        """A frame without detections by design (the detector runs on alternate frames): every
        track's filter is carried to ``timestamp_s``, but nothing counts as a miss (age, hits and
        ``time_since_update`` stay), so the next :meth:`update` predicts on from here."""
        t = float(timestamp_s)
        if not math.isfinite(t):
            raise ValueError("timestamp_s must be finite")
        if self._t_last is not None and t > self._t_last:
            self._predict_all(t - self._t_last, count=False)
            self._t_last = t
        return Tracks(tuple(trk.to_track() for trk in self._tracks), t, frame_index)

    def _predict_all(self, dt: float, count: bool) -> None:
        """Kalman predict of every track to the new time, in one batched step.

        The equations are filterpy's ``KalmanFilter.predict`` (x = F x, P = F P F^T + Q, prior
        saved) with DeepSORT's height-scaled Q; they are evaluated for all tracks at once and
        written into each track's ``KalmanFilter``, because one ``predict`` call per track costs
        more than the whole batch (bench/tracking.py). The update stays filterpy's own. The
        projected measurements (H x, H P H^T + R) are kept for this frame's gating."""
        tracks = self._tracks
        if not tracks:
            self._proj = (np.zeros((0, 4)), np.zeros((0, 4, 4)))
            return
        q_h2, q_c, r_h2, r_c = _noise_bases(self.config)[:4]
        F = np.eye(8)
        F[:4, 4:] = np.eye(4) * dt
        X = np.stack([trk.kf.x for trk in tracks])  # (n, 8, 1)
        P = np.stack([trk.kf.P for trk in tracks])  # (n, 8, 8)
        h = np.maximum(X[:, 3, 0], 1.0)
        X = F @ X
        # DeepSORT's per-frame noise at the reference rate, accumulated over dt
        P = F @ P @ F.T + (q_h2 * (h * h)[:, None, None] + q_c) * (dt * self.config.reference_fps_hz)
        h = np.maximum(X[:, 3, 0], 1.0)
        R = r_h2 * (h * h)[:, None, None] + r_c
        for i, trk in enumerate(tracks):
            kf = trk.kf
            kf.x, kf.P = X[i], P[i]
            kf.x_prior, kf.P_prior = kf.x.copy(), kf.P.copy()
            trk._R = R[i]
            if count:
                trk.age += 1
                trk.time_since_update += 1
        self._proj = (X[:, :4, 0].copy(), P[:, :4, :4] + R)

    # -- association -----------------------------------------------------------------------
    def _gating(self, track_idx: list[int], dets: Detections) -> np.ndarray:
        """(T, D) squared Mahalanobis distances, infinite across cameras."""
        if not track_idx or not len(dets):
            return np.zeros((len(track_idx), len(dets)))
        z = _xyxy_to_xyah(dets.xyxy)
        # this frame's projected measurements, from _predict_all (tracks are still in that order)
        means = self._proj[0][track_idx]
        covs = self._proj[1][track_idx]
        L = np.linalg.cholesky(covs)  # (T, 4, 4)
        diff = z[None, :, :] - means[:, None, :]  # (T, D, 4)
        sol = np.linalg.solve(L, np.transpose(diff, (0, 2, 1)))  # L y = d  -> (T, 4, D)
        d2 = (sol ** 2).sum(axis=1)
        cams = np.array([self._tracks[ti].camera_id for ti in track_idx])
        d2[cams[:, None] != dets.camera_id[None, :]] = np.inf
        return d2

    def _appearance(self, track_idx: list[int], feats: np.ndarray) -> np.ndarray:
        cost = np.ones((len(track_idx), len(feats)))
        for k, ti in enumerate(track_idx):
            gal = self._tracks[ti].features
            if gal:
                sims = np.asarray(gal) @ feats.T
                cost[k] = 1.0 - sims.max(axis=0)
        return cost

    @staticmethod
    def _assign(cost: np.ndarray, max_cost: float, track_idx: list[int], det_idx: list[int]):
        if not track_idx or not det_idx:
            return [], list(track_idx), list(det_idx)
        c = np.where(np.isfinite(cost) & (cost <= max_cost), cost, max_cost + 1e-5)
        c = np.minimum(c, _INFTY)
        rows, cols = linear_sum_assignment(c)
        matches, mt, md = [], set(), set()
        for r, col in zip(rows.tolist(), cols.tolist()):
            if c[r, col] <= max_cost:
                matches.append((track_idx[r], det_idx[col]))
                mt.add(r)
                md.add(col)
        return (matches, [t for k, t in enumerate(track_idx) if k not in mt],
                [d for k, d in enumerate(det_idx) if k not in md])

    def _match(self, dets: Detections, feats: np.ndarray | None):
        cfg = self.config
        n_det = len(dets)
        confirmed = [i for i, t in enumerate(self._tracks) if t.state == _CONFIRMED]
        unconfirmed = [i for i, t in enumerate(self._tracks) if t.state != _CONFIRMED]
        unmatched_dets = list(range(n_det))
        matches: list[tuple[int, int]] = []
        d2_all = self._gating(confirmed, dets)
        row_of = {ti: k for k, ti in enumerate(confirmed)}
        appearance = feats is not None and feats.ndim == 2 and len(feats) == n_det
        app_all = self._appearance(confirmed, feats) if appearance and confirmed else None

        # matching cascade: most recently seen first
        levels = sorted({self._tracks[i].time_since_update for i in confirmed})
        for level in levels:
            if not unmatched_dets:
                break
            tracks_l = [i for i in confirmed if self._tracks[i].time_since_update == level]
            rows = [row_of[i] for i in tracks_l]
            d2 = d2_all[np.ix_(rows, unmatched_dets)]
            if app_all is not None:
                cost = app_all[np.ix_(rows, unmatched_dets)].copy()
                max_cost = cfg.max_cosine_distance
            else:
                cost = d2 / CHI2_95_4DOF
                max_cost = 1.0
            cost[d2 > CHI2_95_4DOF] = np.inf
            m, _, unmatched_dets = self._assign(cost, max_cost, tracks_l, unmatched_dets)
            matches += m
        matched_tracks = {ti for ti, _ in matches}
        unmatched_a = [i for i in confirmed if i not in matched_tracks]

        # IoU stage: unconfirmed tracks and those missed exactly one frame
        iou_candidates = unconfirmed + [i for i in unmatched_a if self._tracks[i].time_since_update == 1]
        unmatched_a = [i for i in unmatched_a if self._tracks[i].time_since_update != 1]
        if iou_candidates and unmatched_dets:
            tb = np.array([_xyah_to_xyxy(self._tracks[i].kf.x[:, 0]) for i in iou_candidates])
            cost = 1.0 - iou_matrix(tb, dets.xyxy[unmatched_dets])
            cams = np.array([self._tracks[i].camera_id for i in iou_candidates])
            cost[cams[:, None] != dets.camera_id[unmatched_dets][None, :]] = np.inf
            m, unmatched_b, unmatched_dets = self._assign(cost, cfg.max_iou_distance,
                                                          iou_candidates, unmatched_dets)
            matches += m
        else:
            unmatched_b = iou_candidates
        return matches, unmatched_a + unmatched_b, unmatched_dets
