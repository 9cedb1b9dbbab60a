#!/usr/bin/env python3
"""The real detector on the real clip: ``vcas run --source ../shared/data/dashcam/test_video.mp4
--detector yolox:../shared/models/yolox_nano_416.onnx --save-tracks`` every frame and with
``--every N``, scored against two hand-annotated cars. Prints JSON and the targets.

    python bench/dashcam.py [--every 2] [--far-field] [--model FILE] [--video FILE]

Ground truth: the two cars ahead of the 38-frame clip (a dark saloon in the next lane, a white
saloon two lanes right), boxed by hand in frames 0 and 37 (fractions of the 1280x720 image,
checked against the pictures) and interpolated linearly in between (both cars drift less than
5 % of the image width over the clip). A car counts as detected in a frame when a track matched
to a detection in that frame (``time_since_update`` 0) covers its box at IoU >= 0.5; its id is
that of the confirmed track covering it best. "From its third frame" = from the frame of its
third detection (frame 2 when the detector runs on every frame, frame 4 with ``--every 2``).

Targets (issue 11): both cars detected in >= 36 of 38 frames, each held by one track id from its
third frame to the end, no frame over the brake threshold. With ``--every N`` it also prints
the id switches and the box error of the predicted tracks against the every-frame run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from hil.detection_quality import iou  # the IoU the HIL reports use (the tracker's iou_matrix)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
VIDEO = SHARED / "data" / "dashcam" / "test_video.mp4"
MODEL = SHARED / "models" / "yolox_nano_416.onnx"

#: hand-annotated boxes (x1, y1, x2, y2 as fractions of the image) in frames 0 and 37
CARS = {
    "dark car (next lane)": ((0.634, 0.569, 0.737, 0.685), (0.637, 0.569, 0.734, 0.683)),
    "white car (two lanes right)": ((0.783, 0.567, 0.934, 0.697), (0.824, 0.563, 0.986, 0.704)),
}
CLIP_FRAMES = 38
TARGET_DETECTED = 36
IOU_MATCH = 0.5


def truth(frame: int, size_wh: tuple[int, int], n_frames: int = CLIP_FRAMES) -> dict:
    """The annotated boxes of ``frame`` in pixels of a ``size_wh`` image."""
    w, h = size_wh
    a = frame / max(1, n_frames - 1)
    out = {}
    for name, (b0, b1) in CARS.items():
        f = [(1 - a) * p + a * q for p, q in zip(b0, b1)]
        out[name] = (f[0] * w, f[1] * h, f[2] * w, f[3] * h)
    return out


def read_tracks(path: str | Path) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def match(records: list[dict], size_wh: tuple[int, int]) -> dict:
    """Per car and frame: detected (bool), track id (or None), track box (or None)."""
    per = {name: {"detected": [], "id": [], "box": []} for name in CARS}
    for rec in records:
        gt = truth(rec["frame_index"], size_wh, len(records))
        for name, g in gt.items():
            best, best_iou = None, IOU_MATCH
            det = False
            for t in rec["tracks"]:
                v = iou(g, t["box"])
                if v >= IOU_MATCH and t["time_since_update"] == 0 and rec.get("detected", True):
                    det = True
                if t["confirmed"] and v >= best_iou:
                    best, best_iou = t, v
            per[name]["detected"].append(det)
            per[name]["id"].append(None if best is None else best["id"])
            per[name]["box"].append(None if best is None else best["box"])
    return per


def score(records: list[dict], size_wh: tuple[int, int], brake_threshold: float = 0.6) -> dict:
    """The clip targets from one ``--save-tracks`` log."""
    per = match(records, size_wh)
    cars = {}
    for name, m in per.items():
        ids = m["id"]
        seen = [i for i, v in enumerate(m["detected"]) if v]
        third = seen[2] if len(seen) >= 3 else None  # the frame of its third detection
        held_id = ids[third] if third is not None and third < len(ids) else None
        held = held_id is not None and all(v == held_id for v in ids[third:])
        switches = sum(1 for a, b in zip(ids, ids[1:])
                       if a is not None and b is not None and a != b)
        cars[name] = {"detected_frames": int(sum(m["detected"])), "frames": len(ids),
                      "tracked_frames": int(sum(v is not None for v in ids)),
                      "third_detection_frame": third,
                      "id_from_third_frame": held_id, "held_to_end": bool(held),
                      "frames_without_track": int(sum(v is None for v in ids)),
                      "id_switches": switches, "ids": sorted({v for v in ids if v is not None})}
    conf = [r.get("confidence", 0.0) for r in records]
    over = sum(c > brake_threshold for c in conf)
    detected_ok = all(c["detected_frames"] >= TARGET_DETECTED * sum(
        r.get("detected", True) for r in records) / max(1, len(records))
        for c in cars.values())
    ok = (detected_ok
          and all(c["held_to_end"] for c in cars.values())
          and len({c["id_from_third_frame"] for c in cars.values()}) == len(cars) and over == 0)
    return {"cars": cars, "max_confidence": max(conf) if conf else 0.0,
            "frames_over_threshold": int(over), "brake_threshold": brake_threshold,
            "targets_met": bool(ok)}


def compare(ref: list[dict], other: list[dict], size_wh: tuple[int, int]) -> dict:
    """Box error (px, mean absolute corner difference) and IoU of ``other``'s track boxes
    against the every-frame run ``ref``, per car, on all frames and on the frames where
    ``other`` did not run the detector."""
    a, b = match(ref, size_wh), match(other, size_wh)
    skipped = [not r.get("detected", True) for r in other]
    out = {}
    for name in CARS:
        err, err_skip, ious = [], [], []
        for k, (p, q) in enumerate(zip(a[name]["box"], b[name]["box"])):
            if p is None or q is None:
                continue
            e = float(np.mean(np.abs(np.subtract(p, q))))
            err.append(e)
            ious.append(iou(p, q))
            if skipped[k]:
                err_skip.append(e)
        out[name] = {"frames_compared": len(err),
                     "mean_corner_error_px": round(float(np.mean(err)), 2) if err else None,
                     "max_corner_error_px": round(float(np.max(err)), 2) if err else None,
                     "mean_corner_error_skipped_px":
                         round(float(np.mean(err_skip)), 2) if err_skip else None,
                     "min_iou": round(float(np.min(ious)), 3) if ious else None}
    return out


def run_clip(out_dir: Path, every: int = 1, far_field: bool = False, model: Path = MODEL,
             video: Path = VIDEO, extra: list[str] | None = None) -> tuple[list[dict], dict]:
    """``vcas run`` on the clip (subprocess, this tree's code): (track records, --json summary)."""
    tracks = out_dir / f"tracks_every{every}{'_ff' if far_field else ''}.jsonl"
    cmd = [sys.executable, "-m", "vcas", "run", "--source", str(video),
           "--detector", f"yolox:{model}", "--save-tracks", str(tracks), "--json", "-q",
           "--every", str(every)] + (["--far-field"] if far_field else []) + list(extra or [])
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"vcas run failed ({p.returncode}): {p.stderr.strip()}")
    return read_tracks(tracks), json.loads(p.stdout)


def save_frame_png(path: Path, frame_index: int, model: Path = MODEL, video: Path = VIDEO,
                   far_field: bool = False) -> Path:
    """The driver display of one frame of the every-frame run as a PNG (the README's picture):
    the same build_pipeline as ``vcas run``, drawn in memory (no video codec in between)."""
    import cv2

    from vcas.cli import build_parser
    from vcas.cli.run import backend_factory, build_pipeline
    from vcas.config import load_app_config

    argv = ["run", "--source", str(video), "--detector", f"yolox:{model}", "-q"]
    args = build_parser().parse_args(argv + (["--far-field"] if far_field else []))
    app = load_app_config(None)
    with build_pipeline(args, app, backend=backend_factory(args, app)) as ctx:
        ctx.pipeline.draw = True
        ctx.pipeline.status_text = False
        for _ in range(frame_index + 1):
            fr = ctx.pipeline.step()
            if fr is None:
                raise RuntimeError(f"the clip has no frame {frame_index}")
        cv2.imwrite(str(path), fr.image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--every", type=int, default=2, help="also run with --every N (1: skip)")
    ap.add_argument("--far-field", action="store_true", help="pass --far-field to vcas run")
    ap.add_argument("--model", type=Path, default=MODEL, help="YOLOX ONNX file")
    ap.add_argument("--video", type=Path, default=VIDEO, help="the dashcam clip")
    ap.add_argument("--png", type=Path, default=None, metavar="FILE",
                    help="also save the annotated frame --png-frame of the every-frame run")
    ap.add_argument("--png-frame", type=int, default=20, metavar="K", help="frame for --png")
    args = ap.parse_args(argv)
    if not args.video.is_file() or not args.model.is_file():
        print(f"bench/dashcam.py: error: needs {args.video} and {args.model} (../shared)",
              file=sys.stderr)
        return 2
    size = (640, 360)  # vcas run's default tile size: one source -> one 640x360 tile
    result = {"benchmark": "dashcam", "video": str(args.video), "model": str(args.model)}
    with tempfile.TemporaryDirectory(prefix="vcas-dashcam-") as tmp:
        ref, summary = run_clip(Path(tmp), 1, args.far_field, args.model, args.video)
        thr = summary.get("brake_threshold", 0.6)
        result["every_1"] = dict(score(ref, size, thr), summary_tracks=summary.get("tracks"),
                                 detect_ms=summary["stages"]["detect"]["mean_ms"])
        if args.every > 1:
            recs, summary = run_clip(Path(tmp), args.every, args.far_field, args.model, args.video)
            result[f"every_{args.every}"] = dict(
                score(recs, size, thr), summary_tracks=summary.get("tracks"),
                box_error_vs_every_1=compare(ref, recs, size))
    if args.png is not None:
        result["png"] = str(save_frame_png(args.png, args.png_frame, args.model, args.video,
                                           args.far_field))
    print(json.dumps(result, indent=2))
    for key in [k for k in result if k.startswith("every_")]:
        r = result[key]
        cars = ", ".join(f"{n}: {c['detected_frames']}/{c['frames']} detected, id "
                         f"{c['id_from_third_frame']} held {c['held_to_end']}, "
                         f"{c['id_switches']} switches" for n, c in r["cars"].items())
        print(f"# {key}: {cars}; max confidence {r['max_confidence']:.2f}, "
              f"{r['frames_over_threshold']} frame(s) over {r['brake_threshold']}; "
              f"targets {'met' if r['targets_met'] else 'NOT met'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
