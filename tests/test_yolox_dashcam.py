"""The real YOLOX-Nano on the real dashcam clip, end to end through ``vcas run`` (issue 11's
targets). Needs ../shared/models/yolox_nano_416.onnx and ../shared/data/dashcam/ (skipped
cleanly without them); the scoring against the two hand-annotated cars is bench/dashcam.py's."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
MODEL = SHARED / "models" / "yolox_nano_416.onnx"
VIDEO = SHARED / "data" / "dashcam" / "test_video.mp4"

pytest.importorskip("onnxruntime")
if not (MODEL.is_file() and VIDEO.is_file()):
    pytest.skip("../shared/models/yolox_nano_416.onnx or ../shared/data/dashcam not present",
                allow_module_level=True)

_spec = importlib.util.spec_from_file_location("bench_dashcam", REPO / "bench" / "dashcam.py")
dashcam = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(dashcam)

TILE = (640, 360)  # one 1280x720 source -> one 640x360 tile


@pytest.fixture(scope="module")
def every1(tmp_path_factory):
    d = tmp_path_factory.mktemp("every1")
    recs, summary = dashcam.run_clip(d, 1, extra=["--out", str(d / "overlay.mp4")])
    return recs, summary, d


@pytest.fixture(scope="module")
def every2(tmp_path_factory):
    return dashcam.run_clip(tmp_path_factory.mktemp("every2"), 2)


def test_both_cars_are_detected_and_held_and_nothing_brakes(every1):
    recs, summary, d = every1
    assert len(recs) == dashcam.CLIP_FRAMES == summary["frames"]
    s = dashcam.score(recs, TILE, summary["brake_threshold"])
    for name, car in s["cars"].items():
        assert car["detected_frames"] >= 36, (name, car)
        assert car["third_detection_frame"] == 2, (name, car)
        assert car["held_to_end"] and car["id_switches"] == 0, (name, car)
    assert len({c["id_from_third_frame"] for c in s["cars"].values()}) == 2  # two tracks
    # a cruising car ahead is not a collision: any frame over the threshold is a false brake
    assert summary["frames_over_threshold"] == 0 == s["frames_over_threshold"]
    assert summary["max_confidence"] < summary["brake_threshold"]
    assert summary["invalid_frames"] == 0
    assert summary["tracks"] >= 2
    assert summary["detector"].startswith("yolox yolox_nano_416.onnx, 80 classes")
    # the overlay video has every frame
    import cv2

    cap = cv2.VideoCapture(str(d / "overlay.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 38
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == TILE
    cap.release()


def test_the_tracks_carry_label_role_range_and_speed(every1):
    recs, _, _ = every1
    s = dashcam.match(recs, TILE)
    ids = {m["id"][-1] for m in s.values()}
    for rec in recs[2:]:
        mine = [t for t in rec["tracks"] if t["id"] in ids]
        assert len(mine) == 2
        for t in mine:
            assert t["label"] == "car" and t["role"] == "vehicle" and t["confirmed"]
            assert t["brake_light"] in ("on", "off", "unknown")
            assert t["range_m"] is not None and 3.0 < t["range_m"] < 40.0
            # the cars cruise with the ego: small closing speeds, never a short TTC
            assert t["closing_speed_mps"] is None or abs(t["closing_speed_mps"]) < 3.0
            assert t["ttc_s"] is None or t["ttc_s"] > 3.0
            assert 0.0 <= t["confidence"] < 0.6


def test_every_2_continues_tracks_and_confidence_on_the_skipped_frames(every1, every2):
    ref, _, _ = every1
    recs, summary = every2
    assert summary["detected_frames"] == 19 and len(recs) == 38
    assert [r["detected"] for r in recs] == [k % 2 == 0 for k in range(38)]
    s = dashcam.score(recs, TILE, summary["brake_threshold"])
    per = dashcam.match(recs, TILE)
    for name, car in s["cars"].items():
        assert car["third_detection_frame"] == 4 and car["held_to_end"], (name, car)
        assert car["id_switches"] == 0
        # from the frame it is confirmed on, every frame (skipped or not) has its track
        ids = per[name]["id"]
        assert all(v == car["id_from_third_frame"] for v in ids[4:])
    assert summary["frames_over_threshold"] == 0
    # confidence continues on the skipped frames: a valid assessment every frame
    assert all(r["valid"] and "confidence" in r for r in recs)
    # the predicted boxes stay on the cars: compared with the every-frame run
    err = dashcam.compare(ref, recs, TILE)
    for name, e in err.items():
        assert e["frames_compared"] >= 34, (name, e)
        assert e["max_corner_error_px"] <= 4.0 and e["min_iou"] >= 0.85, (name, e)


def test_three_tiles_find_the_same_cars_at_their_offsets(tmp_path):
    """The same clip as three cameras: every tile is its own model input, and the boxes land in
    the stitched frame at the tile's offset (0, 640, 1280) at the same tile position."""
    det = tmp_path / "d.jsonl"
    p = subprocess.run([sys.executable, "-m", "vcas", "run", "--source", str(VIDEO), "--source",
                        str(VIDEO), "--source", str(VIDEO), "--detector", f"yolox:{MODEL}",
                        "--max-frames", "2", "--save-detections", str(det), "-q", "--no-risk"],
                       capture_output=True, text=True, cwd=REPO, timeout=300,
                       env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
    assert p.returncode == 0, p.stderr
    for line in det.read_text().splitlines():
        rec = json.loads(line)
        by_cam = {c: [] for c in range(3)}
        for b, c, n in zip(rec["boxes"], rec["camera_ids"], rec["class_names"]):
            if n == "car":
                by_cam[c].append([b[0] - 640 * c, b[1], b[2] - 640 * c, b[3]])
                assert 640 * c <= b[0] < b[2] <= 640 * (c + 1)
        gt = dashcam.truth(rec["frame_index"], TILE)
        for c in range(3):
            for g in gt.values():
                assert max(dashcam.iou(g, b) for b in by_cam[c]) >= 0.5, (c, g, by_cam[c])
        ref = sorted(by_cam[0])
        for c in (1, 2):
            for a, b in zip(ref, sorted(by_cam[c])):
                assert max(abs(x - y) for x, y in zip(a, b)) < 0.5
