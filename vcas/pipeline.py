"""The per-frame chain behind ``vcas run``:

    MultiCamera.read (capture, stitch) -> Detector.detect (preprocess, detect, postprocess)
    -> [backend.update: tracking, motion, brake lights, risk] -> [on_result: actuation]
    -> [draw_overlay] -> [VideoSink.write]

Every stage is timed per frame; :meth:`PerceptionPipeline.run` returns mean / p95 milliseconds
per stage. The backend is any object with ``update(dets, timestamp_s, frame) -> result`` whose
result has ``.tracks``, ``.info`` and ``.risk`` (``vcas.backend.PerceptionBackend``); the
``on_result`` callback receives a :class:`FrameResult` for every frame with new results (the
actuation hook). Both are optional: without them this is ingest + detection + display.

Detection on alternate frames (``detect_every_n_frames = n``, the paper's Jetson setting n = 2):
the detector runs on frames 0, n, 2n, ...; on the frames in between the backend's
``predict(timestamp_s, frame)`` is called when it has one (the tracker's Kalman prediction
carries the tracks forward), otherwise the last result is shown again and ``on_result`` is not
called (no new information, so nothing new to act on).

With a backend the pipeline also keeps run totals of the risk stage (:class:`RiskTotals`: the
highest collision confidence, the frames above ``brake_threshold``, the confirmed track ids) and
can log every frame's tracks as JSON lines (:class:`TrackLogWriter`, ``vcas run
--save-tracks``).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Protocol

import numpy as np

from vcas.detect import Detector
from vcas.overlay import draw_overlay
from vcas.types import Detections, StitchedFrame

__all__ = ["FrameResult", "FrameSource", "PerceptionPipeline", "RiskTotals", "RunSummary",
           "STAGES", "StageTimer", "TrackLogWriter", "track_record"]

#: stages in the order they run (track/risk only with a backend, write only with a sink)
STAGES = ("capture", "stitch", "preprocess", "detect", "postprocess", "track_risk", "actuate",
          "overlay", "write")


class FrameSource(Protocol):
    """What the pipeline reads from: :class:`vcas.ingest.MultiCamera` or anything alike."""

    def read(self) -> StitchedFrame | None: ...


class StageTimer:
    """Per-stage milliseconds of every frame; summary as mean / p95 / max."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = {}

    def add(self, stage: str, ms: float) -> None:
        self.samples.setdefault(stage, []).append(float(ms))

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        order = [s for s in STAGES if s in self.samples] + \
            [s for s in self.samples if s not in STAGES]
        for stage in order:
            v = np.asarray(self.samples[stage])
            out[stage] = {"mean_ms": round(float(v.mean()), 3),
                          "p95_ms": round(float(np.percentile(v, 95)), 3),
                          "max_ms": round(float(v.max()), 3), "n": int(len(v))}
        return out

    def table(self) -> str:
        rows = [f"{'stage':<12} {'mean ms':>9} {'p95 ms':>9} {'frames':>7}"]
        for stage, s in self.summary().items():
            rows.append(f"{stage:<12} {s['mean_ms']:>9.2f} {s['p95_ms']:>9.2f} {s['n']:>7d}")
        return "\n".join(rows)


@dataclass(frozen=True, slots=True)
class FrameResult:
    """Everything the pipeline produced for one frame."""

    frame: StitchedFrame
    detections: Detections
    detected: bool  # the detector ran on this frame (False: skipped by detect_every_n_frames)
    result: Any = None  # the backend's result (PerceptionResult), None without a backend
    image: np.ndarray | None = None  # the overlay, when drawn
    timings_ms: dict = field(default_factory=dict)

    @property
    def tracks(self):
        return getattr(self.result, "tracks", None)

    @property
    def info(self):
        return getattr(self.result, "info", None)

    @property
    def risk(self):
        return getattr(self.result, "risk", None)

    @property
    def cameras_ok(self) -> tuple[bool, ...]:
        return tuple(t.ok for t in self.frame.tiles)


class RiskTotals:
    """Run totals of the risk stage: the highest collision confidence, the frames whose
    confidence lies strictly above ``brake_threshold`` (the policy's brake entry, ``[policy]
    brake_confidence``), the invalid assessments and the distinct confirmed track ids."""

    def __init__(self, brake_threshold: float = 0.6) -> None:
        self.brake_threshold = float(brake_threshold)
        self.frames = 0
        self.max_confidence = 0.0
        self.frames_over_threshold = 0
        self.invalid_frames = 0
        self.track_ids: set[int] = set()

    def add(self, result: Any) -> None:
        risk = getattr(result, "risk", None)
        if risk is None:
            return
        self.frames += 1
        c = float(risk.confidence)
        self.max_confidence = max(self.max_confidence, c)
        self.frames_over_threshold += c > self.brake_threshold
        self.invalid_frames += not risk.valid
        for tid in (getattr(result, "info", None) or {}):
            self.track_ids.add(int(tid))

    def to_dict(self) -> dict:
        return {"max_confidence": round(self.max_confidence, 4),
                "brake_threshold": self.brake_threshold,
                "frames_over_threshold": self.frames_over_threshold,
                "invalid_frames": self.invalid_frames, "tracks": len(self.track_ids)}


@dataclass(frozen=True, slots=True)
class RunSummary:
    frames: int
    detected_frames: int
    wall_s: float
    stages: dict
    frames_written: int = 0
    risk: dict | None = None  # RiskTotals.to_dict() when a backend ran

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        d = {"frames": self.frames, "detected_frames": self.detected_frames,
             "frames_written": self.frames_written, "wall_s": round(self.wall_s, 3),
             "fps": round(self.fps, 2), "stages": self.stages}
        if self.risk is not None:
            d.update(self.risk)
        return d


def _num(v: Any, nd: int = 3):
    if v is None:
        return None
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def track_record(fr: "FrameResult", scorer: Any = None) -> dict:
    """One frame of ``--save-tracks``: the frame's assessment and every track with its box
    (stitched pixels), label, role, range, closing speed, TTC, brake light, corridor and the
    track's own collision confidence (``scorer.evaluate`` for a collision candidate, else 0;
    the frame's ``confidence`` is the scorer's output after debounce)."""
    risk = fr.risk
    info = fr.info or {}
    cands = set()
    if scorer is not None and hasattr(scorer, "candidates") and info:
        cands = {i.track_id for i in scorer.candidates(info.values())}
    rows = []
    for tr in (fr.tracks or ()):
        ti = info.get(tr.track_id)
        row = {"id": int(tr.track_id), "box": [round(float(v), 1) for v in tr.xyxy],
               "camera_id": int(tr.camera_id), "label": str(tr.class_name),
               "score": _num(tr.score), "confirmed": bool(tr.confirmed),
               "time_since_update": int(tr.time_since_update)}
        if ti is not None:
            conf = 0.0
            if tr.track_id in cands and hasattr(scorer, "evaluate"):
                conf = float(scorer.evaluate(ti)[0])
            row.update(role=ti.role, range_m=_num(ti.range_m), lateral_m=_num(ti.lateral_m),
                       closing_speed_mps=_num(ti.closing_speed_mps), ttc_s=_num(ti.ttc_s),
                       speed_kmh=_num(ti.speed_kmh), brake_light=ti.brake_light,
                       indicator=ti.indicator, in_corridor=bool(ti.in_corridor),
                       confidence=round(conf, 4))
        else:  # tentative: no motion estimate yet
            row.update(role=None, range_m=None, lateral_m=None, closing_speed_mps=None,
                       ttc_s=None, speed_kmh=None, brake_light="unknown", indicator="none",
                       in_corridor=None,
                       confidence=0.0)
        rows.append(row)
    out = {"frame_index": int(fr.frame.frame_index), "timestamp_s": round(fr.frame.timestamp_s, 6),
           "detected": bool(fr.detected), "detections": len(fr.detections)}
    if risk is not None:
        out.update(confidence=round(float(risk.confidence), 4), valid=bool(risk.valid),
                   target_track_id=risk.target_track_id, ttc_s=_num(risk.ttc_s),
                   reason=risk.reason.name)
    out["tracks"] = rows
    return out


class TrackLogWriter:
    """``--save-tracks FILE.jsonl``: one :func:`track_record` per frame, one JSON line each."""

    def __init__(self, path: str | Path, scorer: Any = None) -> None:
        from vcas.errors import UserError

        self.path = Path(path)
        self.scorer = scorer
        try:
            self._fh: IO[str] | None = self.path.open("w", encoding="utf-8")
        except OSError as exc:
            raise UserError(f"cannot write tracks to '{self.path}': {exc.strerror}") from None
        self.frames = 0

    def write(self, fr: "FrameResult") -> None:
        assert self._fh is not None, "writer closed"
        self._fh.write(json.dumps(track_record(fr, self.scorer), separators=(",", ":")) + "\n")
        self.frames += 1

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class PerceptionPipeline:
    """Ingest -> detect -> [backend] -> [on_result] -> [overlay] -> [writer], one frame per
    :meth:`step`. ``draw`` defaults to "when there is a sink" (headless otherwise)."""

    def __init__(self, source: FrameSource, detector: Detector, *, backend: Any = None,
                 sink: Any = None, on_result: Callable[[FrameResult], None] | None = None,
                 detect_every_n_frames: int | None = None, draw: bool | None = None,
                 detections_writer: Any = None, max_frames: int | None = None,
                 status_text: bool = True, tracks_writer: Any = None,
                 brake_threshold: float = 0.6) -> None:
        self.source = source
        self.detector = detector
        self.backend = backend
        self.sink = sink
        self.on_result = on_result
        n = detect_every_n_frames if detect_every_n_frames is not None else \
            getattr(getattr(detector, "config", None), "detect_every_n_frames", 1)
        if n < 1:
            raise ValueError("detect_every_n_frames must be >= 1")
        self.detect_every_n_frames = n
        self.draw = (sink is not None) if draw is None else draw
        self.detections_writer = detections_writer
        self.tracks_writer = tracks_writer  # write(FrameResult) per frame (TrackLogWriter)
        self.risk_totals = RiskTotals(brake_threshold)
        self.max_frames = max_frames
        self.status_text = status_text
        self.timer = StageTimer()
        self.frames = 0
        self.detected_frames = 0
        self._last_dets: Detections | None = None
        self._last_result: Any = None
        self._roles = {n: r for n, r in zip(getattr(detector, "class_names", ()),
                                            getattr(detector, "class_roles", ()))}
        self._t_start: float | None = None

    # -- one frame -----------------------------------------------------------------------------
    def step(self) -> FrameResult | None:
        """Process the next frame; None when the source has ended or max_frames is reached."""
        if self.max_frames is not None and self.frames >= self.max_frames:
            return None
        if self._t_start is None:
            self._t_start = time.perf_counter()
        tm: dict[str, float] = {}
        t = time.perf_counter()
        frame = self.source.read()
        src_tm = getattr(self.source, "last_timings_ms", None)
        if frame is None:
            return None
        if src_tm:
            tm.update(src_tm)
        else:
            tm["capture"] = (time.perf_counter() - t) * 1e3
        detect_now = self.frames % self.detect_every_n_frames == 0
        if detect_now:
            dets = self.detector.detect(frame)
            for k in ("preprocess", "detect", "postprocess"):
                if k in self.detector.last_timings_ms:
                    tm[k] = self.detector.last_timings_ms[k]
            self.detected_frames += 1
            if self.detections_writer is not None:
                self.detections_writer.write(dets)
        else:
            dets = Detections.empty(frame.timestamp_s, frame.frame_index)
        result, fresh = self._last_result, False
        if self.backend is not None:
            t = time.perf_counter()
            if detect_now:
                result, fresh = self.backend.update(dets, frame.timestamp_s, frame), True
            elif hasattr(self.backend, "predict"):
                result, fresh = self.backend.predict(frame.timestamp_s, frame), True
            if fresh:
                tm["track_risk"] = (time.perf_counter() - t) * 1e3
            self._last_result = result
        shown = dets if detect_now else (self._last_dets if self._last_dets is not None else dets)
        if detect_now:
            self._last_dets = dets
        image = None
        if self.draw:
            t = time.perf_counter()
            status = None
            if self.status_text:
                el = time.perf_counter() - self._t_start
                fps = (self.frames + 1) / el if el > 0 else 0.0
                status = f"frame {frame.frame_index}  {fps:.1f} fps  {self.detector.name}"
            image = draw_overlay(frame, shown, getattr(result, "tracks", None),
                                 getattr(result, "info", None), getattr(result, "risk", None),
                                 roles=self._roles, status=status)
            tm["overlay"] = (time.perf_counter() - t) * 1e3
        if self.sink is not None:
            t = time.perf_counter()
            self.sink.write(image if image is not None else frame.image)
            tm["write"] = (time.perf_counter() - t) * 1e3
        fr = FrameResult(frame, dets, detect_now, result, image, tm)
        if self.backend is not None:
            self.risk_totals.add(result)
        if self.tracks_writer is not None:
            self.tracks_writer.write(fr)
        if self.on_result is not None and (fresh or self.backend is None and detect_now):
            t = time.perf_counter()
            self.on_result(fr)
            tm["actuate"] = (time.perf_counter() - t) * 1e3
        for k, v in tm.items():
            self.timer.add(k, v)
        self.frames += 1
        return fr

    # -- whole run -----------------------------------------------------------------------------
    def run(self, progress: Callable[[int, float], None] | None = None) -> RunSummary:
        """Step until the source ends (or max_frames); ``progress(frames, fps)`` after each."""
        t0 = time.perf_counter()
        while True:
            fr = self.step()
            if fr is None:
                break
            if progress is not None:
                el = time.perf_counter() - t0
                progress(self.frames, self.frames / el if el > 0 else 0.0)
        return self.summary(time.perf_counter() - t0)

    def summary(self, wall_s: float | None = None) -> RunSummary:
        if wall_s is None:
            wall_s = (time.perf_counter() - self._t_start) if self._t_start else 0.0
        return RunSummary(self.frames, self.detected_frames, wall_s, self.timer.summary(),
                          getattr(self.sink, "frames", 0) if self.sink is not None else 0,
                          self.risk_totals.to_dict() if self.backend is not None else None)
