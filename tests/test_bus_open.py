"""No CAN interface set anywhere (no -i, no [can] interface, no CAN_INTERFACE, no can.conf): every
command that opens a bus says so in one line instead of python-can's 'Unknown interface type
"None"'."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from actuation.bus import NO_INTERFACE, BusOpenError, open_bus
from vcas.cli import main


@pytest.fixture
def no_can_settings(tmp_path, monkeypatch):
    """python-can's environment and config files empty: HOME is an empty directory."""
    for key in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(key, raising=False)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    import can.util

    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/can.conf", "~/.can", "~/.canrc"])
    return home


def test_open_bus_without_any_interface(no_can_settings):
    with pytest.raises(BusOpenError) as err:
        open_bus(channel="vcan0")
    assert str(err.value) == NO_INTERFACE
    assert str(err.value).startswith("no CAN interface: give -i/--interface, CAN_INTERFACE or can.conf")


def test_an_interface_from_can_conf_is_still_used(no_can_settings):
    (no_can_settings / "can.conf").write_text("[default]\ninterface = virtual\nchannel = cfg-x\n")
    bus = open_bus()
    try:
        assert "cfg-x" in bus.channel_info
    finally:
        bus.shutdown()


def test_an_unknown_name_from_the_environment_is_still_named(no_can_settings, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "vcan")
    with pytest.raises(BusOpenError, match=r'Unknown interface type "vcan" in \$CAN_INTERFACE'):
        open_bus()


def _one_error_line(capsys, prog):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0] == f"{prog}: error: {NO_INTERFACE}", err


def test_vcas_ecu_without_any_interface(no_can_settings, capsys):
    assert main(["ecu", "--duration-s", "0.1"]) == 1
    _one_error_line(capsys, "vcas ecu")


def test_vcas_ecu_with_a_config_file_that_names_no_interface(no_can_settings, tmp_path, capsys):
    cfg = tmp_path / "vcas.toml"
    cfg.write_text('[can]\nchannel = "vcan0"\n')
    assert main(["ecu", "--config", str(cfg), "--duration-s", "0.1"]) == 1
    _one_error_line(capsys, "vcas ecu")


def test_vcas_run_bus_without_any_interface(no_can_settings, tmp_path, capsys):
    video = tmp_path / "v.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 180))
    for _ in range(3):
        w.write(np.full((180, 320, 3), 40, np.uint8))
    w.release()
    assert main(["run", "--source", str(video), "--bus", "--pwm", "sim", "-q"]) == 1
    _one_error_line(capsys, "vcas run")
