"""``onnx:FILE``: an exported RT-DETR run by ONNX Runtime, and :func:`export_onnx` to make one.

Execution providers, in order, where this onnxruntime build has them (``[detector]
onnx_providers`` overrides): TensorRT (fp16, engine cache next to the model: the first start on
a Jetson builds the engine, later starts load it), CUDA, CPU. The model needs no torch and no
transformers at run time; labels and preprocessing travel in the ONNX metadata (``vcas.*``
keys written by :func:`export_onnx`), or come from ``[detector] class_names`` for a model
exported elsewhere.

Export (on any machine with torch + transformers)::

    python -m vcas.detect.onnx CHECKPOINT_DIR model.onnx [--size 640] [--opset 17]

The graph has a dynamic batch axis (tiles mode feeds 1..3 images) and a fixed input size.
It uses the TorchScript exporter (``dynamo=False``): on the tiny test model it takes about 2 s
and keeps the batch dynamic, where the torch.export-based exporter of torch 2.13 took about 14 s
and specialised the batch to 1 (the graph then fails on a batch of 3 tiles). For TensorRT without ONNX Runtime: ``trtexec --onnx=model.onnx
--fp16 --minShapes=pixel_values:1x3x640x640 --optShapes=pixel_values:3x3x640x640
--maxShapes=pixel_values:3x3x640x640``.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import warnings
from pathlib import Path

import numpy as np

from vcas.detect import DetectorConfig
from vcas.detect.common import PreprocessConfig, QueryDetector, labels_from_id2label
from vcas.errors import UserError

__all__ = ["OnnxDetector", "PROVIDER_ORDER", "choose_providers", "export_onnx", "main"]

log = logging.getLogger("vcas.detect")

PROVIDER_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
INPUT_NAME = "pixel_values"
OUTPUT_NAMES = ("logits", "pred_boxes")


def _import_ort(detector: str = "onnx"):
    try:
        import onnxruntime as ort
    except ImportError:
        raise UserError(f"detector {detector} needs onnxruntime: pip install onnxruntime "
                        "(onnxruntime-gpu on a CUDA machine; on a Jetson the JetPack wheel)") from None
    return ort


def open_session(p: Path, config, detector: str, load_error, *, spin_on_cpu: bool = True):
    """An onnxruntime session of the model file ``p`` on the best providers for ``config``
    (:func:`choose_providers`; TensorRT with its engine cache beside the model), or a one-line
    :class:`UserError`: ``load_error(first line of onnxruntime's message)`` is its text.
    ``spin_on_cpu=False``: on the CPU provider alone, no busy-waiting worker threads between
    runs."""
    ort = _import_ort(detector)
    so = ort.SessionOptions()
    so.log_severity_level = 3  # warnings about unused initialisers etc. are not for a car
    if config.threads:
        so.intra_op_num_threads = config.threads
    providers = choose_providers(ort.get_available_providers(), config.onnx_providers,
                                 config.device)
    if not spin_on_cpu and providers == ["CPUExecutionProvider"]:
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts = []
    for prov in providers:
        if prov == "TensorrtExecutionProvider":
            cache = p.parent / (p.stem + ".trt-cache")
            opts.append({"trt_fp16_enable": bool(config.half_precision),
                         "trt_engine_cache_enable": True,
                         "trt_engine_cache_path": str(cache)})
        else:
            opts.append({})
    try:
        return ort.InferenceSession(str(p), so, providers=providers, provider_options=opts)
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(load_error(first)) from None


def choose_providers(available: list[str], wanted: tuple[str, ...] = (),
                     device: str = "auto") -> list[str]:
    """Providers to ask for, best first: ``wanted`` (must exist) or TensorRT > CUDA > CPU."""
    if wanted:
        missing = [p for p in wanted if p not in available]
        if missing:
            raise UserError(f"detector: ONNX Runtime provider(s) {', '.join(missing)} not "
                            f"available; this build has: {', '.join(available)}")
        return list(wanted)
    order = PROVIDER_ORDER if device != "cpu" else ("CPUExecutionProvider",)
    chosen = [p for p in order if p in available]
    if device == "cuda" and not any(p in chosen for p in PROVIDER_ORDER[:2]):
        raise UserError("detector: device 'cuda' requested but this onnxruntime has no CUDA or "
                        f"TensorRT provider (has: {', '.join(available)}); install onnxruntime-gpu")
    return chosen or list(available)


class OnnxDetector(QueryDetector):
    """``onnx:FILE`` (see the module docstring)."""

    name = "onnx"

    def __init__(self, path: str, config: DetectorConfig = DetectorConfig()) -> None:
        super().__init__(config)
        p = Path(path)
        if not p.is_file():
            raise UserError(f"detector: ONNX model '{p}' " +
                            ("is a directory (a checkpoint? use rtdetr:DIR)" if p.is_dir()
                             else "does not exist"))
        self.path = p
        self.session = open_session(
            p, config, "onnx", lambda first: f"detector: cannot load ONNX model '{p}': {first}")
        self.providers = self.session.get_providers()
        self.device = "cpu" if self.providers == ["CPUExecutionProvider"] else "cuda"
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.input_type = np.float16 if "float16" in inp.type else np.float32
        shape = list(inp.shape)
        if len(shape) != 4:
            raise UserError(f"detector: '{p}' input '{inp.name}' has shape {shape}; expected "
                            "(batch, 3, height, width)")
        self.fixed_batch = shape[0] if isinstance(shape[0], int) and shape[0] > 0 else None
        meta = self.session.get_modelmeta().custom_metadata_map or {}
        pre = json.loads(meta["vcas.preprocess"]) if "vcas.preprocess" in meta else {}
        if pre:
            pre = {k: tuple(v) if isinstance(v, list) else v for k, v in pre.items()}
            self.pre = PreprocessConfig(**pre)
        h, w = shape[2], shape[3]
        if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
            if config.input_size_px and (config.input_size_px, config.input_size_px) != (w, h):
                raise UserError(f"detector: '{p}' has a fixed {w}x{h} input; [detector] "
                                f"input_size_px = {config.input_size_px} does not fit it")
            self.pre = PreprocessConfig(**{**self.pre.to_dict(), "width_px": w, "height_px": h})
        elif config.input_size_px:
            s = config.input_size_px
            self.pre = PreprocessConfig(**{**self.pre.to_dict(), "width_px": s, "height_px": s})
        self.focal = meta.get("vcas.use_focal_loss", "true") == "true"
        n_out = self.session.get_outputs()[0].shape[-1]
        if "vcas.id2label" in meta:
            id2label = json.loads(meta["vcas.id2label"])
            labels = labels_from_id2label(id2label, len(id2label))
        elif config.class_names:
            labels = list(config.class_names)
        else:
            raise UserError(f"detector: '{p}' carries no class labels (not exported by vcas); "
                            "set [detector] class_names = [...] in the model's class order")
        if isinstance(n_out, int) and n_out != len(labels):
            raise UserError(f"detector: '{p}' predicts {n_out} classes but {len(labels)} labels "
                            "are known")
        self._set_labels(labels, f"ONNX model '{p}'")

    def describe(self) -> str:
        return (f"onnx {self.path.name}, {len(self.class_names)} classes, "
                f"{', '.join(self.providers)}, input {self.pre.width_px}x{self.pre.height_px}, "
                f"{self.config.input_mode}")

    def forward_raw(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw ``(logits, pred_boxes)`` for a preprocessed float32 NCHW batch."""
        x = np.ascontiguousarray(batch, dtype=self.input_type)
        fb = self.fixed_batch
        if fb is None or len(x) == fb:
            logits, boxes = self.session.run(list(OUTPUT_NAMES), {self.input_name: x})[:2]
            return np.asarray(logits, np.float32), np.asarray(boxes, np.float32)
        # a model exported with a fixed batch: run in chunks, zero-padding the last one
        outs_l, outs_b = [], []
        for i in range(0, len(x), fb):
            chunk = x[i:i + fb]
            n = len(chunk)
            if n < fb:
                chunk = np.concatenate([chunk, np.zeros((fb - n, *chunk.shape[1:]), chunk.dtype)])
            lg, bx = self.session.run(list(OUTPUT_NAMES), {self.input_name: chunk})[:2]
            outs_l.append(lg[:n])
            outs_b.append(bx[:n])
        return (np.concatenate(outs_l).astype(np.float32),
                np.concatenate(outs_b).astype(np.float32))

    _infer = forward_raw


def export_onnx(checkpoint_dir: str | Path, out_path: str | Path, *, input_size_px: int = 0,
                opset: int = 17, dynamic_batch: bool = True, example_batch: int = 1) -> Path:
    """Export a transformers RT-DETR checkpoint directory to ONNX with vcas metadata.

    Inputs ``pixel_values`` (B, 3, S, S) float32 (preprocessed as :mod:`vcas.detect.common`),
    outputs ``logits`` (B, Q, C) and ``pred_boxes`` (B, Q, 4). Returns the written path.
    """
    from vcas.detect.rtdetr import _import_torch, load_rtdetr, model_type_of

    torch, _ = _import_torch()
    try:
        import onnx
    except ImportError:
        raise UserError("export needs the onnx package: pip install onnx") from None
    out = Path(out_path)
    if out.parent and not out.parent.exists():
        raise UserError(f"export: directory '{out.parent}' does not exist")
    model, cfg = load_rtdetr(checkpoint_dir, "cpu", half=False)
    pre = PreprocessConfig.from_checkpoint(checkpoint_dir, input_size_px)

    class _Raw(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, pixel_values):
            o = self.m(pixel_values=pixel_values)
            return o.logits, o.pred_boxes

    # eval(): a fresh wrapper is in training mode and export restores that mode afterwards,
    # which would leave the (shared) model training
    wrapper = _Raw(model).eval()
    example = torch.zeros(example_batch, 3, pre.height_px, pre.width_px)
    axes = {INPUT_NAME: {0: "batch"}, "logits": {0: "batch"}, "pred_boxes": {0: "batch"}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings about python ints in the graph
        with torch.no_grad():
            torch.onnx.export(wrapper, (example,), str(out), input_names=[INPUT_NAME],
                              output_names=list(OUTPUT_NAMES), opset_version=opset,
                              dynamic_axes=axes if dynamic_batch else None, dynamo=False)
    labels = labels_from_id2label(cfg.get("id2label"), int(model.config.num_labels))
    proto = onnx.load(str(out))
    meta = {"vcas.id2label": json.dumps({str(i): n for i, n in enumerate(labels)}),
            "vcas.preprocess": json.dumps(pre.to_dict()),
            "vcas.model_type": model_type_of(cfg),
            "vcas.use_focal_loss": "true" if cfg.get("use_focal_loss", True) else "false",
            "vcas.source": str(Path(checkpoint_dir).resolve())}
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(out))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vcas.detect.onnx",
                                 description="Export an RT-DETR checkpoint directory to ONNX.")
    ap.add_argument("checkpoint", help="transformers checkpoint directory (config.json, weights)")
    ap.add_argument("out", help="output .onnx file")
    ap.add_argument("--size", type=int, default=0, help="input size in px (default: checkpoint)")
    ap.add_argument("--opset", type=int, default=17, help="ONNX opset version (default: 17)")
    ap.add_argument("--static-batch", type=int, default=0, metavar="N",
                    help="fixed batch N instead of a dynamic batch axis")
    args = ap.parse_args(argv)
    try:
        p = export_onnx(args.checkpoint, args.out, input_size_px=args.size, opset=args.opset,
                        dynamic_batch=not args.static_batch,
                        example_batch=args.static_batch or 1)
    except UserError as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {p} ({p.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
