"""Appearance embedders of the DeepSORT tracker (vcas.track): boxes of a frame -> one
L2-normalised feature row each, for the tracker's cosine matching cascade.

``TrackerConfig.embedder`` picks one: ``"none"`` (motion only, the CPU default: no embedder),
``"hist"`` (:class:`HistogramEmbedder`, an HSV colour histogram of the crop, needs the frame
image) and ``"torch:PATH"`` (:class:`TorchEmbedder`, a ReID CNN from a TorchScript file or a state
dict of :func:`reid_net`; torch is imported only then). Import them from ``vcas.track`` or here.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vcas.errors import UserError

if TYPE_CHECKING:  # pragma: no cover
    from vcas.track import TrackerConfig

__all__ = ["Embedder", "HistogramEmbedder", "TorchEmbedder", "make_embedder", "reid_net"]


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
    if config is None:
        from vcas.track import TrackerConfig  # vcas.track imports this module

        config = TrackerConfig()
    cfg = config
    if spec == "none":
        return None
    if spec == "hist":
        return HistogramEmbedder(cfg.hist_bins_hue, cfg.hist_bins_saturation)
    if isinstance(spec, str) and spec.startswith("torch:") and spec[6:]:
        return TorchEmbedder(spec[6:], (cfg.torch_input_width_px, cfg.torch_input_height_px))
    raise UserError(f"unknown embedder {spec!r}: use 'none', 'hist' or 'torch:PATH'")
