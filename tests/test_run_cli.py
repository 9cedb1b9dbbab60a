"""``vcas run`` and vcas.pipeline: frames in == frames out, stage timings, progress, errors,
alternate-frame detection and the backend / on_result hooks."""
from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from vcas.cli import main
from vcas.cli.run import ProgressPrinter
from vcas.detect import Detector, DetectorConfig
from vcas.ingest import stitch
from vcas.pipeline import PerceptionPipeline, StageTimer
from vcas.types import Detections, RiskAssessment, RiskReason, Tracks

REPO = Path(__file__).resolve().parents[1]


def write_video(path, n_frames, size_wh=(320, 180), fps=25.0):
    w, h = size_wh
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for i in range(n_frames):
        img = np.full((h, w, 3), 30, np.uint8)
        img[: h // 2, : w // 2] = i * 8 % 256
        vw.write(img)
    vw.release()
    return str(path)


def read_video(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    return frames, cap.get(cv2.CAP_PROP_FPS)


def run(argv, capsys):
    rc = main(["run", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


# -- the CLI end to end -----------------------------------------------------------------------
def test_dashcam_three_cameras_writes_every_stitched_frame(dashcam_dir, tmp_path):
    """The acceptance check, as a user types it (real entry point, subprocess)."""
    v = str(dashcam_dir / "test_video.mp4")
    out = tmp_path / "x.mp4"
    p = subprocess.run([sys.executable, "-m", "vcas", "run", "--source", v, "--source", v,
                        "--source", v, "--detector", "none", "--out", str(out)],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert p.returncode == 0, p.stderr
    frames, fps = read_video(out)
    assert len(frames) == 38 and fps == 25
    assert frames[0].shape == (360, 1920, 3)
    assert "38 frames in" in p.stdout and "38 written" in p.stdout
    for stage in ("capture", "stitch", "detect", "overlay", "write"):
        assert stage in p.stdout
    assert "frames 38/38" in p.stderr  # progress (not a tty: plain lines)
    assert "Traceback" not in p.stderr


def test_generated_videos_of_different_lengths_and_sizes(tmp_path, capsys):
    a = write_video(tmp_path / "a.mp4", 11, (1280, 720))
    b = write_video(tmp_path / "b.mp4", 6, (640, 480))
    c = write_video(tmp_path / "c.mp4", 8, (320, 240))
    out = tmp_path / "o.mp4"
    rc, stdout, _ = run(["--source", a, "--source", b, "--source", c, "--out", str(out),
                         "--json", "-q"], capsys)
    assert rc == 0
    summary = json.loads(stdout)
    assert summary["frames"] == summary["frames_written"] == 11
    assert [cam["frames"] for cam in summary["cameras"]] == [11, 6, 8]
    assert {"capture", "stitch", "detect", "overlay", "write"} <= set(summary["stages"])
    for s in summary["stages"].values():
        assert s["n"] == 11 and 0 <= s["mean_ms"] <= s["max_ms"]
    frames, _ = read_video(out)
    assert len(frames) == 11 and frames[0].shape == (360, 1920, 3)


def test_single_source_tile_size_and_max_frames(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 20)
    out = tmp_path / "o.avi"
    rc, stdout, err = run(["--source", v, "--out", str(out), "--max-frames", "7",
                           "--tile-size", "320x180"], capsys)
    assert rc == 0 and "7 frames in" in stdout
    frames, _ = read_video(out)
    assert len(frames) == 7 and frames[0].shape == (180, 320, 3)
    assert "frames 7/7" in err


def test_without_out_nothing_is_drawn_or_written(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 5)
    rc, stdout, _ = run(["--source", v, "--json", "-q"], capsys)
    s = json.loads(stdout)
    assert rc == 0 and s["frames"] == 5 and s["frames_written"] == 0
    assert "overlay" not in s["stages"] and "write" not in s["stages"]


@pytest.mark.parametrize("argv, msg", [
    (["--source", "x.mp4"], "camera 1: cannot open 'x.mp4': no such file"),
    (["--source", "{v}", "--source", "nope.avi"], "camera 2: cannot open 'nope.avi': no such file"),
    (["--source", "{v}", "--detector", "rtdetr:{tmp}/missing"], "does not exist"),
    (["--source", "{v}", "--detector", "rtdetr:{tmp}"], "has no config.json"),
    (["--source", "{v}", "--detector", "yolo:x"], "unknown detector 'yolo:x'"),
    (["--source", "{v}", "--out", "{tmp}/no/dir/o.mp4"], "does not exist"),
    (["--source", "{v}", "--config", "{tmp}/missing.toml"], "config file not found"),
    ([], "no camera source"),
])
def test_user_mistakes_are_one_line_and_nonzero(tmp_path, capsys, argv, msg):
    v = write_video(tmp_path / "v.mp4", 3)
    argv = [a.format(v=v, tmp=tmp_path) for a in argv]
    rc, out, err = run(argv, capsys)
    assert rc != 0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("vcas run: error: ") and msg in lines[0], err
    assert "Traceback" not in err


def test_config_file_supplies_sources_and_rejects_unknown_keys(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 4)
    cfg = tmp_path / "vcas.toml"
    cfg.write_text(f'[cameras]\nsources = ["{v}", "{v}"]\ntile_width_px = 160\n'
                   'tile_height_px = 90\n[detector]\nspec = "none"\n')
    rc, stdout, _ = run(["--config", str(cfg), "--json", "-q"], capsys)
    s = json.loads(stdout)
    assert rc == 0 and s["frames"] == 4 and len(s["cameras"]) == 2
    cfg.write_text("[cameras]\ntile_widht_px = 160\n")
    rc, _, err = run(["--config", str(cfg), "--source", v], capsys)
    assert rc != 0 and "[cameras] unknown key 'tile_widht_px'" in err and "tile_width_px" in err


def test_detections_recorded_and_replayed_are_identical(tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    from vcas.detect.rtdetr import make_random_checkpoint

    ck = make_random_checkpoint(tmp_path / "ck", ("car", "person"), input_size_px=96)
    v = write_video(tmp_path / "v.mp4", 4, (640, 360))
    rec, rep = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    rc, _, err = run(["--source", v, "--source", v, "--detector", f"rtdetr:{ck}", "--threshold",
                      "0.05", "--device", "cpu", "--save-detections", str(rec), "-q"], capsys)
    assert rc == 0, err
    lines = rec.read_text().splitlines()
    assert len(lines) == 4 and sum(len(json.loads(x)["boxes"]) for x in lines) > 0
    rc, _, err = run(["--source", v, "--source", v, "--detector", f"replay:{rec}",
                      "--save-detections", str(rep), "-q", "--threshold", "0.05"], capsys)
    assert rc == 0, err
    assert rep.read_text() == rec.read_text()


def test_camera_warnings_reach_stderr_as_lines(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 40)
    data = bytearray(Path(v).read_bytes())
    mid = len(data) // 3
    data[mid:mid + 2000] = np.random.default_rng(0).integers(0, 256, 2000, np.uint8).tobytes()
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(bytes(data))
    rc, stdout, err = run(["--source", str(bad), "--source", v, "-q"], capsys)
    assert rc == 0  # a broken camera degrades the run, it does not end it
    assert "vcas run: warning: camera 1" in err and "Traceback" not in err
    assert "40 frames in" in stdout


# -- progress ---------------------------------------------------------------------------------
def test_progress_lines_when_not_a_terminal():
    buf = io.StringIO()
    p = ProgressPrinter(38, every=10, stream=buf, tty=False)
    for i in range(1, 39):
        p(i, 25.0)
    p.finish(38, 25.0)
    assert buf.getvalue().splitlines() == [f"frames {n}/38  25.0 fps" for n in (10, 20, 30, 38)]
    assert "\r" not in buf.getvalue()


def test_progress_rewrites_one_line_on_a_terminal():
    buf = io.StringIO()
    p = ProgressPrinter(None, stream=buf, tty=True)
    for i in range(1, 6):
        p(i, 10.0)
    p.finish(5, 10.0)
    text = buf.getvalue()
    assert text.startswith("\rframes 1  10.0 fps") and text.endswith("\rframes 5  10.0 fps   \n")
    assert text.count("\n") == 1


# -- pipeline hooks ---------------------------------------------------------------------------
class ListSource:
    def __init__(self, n):
        self.frames = [stitch([np.full((36, 64, 3), i, np.uint8)] * 3, (64, 36), i / 10, i)
                       for i in range(n)]

    def read(self):
        return self.frames.pop(0) if self.frames else None


class CountingDetector(Detector):
    name = "counting"

    def __init__(self):
        super().__init__(DetectorConfig())
        self.calls = []

    def _detect(self, frame):
        self.calls.append(frame.frame_index)
        return Detections([[10, 5, 30, 20]], [0.9], [0], ["car"], [1], frame.timestamp_s,
                          frame.frame_index)


class FakeBackend:
    def __init__(self, with_predict=True):
        self.updates, self.predicts = [], []
        if not with_predict:
            self.predict = None
            del self.predict

    def update(self, dets, timestamp_s, frame):
        self.updates.append((frame.frame_index, len(dets), timestamp_s))
        return self._result(timestamp_s, frame.frame_index)

    def predict(self, timestamp_s, frame):
        self.predicts.append(frame.frame_index)
        return self._result(timestamp_s, frame.frame_index)

    @staticmethod
    def _result(t, i):
        return SimpleNamespace(tracks=Tracks((), t, i), info={},
                               risk=RiskAssessment(0.7, 1.2, None, RiskReason.TTC, True, t, i))


class Backend2:
    """A backend without predict()."""

    def __init__(self):
        self.updates = []

    def update(self, dets, timestamp_s, frame):
        self.updates.append(frame.frame_index)
        return FakeBackend._result(timestamp_s, frame.frame_index)


def test_alternate_frame_detection_with_a_predicting_backend():
    det, be, got = CountingDetector(), FakeBackend(), []
    p = PerceptionPipeline(ListSource(7), det, backend=be, on_result=got.append,
                           detect_every_n_frames=2)
    summary = p.run()
    assert det.calls == [0, 2, 4, 6]
    assert [u[0] for u in be.updates] == [0, 2, 4, 6] and all(u[1] == 1 for u in be.updates)
    assert be.predicts == [1, 3, 5]
    assert [r.frame.frame_index for r in got] == list(range(7))  # every frame has news
    assert [r.detected for r in got] == [i % 2 == 0 for i in range(7)]
    assert got[3].risk.confidence == 0.7 and got[3].risk.timestamp_s == pytest.approx(0.3)
    assert summary.frames == 7 and summary.detected_frames == 4
    assert summary.stages["detect"]["n"] == 4 and summary.stages["track_risk"]["n"] == 7
    assert summary.stages["actuate"]["n"] == 7


def test_alternate_frames_without_predict_carry_the_last_result():
    det, be, got = CountingDetector(), Backend2(), []
    p = PerceptionPipeline(ListSource(5), det, backend=be, on_result=got.append,
                           detect_every_n_frames=2, draw=True)
    results = [p.step() for _ in range(5)]
    assert p.step() is None
    assert be.updates == [0, 2, 4]
    assert [r.frame.frame_index for r in got] == [0, 2, 4]  # nothing new to act on in between
    assert results[1].result is results[0].result  # shown again on the skipped frame
    assert all(r.image is not None and r.image.shape == (36, 192, 3) for r in results)
    stages = p.summary().stages
    assert stages["track_risk"]["n"] == 3 and stages["overlay"]["n"] == 5


def test_pipeline_without_backend_and_max_frames():
    det, got = CountingDetector(), []
    p = PerceptionPipeline(ListSource(10), det, on_result=got.append, max_frames=3)
    s = p.run()
    assert s.frames == 3 and det.calls == [0, 1, 2] and len(got) == 3
    assert got[0].risk is None and got[0].tracks is None
    assert got[0].cameras_ok == (True, True, True)
    assert list(got[0].detections.camera_id) == [1]
    assert "overlay" not in s.stages  # headless: no sink, nothing drawn


def test_every_n_comes_from_the_detector_config():
    det = CountingDetector()
    det.config = DetectorConfig(detect_every_n_frames=3)
    PerceptionPipeline(ListSource(7), det).run()
    assert det.calls == [0, 3, 6]


def test_stage_timer_summary():
    t = StageTimer()
    for v in range(1, 101):
        t.add("detect", float(v))
    t.add("capture", 2.0)
    s = t.summary()
    assert list(s) == ["capture", "detect"]  # pipeline order
    assert s["detect"]["mean_ms"] == pytest.approx(50.5) and s["detect"]["n"] == 100
    assert s["detect"]["p95_ms"] == pytest.approx(95.05) and s["detect"]["max_ms"] == 100
    assert "detect" in t.table()


# -- safety and input checks, end to end ------------------------------------------------------
def _approaching_replay(path, label, n=38, fps=25.0):
    from vcas.geometry import default_rig, rear_box_px

    cam = default_rig().camera("center")
    with open(path, "w") as f:
        for k in range(n):
            b = rear_box_px(cam, 20.0 - 10.0 * k / fps, 0.0)
            b[[0, 2]] = np.clip(b[[0, 2]], 0, 640)
            b[[1, 3]] = np.clip(b[[1, 3]], 0, 360)
            f.write(json.dumps({"frame_index": k, "boxes": [b.round(2).tolist()],
                                "scores": [0.9], "class_names": [label],
                                "camera_ids": [0]}) + "\n")
    return str(path)


def _max_confidence(argv):
    from vcas.cli import build_parser
    from vcas.cli.run import handler

    seen = []
    rc = handler(build_parser().parse_args(["run", *argv]),
                 on_result=lambda res: seen.append(res.risk.confidence))
    return rc, max(seen)


@pytest.mark.parametrize("scorer", ["ttc", "paper"])
def test_replayed_non_vehicle_never_brakes(tmp_path, capsys, scorer):
    """An approaching box labelled "traffic light" reached confidence 1.0 from a replay."""
    v = write_video(tmp_path / "v.mp4", 38, (640, 360))
    car = _approaching_replay(tmp_path / "car.jsonl", "car")
    light = _approaching_replay(tmp_path / "tl.jsonl", "traffic light")
    base = ["--source", v, "--scorer", scorer, "-q"]
    assert _max_confidence(base + ["--detector", f"replay:{car}"]) == (0, 1.0)  # the control
    # without a role the label is dropped: a replay of nothing but that is an error
    rc, _, err = run(base + ["--detector", f"replay:{light}"], capsys)
    assert rc == 2 and "none of the labels of the replay" in err and "traffic light" in err
    # keep_other_classes: tracked and drawn, never a collision target
    cfg = tmp_path / "keep.toml"
    cfg.write_text("[detector]\nkeep_other_classes = true\n")
    assert _max_confidence(base + ["--detector", f"replay:{light}", "--config", str(cfg)]) == \
        (0, 0.0)
    capsys.readouterr()
    # a class map naming a label the replay lacks is no longer ignored
    cfg.write_text('[detector]\nvehicle_classes = ["van"]\n')
    rc, _, err = run(base + ["--detector", f"replay:{car}", "--config", str(cfg)], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "vehicle_classes names 'van'" in lines[0]


def test_source_without_a_decodable_frame_is_one_line_and_nonzero(dashcam_dir, tmp_path, capsys):
    head = tmp_path / "head.mp4"
    head.write_bytes((dashcam_dir / "test_video.mp4").read_bytes()[:20000])
    rc, out, err = run(["--source", str(head), "--out", str(tmp_path / "o.mp4")], capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert lines[0] == (f"vcas run: error: camera 1: cannot read '{head}': not a single frame of "
                        "the 38 its container announces could be decoded; truncated or corrupt "
                        "file?")
    assert out == ""


def test_partly_readable_source_warns_with_one_count(dashcam_dir, tmp_path, capsys):
    data = (dashcam_dir / "test_video.mp4").read_bytes()
    half = tmp_path / "half.mp4"
    half.write_bytes(data[: len(data) // 2])
    rc, out, err = run(["--source", str(half)], capsys)
    assert rc == 0
    frames = int(out.split(" frames in")[0])
    lost = 38 - frames
    assert 0 < frames < 38
    assert f"ended after {frames} of 38 frames ({lost} could not be decoded)" in err
    assert f"{frames} frames read, {lost} corrupt" in out  # the summary agrees (was 9)
    assert err.index("vcas run: 1 camera(s)") < err.index("warning")  # header first


@pytest.mark.parametrize("how", ["cli", "config"])
def test_tile_size_is_bounded_on_the_cli_and_in_the_config(tmp_path, capsys, how):
    v = write_video(tmp_path / "v.mp4", 3)
    if how == "cli":
        argv = ["--source", v, "--tile-size", "8192x64"]  # (100000x56250: out of memory)
    else:
        cfg = tmp_path / "c.toml"
        cfg.write_text("[cameras]\ntile_width_px = 5000\n")
        argv = ["--source", v, "--config", str(cfg)]
    rc, _, err = run(argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "at most 4096" in lines[0], err


def test_detections_outside_every_tile_are_counted_in_the_summary(tmp_path, capsys):
    """A replay recorded for three 1280-wide cameras played against one source: its boxes lie
    outside the only tile. The run goes on, but the summary must say they were dropped."""
    video = write_video(tmp_path / "v.mp4", 10, size_wh=(640, 360))
    dets = tmp_path / "three_cams.jsonl"
    with open(dets, "w") as fh:
        for i in range(10):
            fh.write(json.dumps({"frame_index": i, "timestamp_s": i / 25, "boxes": [
                [1500.0, 300.0, 1700.0, 420.0]], "scores": [0.9], "class_names": ["car"],
                "camera_ids": [0]}) + "\n")
    rc = main(["run", "--source", video, "--detector", f"replay:{dets}", "-q"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "detector: 10 replayed boxes outside the frame dropped" in out


# -- --save-tracks and the risk totals of the summary -----------------------------------------
TRACK_FIELDS = {"id", "box", "camera_id", "label", "score", "confirmed", "time_since_update",
                "role", "range_m", "lateral_m", "closing_speed_mps", "ttc_s", "speed_kmh",
                "brake_light", "indicator", "in_corridor", "confidence"}


def test_save_tracks_logs_every_frame_and_the_summary_counts_the_risk(tmp_path, capsys):
    """An approaching car (replayed) reaches the brake threshold: the JSON summary's
    max_confidence / frames_over_threshold / tracks agree with the per-frame log."""
    v = write_video(tmp_path / "v.mp4", 38, (640, 360))
    car = _approaching_replay(tmp_path / "car.jsonl", "car")
    log = tmp_path / "tracks.jsonl"
    rc, stdout, err = run(["--source", v, "--detector", f"replay:{car}", "--save-tracks",
                           str(log), "--json", "-q"], capsys)
    assert rc == 0, err
    s = json.loads(stdout)
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    assert [r["frame_index"] for r in recs] == list(range(38))
    assert all(r["detected"] and r["valid"] for r in recs)
    conf = [r["confidence"] for r in recs]
    assert s["brake_threshold"] == 0.6  # [policy] brake_confidence
    assert s["max_confidence"] == pytest.approx(max(conf), abs=1e-4) and max(conf) == 1.0
    assert s["frames_over_threshold"] == sum(c > 0.6 for c in conf) > 0
    confirmed = {t["id"] for r in recs for t in r["tracks"] if t["confirmed"]}
    assert s["tracks"] == len(confirmed) == 1
    rows = [t for r in recs for t in r["tracks"] if t["confirmed"]]
    assert all(set(t) == TRACK_FIELDS for t in rows)
    last = recs[-1]
    (t,) = last["tracks"]
    assert t["label"] == "car" and t["role"] == "vehicle" and t["in_corridor"] is True
    assert last["target_track_id"] == t["id"] and t["confidence"] > 0.6
    assert 0 < t["range_m"] < 20 and t["closing_speed_mps"] > 5 and 0 < t["ttc_s"] < 3
    x1, y1, x2, y2 = t["box"]
    assert 0 <= x1 < x2 <= 640 and 0 <= y1 < y2 <= 360
    # the tentative first frames carry no motion yet, and say so
    first = recs[0]["tracks"][0]
    assert first["confirmed"] is False and first["range_m"] is None and first["confidence"] == 0


def test_text_summary_has_the_risk_line(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 4, (640, 360))
    rc, stdout, _ = run(["--source", v, "-q"], capsys)
    assert rc == 0
    assert ("risk: max confidence 0.00, 0 frame(s) over the brake threshold 0.60, 0 invalid, "
            "0 confirmed track(s)") in stdout
    rc, stdout, _ = run(["--source", v, "-q", "--no-risk", "--json"], capsys)
    assert rc == 0 and "max_confidence" not in json.loads(stdout)  # no risk stage, no totals


def test_save_tracks_mistakes_are_one_line(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 3, (640, 360))
    for argv, msg in ((["--no-risk", "--save-tracks", str(tmp_path / "t.jsonl")],
                       "--save-tracks needs tracking and risk"),
                      (["--save-tracks", str(tmp_path / "no" / "t.jsonl")],
                       "cannot write tracks to")):
        rc, _, err = run(["--source", v, "-q", *argv], capsys)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc == 2 and len(lines) == 1 and msg in lines[0], err


def test_far_field_with_another_detector_is_a_warning(tmp_path, capsys):
    v = write_video(tmp_path / "v.mp4", 2, (640, 360))
    rc, _, err = run(["--source", v, "--far-field", "-q", "--no-risk"], capsys)
    assert rc == 0
    assert "vcas run: warning: far field is a yolox:FILE option; detector 'none' ignores it" in err
