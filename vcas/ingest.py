"""Camera ingest: the first stage of the perception core.

    sources (device / file / RTSP / GStreamer) --CameraStream x N (one thread each)-->
    latest (live) or next (offline) frame per camera --stitch()--> StitchedFrame --> vcas.detect

Each :class:`CameraStream` owns one ``cv2.VideoCapture`` in its own thread, so a slow or hung
camera never blocks the others, and stamps every frame with its capture time.

* ``live`` mode (a car): latest-frame semantics. The consumer always gets the newest frame of
  each camera and older ones are dropped, so the pipeline never falls behind real time. Files
  are paced at their own frame rate, as if they were a camera.
* offline mode (files, the default for files): every decoded frame is delivered exactly once, in
  order, as fast as the consumer takes them (a bounded queue blocks the reader instead of
  dropping), so frames in == frames out and results are reproducible. Timestamps are media time
  (frame index / fps) so speeds and TTC do not depend on the machine's speed.

Faults are reported, never hidden: a stream that stops delivering is reconnected with an
exponential backoff (live sources), a stream delivering no new or only identical frames for
``freeze_periods`` frame periods is *stale*, a frame that cannot be decoded is skipped and
counted. :class:`MultiCamera` keeps running on the remaining cameras: a dropped or stale camera
keeps its tile (blank image, ``CameraTile.ok=False``) so the stitched layout never shifts, its
state is in :attr:`MultiCamera.health`, and every state change is logged once.

A file's lost frames are one number (``CameraHealth.corrupt_frames``, the end-of-file warning):
the frames skipped as undecodable plus, at the end, the rest of what the container announced
(a truncated file), so frames read + corrupt = frames announced. A partly readable file is a
warning with that count; a file from which not a single frame can be decoded is a UserError
(one line, non-zero exit) from :meth:`MultiCamera.start`.

Tiles are at most ``MAX_TILE_SIDE_PX`` (4096) on each side (:class:`IngestConfig`).

Stitching (the paper's fusion): every camera image is resized to one tile size (default 640x360,
the 16:9 of a 1280x720 camera) and the tiles are concatenated left | centre | right. Tile ``i``
sits at x offset ``i * W``; :func:`camera_of_box` maps a stitched-frame box back to its camera
and tile-local pixels, which is what the per-camera calibration (:mod:`vcas.geometry`) expects.
"""
from __future__ import annotations

import logging
import math
import os
import queue
import re
import threading
import time
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Literal, Sequence

# FFmpeg prints decoder complaints ("header damaged") straight to stderr; we count corrupt
# frames ourselves and report them as one warning, so silence its own log unless asked for.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from vcas.errors import UserError  # noqa: E402
from vcas.types import CameraTile, Detections, StitchedFrame  # noqa: E402

__all__ = [
    "CameraHealth",
    "CameraStream",
    "CapturedFrame",
    "FreezeDetector",
    "IngestConfig",
    "MAX_TILE_SIDE_PX",
    "MultiCamera",
    "SourceKind",
    "assign_cameras",
    "camera_of_box",
    "classify_source",
    "reconnect_delay_s",
    "stitch",
]

log = logging.getLogger("vcas.ingest")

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


# ----------------------------------------------------------------------------------------------
# one camera
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class CapturedFrame:
    """One decoded camera image with its capture time."""

    image: np.ndarray  # H x W x 3 uint8 BGR, the camera's own size
    timestamp_s: float  # live: clock() at capture; offline: media time index / fps
    seq: int  # frames this stream has delivered before this one
    source_index: int  # position in the source (frames decoded, corrupt ones included)
    stale: bool = False  # offline: the freeze detector flagged this frame (media time)

    def __post_init__(self) -> None:
        # frozen includes the image (as vcas.types): a read-only view of the decoder's buffer
        img = self.image
        if isinstance(img, np.ndarray) and img.flags.writeable:
            view = img.view()
            view.flags.writeable = False
            object.__setattr__(self, "image", view)


@dataclass(frozen=True, slots=True)
class CameraHealth:
    """What :attr:`MultiCamera.health` reports per camera."""

    camera_id: int
    name: str
    source: str
    state: str  # "starting" | "ok" | "stale" | "reconnecting" | "ended" | "failed"
    frames: int  # frames delivered
    # frames lost: skipped as undecodable or unusable, and at the end of a file the rest of
    # what its container announced (a truncated file); frames + corrupt_frames = announced
    corrupt_frames: int
    reconnects: int
    fps_hz: float  # the source's nominal rate (or default_fps_hz)
    last_frame_age_s: float | None = None  # live only
    detail: str = ""
    # stitched frames in which this camera's tile was blank (stale, skipped, reconnecting, ...)
    # while the run went on: what perception did not see from it (MultiCamera only)
    blanked_frames: int = 0

    @property
    def ok(self) -> bool:
        return self.state == "ok"


_END = object()  # offline queue sentinel: the stream has ended


class CameraStream:
    """One camera source read by its own thread.

    ``capture_factory(arg, api_preference) -> cv2.VideoCapture``-like object (``isOpened``,
    ``read``, ``get``, ``release``) is injectable so tests can simulate failing cameras; ``clock``
    is the capture clock (``time.monotonic``).
    """

    def __init__(self, source: str | int, camera_id: int = 0, name: str | None = None,
                 config: IngestConfig = IngestConfig(), *, live: bool | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 capture_factory: Callable | None = None) -> None:
        self.config = config
        self.camera_id = camera_id
        self.name = name or (config.names[camera_id] if camera_id < len(config.names)
                             else f"cam{camera_id}")
        self.source = str(source)
        self.kind, self._arg = classify_source(source)
        self.live = config.live if live is None else live
        if self.kind != "file":
            self.live = True  # a camera or a network stream is live by nature
        self._clock = clock
        self._custom_factory = capture_factory is not None
        self._factory = capture_factory or cv2.VideoCapture
        self._cap = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Condition()
        self._latest: CapturedFrame | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_frames)
        self._state = "starting"
        self._detail = ""
        self.frames = 0
        self.corrupt_frames = 0
        self.reconnects = 0
        self.reconnect_delays_s: list[float] = []  # backoff actually used, for logs and tests
        self.fps_hz = config.default_fps_hz
        self.frame_count: int | None = None  # files: frames the container announces
        self._freeze = FreezeDetector(1.0 / self.fps_hz, config.freeze_periods)
        # log records held back (hold_log) until release_log(): MultiCamera holds them while it
        # starts, so a file that yields no frame at all is one error line, not warnings + error
        self._held: list[tuple[int, str, tuple]] | None = None

    # -- opening -------------------------------------------------------------------------------
    @property
    def label(self) -> str:
        return f"camera {self.camera_id + 1} ({self.name})"

    def _api(self) -> int:
        if self.kind == "gstreamer":
            return cv2.CAP_GSTREAMER
        if self.kind in ("file", "url"):
            return cv2.CAP_FFMPEG
        return cv2.CAP_ANY

    def _open_capture(self):
        cap = self._factory(self._arg, self._api())
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            return None
        return cap

    def open(self) -> None:
        """Open the source now; a user mistake raises one clear :class:`UserError` line."""
        prefix = f"camera {self.camera_id + 1}: cannot open '{self.source}'"
        if self.kind == "file":
            p = Path(self._arg)
            if not p.exists():
                raise UserError(f"{prefix}: no such file")
            if p.is_dir():
                raise UserError(f"{prefix}: is a directory, not a video file")
            if not os.access(p, os.R_OK):
                raise UserError(f"{prefix}: permission denied")
        if self.kind == "gstreamer" and not self._custom_factory and not _has_gstreamer():
            raise UserError(f"{prefix}: this OpenCV build has no GStreamer support "
                            "(on a Jetson use the JetPack OpenCV)")
        cap = self._open_capture()
        if cap is None:
            why = {"file": "not a video OpenCV/FFmpeg can read (corrupt or unsupported)",
                   "device": "no such camera device or it is busy",
                   "url": "stream not reachable or not a video stream",
                   "gstreamer": "the pipeline did not start"}[self.kind]
            raise UserError(f"{prefix}: {why}")
        self._cap = cap
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if math.isfinite(fps) and 1.0 <= fps <= 1000.0:
            self.fps_hz = fps
        if self.kind == "file":
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            self.frame_count = n if n > 0 else None
        self._freeze = FreezeDetector(1.0 / self.fps_hz, self.config.freeze_periods)

    def start(self) -> "CameraStream":
        if self._cap is None:
            self.open()
        self._set_state("ok")
        now = self._now_media(0) if not self.live else self._clock()
        self._freeze.start(now)
        self._thread = threading.Thread(target=self._run, name=f"vcas-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        # unblock a reader waiting on a full offline queue
        try:
            while True:
                self._queue.get_nowait()
        except queue.Empty:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        # a reader stuck inside cap.read() (a hung RTSP stream) still owns the capture; it
        # releases it itself when read returns, releasing it under its feet could crash
        if self._cap is not None and (self._thread is None or not self._thread.is_alive()):
            self._cap.release()
            self._cap = None

    # -- logging -------------------------------------------------------------------------------
    def hold_log(self) -> None:
        """Keep this stream's log records until :meth:`release_log`."""
        with self._lock:
            if self._held is None:
                self._held = []

    def release_log(self, discard: bool = False) -> None:
        """Emit (or drop) the records held since :meth:`hold_log`; log directly from now on."""
        with self._lock:
            held, self._held = self._held, None
        if not discard:
            for level, msg, args in held or ():
                log.log(level, msg, *args)

    def _log(self, level: int, msg: str, *args) -> None:
        with self._lock:
            if self._held is not None:
                self._held.append((level, msg, args))
                return
        log.log(level, msg, *args)

    # -- state ---------------------------------------------------------------------------------
    def _set_state(self, state: str, detail: str = "") -> None:
        with self._lock:
            old = self._state
            self._state, self._detail = state, detail
            self._lock.notify_all()
        if old != state and old != "starting":
            msg = f"{self.label}: {old} -> {state}" + (f" ({detail})" if detail else "")
            level = {"ok": logging.INFO, "ended": logging.DEBUG}.get(state, logging.WARNING)
            self._log(level, "%s", msg)

    def wait_first_frame(self, timeout_s: float) -> bool:
        """Wait until the reader has delivered a frame (True) or has ended without one (False);
        True on timeout (undecided: the run goes on and reports what happens)."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._lock:
            while self.frames == 0 and self._state not in ("ended", "failed"):
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return True
                self._lock.wait(min(left, 0.05))
            return self.frames > 0

    @property
    def state(self) -> str:
        """Reader state; "stale" is decided from the freeze detector at the time of asking."""
        with self._lock:
            st = self._state
        if st == "ok" and self.live and self._freeze.stale(self._clock()):
            return "stale"
        return st

    def health(self) -> CameraHealth:
        with self._lock:
            latest = self._latest
        age = None
        if self.live and latest is not None:
            age = max(0.0, self._clock() - latest.timestamp_s)
        return CameraHealth(self.camera_id, self.name, self.source, self.state, self.frames,
                            self.corrupt_frames, self.reconnects, self.fps_hz, age, self._detail)

    # -- reading (thread) ----------------------------------------------------------------------
    def _now_media(self, index: int) -> float:
        return index / self.fps_hz

    def _run(self) -> None:
        try:
            self._read_loop()
        except Exception as exc:  # a reader thread must never die silently
            log.error("%s: reader failed: %s: %s", self.label, type(exc).__name__, exc)
            self._set_state("failed", f"{type(exc).__name__}: {exc}")
        finally:
            if not self.live:
                self._put(_END)
            if self._stop.is_set() and self._cap is not None:
                self._cap.release()
                self._cap = None

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _read_loop(self) -> None:
        cfg = self.config
        source_index = 0
        failures = 0
        t0 = self._clock()
        while not self._stop.is_set():
            cap = self._cap
            if cap is None:
                if not self._reconnect():
                    return
                failures = 0
                continue
            if self.live and self.kind == "file":
                # play the file at its own rate: wait for this frame's due time
                due = t0 + source_index / self.fps_hz
                delay = due - self._clock()
                if delay > 0 and self._stop.wait(delay):
                    return
            try:
                ok, image = cap.read()
            except cv2.error as exc:  # some backends raise on a broken packet
                ok, image = False, None
                self._detail = f"read error: {exc}"
            if not ok:
                failures += 1
                if self.kind == "file":
                    announced = self.frame_count
                    if (announced is not None and source_index < announced
                            and failures < cfg.max_consecutive_read_failures):
                        # the decoder could not produce this frame; later ones may be fine
                        source_index += 1
                        self._count_corrupt(source_index - 1, "decode failed")
                        continue
                    self._end_of_file(source_index)
                    return
                # a camera or stream went away: drop it and reconnect
                self._cap = None
                cap.release()
                self._set_state("reconnecting", "read failed")
                continue
            failures = 0
            bgr = _to_bgr(image)
            index = source_index
            source_index += 1
            if bgr is None:
                self._count_corrupt(index, "not a BGR image: "
                                    f"{getattr(image, 'shape', None)} {getattr(image, 'dtype', '')}")
                continue
            now = self._clock() if self.live else self._now_media(index)
            self._freeze.on_frame(now, bgr)
            # offline the verdict belongs to the frame (the reader runs ahead of the consumer)
            frame = CapturedFrame(bgr, now, self.frames, index,
                                  stale=not self.live and self._freeze.stale(now))
            if self.live:
                with self._lock:
                    self.frames += 1
                    self._latest = frame
                    self._lock.notify_all()
            else:
                with self._lock:
                    self.frames += 1
                    self._lock.notify_all()
                if not self._put(frame):
                    return

    def _count_corrupt(self, index: int, why: str) -> None:
        self.corrupt_frames += 1
        n = self.corrupt_frames
        if n == 1 or n % 100 == 0:  # one line, then a reminder per hundred
            self._log(logging.WARNING, "%s: corrupt frame %d skipped (%s); %d so far",
                      self.label, index, why, n)

    def _end_of_file(self, decoded: int) -> None:
        announced = self.frame_count
        if announced is not None and self.frames + self.corrupt_frames < announced:
            # the frames the container announced but that never came out of the decoder (a
            # truncated file) are lost like the skipped ones: one count covers both
            self.corrupt_frames = announced - self.frames
        lost = self.corrupt_frames
        if self.frames == 0:
            of = f" of the {announced} its container announces" if announced else ""
            detail = f"not a single frame{of} could be decoded"
            self._log(logging.WARNING, "%s: %s: %s; truncated or corrupt file?", self.label,
                      self.source, detail)
            self._set_state("failed", detail)
            return
        detail = f"{self.frames} frames"
        if lost:
            total = self.frames + lost
            detail += f" of {total}; {lost} could not be decoded"
            self._log(logging.WARNING, "%s: %s ended after %d of %d frames (%d could not be "
                      "decoded)", self.label, self.source, self.frames, total, lost)
        self._set_state("ended", detail)

    def _reconnect(self) -> bool:
        cfg = self.config
        attempt = 0
        while not self._stop.is_set():
            if cfg.reconnect_max_attempts and attempt >= cfg.reconnect_max_attempts:
                self._set_state("failed", f"gave up after {attempt} reconnect attempts")
                return False
            delay = reconnect_delay_s(attempt, cfg.reconnect_initial_s, cfg.reconnect_max_s)
            self.reconnect_delays_s.append(delay)
            if self._stop.wait(delay):
                return False
            attempt += 1
            cap = self._open_capture()
            if cap is not None:
                self._cap = cap
                self.reconnects += 1
                self._set_state("ok", f"reconnected after {attempt} attempt(s)")
                return True
        return False

    # -- consuming -----------------------------------------------------------------------------
    def next_frame(self, timeout_s: float | None = None) -> CapturedFrame | None:
        """Offline: the next frame in order (blocks); None when the stream has ended."""
        if self.live:
            raise RuntimeError("next_frame is for offline streams; use latest()")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            wait = 0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic()))
            try:
                item = self._queue.get(timeout=wait)
            except queue.Empty:
                if self._stop.is_set() or (deadline is not None and time.monotonic() >= deadline):
                    return None
                continue
            if item is _END:
                self._queue.put_nowait(_END)  # stay ended for later callers
                return None
            return item

    def latest(self) -> CapturedFrame | None:
        """Live: the newest frame (None before the first one)."""
        with self._lock:
            return self._latest

    def wait_newer(self, seq: int, timeout_s: float) -> CapturedFrame | None:
        """Live: wait up to ``timeout_s`` for a frame with ``seq`` greater than the given one."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._lock:
            while not self._stop.is_set():
                if self._latest is not None and self._latest.seq > seq:
                    return self._latest
                if self._state in ("ended", "failed"):
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._lock.wait(left)
        return None

    def is_stale_at(self, now_s: float) -> bool:
        return self._freeze.stale(now_s)


# ----------------------------------------------------------------------------------------------
# several cameras
# ----------------------------------------------------------------------------------------------
class MultiCamera:
    """Cameras in rig order, read together into :class:`StitchedFrame` s.

    ``read()`` returns the next stitched frame, or None when every source has ended (files).
    Offline: one frame of every camera per call, in lockstep; a camera whose file ended early
    gives a blank ``ok=False`` tile until the longest file ends. Live: the newest frame of every
    camera, waiting up to ``sync_wait_periods`` frame periods for all healthy cameras to deliver
    a new one, so one dead camera slows nothing down.
    """

    def __init__(self, sources: Sequence[str | int], config: IngestConfig = IngestConfig(), *,
                 names: Sequence[str] | None = None, live: bool | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 capture_factory: Callable | None = None) -> None:
        if not sources:
            raise UserError("no camera source given (use --source, or [cameras] sources)")
        n = len(sources)
        if names is None:
            if n == 1:
                names = ["center"]  # one camera looks ahead
            else:
                names = [config.names[i] if i < len(config.names) else f"cam{i}"
                         for i in range(n)]
        if len(names) != n:
            raise UserError(f"{n} camera sources but {len(names)} camera names")
        self.config = config
        self._clock = clock
        self.streams = [CameraStream(s, i, names[i], config, live=live, clock=clock,
                                     capture_factory=capture_factory)
                        for i, s in enumerate(sources)]
        # one live source (a camera) makes the whole rig live: lockstep would stall on it
        self.live = any(s.live for s in self.streams)
        for s in self.streams:
            s.live = self.live
        self.names = tuple(names)
        self.frame_index = 0
        self._last_seq = [-1] * n
        # offline: per stream, the next frame read ahead (frames are aligned by source index)
        self._pending: list = [None] * n
        self._media_index = 0  # offline: source index of the frame being stitched
        self._seen: list[str] = ["starting"] * n  # per tile, as the stitched output saw it
        self._blanked = [0] * n  # per tile: stitched frames it was blank in (not "ok")
        self._started = False
        self.last_timings_ms: dict[str, float] = {}
        #: how long start() waits for the first frame of each file
        self.first_frame_timeout_s = 10.0

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "MultiCamera":
        """Open every source (a bad one raises one UserError line) and start the readers.

        It also waits (up to ``first_frame_timeout_s``) for the first frame of every file: a
        file that yields not a single frame (truncated, undecodable) is one UserError line too,
        before anything else runs. Log records of the readers are held back until the first
        :meth:`read`, so they come after whatever the caller prints once started."""
        try:
            for s in self.streams:
                s.open()
            for s in self.streams:
                s.hold_log()
                s.start()
            for s in self.streams:
                if s.kind == "file" and not s.wait_first_frame(self.first_frame_timeout_s):
                    raise UserError(f"camera {s.camera_id + 1}: cannot read '{s.source}': "
                                    f"{s.health().detail}; truncated or corrupt file?")
        except BaseException:
            for s in self.streams:
                s.release_log(discard=True)
            self.stop()
            raise
        self._started = True
        return self

    def stop(self) -> None:
        for s in self.streams:
            s.stop()
            s.release_log()  # nothing held back may be lost
        self._started = False

    def __enter__(self) -> "MultiCamera":
        return self if self._started else self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __iter__(self):
        while True:
            f = self.read()
            if f is None:
                return
            yield f

    # -- info ----------------------------------------------------------------------------------
    @property
    def fps_hz(self) -> float:
        """The rate frames come out at: the fastest source's nominal rate."""
        return max(s.fps_hz for s in self.streams)

    @property
    def frame_count(self) -> int | None:
        """Offline files: stitched frames to expect (the longest file), else None."""
        counts = [s.frame_count for s in self.streams]
        if self.live or any(c is None for c in counts):
            return None
        return max(counts)

    @property
    def frame_size_wh(self) -> tuple[int, int]:
        return (self.config.tile_width_px * len(self.streams), self.config.tile_height_px)

    @property
    def health(self) -> tuple[CameraHealth, ...]:
        """Per camera: the reader's state, or "stale" when the last stitched frame blanked it."""
        out = []
        for i, s in enumerate(self.streams):
            h = s.health()
            if h.state == "ok" and self._seen[i] == "stale":
                h = replace(h, state="stale", detail="no new frame for "
                            f"{self.config.freeze_periods} frame periods")
            out.append(replace(h, blanked_frames=self._blanked[i]))
        return tuple(out)

    @property
    def cameras_ok(self) -> tuple[bool, ...]:
        return tuple(h.ok for h in self.health)

    # -- reading -------------------------------------------------------------------------------
    def read(self) -> StitchedFrame | None:
        """The next stitched frame, or None when every source has ended. Sets
        ``last_timings_ms`` = {"capture": waiting for frames, "stitch": resize + concatenate}."""
        if not self._started:
            self.start()
        for s in self.streams:
            s.release_log()
        t0 = time.perf_counter()
        got = self._read_live() if self.live else self._read_offline()
        t1 = time.perf_counter()
        if got is None:
            return None
        images, states, stamps = got
        ok = [st == "ok" for st in states]
        for i, st in enumerate(states):
            self._report(i, st)
            if st != "ok":  # (a frame where every source has ended is never handed out)
                self._blanked[i] += 1
        valid = [t for t, good in zip(stamps, ok) if good]
        if self.live:
            ts = max(valid) if valid else self._clock()
        else:
            # media time of the source frame: reproducible, and a skipped corrupt frame leaves
            # its gap in time instead of pulling the later frames earlier
            ts = self._media_index / self.fps_hz
        caps = [t if t is not None else float("nan") for t in stamps]
        frame = stitch(images, self.config.tile_size_wh, ts, self.frame_index, self.names,
                       [s.source for s in self.streams], ok, caps)
        self.frame_index += 1
        self.last_timings_ms = {"capture": (t1 - t0) * 1e3,
                                "stitch": (time.perf_counter() - t1) * 1e3}
        return frame

    def _read_offline(self):
        """The next frame of every file, aligned by position in the source: when one camera's
        frame k could not be decoded (skipped, counted by its stream), the stitched frame k has
        a blank tile there ("skipped") instead of that camera's frame k + 1, so the cameras
        never drift apart for the rest of the run."""
        pend = self._pending
        for i, s in enumerate(self.streams):
            if pend[i] is None:
                pend[i] = s.next_frame() or _END
        live = [g for g in pend if g is not _END]
        if not live:
            return None
        k = min(g.source_index for g in live)
        self._media_index = k
        images, states, stamps = [], [], []
        for i, (s, g) in enumerate(zip(self.streams, pend)):
            if g is _END:
                images.append(None)
                states.append(s.state if s.state != "ok" else "ended")
                stamps.append(None)
            elif g.source_index > k:  # its frame k was skipped: keep g for a later frame
                images.append(None)
                states.append("skipped")
                stamps.append(None)
            else:
                pend[i] = None
                images.append(None if g.stale else g.image)
                states.append("stale" if g.stale else "ok")
                stamps.append(g.timestamp_s)
        return images, states, stamps

    def _read_live(self):
        period = 1.0 / self.fps_hz
        started = time.monotonic()
        while True:
            unseen = any((f := s.latest()) is not None and f.seq > self._last_seq[i]
                         for i, s in enumerate(self.streams))
            # the end of every source ends the run, but not before its last frame is out
            if all(s.state in ("ended", "failed") for s in self.streams) and not unseen:
                return None
            deadline = time.monotonic() + self.config.sync_wait_periods * period
            for i, s in enumerate(self.streams):
                if s.state == "ok":
                    s.wait_newer(self._last_seq[i], max(0.0, deadline - time.monotonic()))
            fresh = any((f := s.latest()) is not None and f.seq > self._last_seq[i]
                        for i, s in enumerate(self.streams))
            # never hand out the same images twice; but when no camera delivers anything for
            # freeze_periods, emit an all-stale frame so the consumers see the outage
            if fresh or time.monotonic() - started > self.config.freeze_periods * period:
                break
            time.sleep(min(period, 0.01))
        now = self._clock()
        images, states, stamps = [], [], []
        for i, s in enumerate(self.streams):
            f = s.latest()
            st = s.state
            if st == "ended" and f is not None and f.seq > self._last_seq[i]:
                st = "ok"  # a file's last frame, read just before its end
            if st == "ok" and (f is None or s.is_stale_at(now)):
                st = "stale"
            images.append(f.image if st == "ok" else None)
            states.append(st)
            stamps.append(f.timestamp_s if f is not None else None)
            if f is not None:
                self._last_seq[i] = f.seq
        return images, states, stamps

    def _report(self, i: int, state: str) -> None:
        # one log line per change of what a camera contributes to the stitched output
        if state == "skipped":
            return  # one undecodable frame: its stream has counted and reported it
        old = self._seen[i]
        self._seen[i] = state
        if state == old or (old == "starting" and state == "ok"):
            return
        s = self.streams[i]
        if state == "ok":
            log.info("%s: delivering frames again", s.label)
        elif state == "ended":
            if any(t.state != "ended" for t in self.streams if t is not s):
                log.info("%s: %s ended; blank tile until the other sources end", s.label,
                         s.source)
        else:
            log.warning("%s: %s; blank tile, continuing on the other cameras", s.label, state)
