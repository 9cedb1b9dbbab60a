"""`vcas run` with tracking, risk and the actuation supervisor wired in (--bus/--pwm).

A car approaching in the centre camera is replayed as detections (projected with the same
calibration the pipeline uses) against a blank video; the run must request braking on the CAN bus
before the end and leave PWM 0 and a final NONE request behind.
"""
from __future__ import annotations

import json
import uuid

import can
import cv2
import numpy as np
import pytest
from conftest import drain

from dbc.e2e import check_crc
from vcas.cli import main
from vcas.geometry import default_rig

FPS = 25.0


def _video(path, frames: int, size=(640, 360)) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, size)
    assert w.isOpened()
    img = np.full((size[1], size[0], 3), 90, np.uint8)
    for _ in range(frames):
        w.write(img)
    w.release()


def _approach(path, frames: int, start_range_m: float, closing_mps: float) -> None:
    """A 1.8 m wide, 1.5 m tall car rear straight ahead, closing at constant speed."""
    cam = default_rig().camera("center")
    with open(path, "w") as fh:
        for i in range(frames):
            r = start_range_m - closing_mps * i / FPS
            corners = np.array([[r, 0.9, 0.0], [r, -0.9, 0.0], [r, 0.9, 1.5], [r, -0.9, 1.5]])
            uv, front = cam.project(corners)
            assert front.all()
            box = [float(uv[:, 0].min()), float(uv[:, 1].min()),
                   float(uv[:, 0].max()), float(uv[:, 1].max())]
            fh.write(json.dumps({"frame_index": i, "timestamp_s": i / FPS, "boxes": [box],
                                 "scores": [0.9], "class_names": ["car"], "camera_ids": [0]}) + "\n")


def _requests(db, bus):
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    out = []
    for msg in drain(bus, keep=lambda m: m.arbitration_id == req.frame_id):
        assert check_crc(req, msg.data)
        out.append(req.decode(msg.data))
    return out


@pytest.mark.parametrize("scorer", ["ttc"])
def test_closing_car_brakes_on_can_and_ends_released(tmp_path, db, scorer, capsys):
    frames = 60  # 2.4 s: 50 km/h onto a stationary car from 34 m -> TTC falls from 2.4 s to ~0
    video, dets = tmp_path / "blank.mp4", tmp_path / "dets.jsonl"
    _video(video, frames)
    _approach(dets, frames, start_range_m=34.0, closing_mps=50 / 3.6)
    channel = f"run-{uuid.uuid4().hex}"
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        rc = main(["run", "--source", str(video), "--detector", f"replay:{dets}", "--live",
                   "--scorer", scorer, "--bus", "-i", "virtual", "-c", channel, "--pwm", "sim",
                   "-q"])
        assert rc == 0
        seen = _requests(db, listener)
    finally:
        listener.shutdown()
    modes = [str(r["REQUEST_MODE"]) for r in seen]
    assert "PARTIAL" in modes or "FULL" in modes, sorted(set(modes))
    assert modes[-1] == "NONE" and str(seen[-1]["REASON"]) == "SHUTDOWN"
    assert seen[-1]["PWM_DUTY"] == 0 and seen[-1]["TARGET_DECEL"] == 0
    out = capsys.readouterr().out
    assert "track_risk" in out and "outputs released on exit" in out


def test_pwm_only_runs_without_a_bus(tmp_path, capsys):
    video = tmp_path / "blank.mp4"
    _video(video, 10)
    assert main(["run", "--source", str(video), "--pwm", "sim", "-q"]) == 0
    assert "last command NONE, PWM 0 %" in capsys.readouterr().out


def test_two_sources_need_a_matching_calibration_to_actuate(tmp_path, capsys):
    video = tmp_path / "blank.mp4"
    _video(video, 3)
    assert main(["run", "--source", str(video), "--source", str(video), "--pwm", "sim",
                 "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "[calibration]" in err


def test_two_sources_without_calibration_run_detection_only(tmp_path, capsys):
    video = tmp_path / "blank.mp4"
    _video(video, 3)
    assert main(["run", "--source", str(video), "--source", str(video)]) == 0
    captured = capsys.readouterr()
    assert "tracking and risk off" in captured.err and "track_risk" not in captured.out


def test_bus_that_cannot_open_is_one_line_and_nothing_runs(tmp_path, capsys):
    video = tmp_path / "blank.mp4"
    _video(video, 3)
    rc = main(["run", "--source", str(video), "--bus", "-i", "no-such-interface", "-q"])
    assert rc != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no-such-interface" in err


def _fake_pwm_chip(root):
    ch = root / "pwmchip0" / "pwm0"
    ch.mkdir(parents=True)
    for name in ("export", "unexport"):
        (root / "pwmchip0" / name).write_text("")
    for name, value in (("period", 0), ("duty_cycle", 0), ("enable", 0)):
        (ch / name).write_text(f"{value}\n")
    return ch


@pytest.mark.realtime
def test_sigterm_in_pwm_only_mode_leaves_pwm_disabled_at_0(tmp_path):
    """`systemctl stop` of a gateway that drives only the PWM pin: SIGTERM while braking must
    run the safe shutdown (duty 0, pin disabled, exit 0), not kill the process mid-brake."""
    import os
    import signal
    import subprocess
    import sys
    import time

    frames = 250  # 10 s live; braking starts ~1.5 s in
    video, dets = tmp_path / "blank.mp4", tmp_path / "dets.jsonl"
    _video(video, frames)
    _approach(dets, 60, start_range_m=34.0, closing_mps=50 / 3.6)
    ch = _fake_pwm_chip(tmp_path / "pwm")
    cfg = tmp_path / "pwm.toml"
    cfg.write_text(f'[pwm]\nbackend = "sysfs"\nchip = 0\nchannel = 0\n'
                   f'sysfs_root = "{tmp_path / "pwm"}"\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "vcas", "run", "--config", str(cfg), "--source", str(video),
         "--detector", f"replay:{dets}", "--live", "--pwm", "sysfs", "-q"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    try:
        deadline = time.monotonic() + 8.0
        while time.monotonic() < deadline and int((ch / "duty_cycle").read_text() or 0) == 0:
            time.sleep(0.02)
        assert int((ch / "duty_cycle").read_text()) > 0, "never braked"
        assert int((ch / "enable").read_text()) == 1
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert int((ch / "duty_cycle").read_text()) == 0 and int((ch / "enable").read_text()) == 0
    assert "Traceback" not in err


def test_a_dbc_that_breaks_the_contract_is_one_line_and_nothing_is_sent(tmp_path, capsys):
    from dbc import DBC_PATH

    video = tmp_path / "blank.mp4"
    _video(video, 3)
    bad = tmp_path / "no_ttc.dbc"
    bad.write_text("".join(ln for ln in DBC_PATH.read_text().splitlines(keepends=True)
                           if not (ln.startswith(" SG_ TTC ") or " 256 TTC " in ln)))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[can]\ndbc_path = "{bad}"\n')
    channel = f"run-{uuid.uuid4().hex}"
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        rc = main(["run", "--config", str(cfg), "--source", str(video), "--bus", "-i", "virtual",
                   "-c", channel, "--pwm", "sim", "-q"])
        assert listener.recv(timeout=0.05) is None
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "lacks required signal TTC" in err


def test_one_camera_rig_is_not_reported_as_two_lost_cameras(tmp_path, capsys):
    """A single forward camera is a supported set-up: its heartbeat must not say CAMERA_LOST
    for the left and right positions it does not have."""
    video = tmp_path / "noise.mp4"
    rng = np.random.default_rng(0)
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (640, 360))
    for _ in range(20):  # changing pixels: the freeze detector must not call it stale
        w.write(rng.integers(0, 255, (360, 640, 3), dtype=np.uint8))
    w.release()
    assert main(["run", "--source", str(video), "--pwm", "sim", "-q"]) == 0
    out = capsys.readouterr().out
    assert "fault NONE" in out and "CAMERA_LOST" not in out
