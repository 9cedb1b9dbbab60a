"""`vcas doctor` against fake machine trees and on this machine, plus the deploy/ files."""
from __future__ import annotations

import configparser
import dataclasses
import importlib.machinery
import re
import shlex
import shutil
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from actuation.can_requester import CanConfig
from actuation.pwm import PwmConfig
from vcas.cli import build_parser, main
from vcas.cli.doctor import (Machine, check_cameras, check_can, check_dbc, check_cuda, check_gpio, check_model,
                             check_pwm, run_checks)
from vcas.detect import DetectorConfig
from vcas.ingest import IngestConfig

REPO = Path(__file__).resolve().parents[1]
LINE = re.compile(r"^\[( OK |FAIL|SKIP)\] [a-z][a-z ]*[a-z]: \S")


@pytest.fixture
def machine(tmp_path):
    (tmp_path / "dev").mkdir()
    (tmp_path / "sys" / "class" / "pwm").mkdir(parents=True)
    (tmp_path / "sys" / "class" / "net").mkdir(parents=True)
    return Machine(dev=tmp_path / "dev", sys_class=tmp_path / "sys" / "class", ip_cmd=None,
                   nvidia_smi=None, check_torch=False, camera_timeout_s=0.5)


def net(machine, name, up=True, operstate="up"):
    d = machine.sys_class / "net" / name
    d.mkdir()
    (d / "flags").write_text("0x1003\n" if up else "0x1002\n")
    (d / "operstate").write_text(operstate + "\n")


def fake_ip(tmp_path, json_text: str) -> str:
    script = tmp_path / "ip"
    script.write_text(f"#!/bin/sh\ncat <<'EOF'\n{json_text}\nEOF\n")
    script.chmod(0o755)
    return str(script)


# -- single checks ------------------------------------------------------------------------------
def test_gpio(machine):
    r = check_gpio(machine)
    assert r.status == "FAIL" and "gpiochip0 not found" in r.detail and r.fix
    (machine.dev / "gpiochip0").write_text("")
    assert check_gpio(machine).status == "OK"  # root here: access and group are given


def test_pwm_jetson_pin_needs_its_pwmchip_and_jetson_gpio(machine, tmp_path, monkeypatch):
    cfg = PwmConfig(backend="jetson", pin=33)
    r = check_pwm(cfg, machine)
    assert r.status == "FAIL" and "32c0000.pwm" in r.detail and "jetson-io" in r.fix
    # what the kernel shows once the controller is enabled: pwmchipN/device -> .../32c0000.pwm
    target = tmp_path / "devices" / "platform" / "32c0000.pwm"
    target.mkdir(parents=True)
    chip = machine.sys_class / "pwm" / "pwmchip3"
    chip.mkdir()
    (chip / "device").symlink_to(target)
    monkeypatch.setitem(sys.modules, "Jetson.GPIO", None)
    r = check_pwm(cfg, machine)
    assert r.status == "FAIL" and "Jetson.GPIO is not installed" in r.detail
    pkg = types.ModuleType("Jetson")
    pkg.__spec__ = importlib.machinery.ModuleSpec("Jetson", None, is_package=True)
    gpio = types.ModuleType("Jetson.GPIO")
    gpio.__spec__ = importlib.machinery.ModuleSpec("Jetson.GPIO", None)
    monkeypatch.setitem(sys.modules, "Jetson", pkg)
    monkeypatch.setitem(sys.modules, "Jetson.GPIO", gpio)
    r = check_pwm(cfg, machine)
    assert r.status == "OK" and "pwmchip3" in r.detail
    assert check_pwm(PwmConfig(backend="jetson", pin=15), machine).status == "FAIL"  # 3280000.pwm


def test_pwm_sysfs_and_sim(machine, tmp_path):
    root = tmp_path / "pwmroot"
    cfg = PwmConfig(backend="sysfs", chip=1, sysfs_root=str(root))
    assert check_pwm(cfg, machine).status == "FAIL"
    (root / "pwmchip1").mkdir(parents=True)
    (root / "pwmchip1" / "export").write_text("")
    assert check_pwm(cfg, machine).status == "OK"
    assert check_pwm(PwmConfig(), machine).status == "SKIP"


def test_dbc_check_loads_the_configured_dbc_with_the_contract(tmp_path):
    assert check_dbc(CanConfig()).status == "OK"  # the packaged dbc/vcas.dbc
    from dbc import DBC_PATH
    bad = tmp_path / "no_ttc.dbc"
    bad.write_text("".join(ln for ln in DBC_PATH.read_text().splitlines(keepends=True)
                           if not (ln.startswith(" SG_ TTC ") or " 256 TTC " in ln)))
    r = check_dbc(CanConfig(dbc_path=str(bad)))
    assert r.status == "FAIL" and "lacks required signal TTC" in r.detail and "dbc_path" in r.fix
    r = check_dbc(CanConfig(dbc_path=str(tmp_path / "missing.dbc")))
    assert r.status == "FAIL" and "not found" in r.detail


def test_can_link_states(machine, tmp_path):
    cfg = CanConfig(interface="socketcan", channel="can0")
    r = check_can(cfg, machine)
    assert r.status == "FAIL" and "can0 does not exist" in r.detail and "setup-can.sh can0" in r.fix
    net(machine, "can0", up=False, operstate="down")
    r = check_can(cfg, machine)
    assert r.status == "FAIL" and "is down" in r.detail and r.fix.startswith("sudo deploy/setup-can.sh can0")


@pytest.mark.parametrize("bitrate,state,status", [(500000, "ERROR-ACTIVE", "OK"), (250000, "ERROR-ACTIVE", "FAIL"),
                                                  (500000, "BUS-OFF", "FAIL")])
def test_can_bitrate_from_ip_details(machine, tmp_path, bitrate, state, status):
    net(machine, "can0")
    js = ('[{"ifname":"can0","linkinfo":{"info_kind":"can","info_data":{"state":"%s",'
          '"bittiming":{"bitrate":%d,"sample_point":"0.875"}}}}]' % (state, bitrate))
    m = dataclasses.replace(machine, ip_cmd=fake_ip(tmp_path, js))
    r = check_can(CanConfig(interface="socketcan", channel="can0"), m)
    assert r.status == status, r.line()
    if bitrate != 500000:
        assert "250000" in r.detail and "--bitrate 500000" in r.fix


def test_can_vcan_and_other_interfaces(machine):
    net(machine, "vcan0", operstate="unknown")
    assert check_can(CanConfig(interface="socketcan", channel="vcan0"), machine).status == "OK"
    assert check_can(CanConfig(interface="virtual", channel="x"), machine).status == "SKIP"
    assert check_can(CanConfig(), machine).status == "FAIL"


class FakeCapture:
    def __init__(self, arg, mode="ok"):
        self.mode = mode

    def isOpened(self):  # noqa: N802 - OpenCV's name
        return self.mode != "closed"

    def read(self):
        if self.mode == "hang":
            time.sleep(2.0)
        if self.mode == "noframe":
            return False, None
        return True, np.zeros((720, 1280, 3), np.uint8)

    def release(self):
        pass


@pytest.mark.parametrize("mode,status,fragment", [("ok", "OK", "delivers 1280x720"),
                                                  ("closed", "FAIL", "cannot open"),
                                                  ("noframe", "FAIL", "no frame"),
                                                  ("hang", "FAIL", "no frame within 0.5 s")])
def test_cameras_are_opened_with_a_timeout(machine, mode, status, fragment):
    (machine.dev / "video0").write_text("")
    m = dataclasses.replace(machine, capture_factory=lambda arg: FakeCapture(arg, mode))
    t0 = time.monotonic()
    (r,) = check_cameras(IngestConfig(sources=("0",)), m)
    assert time.monotonic() - t0 < 1.5
    assert r.status == status and fragment in r.detail and r.name == "camera left"


def test_cameras_missing_device_and_none_configured(machine):
    rs = check_cameras(IngestConfig(sources=("0", "/dev/video7")), machine)
    assert [r.status for r in rs] == ["FAIL", "FAIL"] and "video0 not found" in rs[0].detail
    assert check_cameras(IngestConfig(), machine)[0].status == "SKIP"


def test_model_files(tmp_path):
    d = tmp_path / "rtdetr"
    spec = f"rtdetr:{d}"
    assert "not found" in check_model(DetectorConfig(spec=spec)).detail
    d.mkdir()
    assert "config.json missing" in check_model(DetectorConfig(spec=spec)).detail
    (d / "config.json").write_text("{}")
    assert check_model(DetectorConfig(spec=spec)).status == "FAIL"  # no weights
    (d / "model.safetensors").write_bytes(b"\0" * 16)
    assert check_model(DetectorConfig(spec=spec)).status == "OK"
    assert check_model(DetectorConfig(spec=f"onnx:{tmp_path}/m.onnx")).status == "FAIL"
    assert check_model(DetectorConfig()).status == "SKIP"


def test_cuda_without_torch(machine):
    r = check_cuda(machine)
    assert r.status == "FAIL" and r.fix
    (machine.dev / "nvhost-ctrl-gpu").write_text("")
    assert check_cuda(machine).status == "OK"


# -- whole runs --------------------------------------------------------------------------------
def test_bad_config_is_a_fail_line_and_the_other_checks_still_run(machine, tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[pwm]\nbackend = "jetson"\npin = 12\n[policy]\nmin_hold_secs = 1\n')
    results = run_checks(str(p), machine)
    first = results[0]
    assert first.status == "FAIL" and first.name == "config"
    assert "[policy] unknown key 'min_hold_secs'" in first.detail and "(+1 more)" in first.detail
    assert {r.name: r.status for r in results}["pwm"] == "SKIP"  # its section is invalid
    assert [r.name for r in results][1:3] == ["gpio", "pwm"]


def test_missing_config_file(machine, tmp_path):
    results = run_checks(str(tmp_path / "nope.toml"), machine)
    assert results[0].status == "FAIL" and "config file not found" in results[0].detail


def test_a_ready_bench_passes(machine, tmp_path):
    net(machine, "vcan0", operstate="unknown")
    (machine.dev / "gpiochip0").write_text("")
    (machine.dev / "nvhost-ctrl-gpu").write_text("")
    results = run_checks(str(REPO / "configs" / "bench-vcan.toml"), machine)
    assert all(r.status in ("OK", "SKIP") for r in results), [r.line() for r in results]


def test_on_this_machine_clear_failures_and_exit_1(capsys):
    rc = main(["doctor", "--config", str(REPO / "configs" / "jetson-orin-nano.toml"),
               "--camera-timeout-s", "1"])
    out, err = capsys.readouterr()
    lines = out.strip().splitlines()
    assert rc == 1 and "Traceback" not in out + err
    assert all(LINE.match(line) for line in lines[:-1]), lines
    fails = [line for line in lines if line.startswith("[FAIL]")]
    assert all(" -> fix: " in line for line in fails)
    names = {line.split("]", 1)[1].split(":")[0].strip() for line in fails}
    assert {"gpio", "pwm", "can", "model", "cuda"} <= names
    assert lines[-1].startswith("vcas doctor: ") and "failed" in lines[-1]


def test_cli_bad_option_is_one_line(capsys):
    assert main(["doctor", "--camera-timeout-s", "0"]) == 2
    assert capsys.readouterr().err.strip() == "vcas doctor: error: --camera-timeout-s must be > 0"


# -- deploy/ files -----------------------------------------------------------------------------
SETUP = REPO / "deploy" / "setup-can.sh"


def setup_can(*args):
    return subprocess.run(["bash", str(SETUP), *args], capture_output=True, text=True, timeout=10)


def test_setup_can_default_is_can0_at_500k():
    r = setup_can("--dry-run")
    assert r.returncode == 0
    assert r.stdout.splitlines() == ["ip link set can0 down",
                                     "ip link set can0 type can bitrate 500000 restart-ms 100",
                                     "ip link set can0 txqueuelen 1000", "ip link set can0 up"]


def test_setup_can_vcan_bench():
    r = setup_can("--vcan", "vcan3", "--dry-run")
    assert r.returncode == 0 and r.stdout.splitlines()[-2:] == ["ip link add dev vcan3 type vcan",
                                                                "ip link set vcan3 up"]


@pytest.mark.parametrize("args,fragment", [(["--bitrate", "fast"], "--bitrate must be an integer"),
                                           (["--bitrate"], "--bitrate needs a value"),
                                           (["--frobnicate"], "unknown option '--frobnicate'"),
                                           (["can0", "can1"], "only one CHANNEL"),
                                           (["bad/name"], "invalid interface name")])
def test_setup_can_usage_errors(args, fragment):
    r = setup_can("--dry-run", *args)
    assert r.returncode == 2 and r.stderr.startswith(f"setup-can.sh: error: {fragment}")


def test_setup_can_missing_interface_is_one_line():
    r = setup_can("canX9")
    assert r.returncode == 1 and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and "canX9 does not exist" in r.stderr


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed")
def test_setup_can_is_shellcheck_clean():
    subprocess.run(["shellcheck", str(SETUP)], check=True, timeout=30)


def test_systemd_unit():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(REPO / "deploy" / "vcas.service")
    svc = unit["Service"]
    assert svc["User"] == "vcas" and {"gpio", "dialout"} <= set(svc["SupplementaryGroups"].split())
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/bin/vcas") and argv[1] == "run"
    args = build_parser().parse_args(argv[1:])
    assert args.config == "/etc/vcas/jetson-orin-nano.toml"
    # the deployed gateway must actuate: CAN requests and the PWM pin of the config
    assert args.bus and args.pwm is None
    from vcas.config import load_app_config
    assert load_app_config(REPO / "configs" / "jetson-orin-nano.toml").pwm.backend == "jetson"
    assert svc["Restart"] == "on-failure" and float(svc["RestartSec"]) > 0
    assert svc["KillSignal"] == "SIGTERM" and 0 < float(svc["TimeoutStopSec"]) <= 30
    assert "setup-can.sh can0" in svc["ExecStartPre"] and svc["ExecStartPre"].startswith("+")
    assert "can0" in unit["Unit"]["After"]
    assert unit["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.socketcan
def test_socketcan_setup_script_and_doctor_in_the_guest():
    r = setup_can("--vcan", "vcan5")
    assert r.returncode == 0, r.stderr
    try:
        m = Machine(check_torch=False, nvidia_smi=None)
        assert check_can(CanConfig(interface="socketcan", channel="vcan5"), m).status == "OK"
        assert check_can(CanConfig(interface="socketcan", channel="vcan0"), m).status == "OK"
        subprocess.run(["ip", "link", "set", "vcan5", "down"], check=True)
        r = check_can(CanConfig(interface="socketcan", channel="vcan5"), m)
        assert r.status == "FAIL" and "is down" in r.detail
    finally:
        subprocess.run(["ip", "link", "del", "vcan5"], check=False)
