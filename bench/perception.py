#!/usr/bin/env python3
"""Per-stage timing of the perception front end: capture, stitch, preprocess, detect,
postprocess, overlay (and write) in milliseconds per stitched frame, for 1 and 3 camera streams
of 1280x720, with a tiny RT-DETR and with the default RT-DETR R50 config. Prints JSON.

Weights are random (nothing can be downloaded here): inference time does not depend on the
values, only on the architecture and the input size. The models go through the same path as a
real checkpoint (save_pretrained -> make_detector("rtdetr:DIR")) and the frames through
MultiCamera (offline, every frame) and PerceptionPipeline, exactly as in ``vcas run``.

    python bench/perception.py [--device auto|cpu|cuda] [--frames N] [--r50-frames N]
                               [--models tiny,r50] [--onnx] [--threads N]

The YOLOX path (``--models yolox``; needs onnxruntime, not torch): the real YOLOX-Nano
(``--yolox FILE``, default ../shared/models/yolox_nano_416.onnx) on three copies of the real
dashcam clip (../shared/data/dashcam/test_video.mp4, else the synthetic clip): 3 tiles of 640x360
per stitched frame, tracking and risk on, every frame and ``--every 2``, interleaved
``--repeat`` times beside the detector-less baseline so that a loaded machine disturbs all of
them alike. Target (issue 11): <= 250 ms per stitched frame on the 2-core CPU, and ``--every 2``
halves the mean.

    python bench/perception.py --models yolox [--frames 37] [--repeat 3] [--far-field]

The first frame of every run is a warm-up and is not counted.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vcas.detect import DetectorConfig, make_detector  # noqa: E402
from vcas.ingest import IngestConfig, MultiCamera  # noqa: E402
from vcas.overlay import VideoSink  # noqa: E402
from vcas.pipeline import PerceptionPipeline, StageTimer  # noqa: E402

LABELS = ("car", "truck", "bus", "motorcycle", "bicycle", "person", "brake_on", "brake_off")
SHARED = Path(__file__).resolve().parents[2] / "shared"
YOLOX_MODEL = SHARED / "models" / "yolox_nano_416.onnx"
DASHCAM = SHARED / "data" / "dashcam" / "test_video.mp4"
YOLOX_TARGET_MS = 250.0
STAGES = ("capture", "stitch", "preprocess", "detect", "postprocess", "track_risk", "overlay",
          "write")


def make_video(path: Path, frames: int, size_wh=(1280, 720), fps=30.0) -> str:
    """A synthetic road-ish clip: grey road, moving coloured boxes (something to encode)."""
    w, h = size_wh
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    rng = np.random.default_rng(0)
    cars = rng.uniform([0, h * 0.5, 80, 60], [w, h * 0.8, 260, 180], (6, 4))
    for i in range(frames):
        img = np.full((h, w, 3), (70, 75, 80), np.uint8)
        img[: h // 2] = (200, 170, 120)
        for k, (x, y, bw, bh) in enumerate(cars):
            x0 = int((x + i * (k + 1) * 7) % w)
            cv2.rectangle(img, (x0, int(y)), (x0 + int(bw), int(y + bh)),
                          (40 * k % 255, 90, 200 - 20 * k), -1)
        vw.write(img)
    vw.release()
    return str(path)


def _backend(cam):
    """Tracking, motion, brake lights and risk as in ``vcas run`` (default config)."""
    from vcas.backend import PerceptionBackend
    from vcas.geometry import default_rig

    rig = default_rig()
    tw, th = cam.frame_size_wh[0] // len(cam.streams), cam.frame_size_wh[1]
    return PerceptionBackend(rig.scaled(tw, th), cam.fps_hz, "ttc")


def run_once(sources, spec, det_cfg, frames, out_dir: Path, with_backend: bool = False) -> dict:
    detector = make_detector(spec, det_cfg)
    described = detector.describe()
    try:
        with MultiCamera(sources, IngestConfig()) as cam:
            sink = VideoSink(out_dir / "bench_out.mp4", cam.fps_hz, cam.frame_size_wh)
            try:
                pipe = PerceptionPipeline(cam, detector, sink=sink, max_frames=frames + 1,
                                          backend=_backend(cam) if with_backend else None)
                t_first = None
                t0 = time.perf_counter()
                first = pipe.step()  # warm-up: allocations, lazy inits, cudnn autotune
                if first is None:
                    raise RuntimeError("the benchmark video has no frames")
                t_first = (time.perf_counter() - t0) * 1e3
                warm = StageTimer()
                t1 = time.perf_counter()
                n = 0
                while True:
                    fr = pipe.step()
                    if fr is None:
                        break
                    for k, v in fr.timings_ms.items():
                        warm.add(k, v)
                    n += 1
                wall = time.perf_counter() - t1
            finally:
                sink.close()
    finally:
        detector.close()
    # min next to mean/p95: on a shared machine the minimum is the least disturbed sample
    # stage means over all timed frames (a stage missing on a frame counts 0 there: --every 2
    # skips detect on half of them, and that is the point)
    stages = {k: {"mean_ms": round(sum(warm.samples[k]) / n, 3) if n else 0.0,
                  "p95_ms": v["p95_ms"], "min_ms": round(min(warm.samples[k]), 3)}
              for k, v in warm.summary().items() if k in STAGES}
    total = sum(v["mean_ms"] for v in stages.values())
    return {"detector": described, "frames": n, "warmup_frame_ms": round(t_first, 1),
            "stages": stages, "sum_of_stage_means_ms": round(total, 2),
            "wall_ms_per_frame": round(wall * 1e3 / n, 2) if n else None,
            "fps": round(n / wall, 2) if wall > 0 else None}


def machine_info(device: str) -> dict:
    info = {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "device": device}
    try:
        import torch
    except ImportError:
        torch = None
    else:
        info.update(torch=torch.__version__, threads=torch.get_num_threads(),
                    cuda_available=torch.cuda.is_available())
    try:
        import onnxruntime

        info["onnxruntime"] = onnxruntime.__version__
        info["onnxruntime_providers"] = onnxruntime.get_available_providers()
    except ImportError:
        pass
    try:
        import transformers

        info["transformers"] = transformers.__version__
    except ImportError:
        pass
    info["opencv"] = cv2.__version__
    if device == "cuda" and torch is not None and torch.cuda.is_available():
        info["device_name"] = torch.cuda.get_device_name(0)
    else:
        info["device_name"] = "cpu"
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    ap.add_argument("--frames", type=int, default=None,
                    help="timed frames per tiny-model run (default 10; yolox: 37, the clip)")
    ap.add_argument("--r50-frames", type=int, default=3, help="timed frames per R50 run")
    ap.add_argument("--models", default="tiny,r50", help="which random models: tiny,r50")
    ap.add_argument("--skip-r50", action="store_true", help="same as --models tiny")
    ap.add_argument("--no-ingest-only", action="store_true", help="skip the detector-less run")
    ap.add_argument("--onnx", action="store_true", help="also time the tiny model in ONNX Runtime")
    ap.add_argument("--threads", type=int, default=0,
                    help="CPU threads for torch and ONNX Runtime (0: library default)")
    ap.add_argument("--modes", default="tiles,stitched",
                    help="input modes to time with 3 streams (1 stream is always tiles)")
    ap.add_argument("--yolox", type=Path, default=YOLOX_MODEL,
                    help="YOLOX ONNX file for --models yolox")
    ap.add_argument("--repeat", type=int, default=3,
                    help="yolox: interleaved repetitions of baseline / every 1 / every 2")
    ap.add_argument("--far-field", action="store_true", help="yolox: also time --far-field")
    args = ap.parse_args(argv)
    if [m for m in args.models.split(",") if m] == ["yolox"]:
        return bench_yolox(args)
    args.frames = 10 if args.frames is None else args.frames

    import torch

    from vcas.detect.rtdetr import make_random_checkpoint, select_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = select_device(args.device)
    modes = [m for m in args.modes.split(",") if m]
    result = {"benchmark": "perception", "machine": machine_info(device), "runs": []}
    with tempfile.TemporaryDirectory(prefix="vcas-bench-") as tmp:
        tmp = Path(tmp)
        longest = max(args.frames, args.r50_frames) + 1
        video = make_video(tmp / "cam.mp4", longest)
        wanted = [m for m in args.models.split(",") if m]
        if args.skip_r50:
            wanted = [m for m in wanted if m != "r50"]
        models = [(m, args.r50_frames if m == "r50" else args.frames) for m in wanted]
        for size, frames in models:
            ck = make_random_checkpoint(tmp / size, LABELS, size=size, input_size_px=640)
            specs = [("torch", f"rtdetr:{ck}")]
            if args.onnx and size == "tiny":
                from vcas.detect.onnx import export_onnx

                specs.append(("onnxruntime", f"onnx:{export_onnx(ck, tmp / 'tiny.onnx')}"))
            for backend, spec in specs:
                combos = [(1, "tiles")] + [(3, m) for m in modes]
                for streams, mode in combos:
                    cfg = DetectorConfig(device=args.device, input_mode=mode, score_threshold=0.5,
                                         threads=args.threads)
                    r = run_once([video] * streams, spec, cfg, frames, tmp)
                    r.update(model=size, backend=backend, streams=streams, input_mode=mode,
                             camera_px="1280x720", tile_px="640x360", model_input_px=640)
                    result["runs"].append(r)
                    print(f"# {size} {backend} {streams} stream(s) {mode}: "
                          f"{r['sum_of_stage_means_ms']:.0f} ms/frame", file=sys.stderr)
        if not args.no_ingest_only:  # the ingest path alone, no model
            r = run_once([video] * 3, "none", DetectorConfig(), args.frames, tmp)
            r.update(model="none", backend="none", streams=3, input_mode="-",
                     camera_px="1280x720", tile_px="640x360")
            result["runs"].append(r)
    print(json.dumps(result, indent=2))
    return 0


def _yolox_device(device: str) -> str:
    import onnxruntime as ort

    gpu = {"CUDAExecutionProvider", "TensorrtExecutionProvider"} & set(
        ort.get_available_providers())
    return "cuda" if device == "cuda" or (device == "auto" and gpu) else "cpu"


def bench_yolox(args) -> int:
    """The YOLOX path (see the module docstring): ms per stitched frame of 3 tiles, every frame
    and every 2nd, interleaved with the detector-less baseline."""
    import statistics

    if not args.yolox.is_file():
        print(f"bench/perception.py: error: no YOLOX model at {args.yolox} (give --yolox FILE)",
              file=sys.stderr)
        return 2
    device = _yolox_device(args.device)
    result = {"benchmark": "perception-yolox", "machine": machine_info(device), "runs": []}
    spec = f"yolox:{args.yolox}"
    with tempfile.TemporaryDirectory(prefix="vcas-bench-") as tmp:
        tmp = Path(tmp)
        if DASHCAM.is_file():
            video, clip = str(DASHCAM), "dashcam test_video.mp4 (1280x720, 38 frames)"
            frames = min(args.frames or 37, 37)
        else:
            frames = args.frames or 37
            video, clip = make_video(tmp / "cam.mp4", frames + 1), "synthetic 1280x720"
        result["clip"] = clip
        variants = [("none", "none", 1, False), ("yolox", spec, 1, False),
                    ("yolox --every 2", spec, 2, False)]
        if args.far_field:
            variants += [("yolox --far-field", spec, 1, True),
                         ("yolox --far-field --every 2", spec, 2, True)]
        per: dict[str, list[dict]] = {v[0]: [] for v in variants}
        for rep in range(max(1, args.repeat)):
            for name, sp, every, ff in variants:
                cfg = DetectorConfig(device=args.device, threads=args.threads,
                                     detect_every_n_frames=every, far_field=ff)
                r = run_once([video] * 3, sp, cfg, frames, tmp, with_backend=True)
                r.update(variant=name, repeat=rep, streams=3, tile_px="640x360",
                         detect_every_n_frames=every, far_field=ff)
                result["runs"].append(r)
                per[name].append(r)
                print(f"# {name} (rep {rep}): {r['wall_ms_per_frame']:.1f} ms/frame wall, "
                      f"detect {r['stages'].get('detect', {}).get('mean_ms', 0):.1f} ms",
                      file=sys.stderr)
    summary = {}
    for name, runs in per.items():
        walls = [r["wall_ms_per_frame"] for r in runs]
        det = [sum(r["stages"].get(k, {}).get("mean_ms", 0.0)
                   for k in ("preprocess", "detect", "postprocess")) for r in runs]
        summary[name] = {"median_wall_ms_per_frame": round(statistics.median(walls), 2),
                         "median_detector_ms_per_frame": round(statistics.median(det), 2),
                         "min_wall_ms_per_frame": round(min(walls), 2),
                         "median_sum_of_stage_means_ms": round(statistics.median(
                             [r["sum_of_stage_means_ms"] for r in runs]), 2)}
    y1 = summary["yolox"]["median_wall_ms_per_frame"]
    y2 = summary["yolox --every 2"]["median_wall_ms_per_frame"]
    base = summary["none"]["median_wall_ms_per_frame"]
    summary["targets"] = {
        "yolox_3_tiles_ms_per_frame": y1, "target_ms": YOLOX_TARGET_MS,
        "yolox_3_tiles_within_target": y1 <= YOLOX_TARGET_MS,
        "every_2_over_every_1": round(y2 / y1, 3) if y1 else None,
        "every_2_model_share_over_every_1": round((y2 - base) / (y1 - base), 3)
        if y1 > base else None,
        "every_2_halves_the_mean": y2 <= 0.5 * y1 + 1e-9,
        "every_2_detector_ms_over_every_1": round(
            summary["yolox --every 2"]["median_detector_ms_per_frame"]
            / summary["yolox"]["median_detector_ms_per_frame"], 3)
        if summary["yolox"]["median_detector_ms_per_frame"] else None}
    result["summary"] = summary
    print(json.dumps(result, indent=2))
    t = summary["targets"]
    print(f"# yolox 3 tiles: {y1:.1f} ms per stitched frame (target <= {YOLOX_TARGET_MS:g}: "
          f"{'met' if t['yolox_3_tiles_within_target'] else 'NOT met'}); --every 2: {y2:.1f} ms "
          f"= {t['every_2_over_every_1']:.2f} x (halves: "
          f"{'yes' if t['every_2_halves_the_mean'] else 'no'}); baseline (no detector) "
          f"{base:.1f} ms; {device}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
