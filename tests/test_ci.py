"""CI cannot hang: every bus read has an absolute deadline, a hung test fails by name within its
own timeout (also a `realtime` test, which is retried on failure), and `make test-socketcan`
(what `.ci/run` runs) sets the per-test and guest timeouts and treats "no test" as a failure."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import can
import pytest

from conftest import drain

REPO = Path(__file__).resolve().parents[1]


def test_drain_returns_by_its_deadline_while_a_node_keeps_sending():
    """The ECU sends its status every 10 ms: waiting for 100 ms of silence never ends."""
    channel = f"ci-{uuid.uuid4().hex[:8]}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    task = tx.send_periodic(can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False),
                            0.01)
    try:
        t0 = time.monotonic()
        frames = drain(rx, quiet_s=0.1, within_s=0.5)
        elapsed = time.monotonic() - t0
    finally:
        task.stop()
        tx.shutdown()
        rx.shutdown()
    assert 0.5 <= elapsed < 2.0
    assert len(frames) >= 10  # it did read while the node kept sending


def test_drain_stops_at_silence_and_filters():
    channel = f"ci-{uuid.uuid4().hex[:8]}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        for i in range(5):
            tx.send(can.Message(arbitration_id=0x100 + i % 2, data=bytes([i]), is_extended_id=False))
        t0 = time.monotonic()
        kept = drain(rx, quiet_s=0.05, within_s=5.0, keep=lambda m: m.arbitration_id == 0x100)
        assert time.monotonic() - t0 < 1.0
        tx.send(can.Message(arbitration_id=0x100, data=b"\x09", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x100, data=b"\x0a", is_extended_id=False))
        one = drain(rx, first=True)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert [m.data[0] for m in kept] == [0, 2, 4]
    assert [m.data[0] for m in one] == [9]


HUNG = '''
import pathlib, time
import pytest

@pytest.mark.realtime
def test_stuck_realtime():
    with open(pathlib.Path(__file__).with_name("attempts.txt"), "a") as fh:
        fh.write("x")
    time.sleep(120)

def test_after_it():
    pass
'''


def test_a_hung_realtime_test_fails_by_its_timeout_once_and_by_name(tmp_path):
    """pytest-timeout arms one timer around the whole run protocol; retrying a timed-out
    `realtime` test would run the next attempts with no timer at all."""
    shutil.copy(REPO / "tests" / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_hung.py").write_text(HUNG)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "--timeout", "2", "--timeout-method", "signal", str(tmp_path)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=90)
    elapsed = time.monotonic() - t0
    assert res.returncode == 1, res.stdout + res.stderr
    assert "FAILED test_hung.py::test_stuck_realtime - Failed: Timeout (>2.0s)" in res.stdout
    assert "1 failed, 1 passed" in res.stdout
    assert (tmp_path / "attempts.txt").read_text() == "x"  # not retried
    assert elapsed < 60


@pytest.fixture
def fake_venv(tmp_path):
    """A VENV whose .installed is newer than the Makefile: make installs nothing."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").symlink_to(sys.executable)
    (venv / ".installed").touch()
    later = time.time() + 3600
    os.utime(venv / ".installed", (later, later))
    return venv


def _make_socketcan(tmp_path, fake_venv, script):
    vm = tmp_path / "vm.sh"
    vm.write_text("#!/bin/bash\n" + textwrap.dedent(script))
    return subprocess.run(["make", "-s", "-C", str(REPO), "test-socketcan", f"VENV={fake_venv}",
                           f"VCANVM={vm}"], capture_output=True, text=True, timeout=60)


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_test_socketcan_sets_a_timeout_per_test_and_for_the_guest(tmp_path, fake_venv):
    res = _make_socketcan(tmp_path, fake_venv, 'echo "guest=$VCANVM_TIMEOUT args=$*"\n')
    assert res.returncode == 0, res.stderr
    line = res.stdout.strip()
    assert line.startswith("guest=600 args=") and "-m pytest -m socketcan" in line
    assert "--timeout 60 --timeout-method signal" in line and "--session-timeout 420" in line


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
@pytest.mark.parametrize("rc, needle", [
    (5, "no SocketCAN test was selected (pytest exit 5)"),
    (124, "the guest timed out after 600 s"),
])
def test_make_test_socketcan_fails_with_a_reason(tmp_path, fake_venv, rc, needle):
    res = _make_socketcan(tmp_path, fake_venv, f"exit {rc}\n")
    assert res.returncode != 0
    assert f"test-socketcan: {needle}" in res.stderr


# -- a checkout with a user's leftovers --------------------------------------------------------
LEFTOVERS = ("x.mp4", "nope.avi", "nope.mp4", "rear.png", "missing.png", "missing.toml",
             "missing.log", "vcas.toml")


def test_tests_do_not_see_files_a_user_left_in_the_working_directory(tmp_path):
    """After the README's `vcas run ... --out x.mp4` a user runs `make test`: tests that name
    relative paths must not find that file (or any other leftover) in the directory they run
    from."""
    for name in LEFTOVERS:
        (tmp_path / name).write_bytes(b"left behind by a user\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(REPO),
         "-c", str(REPO / "pyproject.toml"),
         str(REPO / "tests" / "test_run_cli.py") + "::test_user_mistakes_are_one_line_and_nonzero",
         str(REPO / "tests" / "test_ingest.py")
         + "::test_second_source_missing_names_camera_2_and_opens_nothing",
         str(REPO / "tests" / "test_brakelight.py") + "::test_cli_user_errors_are_one_line",
         str(REPO / "tests" / "test_config.py") + "::test_config_show_mistakes_are_one_line"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert " passed" in res.stdout and "failed" not in res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(LEFTOVERS)  # nothing written here
