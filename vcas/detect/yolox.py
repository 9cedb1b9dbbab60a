"""``yolox:FILE``: a COCO-pretrained YOLOX exported to ONNX (e.g. YOLOX-Nano 416), run by ONNX
Runtime. What a user can run out of the box; RT-DETR stays the paper's detector and the path
for a fine-tuned checkpoint.

The model contract (the official YOLOX ONNX export, ``decode_in_inference=False``)::

    input  [1, 3, S, S] float32, BGR, raw 0..255 (no mean/std), S a multiple of 32; the image
           letterboxed: resized by r = min(S/h, S/w) keeping its aspect, placed at the top-left
           of an S x S canvas filled with 114
    output [1, A, 5 + C] float32, A = (S/8)^2 + (S/16)^2 + (S/32)^2 anchor points (strides 8,
           16, 32, row-major per level); per row cx, cy, w, h (raw), objectness, C class
           scores (already sigmoid)

Decode: ``cx, cy = (raw + grid_xy) * stride``, ``w, h = exp(raw) * stride``, score = objectness
x best class score, boxes / r back to the image, then class-aware NMS (IoU 0.45). A file of
another layout is one line naming this one.

Inputs per stitched frame: one per camera tile (``tiles``; ``stitched`` feeds the whole frame
as one), the boxes mapped back into the stitched frame. Optional far field
(``[detector] far_field = true``): a second input per camera, the region around the horizon
(row ``far_field_center_y_frac`` of the tile) at the tile's own pixel scale (S wide, as tall as
fits), where a distant car is 1/r times larger than in the full-tile input (1.54x for a 640x360
tile into 416). Its boxes are merged with the full tile's: a far-field box cut by the crop's
edge (inside the tile) is dropped (the full-tile input sees that object whole), so is one lying
mostly (>= 60 % of its area, :data:`FAR_INSIDE`) inside a full-tile box (a part of that object:
a car cut by the crop, seen as a smaller car), and duplicates are suppressed by the same
class-aware NMS (the higher score stays).

Classes: the 80 COCO names (a model with another class count needs ``[detector] class_names``).
Roles when the config leaves the lists unset: car, truck, bus, motorcycle -> vehicle; person,
bicycle -> pedestrian (a cyclist is a vulnerable road user); the rest have no role (dropped, or
"other" with ``keep_other_classes``).

Execution providers: TensorRT (fp16, engine cache beside the model), CUDA, CPU, where this
onnxruntime build has them (``[detector] onnx_providers`` overrides).
"""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from vcas.detect import Detector, DetectorConfig, resolve_class_roles
from vcas.errors import UserError
from vcas.types import Detections, StitchedFrame

__all__ = ["COCO_CLASSES", "YOLOX_ROLES", "YoloxDetector", "class_aware_nms", "decode_yolox",
           "far_field_region", "letterbox", "yolox_class_map", "yolox_grid"]

log = logging.getLogger("vcas.detect")

COCO_CLASSES = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich",
    "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote",
    "keyboard", "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book",
    "clock", "vase", "scissors", "teddy bear", "hair drier", "toothbrush")

#: the class map of a COCO YOLOX when ``[detector]`` sets no lists
YOLOX_ROLES = {"vehicle": ("car", "truck", "bus", "motorcycle"),
               "pedestrian": ("person", "bicycle")}

STRIDES = (8, 16, 32)
PAD_VALUE = 114
NMS_IOU = 0.45
LAYOUT = ("input [1, 3, S, S] float32 (BGR 0..255, S a multiple of 32) and output "
          "[1, (S/8)^2 + (S/16)^2 + (S/32)^2, 5 + classes] (cx, cy, w, h, objectness, class "
          "scores; YOLOX exported with decode_in_inference=False)")


def yolox_grid(size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """``(grid_xy (A, 2), stride (A, 1))`` of the anchor points of an S x S input."""
    grids, strides = [], []
    for s in STRIDES:
        n = size_px // s
        yv, xv = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        grids.append(np.stack([xv, yv], -1).reshape(-1, 2))
        strides.append(np.full((n * n, 1), s))
    return (np.concatenate(grids).astype(np.float32),
            np.concatenate(strides).astype(np.float32))


def letterbox(image: np.ndarray, size_px: int, out: np.ndarray | None = None
              ) -> tuple[np.ndarray, float]:
    """BGR uint8 ``(h, w, 3)`` -> ``((3, S, S) float32 0..255, r)``: resized by ``r = min(S/h,
    S/w)`` (INTER_LINEAR), top-left, the rest 114. ``out`` (3, S, S) is reused when given."""
    import cv2

    h, w = image.shape[:2]
    r = min(size_px / h, size_px / w)
    nw, nh = max(1, int(round(w * r))), max(1, int(round(h * r)))
    nw, nh = min(nw, size_px), min(nh, size_px)
    if out is None or out.shape != (3, size_px, size_px):
        out = np.empty((3, size_px, size_px), np.float32)
    out.fill(PAD_VALUE)
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh),
                                                          interpolation=cv2.INTER_LINEAR)
    out[:, :nh, :nw] = resized.transpose(2, 0, 1)
    return out, r


def class_aware_nms(xyxy: np.ndarray, scores: np.ndarray, labels: np.ndarray,
                    iou: float = NMS_IOU) -> np.ndarray:
    """Indices kept by greedy NMS per class (highest score first), in descending score."""
    n = len(scores)
    if n == 0:
        return np.zeros(0, np.int64)
    # boxes of different classes never overlap once shifted apart by more than any extent
    off = labels.astype(np.float64)[:, None] * (float(np.abs(xyxy).max()) + 1.0) * 2.0
    b = xyxy.astype(np.float64) + off
    area = np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        xx1 = np.maximum(b[i, 0], b[rest, 0])
        yy1 = np.maximum(b[i, 1], b[rest, 1])
        xx2 = np.minimum(b[i, 2], b[rest, 2])
        yy2 = np.minimum(b[i, 3], b[rest, 3])
        inter = np.maximum(xx2 - xx1, 0) * np.maximum(yy2 - yy1, 0)
        union = area[i] + area[rest] - inter
        ov = np.where(union > 0, inter / np.where(union > 0, union, 1), 0)
        order = rest[ov <= iou]
    return np.asarray(keep, np.int64)


def decode_yolox(output: np.ndarray, r: float, grid: tuple[np.ndarray, np.ndarray],
                 score_threshold: float, iou: float = NMS_IOU, max_detections: int = 100
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's raw output ``(A, 5 + C)`` -> ``(scores, labels, xyxy)`` in the pixels of the
    image that was letterboxed with scale ``r``, after class-aware NMS, by descending score."""
    out = np.asarray(output, np.float32)
    if out.ndim == 3:
        out = out[0]
    gxy, stride = grid
    obj = out[:, 4]
    cls = out[:, 5:]
    labels = cls.argmax(1)
    scores = obj * cls[np.arange(len(cls)), labels]
    cand = np.flatnonzero(np.isfinite(scores) & (scores >= score_threshold))
    if cand.size == 0:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 4))
    rows = out[cand]
    cxy = (rows[:, :2] + gxy[cand]) * stride[cand]
    wh = np.exp(np.minimum(rows[:, 2:4], 20.0)) * stride[cand]
    xyxy = np.concatenate([cxy - wh / 2, cxy + wh / 2], 1) / np.float32(r)
    sc, lb = scores[cand], labels[cand]
    ok = np.isfinite(xyxy).all(1)
    xyxy, sc, lb = xyxy[ok], sc[ok], lb[ok]
    keep = class_aware_nms(xyxy, sc, lb, iou)[:max_detections]
    return sc[keep].astype(np.float64), lb[keep].astype(np.int64), xyxy[keep].astype(np.float64)


def yolox_class_map(class_names: Sequence[str], config: DetectorConfig) -> DetectorConfig:
    """``config`` with the YOLOX roles (:data:`YOLOX_ROLES`) filled in for the role lists it
    leaves unset: those of their labels the model has, minus any the config gives to another
    role (``vehicle_classes = [..., "bicycle"]`` takes bicycle off pedestrian). A model with
    none of them keeps the generic defaults."""
    have = set(class_names)
    taken = {n for r in ("vehicle", "pedestrian", "brake_on", "brake_off")
             for n in (config.classes_for(r) or ())}
    over = {}
    for role, names in YOLOX_ROLES.items():
        if config.classes_for(role) is None:
            mine = tuple(n for n in names if n in have and n not in taken)
            if mine:
                over[f"{role}_classes"] = mine
    return dataclasses.replace(config, **over) if over else config


def far_field_region(tile_w: int, tile_h: int, size_px: int, center_y_frac: float
                     ) -> tuple[int, int, int, int] | None:
    """``(x, y, w, h)`` in tile pixels of the far-field crop: ``size_px`` square at the tile's
    pixel scale (clipped to the tile), centred horizontally and on row ``center_y_frac * h``;
    None when it would be the whole tile (nothing gained)."""
    w, h = min(size_px, tile_w), min(size_px, tile_h)
    if (w, h) == (tile_w, tile_h):
        return None
    x = (tile_w - w) // 2
    y = int(round(center_y_frac * tile_h - h / 2))
    y = min(max(y, 0), tile_h - h)
    return x, y, w, h


#: a far-field box with this share of its area inside a full-tile box (any class) is a part of
#: that object (a wheel, a car cut by the crop seen as a smaller car) and is dropped
FAR_INSIDE = 0.6


def _outside(piece, near_xyxy: np.ndarray, share: float):
    """``piece`` (scores, labels, xyxy, far) without the boxes of which at least ``share`` of
    the area lies inside one of ``near_xyxy``."""
    sc, lb, bx, far = piece
    if not len(sc):
        return piece
    ix1 = np.maximum(bx[:, None, 0], near_xyxy[None, :, 0])
    iy1 = np.maximum(bx[:, None, 1], near_xyxy[None, :, 1])
    ix2 = np.minimum(bx[:, None, 2], near_xyxy[None, :, 2])
    iy2 = np.minimum(bx[:, None, 3], near_xyxy[None, :, 3])
    inter = np.maximum(ix2 - ix1, 0) * np.maximum(iy2 - iy1, 0)
    area = np.maximum((bx[:, 2] - bx[:, 0]) * (bx[:, 3] - bx[:, 1]), 1e-9)
    keep = ~((inter / area[:, None]) >= share).any(1)
    # an exact duplicate (IoU ~1) is left to the NMS, which keeps the better score
    same = np.zeros(len(sc), bool)
    if len(near_xyxy):
        a_near = (near_xyxy[:, 2] - near_xyxy[:, 0]) * (near_xyxy[:, 3] - near_xyxy[:, 1])
        iou = inter / np.maximum(area[:, None] + a_near[None, :] - inter, 1e-9)
        same = (iou > NMS_IOU).any(1)
    keep |= same
    return sc[keep], lb[keep], bx[keep], far


class YoloxDetector(Detector):
    """``yolox:FILE`` (see the module docstring)."""

    name = "yolox"

    def __init__(self, path: str, config: DetectorConfig = DetectorConfig()) -> None:
        super().__init__(config)
        from vcas.detect.onnx import open_session

        p = Path(path)
        if not p.is_file():
            raise UserError(f"detector: YOLOX model '{p}' " +
                            ("is a directory; yolox:FILE needs an .onnx file" if p.is_dir()
                             else "does not exist"))
        self.path = p
        # spin_on_cpu=False: busy-waiting worker threads would spin on the cores that tracking,
        # overlay and the other tiles' preprocessing need (measured on the loaded 2-core
        # machine: 2 threads 124-155 ms per 416 input spinning, 72-75 ms not)
        self.session = open_session(
            p, config, "yolox", lambda first: f"detector: cannot load '{p}' as ONNX ({first}); "
            f"yolox:FILE expects a YOLOX model: {LAYOUT}", spin_on_cpu=False)
        self.providers = self.session.get_providers()
        self.device = "cpu" if self.providers == ["CPUExecutionProvider"] else "cuda"
        self._check_layout(config)
        self._grid = yolox_grid(self.size_px)
        self.config = yolox_class_map(self.class_names, config)
        self.class_roles = resolve_class_roles(self.class_names, self.config,
                                               f"YOLOX model '{p}'")
        self._names = np.array(self.class_names + ("?",), dtype=object)
        self._buf = np.empty((1, 3, self.size_px, self.size_px), np.float32)

    def _check_layout(self, config: DetectorConfig) -> None:
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        got = (f"'{self.path}' has input(s) " +
               ", ".join(f"{i.name} {list(i.shape)}" for i in ins) + " and output(s) " +
               ", ".join(f"{o.name} {list(o.shape)}" for o in outs))
        bad = UserError(f"detector: not a YOLOX model: {got}; yolox:FILE expects {LAYOUT}")
        if len(ins) != 1 or not outs:
            raise bad
        inp, out = ins[0], outs[0]
        if "float" not in inp.type or len(inp.shape) != 4 or len(out.shape) != 3:
            raise bad
        b, c, h, w = inp.shape
        if isinstance(c, int) and c != 3:
            raise bad
        dynamic = not isinstance(h, int) and not isinstance(w, int)
        if dynamic and not config.input_size_px:
            raise UserError(f"detector: '{self.path}' has a dynamic input size {list(inp.shape)}; "
                            "set [detector] input_size_px (a multiple of 32, e.g. 416)")
        size = config.input_size_px if dynamic else (h if h == w else 0)
        if not isinstance(size, int) or size <= 0 or size % 32:
            raise bad
        if config.input_size_px and config.input_size_px != size:
            raise UserError(f"detector: '{self.path}' has a fixed {size}x{size} input; "
                            f"[detector] input_size_px = {config.input_size_px} does not fit it")
        anchors = sum((size // s) ** 2 for s in STRIDES)
        a, k = out.shape[1], out.shape[2]
        if isinstance(a, int) and a != anchors:
            raise bad
        if not isinstance(k, int) or k < 6:
            raise bad
        n_cls = k - 5
        if config.class_names:
            if len(config.class_names) != n_cls:
                raise UserError(f"detector: '{self.path}' predicts {n_cls} classes but "
                                f"[detector] class_names has {len(config.class_names)}")
            names = tuple(str(x) for x in config.class_names)
        elif n_cls == len(COCO_CLASSES):
            names = COCO_CLASSES
        else:
            raise UserError(f"detector: '{self.path}' predicts {n_cls} classes, not the 80 of "
                            "COCO; set [detector] class_names = [...] in the model's class order")
        self.size_px = size
        self.fixed_batch = b if isinstance(b, int) and b > 0 else None
        self.input_name, self.output_name = inp.name, out.name
        self.input_type = np.float16 if "float16" in inp.type else np.float32
        self.class_names = names

    def describe(self) -> str:
        ff = ", far field" if self.config.far_field else ""
        return (f"yolox {self.path.name}, {len(self.class_names)} classes, "
                f"{', '.join(self.providers)}, input {self.size_px}x{self.size_px}, "
                f"{self.config.input_mode}{ff}")

    # -- inputs --------------------------------------------------------------------------------
    def regions(self, frame: StitchedFrame) -> list[tuple[int, int, int, int, int, bool]]:
        """``(camera_id, x, y, w, h, far)`` in stitched pixels per model input; camera -1 = the
        whole stitched frame, ``far`` = a far-field crop."""
        cfg = self.config
        if cfg.input_mode == "stitched":
            h, w = frame.image.shape[:2]
            return [(-1, 0, 0, w, h, False)]
        out = []
        for t in frame.tiles:
            if not t.ok and cfg.skip_blank_tiles:
                continue
            out.append((t.camera_id, t.x_offset_px, t.y_offset_px, t.width_px, t.height_px,
                        False))
            if cfg.far_field:
                ff = far_field_region(t.width_px, t.height_px, self.size_px,
                                      cfg.far_field_center_y_frac)
                if ff is not None:
                    fx, fy, fw, fh = ff
                    out.append((t.camera_id, t.x_offset_px + fx, t.y_offset_px + fy, fw, fh,
                                True))
        return out

    def forward_raw(self, batch: np.ndarray) -> np.ndarray:
        """Raw output ``(N, A, 5 + C)`` of a letterboxed ``(N, 3, S, S)`` batch."""
        x = batch if batch.dtype == self.input_type else batch.astype(self.input_type)
        if self.fixed_batch is None or self.fixed_batch == len(x):
            return np.asarray(self.session.run([self.output_name], {self.input_name: x})[0],
                              np.float32)
        fb = self.fixed_batch
        outs = []
        for i in range(0, len(x), fb):
            chunk = x[i:i + fb]
            n = len(chunk)
            if n < fb:
                chunk = np.concatenate([chunk, np.zeros((fb - n, *chunk.shape[1:]), chunk.dtype)])
            outs.append(np.asarray(self.session.run([self.output_name],
                                                    {self.input_name: chunk})[0][:n], np.float32))
        return np.concatenate(outs)

    def _detect(self, frame: StitchedFrame) -> Detections:
        tm = self.last_timings_ms
        t0 = time.perf_counter()
        regions = self.regions(frame)
        if not regions:
            tm.update(preprocess=0.0, detect=0.0, postprocess=0.0)
            return Detections.empty(frame.timestamp_s, frame.frame_index)
        n = len(regions)
        if self._buf.shape[0] != n:
            self._buf = np.empty((n, 3, self.size_px, self.size_px), np.float32)
        ratios = []
        img = frame.image
        for i, (_, x, y, w, h, _) in enumerate(regions):
            ratios.append(letterbox(img[y:y + h, x:x + w], self.size_px, self._buf[i])[1])
        t1 = time.perf_counter()
        raw = self.forward_raw(self._buf)
        t2 = time.perf_counter()
        dets = self.decode(raw, regions, ratios, frame)
        t3 = time.perf_counter()
        tm.update(preprocess=(t1 - t0) * 1e3, detect=(t2 - t1) * 1e3,
                  postprocess=(t3 - t2) * 1e3)
        return dets

    def decode(self, raw: np.ndarray, regions: Sequence[tuple], ratios: Sequence[float],
               frame: StitchedFrame) -> Detections:
        """Raw outputs of ``regions`` -> Detections in stitched pixels (tiles clipped, far
        field merged, stitched-mode boxes assigned to cameras)."""
        cfg = self.config
        per_cam: dict[int, list] = {}
        for out, (cam, x, y, w, h, far), r in zip(raw, regions, ratios):
            sc, lb, bx = decode_yolox(out, r, self._grid, cfg.score_threshold, NMS_IOU,
                                      cfg.max_detections_per_image)
            if far and len(sc):
                tile = frame.tile(cam)
                # a box touching a crop edge that is not the tile's edge is a cut-off object
                m = 2.0
                cut = np.zeros(len(sc), bool)
                if x > tile.x_offset_px:
                    cut |= bx[:, 0] <= m
                if x + w < tile.x_offset_px + tile.width_px:
                    cut |= bx[:, 2] >= w - m
                if y > tile.y_offset_px:
                    cut |= bx[:, 1] <= m
                if y + h < tile.y_offset_px + tile.height_px:
                    cut |= bx[:, 3] >= h - m
                sc, lb, bx = sc[~cut], lb[~cut], bx[~cut]
            bx = bx.copy()
            bx[:, 0::2] = np.clip(bx[:, 0::2], 0, w) + x
            bx[:, 1::2] = np.clip(bx[:, 1::2], 0, h) + y
            per_cam.setdefault(cam, []).append((sc, lb, bx, far))
        parts = []
        for cam, pieces in per_cam.items():
            near = [p[2] for p in pieces if not p[3]]
            near_bx = np.concatenate(near).reshape(-1, 4) if near else np.zeros((0, 4))
            if len(near_bx):  # a far-field box lying inside a full-tile box is a part of it
                pieces = [(p[0], p[1], p[2], p[3]) if not p[3] else
                          _outside(p, near_bx, FAR_INSIDE) for p in pieces]
            sc = np.concatenate([p[0] for p in pieces])
            lb = np.concatenate([p[1] for p in pieces])
            bx = np.concatenate([p[2] for p in pieces]).reshape(-1, 4)
            if len(pieces) > 1 and len(sc):  # full tile + far field: one box per object
                keep = class_aware_nms(bx, sc, lb, NMS_IOU)[:cfg.max_detections_per_image]
                sc, lb, bx = sc[keep], lb[keep], bx[keep]
            names = self._names[np.where(lb < len(self.class_names), lb, -1)]
            parts.append(Detections.sanitized(bx, sc, lb, names, np.full(len(sc), cam, np.int64),
                                              frame.timestamp_s, frame.frame_index))
        dets = Detections.concat(parts, frame.timestamp_s, frame.frame_index)
        if cfg.input_mode == "stitched":
            from vcas.ingest import assign_cameras

            dets = assign_cameras(dets, frame)
        return dets
