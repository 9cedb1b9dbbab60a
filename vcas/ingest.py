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

Modules: this one holds :class:`MultiCamera`; :mod:`vcas.ingest_sources` the configuration,
the source kinds and the freeze detector, :mod:`vcas.ingest_camera` the per-camera thread
(:class:`CameraStream`), :mod:`vcas.ingest_stitch` the stitching and the box-to-camera mapping.
Every public name is importable from ``vcas.ingest``.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import replace
from typing import Callable, Sequence

# FFmpeg prints decoder complaints ("header damaged") straight to stderr; we count corrupt
# frames ourselves and report them as one warning, so silence its own log unless asked for.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")

from vcas.errors import UserError  # noqa: E402
from vcas.ingest_camera import _END, CameraHealth, CameraStream, CapturedFrame  # noqa: E402
from vcas.ingest_sources import (DEFAULT_NAMES, MAX_TILE_SIDE_PX, FreezeDetector,  # noqa: E402,F401
                                 IngestConfig, SourceKind, _has_gstreamer, classify_source,
                                 reconnect_delay_s)
from vcas.ingest_stitch import assign_cameras, camera_of_box, stitch  # noqa: E402
from vcas.types import StitchedFrame  # noqa: E402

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
