"""Any DBC, several at once: a second DBC (tests/data/chassis_e2e.dbc, E2E declared the V-CAS
way) beside ours, its KCD twin through cantools, decode and plot of any signal by name, and
``-`` reading a candump log from standard input (a pipe, and a pipe kept open: live)."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import cantools
import pytest

from dbc import DBC_PATH, e2e
from vcas.tracetool import TraceError, decode_lines, inspect_trace, load_dbcs, plot_trace
from vcas.tracetool.synth import FrameFactory

from test_trace_timing import T0, write_log

DATA = Path(__file__).parent / "data"
CHASSIS = DATA / "chassis_e2e.dbc"
CHASSIS_KCD = DATA / "chassis_e2e.kcd"
REPO = Path(__file__).resolve().parents[1]


def _steering(n: int, t0: float = T0, corrupt=(), channel="can1"):
    db = cantools.database.load_file(str(CHASSIS))
    msg = db.get_message_by_name("STEERING")
    out = []
    for k in range(n):
        raw = msg.encode({"CRC": 0, "COUNTER": 0, "STEER_ANGLE": -12.5 + k * 0.1,
                          "STEER_RATE": k, "EPS_STATE": "ACTIVE"}, strict=False)
        data = bytearray(e2e.protect(msg, raw, k % 16))
        if k in corrupt:
            data[0] ^= 0xFF
        out.append((t0 + 0.010 * k, msg.frame_id, bytes(data), channel))
    return out


def _mixed(tmp_path, db, corrupt=()):
    fac = FrameFactory(db)
    frames = []
    for k in range(100):
        f = fac.frame("BRAKE_ECU_STATUS", T0 + 0.010 * k + 0.002, channel="can0")
        frames.append((f.timestamp_s, f.arbitration_id, f.data, "can0"))
    frames += _steering(100, corrupt=corrupt)
    frames += [(T0 + 0.050 * k + 0.004, 0x3A0, bytes([0x2C, 0x11, 0, 0]), "can1") for k in range(20)]
    frames.sort(key=lambda f: f[0])
    return write_log(tmp_path / "mixed.log", frames)


def test_e2e_is_checked_in_a_second_dbc(tmp_path, db):
    path = _mixed(tmp_path, db, corrupt={10, 50})
    r = inspect_trace(path, load_dbcs([DBC_PATH, CHASSIS]))
    by = {m.name: m for m in r.messages}
    assert set(by) == {"BRAKE_ECU_STATUS", "STEERING", "PARK_ASSIST"}
    assert by["STEERING"].dbc == str(CHASSIS)
    assert by["STEERING"].e2e["checked"] == 100 and by["STEERING"].e2e["crc_errors"] == 2
    assert by["PARK_ASSIST"].e2e is None  # no E2E_DataIDList: not checked
    assert by["BRAKE_ECU_STATUS"].e2e["crc_errors"] == 0
    assert r.violations["e2e_crc"] == 2
    assert by["PARK_ASSIST"].timing["nominal_cycle_ms"] == 50
    assert by["PARK_ASSIST"].timing["nominal_from"] == "dbc"
    assert not r.unknown_ids


def test_decode_with_two_dbcs(tmp_path, db):
    path = _mixed(tmp_path, db)
    lines = list(decode_lines(path, load_dbcs([DBC_PATH, CHASSIS])))
    steer = [ln for ln in lines if "STEERING(" in ln]
    assert len(steer) == 100
    assert "STEER_ANGLE: -12.5 deg" in steer[0] and "EPS_STATE: ACTIVE" in steer[0]
    assert sum("BRAKE_ECU_STATUS(" in ln for ln in lines) == 100
    assert sum("PARK_ASSIST(" in ln and "DIST_REAR: 3.0 m" in ln for ln in lines) == 20
    only_ours = list(decode_lines(path, load_dbcs([DBC_PATH])))
    assert sum("Unknown frame id 200" in ln for ln in only_ours) == 100


def test_kcd_through_cantools_decodes_the_same(tmp_path, db):
    path = _mixed(tmp_path, db)
    a = [ln for ln in decode_lines(path, load_dbcs([CHASSIS])) if "STEERING(" in ln]
    b = [ln for ln in decode_lines(path, load_dbcs([CHASSIS_KCD])) if "STEERING(" in ln]
    assert a == b and len(a) == 100
    r = inspect_trace(path, load_dbcs([CHASSIS_KCD]))
    assert {b["channel"]: b["bitrate_bps"] for b in r.bus_load}["can1"] == 250_000


def test_broken_arxml_and_kcd_are_one_line(tmp_path):
    for name, text in (("x.arxml", "<AUTOSAR><oops"), ("x.kcd", "\x00\x01 not xml")):
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(TraceError) as exc:
            load_dbcs([p])
        msg = str(exc.value)
        assert "\n" not in msg and f"cannot load {name.split('.')[1].upper()}" in msg
        assert msg.isprintable()
    with pytest.raises(TraceError, match="no such file"):
        load_dbcs([tmp_path / "none.arxml"])


def test_plot_any_signal_of_a_second_dbc(tmp_path, db):
    path = _mixed(tmp_path, db, corrupt={3})
    res = plot_trace(path, load_dbcs([DBC_PATH, CHASSIS]), tmp_path / "s.png",
                     ["STEERING.STEER_ANGLE,STEERING.STEER_RATE", "PARK_ASSIST.DIST_REAR",
                      "BRAKE_ECU_STATUS.ECU_STATE"])
    assert res.samples == {"STEERING.STEER_ANGLE": 99, "STEERING.STEER_RATE": 99,
                           "PARK_ASSIST.DIST_REAR": 20, "BRAKE_ECU_STATUS.ECU_STATE": 100}
    assert res.frames_skipped == 1  # the CRC error is not plotted
    with pytest.raises(TraceError, match="message STEERING has no signal NOPE"):
        plot_trace(path, load_dbcs([DBC_PATH, CHASSIS]), tmp_path / "s.png", ["STEERING.NOPE"])


# -- `-`: a candump log on standard input ----------------------------------------------------
def _vcas(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "vcas", *args], env=env, cwd=REPO, **kw)


def test_decode_stdin_from_a_pipe(tmp_path, db):
    path = _mixed(tmp_path, db)
    text = path.read_text()
    p = _vcas("trace", "decode", "-", "--dbc", str(DBC_PATH), "--dbc", str(CHASSIS),
              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate(text, timeout=60)
    assert p.returncode == 0, err
    want = list(decode_lines(path, load_dbcs([DBC_PATH, CHASSIS])))
    assert out.splitlines() == want


def test_decode_stdin_default_format_and_empty_input(tmp_path):
    p = _vcas("trace", "decode", "-", stdin=subprocess.PIPE, stdout=subprocess.PIPE,
              stderr=subprocess.PIPE, text=True)
    out, err = p.communicate((DATA / "candump_default.log").read_text(), timeout=60)
    assert p.returncode == 0 and "VCAS_BRAKE_REQUEST(" in out
    p = _vcas("trace", "decode", "-", stdin=subprocess.PIPE, stdout=subprocess.PIPE,
              stderr=subprocess.PIPE, text=True)
    out, err = p.communicate("", timeout=60)
    assert p.returncode == 2 and err.strip() == ("vcas trace: error: -: no CAN frames on "
                                                  "standard input (candump-L)")


def test_decode_stdin_is_live(tmp_path, db):
    """A line written into a pipe that stays open is decoded before the pipe closes."""
    fac = FrameFactory(db)
    p = _vcas("trace", "decode", "-", stdin=subprocess.PIPE, stdout=subprocess.PIPE,
              stderr=subprocess.PIPE, text=True, bufsize=1)
    try:
        for k in range(3):
            f = fac.frame("VCAS_HEARTBEAT", T0 + 0.1 * k)
            p.stdin.write(f"({f.timestamp_s:.6f}) vcan0 {f.arbitration_id:03X}#{f.data.hex().upper()}\n")
            p.stdin.flush()
            deadline = time.monotonic() + 30
            line = ""
            import selectors

            sel = selectors.DefaultSelector()
            sel.register(p.stdout, selectors.EVENT_READ)
            while not line and time.monotonic() < deadline:
                if sel.select(timeout=0.5):
                    line = p.stdout.readline()
            sel.close()
            assert f"COUNTER: {k}," in line and "VCAS_HEARTBEAT(" in line, line
    finally:
        p.stdin.close()
        p.wait(timeout=30)
    assert p.returncode == 0
