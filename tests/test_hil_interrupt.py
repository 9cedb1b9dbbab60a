"""What a user meets at the edges of `vcas hil run` / `vcas hil sweep`: Ctrl-C (a real SIGINT to
the CLI process), an --out on a read-only file system, a SocketCAN channel that is missing or
down. Each is one line and a non-zero exit; an interrupted run leaves a closed, readable trace."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.bus import BenchError, check_link
from hil.trace import read_trace
from vcas.cli import main

REPO = Path(__file__).resolve().parents[1]


def _env():
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _interrupt(argv, out: Path, after_s: float):
    """Start ``vcas ARGV``, SIGINT it ``after_s`` after its trace appeared; (rc, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "vcas", *argv], cwd=REPO, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "trace.log").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no trace.log within 60 s"
            time.sleep(0.05)
        time.sleep(after_s)
        assert proc.poll() is None, "the run ended before the interrupt"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err


@pytest.mark.timeout(120)
@pytest.mark.parametrize("realtime", [True, False], ids=["realtime", "simulated"])
def test_sigint_ends_a_run_with_interrupted_130_and_a_closed_readable_trace(tmp_path, realtime):
    out = tmp_path / "run"
    argv = ["hil", "run", "fa-following-2s", "--set", "duration_s=60", "--no-plot",
            "--out", str(out)] + (["--realtime"] if realtime else [])
    rc, err = _interrupt(argv, out, 1.0)
    lines = err.strip().splitlines()
    assert rc == 130 and len(lines) == 1 and "interrupted at t=" in lines[0], err
    assert "Traceback" not in err and not (out / "report.json").exists()
    t_int = float(lines[0].split("t=")[1].split()[0])
    assert 0.0 < t_int < 60.0
    text = (out / "trace.log").read_text()
    assert text.endswith("\n")  # flushed and closed: no half-written last line
    frames = read_trace(out / "trace.log")
    # every cyclic stream up to the interrupt (3 frames per 10 ms and more), in time order,
    # none after it; the gateway's last frame is its fail-safe NONE on the way out
    assert len(frames) >= 3 * int(t_int / 0.01) * 0.9
    assert all(b.timestamp >= a.timestamp for a, b in zip(frames, frames[1:]))
    assert frames[-1].timestamp <= t_int + 1e-6
    if realtime:
        assert 0.5 < t_int < 10.0  # paced: about the wall time the run had


def _readonly_shell():
    """A shell command prefix that runs inside a user+mount namespace with a read-only tmpfs
    at $RO, or None where this kernel does not allow unprivileged namespaces."""
    if shutil.which("unshare") is None:
        return None
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mkdir -p /tmp/.ro-probe && mount -t "
                            "tmpfs -o ro tmpfs /tmp/.ro-probe && ! touch /tmp/.ro-probe/x"],
                           capture_output=True, timeout=10)
    return probe.returncode == 0


@pytest.mark.timeout(120)
@pytest.mark.parametrize("argv", [["hil", "run", "ccrs", "--no-plot"],
                                  ["hil", "sweep", "euro-ncap", "--only", "fa-following"]],
                         ids=["run", "sweep"])
@pytest.mark.parametrize("sub", ["", "/new/folder"], ids=["existing", "to-make"])
def test_out_on_a_read_only_file_system_is_one_line_and_nothing_runs(tmp_path, argv, sub):
    if not _readonly_shell():
        pytest.skip("no unprivileged user and mount namespaces here (unshare -rm)")
    ro = tmp_path / "ro"
    ro.mkdir()
    cmd = " ".join([sys.executable, "-m", "vcas", *argv, "--out", f"{ro}{sub}"])
    res = subprocess.run(["unshare", "-rm", "sh", "-c",
                          f"mount -t tmpfs -o ro tmpfs {ro} && exec {cmd}"],
                         cwd=REPO, env=_env(), capture_output=True, text=True, timeout=100)
    err = res.stderr.strip()
    assert res.returncode == 2 and len(err.splitlines()) == 1, res.stderr
    assert err.startswith("vcas hil: error: --out") and "Read-only file system" in err


def test_a_socketcan_channel_missing_or_down_is_one_line_as_vcas_doctor_says(tmp_path, capsys):
    net = tmp_path / "net"
    (net / "vcan7").mkdir(parents=True)
    (net / "vcan7" / "flags").write_text("0x1002\n")  # IFF_UP clear
    (net / "vcan7" / "operstate").write_text("down\n")
    with pytest.raises(BenchError, match=r"vcan7 is down \(operstate down; sudo "
                                         r"deploy/setup-can.sh --vcan vcan7\)"):
        check_link("vcan7", net)
    (net / "vcan7" / "flags").write_text("0x1003\n")
    (net / "vcan7" / "operstate").write_text("unknown\n")  # vcan when up
    check_link("vcan7", net)
    # through the CLI, on this machine's own /sys: a channel that does not exist
    rc = main(["hil", "run", "ccrs", "--bus", "socketcan:vcasnope0", "--out", str(tmp_path / "o"),
               "--no-plot"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and len(err.splitlines()) == 1 and "vcasnope0 does not exist" in err
    assert not (tmp_path / "o" / "trace.log").exists()


@pytest.mark.socketcan
@pytest.mark.timeout(60)
def test_vcan0_down_is_one_line_before_anything_runs(tmp_path, capsys):
    subprocess.run(["ip", "link", "set", "down", "vcan0"], check=True, timeout=10)
    try:
        rc = main(["hil", "run", "ccrs", "--bus", "socketcan:vcan0", "--out", str(tmp_path),
                   "--no-plot"])
    finally:
        subprocess.run(["ip", "link", "set", "up", "vcan0"], check=True, timeout=10)
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "vcan0 is down" in err, err
    assert "Traceback" not in err and not (tmp_path / "trace.log").exists()
