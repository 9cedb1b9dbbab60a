"""Camera ingest, the sources: the ``[cameras]`` configuration (:class:`IngestConfig`), what a
``--source`` names (:func:`classify_source`), the reconnect backoff and the frozen-image detector
(:class:`FreezeDetector`). Part of vcas.ingest (see there); every name is importable from
``vcas.ingest``.
"""
from __future__ import annotations

import math
import os
import re
import zlib
from dataclasses import dataclass
from typing import Literal

# FFmpeg prints decoder complaints ("header damaged") straight to stderr; we count corrupt
# frames ourselves and report them as one warning, so silence its own log unless asked for.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


DEFAULT_NAMES = ("left", "center", "right")
#: largest tile side (px): 4096 is beyond any camera a car carries (4K is 3840x2160), and a
#: stitched frame of three 4096x4096 tiles is already 150 MB
MAX_TILE_SIDE_PX = 4096
SourceKind = Literal["device", "file", "url", "gstreamer"]


@dataclass(frozen=True, slots=True)
class IngestConfig:
    """``[cameras]`` section of the config file."""

    tile_width_px: int = 640
    tile_height_px: int = 360
    # camera sources in rig order (left, center, right); ``vcas run --source`` overrides them.
    # A device index may be an integer (0) or a string ("0"); anything else is a string.
    sources: tuple[str | int, ...] = ()
    names: tuple[str, ...] = DEFAULT_NAMES
    # false: files are read offline (every frame once, as fast as possible); true: real time
    live: bool = False
    # frame rate assumed when the source does not report one (devices, some RTSP streams)
    default_fps_hz: float = 30.0
    # stale after this many frame periods without a new (different) frame
    freeze_periods: int = 10
    # reconnect backoff: initial * 2**attempt, capped at max; 0 attempts = retry for ever
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 8.0
    reconnect_max_attempts: int = 0
    # a file read that fails this many times in a row is its end (decoders skip bad frames)
    max_consecutive_read_failures: int = 10
    # offline: frames buffered per camera ahead of the consumer (memory: W x H x 3 bytes each)
    queue_frames: int = 8
    # live: how long MultiCamera.read waits for every healthy camera, in frame periods
    sync_wait_periods: float = 1.5

    def __post_init__(self) -> None:
        if self.tile_width_px <= 0 or self.tile_height_px <= 0:
            raise ValueError("tile_width_px and tile_height_px must be > 0")
        if self.tile_width_px > MAX_TILE_SIDE_PX or self.tile_height_px > MAX_TILE_SIDE_PX:
            raise ValueError(f"tile size {self.tile_width_px}x{self.tile_height_px} is too large: "
                             f"tile_width_px and tile_height_px must be at most "
                             f"{MAX_TILE_SIDE_PX} (--tile-size WxH, [cameras])")
        if self.default_fps_hz <= 0 or not math.isfinite(self.default_fps_hz):
            raise ValueError("default_fps_hz must be > 0")
        if self.freeze_periods < 1:
            raise ValueError("freeze_periods must be >= 1")
        if not (0 < self.reconnect_initial_s <= self.reconnect_max_s):
            raise ValueError("need 0 < reconnect_initial_s <= reconnect_max_s")
        if self.reconnect_max_attempts < 0 or self.max_consecutive_read_failures < 1:
            raise ValueError("reconnect_max_attempts must be >= 0, "
                             "max_consecutive_read_failures >= 1")
        if self.queue_frames < 1 or self.sync_wait_periods <= 0:
            raise ValueError("queue_frames must be >= 1 and sync_wait_periods > 0")
        for i, src in enumerate(self.sources):
            if isinstance(src, bool) or not isinstance(src, (str, int)) \
                    or (isinstance(src, int) and src < 0) or (isinstance(src, str) and not src.strip()):
                raise ValueError(f"sources[{i}] must be a device index (an integer >= 0) or a "
                                 f"non-empty file, URL or pipeline string, got {src!r}")
        if not self.names or len(set(self.names)) != len(self.names):
            raise ValueError(f"camera names must be unique and non-empty, got {self.names}")

    @property
    def tile_size_wh(self) -> tuple[int, int]:
        return (self.tile_width_px, self.tile_height_px)


# ----------------------------------------------------------------------------------------------
# pure helpers
# ----------------------------------------------------------------------------------------------
def classify_source(source: str | int) -> tuple[SourceKind, str | int]:
    """What a ``--source`` string names, and the argument for ``cv2.VideoCapture``.

    ``"0"`` -> device 0; ``rtsp://``, ``http(s)://``, ``udp://`` -> url; a string containing
    ``" ! "`` (gst-launch syntax) -> GStreamer pipeline; anything else -> a file path.
    """
    if isinstance(source, int):
        return "device", source
    s = str(source).strip()
    if re.fullmatch(r"\d+", s):
        return "device", int(s)
    if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*://", s) and not s.lower().startswith("file://"):
        return "url", s
    if "!" in s:
        return "gstreamer", s
    if s.lower().startswith("file://"):
        s = s[len("file://"):]
    return "file", s


def reconnect_delay_s(attempt: int, initial_s: float, max_s: float) -> float:
    """Exponential backoff: ``initial * 2**attempt`` seconds, capped at ``max_s``."""
    if attempt < 0:
        raise ValueError("attempt must be >= 0")
    return min(max_s, initial_s * 2.0 ** min(attempt, 62))


def _signature(image: np.ndarray) -> int:
    # A frozen encoder repeats the same buffer bit for bit; a live sensor never does (noise).
    # A CRC of every 8th pixel is enough to tell and costs microseconds.
    return zlib.crc32(np.ascontiguousarray(image[::8, ::8]).data)


class FreezeDetector:
    """Stale after ``periods`` frame periods without a *new* frame (none, or only identical ones).

    Pure logic with injected times: live streams feed the wall clock, offline files media time
    (frame index / fps), so a recorded freeze is detected the same way in a replay.
    """

    def __init__(self, period_s: float, periods: int) -> None:
        if period_s <= 0 or periods < 1:
            raise ValueError("period_s must be > 0 and periods >= 1")
        self.period_s = period_s
        self.periods = periods
        self._last_sig: int | None = None
        self._last_new_s: float | None = None
        self._start_s: float | None = None
        self.identical_run = 0

    def start(self, now_s: float) -> None:
        self._start_s = now_s

    def on_frame(self, now_s: float, image: np.ndarray) -> bool:
        """Record a frame; returns True when it differs from the previous one."""
        sig = _signature(image)
        new = sig != self._last_sig
        if new:
            self._last_sig = sig
            self._last_new_s = now_s
            self.identical_run = 0
        else:
            self.identical_run += 1
        return new

    def stale(self, now_s: float) -> bool:
        ref = self._last_new_s if self._last_new_s is not None else self._start_s
        if ref is None:
            return False
        # the tolerance keeps exactly N periods (in media time) from flipping on float error
        return now_s - ref > self.periods * self.period_s * (1 + 1e-9)


_GSTREAMER: bool | None = None


def _has_gstreamer() -> bool:
    global _GSTREAMER
    if _GSTREAMER is None:
        info = cv2.getBuildInformation()
        _GSTREAMER = bool(re.search(r"GStreamer:\s+YES", info))
    return _GSTREAMER
