"""Camera ingest, the stitching (the paper's fusion): every camera image resized to one tile size and
the tiles concatenated left | centre | right (:func:`stitch`); a stitched-frame box mapped back to
its camera and tile pixels (:func:`camera_of_box`, :func:`assign_cameras`). Part of vcas.ingest
(see there); every name is importable from ``vcas.ingest``.
"""
from __future__ import annotations

import os
from typing import Sequence

# FFmpeg prints decoder complaints ("header damaged") straight to stderr; we count corrupt
# frames ourselves and report them as one warning, so silence its own log unless asked for.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from vcas.ingest_sources import DEFAULT_NAMES  # noqa: E402
from vcas.types import CameraTile, Detections, StitchedFrame  # noqa: E402


def _to_bgr(image: np.ndarray) -> np.ndarray | None:
    """A decoded image as HxWx3 uint8 BGR, or None when it is not an image (corrupt)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.size == 0:
        return None
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    return None


def stitch(images: Sequence[np.ndarray | None], tile_size_wh: tuple[int, int],
           timestamp_s: float, frame_index: int = 0, names: Sequence[str] | None = None,
           sources: Sequence[str] | None = None, ok: Sequence[bool] | None = None,
           capture_timestamps_s: Sequence[float] | None = None) -> StitchedFrame:
    """Resize every camera image to ``tile_size_wh`` and concatenate them left to right.

    ``None`` (no frame), an unusable array or ``ok[i] = False`` (stale) gives a black tile with
    ``CameraTile.ok=False``; the layout never shifts. Pure: no state, no clock.
    Downscaling uses INTER_AREA (no aliasing), upscaling INTER_LINEAR.
    """
    w, h = int(tile_size_wh[0]), int(tile_size_wh[1])
    n = len(images)
    if n == 0:
        raise ValueError("stitch needs at least one image slot")
    if w <= 0 or h <= 0:
        raise ValueError("tile size must be positive")
    names = list(names) if names is not None else [
        DEFAULT_NAMES[i] if n == 3 else f"cam{i}" for i in range(n)]
    if n == 1 and names == ["cam0"]:
        names = ["center"]
    sources = list(sources) if sources is not None else [""] * n
    if len(names) != n or len(sources) != n or (ok is not None and len(ok) != n):
        raise ValueError("names, sources and ok must have one entry per image")
    canvas = np.zeros((h, w * n, 3), np.uint8)
    tiles = []
    for i, img in enumerate(images):
        bgr = _to_bgr(img) if img is not None else None
        tile_ok = bgr is not None and (ok is None or bool(ok[i]))
        if tile_ok:
            ih, iw = bgr.shape[:2]
            if (iw, ih) == (w, h):
                canvas[:, i * w:(i + 1) * w] = bgr
            else:
                interp = cv2.INTER_AREA if iw >= w and ih >= h else cv2.INTER_LINEAR
                canvas[:, i * w:(i + 1) * w] = cv2.resize(bgr, (w, h), interpolation=interp)
        tiles.append(CameraTile(camera_id=i, name=str(names[i]), source=str(sources[i]),
                                x_offset_px=i * w, y_offset_px=0, width_px=w, height_px=h,
                                ok=tile_ok))
    caps = tuple(float(t) for t in capture_timestamps_s) if capture_timestamps_s is not None else ()
    return StitchedFrame(canvas, tuple(tiles), float(timestamp_s), int(frame_index), caps)


def camera_of_box(frame: StitchedFrame, xyxy: Sequence[float]) -> tuple[int, tuple[float, ...]]:
    """Which camera a stitched-frame box belongs to, and the box in that tile's own pixels.

    The tile holding the box centre wins; the box is clipped to that tile (a box straddling a
    seam in stitched mode belongs to one camera only). Returns ``(-1, box)`` when the centre lies
    outside every tile.
    """
    x1, y1, x2, y2 = (float(v) for v in xyxy)
    tile = frame.tile_of_x((x1 + x2) / 2)
    if tile is None:
        return -1, (x1, y1, x2, y2)
    ox, oy = tile.x_offset_px, tile.y_offset_px
    lx1 = min(max(x1 - ox, 0.0), tile.width_px)
    lx2 = min(max(x2 - ox, 0.0), tile.width_px)
    ly1 = min(max(y1 - oy, 0.0), tile.height_px)
    ly2 = min(max(y2 - oy, 0.0), tile.height_px)
    return tile.camera_id, (lx1, ly1, lx2, ly2)


def assign_cameras(dets: Detections, frame: StitchedFrame) -> Detections:
    """Set ``camera_id`` of every box from the tile holding its centre and clip the box to that
    tile (stitched coordinates). Boxes whose centre lies outside every tile are dropped."""
    if len(dets) == 0:
        return dets
    cx = (dets.xyxy[:, 0] + dets.xyxy[:, 2]) / 2
    cam = np.full(len(dets), -1, np.int64)
    xyxy = dets.xyxy.copy()
    for t in frame.tiles:
        inside = (cx >= t.x_offset_px) & (cx < t.x_offset_px + t.width_px)
        cam[inside] = t.camera_id
        xyxy[inside, 0::2] = np.clip(xyxy[inside, 0::2], t.x_offset_px, t.x_offset_px + t.width_px)
        xyxy[inside, 1::2] = np.clip(xyxy[inside, 1::2], t.y_offset_px, t.y_offset_px + t.height_px)
    keep = cam >= 0
    return Detections.sanitized(xyxy[keep], dets.score[keep], dets.class_id[keep],
                                dets.class_name[keep], cam[keep], dets.timestamp_s,
                                dets.frame_index, role=dets.role[keep])
