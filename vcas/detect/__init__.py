"""Object detection: the second stage of the perception core.

    vcas.ingest (StitchedFrame) --Detector.detect()--> Detections (stitched pixels, camera_id)
    --> vcas.track / vcas.backend

One interface, several backends, chosen by a spec string (``make_detector``):

    rtdetr:DIR    a HuggingFace transformers RT-DETR / RT-DETRv2 checkpoint directory (torch)
    onnx:FILE     the same model exported to ONNX (ONNX Runtime: TensorRT, CUDA or CPU EP)
    yolox:FILE    a COCO-pretrained YOLOX ONNX export (ONNX Runtime), see vcas.detect.yolox
    replay:FILE   detections recorded as JSON lines (one line per frame), see vcas.detect.replay
    none          no detections (plumbing, ingest/overlay benchmarks)

Backends are imported lazily ("name -> module:Class"), so ``--detector none`` never imports
torch and a missing torch/onnxruntime is one clear line, not an ImportError at start-up.

The public :meth:`Detector.detect` calls the backend hook ``_detect`` (which returns boxes in
stitched-frame pixels with ``camera_id`` set), then applies what every backend shares: the score
threshold, the class map (which model labels are vehicles, pedestrians or brake lights; other
labels are dropped, or kept with role "other" when ``keep_other_classes``), and the frame's
timestamp and index. Every box that leaves ``detect`` carries its role (``Detections.role``);
replay applies the same class map as the model backends (to the labels its file holds).

What a role means downstream: only the roles in ``[risk] target_roles`` (default "vehicle" and
"pedestrian") can become a collision target (vcas.risk refuses every other role); "other" boxes
are tracked and drawn, never scored; brake-light boxes are set aside for vcas.brakelight.
"""
from __future__ import annotations

import importlib
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from vcas.errors import UserError
from vcas.types import Detections, StitchedFrame

__all__ = [
    "BACKENDS",
    "DEFAULT_CLASSES",
    "Detector",
    "DetectorConfig",
    "NoDetector",
    "ROLES",
    "make_detector",
    "normalize_label",
    "parse_spec",
    "resolve_class_roles",
    "role_of_label",
]

log = logging.getLogger("vcas.detect")

#: what a detected class means to the rest of the system
ROLES = ("vehicle", "pedestrian", "brake_on", "brake_off")

#: label names recognised when the config leaves a class list unset (compared after
#: normalize_label: "Brake ON" == "brake_on"). Covers COCO (PekingU/rtdetr_* checkpoints), common
#: driving data sets and the paper's two-class brake-light model.
DEFAULT_CLASSES: dict[str, tuple[str, ...]] = {
    "vehicle": ("car", "truck", "bus", "motorcycle", "motorbike", "bicycle", "van", "vehicle",
                "trailer", "train", "pickup", "suv", "ambulance", "police_car", "fire_truck",
                "auto_rickshaw", "scooter", "tractor"),
    "pedestrian": ("person", "pedestrian", "people"),
    "brake_on": ("brake_on", "brakeon", "brake_light_on"),
    "brake_off": ("brake_off", "brakeoff", "brake_light_off"),
}


def normalize_label(name: str) -> str:
    """``"Brake ON"`` -> ``"brake_on"``: lower case, runs of spaces/dashes/dots -> one '_'."""
    return re.sub(r"[\s\-./]+", "_", str(name).strip().lower())


def role_nms(dets: Detections, iou: float) -> np.ndarray:
    """Indices (ascending) of the boxes kept by greedy NMS per (camera, role), highest score
    first: of the boxes of one role in one camera that overlap by IoU >= ``iou`` only the best
    stays, whatever their class names ("car", "truck" and "bus" on the same car)."""
    from vcas.detect.yolox import class_aware_nms

    roles = dets.role if dets.role is not None else np.full(len(dets), "", dtype=object)
    _, group = np.unique(np.array([f"{c}|{r}" for c, r in zip(dets.camera_id, roles)]),
                         return_inverse=True)
    # class_aware_nms suppresses at IoU > its threshold; >= iou here
    return np.sort(class_aware_nms(dets.xyxy, dets.score, group, np.nextafter(iou, 0.0)))


@dataclass(frozen=True, slots=True)
class DetectorConfig:
    """``[detector]`` section of the config file."""

    # detector used when ``vcas run`` gets no --detector:
    # rtdetr:DIR | onnx:FILE | yolox:FILE | replay:FILE | none
    spec: str = "none"
    score_threshold: float = 0.5
    # "tiles": the camera tiles as a batch (one model input per camera, full resolution);
    # "stitched": the whole stitched frame as one model input (the paper; cheaper, coarser)
    input_mode: Literal["tiles", "stitched"] = "tiles"
    # model input size (square); 0 = the checkpoint's preprocessor_config.json (RT-DETR: 640)
    input_size_px: int = 0
    device: Literal["auto", "cuda", "cpu"] = "auto"
    half_precision: bool = True  # fp16 on CUDA; CPU always runs fp32
    threads: int = 0  # CPU threads for torch / ONNX Runtime; 0 = library default
    # class map: model labels per role; unset (None) = those of DEFAULT_CLASSES the model has.
    # A label set here that the model does not have is an error that lists the model's labels.
    # Boxes of the brake-light roles are reported as "brake_on" / "brake_off" (the names
    # vcas.brakelight expects), all others under the model's own label.
    vehicle_classes: tuple[str, ...] | None = None
    pedestrian_classes: tuple[str, ...] | None = None
    brake_on_classes: tuple[str, ...] | None = None
    brake_off_classes: tuple[str, ...] | None = None
    keep_other_classes: bool = False  # keep labels outside the map (role "other")
    max_detections_per_image: int = 100
    # run the detector on every n-th frame only (the paper's Jetson setting is 2); in between
    # the tracker predicts (PerceptionBackend.predict) or the last result is carried
    detect_every_n_frames: int = 1
    # ONNX Runtime providers in order of preference; empty = TensorRT, CUDA, CPU where available
    onnx_providers: tuple[str, ...] = ()
    # labels of an ONNX model exported without vcas metadata (index = class id)
    class_names: tuple[str, ...] = ()
    # tiles mode: do not run the model on blank tiles of dropped or stale cameras
    skip_blank_tiles: bool = True
    # yolox: a second model input per camera, the region around the horizon at the tile's own
    # pixel scale (distant cars 1/r larger), merged with the full-tile boxes
    far_field: bool = False
    far_field_center_y_frac: float = 0.5  # horizon row of the far-field crop / tile height
    # one box per object and role: boxes of the same role in the same camera overlapping by at
    # least this IoU are one object, the highest score stays (a COCO detector reports one car
    # as car, truck and bus at once, and each box would become a track); 0 = off
    role_nms_iou: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.score_threshold <= 1.0) or math.isnan(self.score_threshold):
            raise ValueError("score_threshold must lie in [0, 1]")
        if self.input_mode not in ("tiles", "stitched"):
            raise ValueError("input_mode must be 'tiles' or 'stitched'")
        if self.device not in ("auto", "cuda", "cpu"):
            raise ValueError("device must be 'auto', 'cuda' or 'cpu'")
        if self.input_size_px < 0 or (self.input_size_px and self.input_size_px % 32):
            raise ValueError("input_size_px must be 0 or a positive multiple of 32")
        if self.threads < 0:
            raise ValueError("threads must be >= 0")
        if self.max_detections_per_image < 1:
            raise ValueError("max_detections_per_image must be >= 1")
        if self.detect_every_n_frames < 1:
            raise ValueError("detect_every_n_frames must be >= 1")
        if not (0.0 <= self.far_field_center_y_frac <= 1.0):
            raise ValueError("far_field_center_y_frac must lie in [0, 1]")
        if not (0.0 <= self.role_nms_iou <= 1.0):
            raise ValueError("role_nms_iou must lie in [0, 1] (0 = off)")

    def classes_for(self, role: str) -> tuple[str, ...] | None:
        return {"vehicle": self.vehicle_classes, "pedestrian": self.pedestrian_classes,
                "brake_on": self.brake_on_classes, "brake_off": self.brake_off_classes}[role]


def resolve_class_roles(labels: Sequence[str], config: DetectorConfig = DetectorConfig(),
                        where: str = "model", strict: bool = True) -> tuple[str, ...]:
    """The role of every model class id: "vehicle", "pedestrian", "brake_on", "brake_off", or ""
    (not in the map; dropped unless ``keep_other_classes``, then "other").

    Raises one UserError line when the config names a label the model lacks, or when nothing at
    all maps (every detection would be dropped: silent data loss). ``strict=False`` (replay: a
    recording holds only the labels that were detected, not every label of the model) logs one
    warning line per missing label instead of raising; nothing mapping stays an error."""
    norm = [normalize_label(x) for x in labels]
    roles = [""] * len(labels)
    shown = ", ".join(labels) if len(labels) <= 40 else ", ".join(labels[:40]) + ", ..."
    # explicit lists first (strict), then the defaults fill in labels still unmapped
    explicit_first = sorted(ROLES, key=lambda r: config.classes_for(r) is None)
    missing: list[str] = []  # strict=False: labels named in the config that are not there
    for role in explicit_first:
        explicit = config.classes_for(role)
        for name in (explicit if explicit is not None else DEFAULT_CLASSES[role]):
            key = normalize_label(name)
            hits = [i for i, n in enumerate(norm) if n == key]
            if not hits and explicit is not None:
                msg = (f"detector: {role}_classes names '{name}' but the {where} has no such "
                       f"class; its labels are: {shown or '(none)'}")
                if strict:
                    raise UserError(msg)
                missing.append(msg)
            for i in hits:
                if roles[i] and roles[i] != role and explicit is not None:
                    raise UserError(f"detector: class '{labels[i]}' is mapped to both "
                                    f"{roles[i]} and {role}")
                roles[i] = roles[i] or role
    if config.keep_other_classes:
        roles = [r or "other" for r in roles]
    if labels and not any(roles) and missing:
        raise UserError(f"{missing[0]}; none of its labels has a role")
    for msg in missing:
        log.warning("%s", msg)
    if labels and not any(roles):
        whose = f"the {where}'s labels" if where == "model" else f"the labels of the {where}"
        raise UserError(f"detector: none of {whose} is a vehicle, pedestrian or "
                        f"brake-light class ({shown}); set [detector] vehicle_classes = [...]")
    return tuple(roles)


def role_of_label(name: str, config: DetectorConfig = DetectorConfig()) -> str:
    """The role one label gets from the class map (the rules of :func:`resolve_class_roles`,
    without its checks): "vehicle", "pedestrian", "brake_on", "brake_off", "other" (outside the
    map, ``keep_other_classes``) or "" (outside the map). For boxes whose detector did not state
    a role (``Detections.role`` "")."""
    key = normalize_label(name)
    for role in sorted(ROLES, key=lambda r: config.classes_for(r) is None):
        explicit = config.classes_for(role)
        names = explicit if explicit is not None else DEFAULT_CLASSES[role]
        if any(normalize_label(n) == key for n in names):
            return role
    return "other" if config.keep_other_classes else ""


class Detector:
    """Base class. ``detect(frame) -> Detections`` in stitched-frame pixels with ``camera_id``.

    Attributes every backend sets: ``class_names`` (model labels, index = class id),
    ``class_roles`` (same length, see :func:`resolve_class_roles`) and ``last_timings_ms``
    (``{"preprocess", "detect", "postprocess"}`` of the last call, for ``vcas run``'s summary).
    """

    name = "base"

    def __init__(self, config: DetectorConfig = DetectorConfig()) -> None:
        self.config = config
        self.class_names: tuple[str, ...] = ()
        self.class_roles: tuple[str, ...] = ()
        self.last_timings_ms: dict[str, float] = {}
        self.device = "cpu"

    def detect(self, frame: StitchedFrame) -> Detections:
        t0 = time.perf_counter()
        self.last_timings_ms = {}
        dets = self._detect(frame)
        t1 = time.perf_counter()
        keep = dets.score >= self.config.score_threshold
        roles = self.box_roles(dets)
        if self.class_roles and len(dets):
            keep &= roles != ""  # labels without a role are dropped (the class map)
        out = Detections(dets.xyxy[keep], dets.score[keep], dets.class_id[keep],
                         dets.class_name[keep], dets.camera_id[keep], frame.timestamp_s,
                         frame.frame_index, roles[keep])
        if self.config.role_nms_iou > 0 and len(out) > 1:
            out = out[role_nms(out, self.config.role_nms_iou)]
        tm = self.last_timings_ms  # backends fill preprocess/detect/postprocess themselves
        if not tm:
            tm["detect"] = (t1 - t0) * 1e3
        tm["postprocess"] = tm.get("postprocess", 0.0) + (time.perf_counter() - t1) * 1e3
        return out

    def _detect(self, frame: StitchedFrame) -> Detections:  # pragma: no cover - abstract
        raise NotImplementedError

    def box_roles(self, dets: Detections) -> np.ndarray:
        """(N,) role of every box from the class map ("" = none): by ``class_id`` (an index into
        ``class_roles``); a backend whose ids are not that (replay) overrides this. Without a
        class map (``class_roles`` empty) every role is "" (not stated)."""
        n = len(dets)
        if not self.class_roles or n == 0:
            return np.full(n, "", dtype=object)
        ids = dets.class_id
        known = (ids >= 0) & (ids < len(self.class_roles))
        table = np.array(self.class_roles + ("",), dtype=object)
        return table[np.where(known, ids, len(self.class_roles))]

    def role_of(self, class_name: str) -> str:
        for n, r in zip(self.class_names, self.class_roles):
            if n == class_name:
                return r
        return ""

    def describe(self) -> str:
        return self.name

    def close(self) -> None:
        """Release the model (GPU memory, sessions)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NoDetector(Detector):
    """``none``: never detects anything. For plumbing and ingest/overlay measurements."""

    name = "none"

    def __init__(self, arg: str = "", config: DetectorConfig = DetectorConfig()) -> None:
        super().__init__(config)
        if arg:
            raise UserError(f"detector 'none' takes no argument, got 'none:{arg}'")

    def _detect(self, frame: StitchedFrame) -> Detections:
        return Detections.empty(frame.timestamp_s, frame.frame_index)


#: spec prefix -> "module:Class"; imported only when used
BACKENDS: dict[str, str] = {
    "rtdetr": "vcas.detect.rtdetr:RTDetrDetector",
    "onnx": "vcas.detect.onnx:OnnxDetector",
    "yolox": "vcas.detect.yolox:YoloxDetector",
    "replay": "vcas.detect.replay:ReplayDetector",
    "none": "vcas.detect:NoDetector",
}


def parse_spec(spec: str) -> tuple[str, str]:
    """``"rtdetr:/m"`` -> ``("rtdetr", "/m")``. A bare path is recognised too: a directory ->
    rtdetr, ``*.onnx`` -> onnx, ``*.jsonl``/``*.json`` -> replay."""
    s = str(spec).strip()
    if not s:
        raise UserError("detector: empty spec (use rtdetr:DIR, onnx:FILE, yolox:FILE, "
                        "replay:FILE or none)")
    name, sep, arg = s.partition(":")
    if sep and name in BACKENDS:
        return name, arg
    if s in BACKENDS:
        return s, ""
    p = Path(s)
    if p.suffix.lower() == ".onnx":
        return "onnx", s
    if p.suffix.lower() in (".jsonl", ".json"):
        return "replay", s
    if p.is_dir():
        return "rtdetr", s
    raise UserError(f"detector: unknown detector '{spec}' (use rtdetr:DIR, onnx:FILE, "
                    "yolox:FILE, replay:FILE or none)")


def make_detector(spec: str, config: DetectorConfig = DetectorConfig()) -> Detector:
    """Build the detector a spec names: ``rtdetr:DIR``, ``onnx:FILE``, ``yolox:FILE``,
    ``replay:FILE``, ``none``."""
    name, arg = parse_spec(spec)
    if name != "none" and not arg:
        raise UserError(f"detector '{name}' needs a path: {name}:PATH")
    module, _, cls = BACKENDS[name].partition(":")
    backend = getattr(importlib.import_module(module), cls)
    return backend(arg, config)
