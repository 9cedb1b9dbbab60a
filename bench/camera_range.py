#!/usr/bin/env python3
"""How far the real detector sees the camera sensor's photo-real target: recall, precision and
mean IoU at IoU 0.5 by range bin, for each tile resolution and far-field setting asked for.

The target stands still at ranges 5..80 m (``--step`` m apart) and lateral offsets
``--lateral`` (m, centre of the target from the ego's centre line) in front of the bench rig;
every annotated car (``hil/data/camera_targets.json``), lamps off and lit, a fresh noise draw per
frame; ground truth = the exact projection (``hil.sensors.truth_boxes``); metric
``hil.detection_quality`` (the one every report.json carries). Also prints the issue's bins
(<= 30 m, 30-50 m, 50-80 m). Needs ../shared (pictures, model) and onnxruntime.

    python bench/camera_range.py [--tiles 640x360,1280x720] [--far-field both|on|off]
                                 [--step 2.5] [--lateral 0,0.5] [--png docs/camera_sensor.png]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.camera import CameraConfig, CameraSensor, shared_problem  # noqa: E402
from hil.detection_quality import DetectionQuality, _Bin  # noqa: E402
from hil.sensors import ObjectsSensor, SensorConfig  # noqa: E402
from hil.world import EgoState, TargetState  # noqa: E402
from vcas.geometry import default_rig  # noqa: E402
from vcas.ingest import stitch  # noqa: E402

ISSUE_BINS = ((0.0, 30.0), (30.0, 50.0), (50.0, 80.0001))


def measure(w: int, h: int, far: bool, ranges, laterals, png: str | None = None) -> dict:
    rig = default_rig(w, h)
    scfg = SensorConfig(tile_width_px=w, tile_height_px=h)
    truth = ObjectsSensor(scfg, rig)
    q = DetectionQuality(w)
    issue = {b: _Bin() for b in ISSUE_BINS}
    det_ms = []
    n_sprites = len(CameraSensor(rig, CameraConfig(), scfg).sprites)
    for sp in range(n_sprites):
        cs = CameraSensor(rig, CameraConfig(sprite=sp, far_field=far), replace(scfg, seed=sp))
        det = cs.make_detector()
        for r in ranges:
            for y in laterals:
                for lamps in (False, True):
                    ego = EgoState(0.0, 10.0)
                    tgt = TargetState(0.0, r, y, 0.0, 0.0, lamps)
                    imgs = cs.render(ego, tgt)
                    frame = stitch(imgs, (w, h), 0.0, 1)
                    t0 = time.perf_counter()
                    d = det.detect(frame)
                    det_ms.append((time.perf_counter() - t0) * 1e3)
                    trs = truth.truth(ego, tgt)
                    rng = float(np.hypot(r, y))
                    one = DetectionQuality(w)
                    one.add(trs, d, rng)
                    q.add(trs, d, rng)
                    for (lo, hi), b in issue.items():
                        if lo <= rng < hi:
                            b.add(next(iter(x for x in one.bins.values() if x.truths
                                            or x.detections), _Bin()))
                    if png and sp == 0 and not y and r in (15.0, 40.0) and lamps == (r < 20):
                        _save_png(png, frame, d, w, h, r, lamps)
    rep = q.report()
    rep["issue_bins"] = {f"{lo:g}-{min(hi, 80):g}m": b.report() for (lo, hi), b in issue.items()}
    rep["tiles"] = f"{w}x{h}"
    rep["far_field"] = far
    rep["detector_ms_median"] = round(float(np.median(det_ms)), 1)
    return rep


_PNG: list = []


def _save_png(path, frame, dets, w, h, r, lamps) -> None:
    """docs/ picture: the centre tile with the detector's boxes, two ranges side by side."""
    import cv2

    img = frame.image[:, w:2 * w].copy()
    for b, s, n, c in zip(dets.xyxy, dets.score, dets.class_name, dets.camera_id):
        if c != 1:
            continue
        x1, y1, x2, y2 = (int(round(v)) for v in (b[0] - w, b[1], b[2] - w, b[3]))
        fs = h / 360
        cv2.rectangle(img, (x1, y1), (x2, y2), (0, 255, 0), max(1, int(fs)))
        cv2.putText(img, f"{n} {s:.2f}", (x1, max(y1 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4 * fs, (0, 255, 0), max(1, int(fs)), cv2.LINE_AA)
    fs = h / 360
    cv2.putText(img, f"{r:g} m, brake lamps {'lit' if lamps else 'off'}",
                (int(0.21 * w), int(0.3 * h + 22 * fs)), cv2.FONT_HERSHEY_SIMPLEX, 0.55 * fs,
                (255, 255, 255), max(1, int(fs)), cv2.LINE_AA)
    _PNG.append(img)
    if len(_PNG) == 2:  # the road ahead of each frame, side by side, small
        x0, x1 = int(0.2 * w), int(0.8 * w)
        y0, y1 = int(0.3 * h), int(0.75 * h)
        cut = [cv2.resize(p[y0:y1, x0:x1], (440, int(440 * (y1 - y0) / (x1 - x0))),
                          interpolation=cv2.INTER_AREA) for p in _PNG]
        cv2.imwrite(path, np.hstack(cut), [cv2.IMWRITE_PNG_COMPRESSION, 9])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiles", default="640x360", help="tile sizes WxH, comma-separated")
    ap.add_argument("--far-field", default="on", choices=("on", "off", "both"),
                    help="the yolox far-field input (default: on)")
    ap.add_argument("--step", type=float, default=2.5, help="range step in m (default 2.5)")
    ap.add_argument("--lateral", default="0,0.5", help="lateral offsets in m, comma-separated")
    ap.add_argument("--png", default=None, help="write a picture of two composited frames with "
                                                "the detector's boxes here (first setting only)")
    a = ap.parse_args()
    problem = shared_problem(CameraConfig().shared_dir)
    if problem:
        print(f"camera_range: {problem}", file=sys.stderr)
        return 2
    ranges = [float(x) for x in np.arange(5.0, 80.0 + 1e-9, a.step)]
    laterals = [float(v) for v in a.lateral.split(",")]
    fars = {"on": [True], "off": [False], "both": [True, False]}[a.far_field]
    out = []
    t0 = time.perf_counter()
    for tiles in a.tiles.split(","):
        w, h = (int(v) for v in tiles.lower().split("x"))
        for far in fars:
            rep = measure(w, h, far, ranges, laterals, a.png if not out else None)
            out.append(rep)
            row = "; ".join(f"{n} recall {b['recall']} precision {b['precision']} IoU "
                            f"{b['mean_iou']}" for n, b in rep["bins"].items() if b["truths"])
            iss = "; ".join(f"{n} recall {b['recall']}" for n, b in rep["issue_bins"].items())
            print(f"{w}x{h} far field {'on' if far else 'off'} "
                  f"({rep['detector_ms_median']} ms/frame): {row}\n    issue bins: {iss} "
                  f"(target >= 0.95 at <= 30 m, >= 0.8 at 30-50 m)", file=sys.stderr)
    print(json.dumps({"wall_s": round(time.perf_counter() - t0, 1), "settings": out}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
