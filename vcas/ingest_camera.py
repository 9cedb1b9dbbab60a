"""Camera ingest, one camera: :class:`CameraStream` reads one source in its own thread (latest-frame
or offline queue semantics, reconnects, freeze and corrupt-frame accounting) and hands out
:class:`CapturedFrame` s; :class:`CameraHealth` is its state. Part of vcas.ingest (see there);
every name is importable from ``vcas.ingest``.
"""
from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

# FFmpeg prints decoder complaints ("header damaged") straight to stderr; we count corrupt
# frames ourselves and report them as one warning, so silence its own log unless asked for.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from vcas.errors import UserError  # noqa: E402
from vcas.ingest_sources import (FreezeDetector, IngestConfig, _has_gstreamer,  # noqa: E402
                                 classify_source, reconnect_delay_s)
from vcas.ingest_stitch import _to_bgr  # noqa: E402

log = logging.getLogger("vcas.ingest")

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
