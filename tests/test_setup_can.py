"""deploy/setup-can.sh checks everything before it touches the link: `setup-can.sh vcan0` (without
--vcan) used to set vcan0 down first and fail afterwards. Tested with a fake `ip` and `modprobe`
on PATH that log every call, and a fake /sys/class/net (SETUP_CAN_SYSFS_NET): no root, no CAN."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SETUP = REPO / "deploy" / "setup-can.sh"

FAKE_IP = """#!/bin/bash
echo "ip $*" >> "$FAKE_LOG"
if [[ "$*" == "-details -json link show dev "* ]]; then
    name=${*: -1}
    kind=$(cat "$FAKE_SYSFS/$name/kind" 2>/dev/null) || exit 1
    echo "[{\\"ifname\\":\\"$name\\",\\"linkinfo\\":{\\"info_kind\\":\\"$kind\\"}}]"
fi
exit 0
"""


@pytest.fixture
def fake(tmp_path):
    """PATH with a logging `ip` and `modprobe`; a sysfs with vcan0 (vcan), can0 (a controller)
    and eth0 (not CAN)."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "ip").write_text(FAKE_IP)
    (bin_ / "modprobe").write_text('#!/bin/bash\necho "modprobe $*" >> "$FAKE_LOG"\n')
    for f in bin_.iterdir():
        f.chmod(0o755)
    sysfs = tmp_path / "net"
    for name, type_, kind in (("vcan0", "280", "vcan"), ("can0", "280", "can"),
                              ("eth0", "1", "")):
        d = sysfs / name
        d.mkdir(parents=True)
        (d / "type").write_text(type_ + "\n")
        (d / "operstate").write_text("unknown\n")
        if kind:
            (d / "kind").write_text(kind)
    log = tmp_path / "calls.log"
    log.touch()
    env = dict(os.environ, PATH=f"{bin_}:{os.environ['PATH']}", FAKE_LOG=str(log),
               FAKE_SYSFS=str(sysfs), SETUP_CAN_SYSFS_NET=str(sysfs))

    def run(*args):
        r = subprocess.run(["bash", str(SETUP), *args], capture_output=True, text=True,
                           env=env, timeout=30)
        return r, log.read_text().splitlines()

    return run


def _changes(calls):
    """The calls that change something (everything but the read-only `ip ... show`)."""
    return [c for c in calls if not c.startswith("ip -details -json link show")]


@pytest.mark.parametrize("args, fragment", [
    (["vcan0"], "vcan0 is a virtual CAN interface: use --vcan vcan0"),
    (["--vcan", "can0"], "can0 exists and is not a virtual CAN interface (can): drop --vcan"),
    (["--vcan", "eth0"], "eth0 exists and is not a virtual CAN interface (other): drop --vcan"),
    (["eth0"], "eth0 is not a CAN interface"),
    (["vcan0", "--bitrate", "fast"], "--bitrate must be an integer"),
    (["can0", "--restart-ms", "-1"], "--restart-ms must be a non-negative integer"),
])
def test_a_wrong_channel_or_argument_leaves_the_link_untouched(fake, args, fragment):
    r, calls = fake(*args)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"setup-can.sh: error: {fragment}"), r.stderr
    assert _changes(calls) == []  # not set down, no module loaded


@pytest.mark.skipif(os.geteuid() != 0, reason="the script itself refuses to change links as non-root")
def test_a_can_controller_is_set_down_configured_and_up(fake):
    r, calls = fake("can0", "--bitrate", "250000")
    assert r.returncode == 0, r.stderr
    assert _changes(calls) == ["modprobe can_raw", "ip link set can0 down",
                               "ip link set can0 type can bitrate 250000 restart-ms 100",
                               "ip link set can0 txqueuelen 1000", "ip link set can0 up"]
    assert r.stdout.strip() == "setup-can.sh: can0 up at 250000 bit/s, restart-ms 100 (operstate unknown)"


@pytest.mark.skipif(os.geteuid() != 0, reason="the script itself refuses to change links as non-root")
def test_an_existing_vcan_is_brought_up_with_vcan(fake):
    r, calls = fake("--vcan", "vcan0")
    assert r.returncode == 0, r.stderr
    assert _changes(calls) == ["modprobe vcan", "ip link set vcan0 up"]


@pytest.mark.skipif(os.geteuid() == 0, reason="needs a non-root user")
def test_non_root_is_refused_after_the_checks_before_any_change(fake):
    r, calls = fake("can0")
    assert r.returncode == 1 and "must run as root" in r.stderr and _changes(calls) == []


def test_the_fake_ip_speaks_iproute2_json(fake, tmp_path):
    """The kind comes from `ip -details -json link show dev CH` as iproute2 prints it."""
    out = subprocess.run([str(tmp_path / "bin" / "ip"), "-details", "-json", "link", "show",
                          "dev", "vcan0"], capture_output=True, text=True, timeout=10,
                         env=dict(os.environ, FAKE_LOG=str(tmp_path / "x.log"),
                                  FAKE_SYSFS=str(tmp_path / "net"))).stdout
    assert json.loads(out)[0]["linkinfo"]["info_kind"] == "vcan"
