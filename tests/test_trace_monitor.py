"""``vcas trace monitor``: on a terminal (a pty) it redraws in place, on a pipe it prints plain
blocks, ``--log`` records what it shows, Ctrl-C ends it cleanly. The bus is python-can's virtual
bus inside the monitor's own process (a virtual bus is per process), fed by a thread replaying
synthetic vcas traffic in real time. The ``socketcan`` test runs it in the vcan guest against
``vcas ecu`` and ``vcas hil run --bus socketcan:vcan0``."""
from __future__ import annotations

import os
import pty
import re
import select
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable

# The child: a sender thread on a virtual bus (synthetic vcas traffic, frames CORRUPT get a bad
# CRC), then the monitor's CLI in the same process.
CHILD = r"""
import sys, threading, time, can
from vcas.tracetool.synth import synthesize_vcas_trace
from vcas.cli import main
channel, corrupt, argv = sys.argv[1], {int(x) for x in sys.argv[2].split(",") if x}, sys.argv[3:]
def send():
    bus = can.Bus(interface="virtual", channel=channel)
    frames = list(synthesize_vcas_trace(30.0, start_s=0.0, brake_every_s=30.0, first_brake_s=0.3))
    t0 = time.monotonic()
    for i, f in enumerate(frames):
        d = f.timestamp_s - (time.monotonic() - t0)
        if d > 0:
            time.sleep(d)
        data = bytearray(f.data)
        if i in corrupt:
            data[0] ^= 0x5A
        bus.send(can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=data))
threading.Thread(target=send, daemon=True).start()
time.sleep(0.05)
sys.exit(main(["trace", "monitor", "-i", "virtual", "-c", channel] + argv))
"""


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
                COLUMNS="200", LINES="60")


def _run_in_pty(args, corrupt="", interrupt_after_s=None, deadline_s=40.0):
    """Run the child on a pty; -> (exit status, everything it wrote)."""
    pid, fd = pty.fork()
    if pid == 0:  # pragma: no cover - the child
        os.chdir(REPO)
        os.execve(PY, [PY, "-c", CHILD, f"mon-{uuid.uuid4().hex[:8]}", corrupt, *args], _env())
    out = b""
    t0 = time.monotonic()
    sent = False
    status = None
    try:
        while time.monotonic() - t0 < deadline_s:
            if interrupt_after_s is not None and not sent and time.monotonic() - t0 > interrupt_after_s:
                os.write(fd, b"\x03")  # Ctrl-C on the terminal: SIGINT to the foreground group
                sent = True
            r, _, _ = select.select([fd], [], [], 0.2)
            if r:
                try:
                    chunk = os.read(fd, 65536)
                except OSError:  # EIO: the child closed the pty
                    chunk = b""
                if not chunk:
                    break
                out += chunk
            done, st = os.waitpid(pid, os.WNOHANG)
            if done:
                status = st
                break
        while status is None and time.monotonic() - t0 < deadline_s:
            done, st = os.waitpid(pid, os.WNOHANG)  # the pty closed: the child is ending
            if done:
                status = st
            else:
                time.sleep(0.05)
        # drain what is left
        while True:
            r, _, _ = select.select([fd], [], [], 0.2)
            if not r:
                break
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
    finally:
        if status is None:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail(f"monitor did not end within {deadline_s} s; output: {out[-2000:]!r}")
        os.close(fd)
    return os.waitstatus_to_exitcode(status), out.decode("utf-8", "replace")


def _last_block(text: str) -> str:
    return text[text.rindex("--- t = "):]


def test_monitor_redraws_in_place_on_a_terminal(tmp_path):
    log = tmp_path / "mon.txt"
    rc, out = _run_in_pty(["--duration", "2.2", "--interval", "0.4", "--log", str(log)])
    assert rc == 0, out[-2000:]
    # redrawn in place several times: cursor home + clear, no scrolling blocks in between
    assert out.count("\x1b[H\x1b[J") >= 4
    screens = out.split("\x1b[H\x1b[J")
    assert "--- t = " not in screens[2]
    last = _last_block(out)  # the final view stays on the screen, in plain form
    assert "VCAS_BRAKE_REQUEST" in last and "REQUEST_MODE=" in last
    assert re.search(r"0x100\s+VCAS_BRAKE_REQUEST\s+(9\d|10\d)\.\d", last), last  # ~100 Hz
    assert "OK crc 0 seq 0 rep 0" in last and "violations 0" in last
    assert "REQUEST_MODE NONE -> WARN" in last  # the brake timeline so far (WARN at 0.3 s)
    assert "bus load" in last
    assert re.search(r"monitor stopped after 2\.\d s: \d+ frames, 0 violation\(s\)", out)
    # --log: every refresh, plain
    text = log.read_text()
    assert "\x1b" not in text and text.count("--- t = ") >= 4
    assert "monitor stopped after" in text


def test_monitor_counts_violations_and_shows_the_e2e_status():
    # frames 40 and 41 (BRAKE_REQUEST and BRAKE_ECU_STATUS of the 11th tick) with a bad CRC
    rc, out = _run_in_pty(["--duration", "1.5", "--interval", "0.5"], corrupt="40,41")
    assert rc == 0, out[-2000:]
    last = _last_block(out)
    assert "violations 2 (crc 2," in last
    assert not re.search(r"VCAS_BRAKE_REQUEST\s+0\.0 ", last)  # rates survive the final view
    assert re.search(r"BRAKE_ECU_STATUS.*crc 1 seq 0 rep 0", last) or \
        re.search(r"VCAS_BRAKE_REQUEST.*crc 1 seq 0 rep 0", last)
    assert "monitor stopped" in out and "2 violation(s)" in out


def test_monitor_ctrl_c_ends_cleanly():
    rc, out = _run_in_pty(["--interval", "0.3"], interrupt_after_s=2.0)
    assert rc == 0, out[-2000:]
    assert "Traceback" not in out
    assert re.search(r"monitor interrupted after \d+\.\d s: \d+ frames", out)
    assert "\x1b[?25h" in out  # the cursor is given back


def test_monitor_prints_plain_blocks_when_not_a_terminal():
    p = subprocess.run([PY, "-c", CHILD, f"mon-{uuid.uuid4().hex[:8]}", "", "--duration", "1.6",
                        "--interval", "0.5"], cwd=REPO, env=_env(), capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "\x1b" not in p.stdout
    assert p.stdout.count("--- t = ") >= 3
    assert "VCAS_HEARTBEAT" in _last_block(p.stdout)


def test_monitor_bad_log_path_is_one_line(tmp_path):
    p = subprocess.run([PY, "-m", "vcas", "trace", "monitor", "-i", "virtual", "-c", "x",
                        "--log", str(tmp_path / "no" / "dir.txt"), "--duration", "0.1"],
                       cwd=REPO, env=_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1
    assert "--log" in p.stderr and "cannot write" in p.stderr


# -- in the vcan guest: vcas ecu + vcas hil run on vcan0, the monitor in a pty -------------------
def _vcan_up() -> bool:
    return Path("/sys/class/net/vcan0").exists()


@pytest.mark.socketcan
@pytest.mark.skipif(not _vcan_up(), reason="needs vcan0 (run in the vcan guest)")
def test_monitor_on_vcan0_against_vcas_ecu_and_the_hil(tmp_path):
    """`vcas hil run --bus socketcan:vcan0` starts its ECU as a `vcas ecu` process; the monitor
    watches both on vcan0 from a pty and is ended with Ctrl-C."""
    env = _env()
    vcas = [PY, "-m", "vcas"]
    pid, fd = pty.fork()
    if pid == 0:  # pragma: no cover - the child
        os.chdir(REPO)
        os.execve(PY, vcas + ["trace", "monitor", "-i", "socketcan", "-c", "vcan0",
                              "--interval", "0.5", "--log", str(tmp_path / "mon.txt")], env)
    out = b""
    status = None

    def read_for(seconds):
        nonlocal out
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            r, _, _ = select.select([fd], [], [], 0.1)
            if r:
                try:
                    out += os.read(fd, 65536)
                except OSError:
                    return

    try:
        read_for(1.5)
        # a loaded machine can take more than the default 5 s to start `vcas ecu`
        hil = subprocess.Popen(vcas + ["hil", "run", "ccrs", "--bus", "socketcan:vcan0",
                                       "--out", str(tmp_path / "hil"), "--no-plot",
                                       "--bench", "ecu_start_timeout_s=60"],
                               cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 120
        while hil.poll() is None and time.monotonic() < deadline:
            read_for(0.5)  # keep draining the pty so the monitor never blocks on its output
        if hil.poll() is None:
            hil.kill()
        _, hil_err = hil.communicate(timeout=30)
        assert hil.returncode == 0, hil_err[-2000:]
        read_for(1.5)
        os.write(fd, b"\x03")
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            read_for(0.2)
            done, st = os.waitpid(pid, os.WNOHANG)
            if done:
                status = st
                break
        assert status is not None, "monitor did not end on Ctrl-C"
        assert os.waitstatus_to_exitcode(status) == 0
    finally:
        if status is None:
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ChildProcessError, ProcessLookupError, OSError):
                pass
        os.close(fd)
    text = out.decode("utf-8", "replace")
    last = _last_block(text)
    for name in ("VCAS_BRAKE_REQUEST", "BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS", "VCAS_HEARTBEAT"):
        assert name in last, last
    # CCRs brakes once: one brake request ended (the timeline shows the last 8 changes only,
    # which on a starved bench can all be ECU_STATE timeouts)
    m = re.search(r"(\d+) brake request\(s\) ended", last)
    assert m and int(m.group(1)) >= 1, last
    assert "ECU_STATE" in last, last
    assert "crc 0 seq 0 rep 0" in last
    assert "monitor interrupted after" in text
    log = (tmp_path / "mon.txt").read_text()
    assert "\x1b" not in log and log.count("--- t = ") >= 3


@pytest.mark.socketcan
@pytest.mark.skipif(not _vcan_up() or shutil.which("candump") is None,
                    reason="needs vcan0 and candump (run in the vcan guest)")
def test_candump_piped_into_decode_is_live():
    """`candump -L vcan0 | vcas trace decode -`: each frame is decoded while candump runs."""
    import can

    from vcas.tracetool.synth import FrameFactory

    dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL)
    dec = subprocess.Popen([PY, "-m", "vcas", "trace", "decode", "-"], cwd=REPO, env=_env(),
                           stdin=dump.stdout, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    dump.stdout.close()
    bus = can.Bus(interface="socketcan", channel="vcan0")
    fac = FrameFactory()
    lines = []
    try:
        time.sleep(0.5)
        for k in range(3):
            f = fac.frame("VCAS_HEARTBEAT", 0.0)
            bus.send(can.Message(arbitration_id=f.arbitration_id, is_extended_id=False, data=f.data))
            deadline = time.monotonic() + 20
            line = ""
            while not line and time.monotonic() < deadline:
                r, _, _ = select.select([dec.stdout], [], [], 0.2)
                if r:
                    line = dec.stdout.readline()
            lines.append(line)
            assert "VCAS_HEARTBEAT(" in line and f"COUNTER: {k}," in line, line
    finally:
        bus.shutdown()
        dump.send_signal(signal.SIGINT)
        try:
            dump.wait(timeout=10)
            dec.wait(timeout=20)
        except subprocess.TimeoutExpired:
            dump.kill()
            dec.kill()
    assert dec.returncode == 0
