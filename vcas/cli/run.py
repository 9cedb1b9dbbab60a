"""``vcas run``: cameras -> stitched frame -> detector -> [tracking/risk] -> overlay -> video.

    vcas run --source L.mp4 --source C.mp4 --source R.mp4 --detector rtdetr:models/rtdetr \\
             --out annotated.mp4

Files are read offline (every frame once, as fast as possible) unless ``--live``; cameras and
streams are always live. A progress line goes to stderr (updated in place on a terminal, one line
every ``--progress-every`` frames otherwise) and a per-stage timing table to stdout at the end.

Extension points for the stages wired in later (tracking/risk ``--scorer``, actuation
``--bus/--pwm``): :func:`add_run_arguments` defines the options on any parser, and
:func:`build_pipeline` builds a :class:`RunContext` from parsed args and the app config, taking
an optional ``backend`` (object, or factory ``camera -> backend``) and ``on_result`` callback.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from vcas.cli.busargs import BUS_METAVAR, add_bus_arguments, split_bus_spec
from vcas.cli.params import add_param_argument, load_config
from vcas.config import AppConfig
from vcas.errors import UserError

__all__ = ["ProgressPrinter", "RunContext", "add_run_arguments", "add_subparser",
           "build_pipeline", "handler", "parse_tile_size"]

log = logging.getLogger("vcas.run")


def parse_tile_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"tile size must look like 640x360, got '{text}'")
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError("tile size must be positive")
    return w, h


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got '{text}'")
    return v


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``vcas run`` (ingest, detector, output); callable on any parser."""
    g = p.add_argument_group("input")
    g.add_argument("--source", action="append", default=None, metavar="SRC",
                   help="camera source in rig order (left, center, right): a device index "
                        "(0), a video file, an rtsp:// URL or a GStreamer pipeline; repeat for "
                        "each camera (default: [cameras] sources of --config)")
    g.add_argument("--live", action="store_true", default=None,
                   help="play files in real time with latest-frame semantics (default for "
                        "files: offline, every frame once, as fast as possible)")
    g.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help="stop after N stitched frames")
    g.add_argument("--tile-size", type=parse_tile_size, default=None, metavar="WxH",
                   help="size every camera is resized to (default 640x360)")
    g = p.add_argument_group("detection")
    g.add_argument("--detector", default=None, metavar="SPEC",
                   help="rtdetr:DIR | onnx:FILE | replay:FILE | none "
                        "(default: [detector] spec of --config, else none)")
    g.add_argument("--device", choices=("auto", "cuda", "cpu"), default=None,
                   help="where the model runs (default auto: CUDA with fp16 when present)")
    g.add_argument("--input-mode", choices=("tiles", "stitched"), default=None,
                   help="tiles: the cameras as a batch (default); stitched: the whole frame as "
                        "one model input (the paper)")
    g.add_argument("--threshold", type=float, default=None, metavar="SCORE",
                   help="minimum detection score (default 0.5)")
    g.add_argument("--every", type=_positive_int, default=None, metavar="N",
                   help="run the detector on every N-th frame only (the paper uses 2 on a "
                        "Jetson)")
    g.add_argument("--far-field", action="store_true", default=None,
                   help="yolox: also run the model on the region around the horizon of every "
                        "camera at the tile's pixel scale, for distant cars ([detector] "
                        "far_field)")
    g = p.add_argument_group("tracking and risk")
    g.add_argument("--scorer", choices=("ttc", "paper"), default=None,
                   help="collision-confidence scorer (default: [risk] scorer, 'ttc')")
    g.add_argument("--no-risk", action="store_true",
                   help="detection only: no tracking, motion, brake lights or risk")
    g = p.add_argument_group("actuation (only when --bus or --pwm is given)")
    g.add_argument("--bus", nargs="?", const=True, default=False, metavar=BUS_METAVAR,
                   help="send CAN brake requests and the heartbeat, monitor the brake ECU; the bus "
                        "comes from INTERFACE[:CHANNEL] (e.g. socketcan:can0, the short form of "
                        "-i/-c) or --interface/--channel/--bitrate, else [can], can.conf or "
                        "CAN_INTERFACE/CAN_CHANNEL")
    g.add_argument("--pwm", choices=("sim", "jetson", "sysfs"), default=None,
                   help="drive the PWM brake output with this backend (default: [pwm] backend "
                        "when --bus is given)")
    add_bus_arguments(p)
    g = p.add_argument_group("output")
    g.add_argument("--out", default=None, metavar="VIDEO",
                   help="write the annotated stitched video here (.mp4: mp4v, .avi: MJPG)")
    g.add_argument("--save-detections", default=None, metavar="JSONL",
                   help="record every frame's detections as JSON lines (replay:FILE reads them)")
    g.add_argument("--save-tracks", default=None, metavar="JSONL",
                   help="record every frame's tracks as JSON lines: id, box, label, role, range, "
                        "closing speed, TTC, brake light, in-corridor, confidence")
    g.add_argument("--config", default=None, metavar="TOML", help="vcas config file")
    add_param_argument(g)
    g.add_argument("--progress-every", type=_positive_int, default=100, metavar="N",
                   help="progress line every N frames when stderr is not a terminal")
    g.add_argument("--json", action="store_true",
                   help="print the run summary as JSON instead of a table")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress line")
    g.add_argument("-v", "--verbose", action="store_true", help="log camera state changes")


def add_subparser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run", help="run perception on cameras or video files",
        description="Capture 1-3 cameras, stitch them left|center|right, detect, draw the "
                    "driver display and write it to a video.")
    add_run_arguments(p)
    p.set_defaults(func=handler)
    return p


@dataclass
class RunContext:
    """What :func:`build_pipeline` opened; :meth:`close` releases all of it (also on error)."""

    pipeline: Any
    camera: Any
    detector: Any
    sink: Any = None
    detections_writer: Any = None
    app_config: AppConfig | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for c in reversed(self.closers):
            try:
                c()
            except Exception as exc:  # closing must not hide the run's own outcome
                log.warning("while closing: %s: %s", type(exc).__name__, exc)
        self.closers.clear()

    def __enter__(self) -> "RunContext":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _configs(args: argparse.Namespace, app: AppConfig):
    cams = app.cameras
    over: dict[str, Any] = {}
    if getattr(args, "live", None):
        over["live"] = True
    if getattr(args, "tile_size", None):
        over["tile_width_px"], over["tile_height_px"] = args.tile_size
    try:
        cams = dataclasses.replace(cams, **over) if over else cams
    except ValueError as exc:
        raise UserError(str(exc)) from None
    det = app.detector
    over = {}
    for arg, key in (("device", "device"), ("input_mode", "input_mode"),
                     ("threshold", "score_threshold"), ("every", "detect_every_n_frames"),
                     ("far_field", "far_field")):
        v = getattr(args, arg, None)
        if v is not None:
            over[key] = v
    try:
        det = dataclasses.replace(det, **over) if over else det
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return cams, det


def build_pipeline(args: argparse.Namespace, app: AppConfig | None = None, *,
                   backend: Any = None, on_result: Callable | None = None) -> RunContext:
    """Open cameras, detector and outputs from ``vcas run`` arguments.

    ``backend``: an object with ``update(dets, timestamp_s, frame)``, or a factory called with
    the started :class:`~vcas.ingest.MultiCamera` (its ``fps_hz``, tile size) returning one.
    """
    from vcas.detect import make_detector
    from vcas.ingest import MultiCamera
    from vcas.overlay import VideoSink
    from vcas.pipeline import PerceptionPipeline

    app = app if app is not None else _app_config(args)
    cams_cfg, det_cfg = _configs(args, app)
    sources = list(getattr(args, "source", None) or cams_cfg.sources)
    if not sources:
        raise UserError("no camera source: give --source (up to 3, left to right) or "
                        "[cameras] sources in --config")
    spec = getattr(args, "detector", None) or det_cfg.spec
    ctx = RunContext(None, None, None, app_config=app)
    try:
        # sources first: a typo in a path should not wait for a model to load
        camera = MultiCamera(sources, cams_cfg)
        camera.start()
        ctx.camera = camera
        ctx.closers.append(camera.stop)
        detector = make_detector(spec, det_cfg)
        ctx.detector = detector
        ctx.closers.append(detector.close)
        if det_cfg.far_field and detector.name != "yolox":
            log.warning("far field is a yolox:FILE option; detector '%s' ignores it",
                        detector.name)
        if backend is not None and not hasattr(backend, "update") and callable(backend):
            backend = backend(camera)
        save_tracks = getattr(args, "save_tracks", None)
        if save_tracks and backend is None:
            raise UserError("--save-tracks needs tracking and risk (drop --no-risk; a single "
                            "source or a [calibration] with one camera per source)")
        out = getattr(args, "out", None)
        if out:
            ctx.sink = VideoSink(out, camera.fps_hz, camera.frame_size_wh)
            ctx.closers.append(ctx.sink.close)
        save = getattr(args, "save_detections", None)
        if save:
            from vcas.detect.replay import ReplayWriter

            ctx.detections_writer = ReplayWriter(save)
            ctx.closers.append(ctx.detections_writer.close)
        tracks_writer = None
        if save_tracks:
            from vcas.pipeline import TrackLogWriter

            tracks_writer = TrackLogWriter(save_tracks, getattr(backend, "scorer", None))
            ctx.closers.append(tracks_writer.close)
        ctx.pipeline = PerceptionPipeline(
            camera, detector, backend=backend, sink=ctx.sink, on_result=on_result,
            detect_every_n_frames=det_cfg.detect_every_n_frames,
            detections_writer=ctx.detections_writer,
            max_frames=getattr(args, "max_frames", None), tracks_writer=tracks_writer,
            brake_threshold=_brake_threshold(app))
    except BaseException:
        ctx.close()
        raise
    return ctx


def _brake_threshold(app: AppConfig) -> float:
    """The confidence above which the policy brakes ([policy] brake_confidence), for the run
    summary's ``frames_over_threshold``."""
    try:
        return float(app.policy.brake_confidence)
    except ImportError:  # no actuation package installed: the paper's 60 %
        return 0.6


class ProgressPrinter:
    """``frames 12/38  25.1 fps`` on stderr: rewritten in place (``\\r``) on a terminal, at most
    5 times a second; otherwise one line every ``every`` frames (logs stay readable)."""

    def __init__(self, total: int | None, every: int = 100, stream=None,
                 tty: bool | None = None) -> None:
        self.total = total
        self.every = every
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._last = 0.0
        self._dirty = False
        self.lines = 0

    def text(self, frames: int, fps: float) -> str:
        of = f"/{self.total}" if self.total else ""
        return f"frames {frames}{of}  {fps:.1f} fps"

    def __call__(self, frames: int, fps: float) -> None:
        if self.tty:
            now = time.monotonic()
            if now - self._last >= 0.2 or (self.total and frames >= self.total):
                self.stream.write("\r" + self.text(frames, fps) + "   ")
                self.stream.flush()
                self._last = now
                self._dirty = True
        elif frames % self.every == 0:
            self.stream.write(self.text(frames, fps) + "\n")
            self.stream.flush()
            self.lines += 1

    def finish(self, frames: int, fps: float) -> None:
        if self.tty:
            self.stream.write("\r" + self.text(frames, fps) + "   \n")
        elif frames % self.every != 0 or frames == 0:
            self.stream.write(self.text(frames, fps) + "\n")
        self.stream.flush()


class _LowerLevelFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        record = logging.makeLogRecord(record.__dict__)
        record.levelname = record.levelname.lower()
        return super().format(record)


@contextlib.contextmanager
def _logging_to_stderr(verbose: bool):
    """Warnings (camera drops, corrupt frames) as ``vcas run: warning: ...`` lines on stderr for
    the duration of the command; the logger is restored afterwards (in-process callers, tests)."""
    logger = logging.getLogger("vcas")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LowerLevelFormatter("vcas run: %(levelname)s: %(message)s"))
    old_level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO if verbose else logging.WARNING)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)


def print_summary(ctx: RunContext, summary, out=None, as_json: bool = False) -> None:
    out = out if out is not None else sys.stdout
    health = [dataclasses.asdict(h) for h in ctx.camera.health]
    if as_json:
        d = summary.to_dict()
        d["cameras"] = health
        d["detector"] = ctx.detector.describe()
        out.write(json.dumps(d, indent=2) + "\n")
        return
    line = (f"{summary.frames} frames in {summary.wall_s:.2f} s ({summary.fps:.1f} fps), "
            f"detector on {summary.detected_frames}")
    if ctx.sink is not None:
        line += f", {summary.frames_written} written to {ctx.sink.path}"
    out.write(line + "\n")
    if summary.risk is not None:
        r = summary.risk
        out.write(f"risk: max confidence {r['max_confidence']:.2f}, "
                  f"{r['frames_over_threshold']} frame(s) over the brake threshold "
                  f"{r['brake_threshold']:.2f}, {r['invalid_frames']} invalid, "
                  f"{r['tracks']} confirmed track(s)\n")
    rows = [f"{'stage':<12} {'mean ms':>9} {'p95 ms':>9} {'frames':>7}"]
    for stage, s in summary.stages.items():
        rows.append(f"{stage:<12} {s['mean_ms']:>9.2f} {s['p95_ms']:>9.2f} {s['n']:>7d}")
    out.write("\n".join(rows) + "\n")
    for h in ctx.camera.health:
        extra = f", {h.detail}" if h.detail and h.state not in ("ended",) else ""
        blanked = getattr(h, "blanked_frames", 0)
        out.write(f"camera {h.camera_id + 1} ({h.name}): {h.state}, {h.frames} frames read, "
                  f"{h.corrupt_frames} corrupt, {h.reconnects} reconnects"
                  + (f", blank in {blanked} stitched frame(s)" if blanked else "")
                  + f"{extra}\n")
    outside = getattr(ctx.detector, "outside_boxes", 0)
    if outside:  # a replay recorded for another camera layout: never silent
        out.write(f"detector: {outside} replayed boxes outside the frame dropped (recorded "
                  "with more cameras or another tile size?)\n")
    backend = getattr(ctx.pipeline, "backend", None)
    dropped = backend.summary_line() if hasattr(backend, "summary_line") else ""
    if dropped:  # detections the stages could not place: never silent
        out.write(dropped + "\n")


def _rig_for_sources(rig, n_sources: int):
    """The calibration for ``n`` sources: the rig as is for as many cameras, its centre camera
    for a single forward source; anything else must be calibrated by the user."""
    from vcas.geometry import RigCalibration

    if n_sources == len(rig.cameras):
        return rig
    if n_sources == 1:
        try:
            return RigCalibration((rig.camera("center"),))
        except KeyError:
            pass
    raise UserError(f"{n_sources} camera source(s) but [calibration] describes "
                    f"{len(rig.cameras)} cameras: give a [calibration] with one camera per source")


def backend_factory(args: argparse.Namespace, app: AppConfig):
    """A factory ``camera -> PerceptionBackend`` (tracking, motion, brake lights, risk) built
    from the config, calibrated for the sources actually opened and their tile size."""
    from vcas.backend import PerceptionBackend

    actuating = bool(getattr(args, "bus", False) or getattr(args, "pwm", None))

    def make(camera):
        try:
            rig = _rig_for_sources(app.calibration, len(camera.streams))
        except UserError as exc:
            if actuating:  # never brake on an uncalibrated rig
                raise
            log.warning("tracking and risk off: %s", exc)
            return None
        tw, th = app.cameras.tile_width_px, app.cameras.tile_height_px
        if getattr(args, "tile_size", None):
            tw, th = args.tile_size
        try:
            rig = rig.scaled(tw, th)
        except ValueError as exc:
            raise UserError(f"[calibration] does not fit {tw}x{th} tiles: {exc}") from None
        scorer = getattr(args, "scorer", None) or app.risk.scorer
        return PerceptionBackend(rig, camera.fps_hz, scorer, tracker=app.tracker,
                                 motion=app.motion, brakelight=app.brakelight, risk=app.risk,
                                 classes=app.detector)
    return make


@contextlib.contextmanager
def actuation(args: argparse.Namespace, app: AppConfig):
    """The supervisor driving PWM and/or CAN when ``--bus``/``--pwm`` ask for it, else None.
    Leaving the block for any reason (end of input, Ctrl-C, SIGTERM, a crash) drives PWM 0 and
    sends one last NONE request."""
    if not (getattr(args, "bus", False) or getattr(args, "pwm", None)):
        yield None
        return
    from actuation.pwm import make_pwm
    from actuation.supervisor import Supervisor, run_supervised

    if args.pwm:
        app.replace("pwm", backend=args.pwm)
    if not (args.live or app.cameras.live):
        # offline files carry media time, not the supervisor's clock: judge freshness on arrival
        app.replace("supervisor", restamp_assessments=True)
    if args.bus:
        spec_interface, spec_channel = split_bus_spec(args.bus)
        over = {k: v for k, v in (("interface", args.interface or spec_interface),
                                  ("channel", args.channel or spec_channel),
                                  ("bitrate_bps", args.bitrate)) if v is not None}
        if over:
            app.replace("can", **over)
        with run_supervised(app) as sup:
            yield sup
        return
    from actuation.policy import BrakePolicy
    from actuation.supervisor import supervised

    # PWM only, run like run_supervised (SIGTERM handled), so systemctl stop drives PWM 0
    with supervised(Supervisor(BrakePolicy(app.policy), make_pwm(app.pwm), None,
                               app.supervisor)) as sup:
        yield sup


def _app_config(args: argparse.Namespace) -> AppConfig:
    return load_config(getattr(args, "config", None), getattr(args, "param", None) or ())


def handler(args: argparse.Namespace, *, backend: Any = None,
            on_result: Callable | None = None) -> int:
    app = _app_config(args)
    if backend is None and not getattr(args, "no_risk", False):
        backend = backend_factory(args, app)
    with _logging_to_stderr(getattr(args, "verbose", False)), actuation(args, app) as sup:
        if sup is not None:
            backend = _with_ego_speed(backend, sup)
            user_cb = on_result

            def on_result(res, _cb=user_cb):  # noqa: F811 - chains the caller's callback
                if res.risk is not None:
                    sup.update(res.risk)
                health = {t.name: t.ok for t in res.frame.tiles}
                if not set(health) <= {"left", "center", "right"}:
                    health = [t.ok for t in res.frame.tiles]  # custom names: rig order
                sup.set_camera_health(health)  # positions without a camera are not "lost"
                if _cb is not None:
                    _cb(res)
        return _run(args, app, backend, on_result, sup)


def _with_ego_speed(backend, sup):
    """The ego speed the gateway reads (VEHICLE_DYNAMICS) for the risk stage of ``backend`` (an
    object or a factory camera -> backend; one without ``ego_speed_source`` is left as it is)."""
    def attach(b):
        if b is not None and hasattr(b, "ego_speed_source"):
            b.ego_speed_source = sup.ego_speed_mps
        return b

    if backend is None or hasattr(backend, "update"):
        return attach(backend)
    return lambda camera: attach(backend(camera))


def _run(args, app, backend, on_result, sup) -> int:
    with build_pipeline(args, app, backend=backend, on_result=on_result) as ctx:
        cam = ctx.camera
        mode = "live" if cam.live else "offline"
        w, h = cam.frame_size_wh
        total = cam.frame_count
        if args.max_frames is not None and total is not None:
            total = min(total, args.max_frames)
        elif args.max_frames is not None:
            total = args.max_frames
        if not args.quiet:
            print(f"vcas run: {len(cam.streams)} camera(s) {', '.join(cam.names)} -> {w}x{h}, "
                  f"{mode}, {cam.fps_hz:g} fps; detector {ctx.detector.describe()}",
                  file=sys.stderr)
        progress = None if args.quiet else ProgressPrinter(total, args.progress_every)
        rc = 0
        try:
            summary = ctx.pipeline.run(progress)
        except KeyboardInterrupt:  # the normal way to end a live run: still report it
            summary, rc = ctx.pipeline.summary(), 130
        if progress is not None:
            progress.finish(summary.frames, summary.fps)
        print_summary(ctx, summary, as_json=args.json)
        if sup is not None and not args.json:
            st = sup.status
            print(f"actuation: last command {st.command.mode.name}, PWM {st.pwm_duty_pct:.0f} %, "
                  f"system {st.system_state}, fault {st.fault_code}; outputs released on exit")
    return rc
