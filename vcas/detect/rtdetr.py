"""``rtdetr:DIR``: RT-DETR / RT-DETRv2 through HuggingFace transformers (torch).

DIR is a transformers checkpoint directory (``config.json`` + ``model.safetensors``, optionally
``preprocessor_config.json``), e.g. ``huggingface-cli download PekingU/rtdetr_r50vd --local-dir
DIR`` on a machine with network access, or the output of ``Trainer.save_model`` after
fine-tuning on your classes. It is always loaded offline (``local_files_only=True``): a car never
downloads weights. The class is chosen from ``config.json``: ``model_type`` ``rt_detr`` ->
``RTDetrForObjectDetection``, ``rt_detr_v2`` -> ``RTDetrV2ForObjectDetection``.

Device: CUDA with fp16 when available (``[detector] device``/``half_precision``), CPU fp32
otherwise. Preprocessing, decoding and the tiles/stitched modes are in :mod:`vcas.detect.common`.
"""
from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path

import numpy as np

from vcas.detect import DetectorConfig
from vcas.detect.common import PreprocessConfig, QueryDetector, labels_from_id2label
from vcas.errors import UserError

__all__ = ["MODEL_CLASSES", "RTDetrDetector", "load_rtdetr", "read_checkpoint_config",
           "select_device"]

log = logging.getLogger("vcas.detect")

#: config.json model_type -> transformers class name
MODEL_CLASSES = {
    "rt_detr": "RTDetrForObjectDetection",
    "rt_detr_v2": "RTDetrV2ForObjectDetection",
}
_ARCH_TO_TYPE = {v: k for k, v in MODEL_CLASSES.items()}


def read_checkpoint_config(directory: str | Path) -> dict:
    """``config.json`` of a checkpoint directory; every problem is one UserError line."""
    d = Path(directory)
    if not d.exists():
        raise UserError(f"detector: checkpoint directory '{d}' does not exist")
    if not d.is_dir():
        raise UserError(f"detector: rtdetr needs a checkpoint directory, '{d}' is a file "
                        "(an .onnx file? use onnx:FILE)")
    cfg_path = d / "config.json"
    if not cfg_path.is_file():
        raise UserError(f"detector: '{d}' has no config.json; a transformers checkpoint "
                        "directory holds config.json and model.safetensors "
                        "(huggingface-cli download PekingU/rtdetr_r50vd --local-dir DIR)")
    try:
        cfg = json.loads(cfg_path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"detector: {cfg_path}: not valid JSON: {exc}") from None
    if not isinstance(cfg, dict):
        raise UserError(f"detector: {cfg_path}: not a model config")
    return cfg


def model_type_of(cfg: dict, where: str = "checkpoint") -> str:
    mt = cfg.get("model_type")
    if mt in MODEL_CLASSES:
        return mt
    for arch in cfg.get("architectures") or ():
        if arch in _ARCH_TO_TYPE:
            return _ARCH_TO_TYPE[arch]
    raise UserError(f"detector: {where} is a '{mt or 'unknown'}' model; rtdetr: loads "
                    f"{' / '.join(MODEL_CLASSES)} ({' / '.join(MODEL_CLASSES.values())})")


def _import_torch():
    try:
        import torch
        import transformers
    except ImportError as exc:
        raise UserError(f"detector rtdetr needs torch and transformers ({exc.name} is missing): "
                        "pip install -e '.[perception]' in the V-CAS checkout (or make venv)") from None
    return torch, transformers


def select_device(requested: str = "auto") -> str:
    """"auto" -> "cuda" when torch sees a GPU, else "cpu"; "cuda" without a GPU is an error."""
    torch, _ = _import_torch()
    has_cuda = torch.cuda.is_available()
    if requested == "cuda" and not has_cuda:
        raise UserError("detector: device 'cuda' requested but torch sees no CUDA GPU "
                        f"(torch {torch.__version__})")
    if requested == "auto":
        return "cuda" if has_cuda else "cpu"
    return requested


def load_rtdetr(directory: str | Path, device: str = "cpu", half: bool = False):
    """Load a checkpoint directory offline; returns ``(model, config dict)``, model in eval mode."""
    cfg = read_checkpoint_config(directory)
    mt = model_type_of(cfg, f"'{directory}'")
    d = Path(directory)
    if not any((d / n).is_file() for n in ("model.safetensors", "model.safetensors.index.json",
                                           "pytorch_model.bin", "pytorch_model.bin.index.json")):
        raise UserError(f"detector: '{d}' has config.json but no weights "
                        "(model.safetensors or pytorch_model.bin)")
    torch, transformers = _import_torch()
    cls = getattr(transformers, MODEL_CLASSES[mt], None)
    if cls is None:
        raise UserError(f"detector: transformers {transformers.__version__} has no "
                        f"{MODEL_CLASSES[mt]}; upgrade transformers")
    # loading chatter (progress bars, "unexpected keys" of the training head) is not for a car
    transformers.utils.logging.disable_progress_bar()
    prev = transformers.utils.logging.get_verbosity()
    transformers.utils.logging.set_verbosity_error()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = cls.from_pretrained(str(d), local_files_only=True)
            model.eval()
            if half and device != "cpu":
                model = model.half()
            model = model.to(device)
    except Exception as exc:  # noqa: BLE001 - every loader failure is one line naming DIR
        # OSError/ValueError/RuntimeError from transformers and torch (a CUDA OOM moving it to
        # the GPU too), but also the weight readers' own types: safetensors' SafetensorError for
        # a truncated or damaged model.safetensors, unpickling errors of a pytorch_model.bin,
        # transformers' config validation errors, ...
        raise UserError(f"detector: cannot load checkpoint '{d}': {_one_line(exc)}") from None
    finally:
        transformers.utils.logging.set_verbosity(prev)
    return model, cfg


def _one_line(exc: BaseException, limit: int = 300) -> str:
    """``Type: message`` with the message's lines joined, at most ``limit`` characters."""
    text = " ".join(str(exc).split())
    if len(text) > limit:
        text = text[:limit - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class RTDetrDetector(QueryDetector):
    """``rtdetr:DIR`` (see the module docstring)."""

    name = "rtdetr"

    def __init__(self, directory: str, config: DetectorConfig = DetectorConfig()) -> None:
        super().__init__(config)
        model_type_of(read_checkpoint_config(directory), f"'{directory}'")  # before torch loads
        torch, _ = _import_torch()
        self.torch = torch
        self.directory = Path(directory)
        if config.threads:
            torch.set_num_threads(config.threads)
        self.device = select_device(config.device)
        self.half = bool(config.half_precision and self.device != "cpu")
        self.model, cfg = load_rtdetr(directory, self.device, self.half)
        self.model_type = model_type_of(cfg)
        self.focal = bool(cfg.get("use_focal_loss", True))
        num_labels = int(getattr(self.model.config, "num_labels", 0) or len(cfg.get("id2label") or {}))
        self._set_labels(labels_from_id2label(cfg.get("id2label"), num_labels),
                         f"checkpoint '{directory}'")
        self.pre = PreprocessConfig.from_checkpoint(directory, config.input_size_px)
        self.dtype = torch.float16 if self.half else torch.float32
        self.num_parameters = sum(p.numel() for p in self.model.parameters())

    def describe(self) -> str:
        n = self.num_parameters
        return (f"rtdetr {self.model_type} {n / 1e6:.1f} M params, {len(self.class_names)} "
                f"classes, {self.device}{' fp16' if self.half else ' fp32'}, input "
                f"{self.pre.width_px}x{self.pre.height_px}, {self.config.input_mode}")

    def forward_raw(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw ``(logits, pred_boxes)`` for a preprocessed float32 NCHW batch (as numpy)."""
        torch = self.torch
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(batch)).to(self.device, self.dtype)
            out = self.model(pixel_values=x)
            return (out.logits.float().cpu().numpy(), out.pred_boxes.float().cpu().numpy())

    _infer = forward_raw

    def close(self) -> None:
        self.model = None
        if self.device == "cuda":
            self.torch.cuda.empty_cache()


#: model sizes for :func:`make_random_checkpoint`
RANDOM_SIZES = ("tiny", "r50")


def make_random_checkpoint(directory: str | Path, labels: tuple[str, ...] = (
        "car", "truck", "bus", "motorcycle", "bicycle", "person", "brake_on", "brake_off"),
        size: str = "tiny", model_type: str = "rt_detr", input_size_px: int = 640,
        seed: int = 0, num_queries: int | None = None) -> Path:
    """Write a randomly initialised RT-DETR checkpoint directory (config.json,
    model.safetensors, preprocessor_config.json), loadable by ``rtdetr:DIR`` exactly like a
    downloaded one. For tests, benchmarks and plumbing: it detects nothing meaningful.

    ``size="tiny"``: ResNet [1, 1, 1, 1] backbone, d_model 64, 2 decoder layers, 50 queries
    (1.4 M parameters); ``"r50"``: the default RTDetrConfig (ResNet-50-vd, 42.7 M parameters,
    the speed of PekingU/rtdetr_r50vd). ``num_queries`` overrides the query count.
    """
    torch, transformers = _import_torch()
    if size not in RANDOM_SIZES:
        raise UserError(f"random checkpoint size must be one of {', '.join(RANDOM_SIZES)}")
    if model_type not in MODEL_CLASSES:
        raise UserError(f"model_type must be one of {', '.join(MODEL_CLASSES)}")
    id2label = {i: n for i, n in enumerate(labels)}
    label2id = {n: i for i, n in id2label.items()}
    common = dict(id2label=id2label, label2id=label2id)
    if size == "tiny":
        backbone = transformers.RTDetrResNetConfig(
            depths=[1, 1, 1, 1], hidden_sizes=[64, 128, 256, 512], embedding_size=32,
            layer_type="bottleneck", out_features=["stage2", "stage3", "stage4"])
        common.update(backbone_config=backbone, encoder_in_channels=[128, 256, 512], d_model=64,
                      encoder_hidden_dim=64, encoder_ffn_dim=128, decoder_ffn_dim=128,
                      decoder_in_channels=[64, 64, 64], decoder_layers=2, num_queries=50,
                      encoder_attention_heads=4, decoder_attention_heads=4, num_denoising=0)
    if num_queries is not None:
        common["num_queries"] = int(num_queries)
    cfg_cls = transformers.RTDetrConfig if model_type == "rt_detr" else transformers.RTDetrV2Config
    model_cls = getattr(transformers, MODEL_CLASSES[model_type])
    torch.manual_seed(seed)
    transformers.utils.logging.disable_progress_bar()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = model_cls(cfg_cls(**common)).eval()
        if size == "tiny":
            # The library's initialisation makes a tiny random encoder output the same features
            # at every position, so every query scores the same and top-k picks arbitrary ties
            # (and differently in torch and ONNX Runtime). Jitter the weights so queries differ.
            g = torch.Generator().manual_seed(seed)
            with torch.no_grad():
                for p in model.parameters():
                    p.add_(torch.randn(p.shape, generator=g) * 0.1)
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        model.save_pretrained(str(out))
    pre = {"image_processor_type": "RTDetrImageProcessor", "do_resize": True,
           "size": {"height": input_size_px, "width": input_size_px}, "do_rescale": True,
           "rescale_factor": 1 / 255, "do_normalize": False, "do_pad": False,
           "image_mean": [0.485, 0.456, 0.406], "image_std": [0.229, 0.224, 0.225],
           "resample": 2, "format": "coco_detection"}
    (out / "preprocessor_config.json").write_text(json.dumps(pre, indent=2))
    return out
