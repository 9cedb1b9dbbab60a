"""`--bus` means one thing in every command: the CAN bus, `--bus INTERFACE[:CHANNEL]` being the
short form of `-i/-c`. And `vcas hil run ccrs -c vcan0` (no -i) runs on SocketCAN vcan0, or says
why not; it used to run silently on a private virtual bus called vcan0."""
from __future__ import annotations

import uuid

import can
import cv2
import numpy as np
import pytest
from conftest import drain, socketcan_available

from vcas.cli import build_parser, main
from vcas.cli.busargs import split_bus_spec
from vcas.cli.hil import _bench_bus
from vcas.errors import UserError


@pytest.mark.parametrize("spec, parts", [
    ("socketcan:vcan0", ("socketcan", "vcan0")), ("virtual", ("virtual", None)),
    (" slcan:/dev/ttyACM0@115200 ", ("slcan", "/dev/ttyACM0@115200")),
    (True, (None, None)), (None, (None, None)), ("", (None, None)),
])
def test_split_bus_spec(spec, parts):
    assert split_bus_spec(spec) == parts


def _hil_args(*argv):
    return build_parser().parse_args(["hil", "run", "ccrs", *argv])


@pytest.mark.parametrize("argv, bus", [
    ([], (None, None)),  # the bench's fresh virtual bus
    (["--bus"], (None, None)),
    (["--bus", "virtual"], ("virtual", None)),
    (["-c", "vcan0"], ("socketcan", "vcan0")),  # the case
    (["--bus", "socketcan:vcan0"], ("socketcan", "vcan0")),
    (["-i", "socketcan", "-c", "vcan1"], ("socketcan", "vcan1")),
    (["--bus", "socketcan:vcan0", "-c", "vcan1"], ("socketcan", "vcan1")),  # -c wins
])
def test_hil_bus_selection(argv, bus):
    assert _bench_bus(_hil_args(*argv)) == bus


@pytest.mark.parametrize("argv", [["-i", "virtual", "-c", "vcan0"], ["--bus", "virtual:x"],
                                  ["--bus", "virtual", "-c", "vcan0"]])
def test_a_channel_on_the_bench_s_virtual_bus_is_refused(argv):
    with pytest.raises(UserError, match="virtual bus is in-process and takes no channel"):
        _bench_bus(_hil_args(*argv))


@pytest.mark.skipif(socketcan_available(), reason="here vcan0 exists and the run would go ahead")
def test_vcas_hil_run_with_only_a_channel_goes_to_socketcan(tmp_path, capsys):
    rc = main(["hil", "run", "ccrs", "-c", "vcan0", "--out", str(tmp_path / "o"), "--no-plot"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1
    # taken as SocketCAN: the bench's check of the link names the bus it was given (this
    # kernel has no vcan0; in the guest the run itself would go ahead on vcan0)
    assert err[0].startswith("vcas hil: error: --bus socketcan:vcan0: vcan0 "), err


def test_vcas_hil_run_channel_on_virtual_is_one_line(tmp_path, capsys):
    rc = main(["hil", "run", "ccrs", "-i", "virtual", "-c", "vcan0", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == ["vcas hil: error: -c vcan0: the bench's virtual bus is in-process "
                               "and takes no channel; for SocketCAN give -i socketcan -c vcan0 "
                               "(or --bus socketcan:vcan0)"]
    assert not (tmp_path / "o").exists()


def _video(path):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 180))
    for _ in range(5):
        w.write(np.full((180, 320, 3), 40, np.uint8))
    w.release()
    return str(path)


@pytest.mark.parametrize("form", ["spec", "flags"])
def test_vcas_run_bus_spec_is_the_short_form_of_i_and_c(tmp_path, capsys, form):
    channel = f"busflag-{uuid.uuid4().hex[:8]}"
    video = _video(tmp_path / "v.mp4")
    bus_args = (["--bus", f"virtual:{channel}"] if form == "spec"
                else ["--bus", "-i", "virtual", "-c", channel])
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        rc = main(["run", "--source", video, *bus_args, "--pwm", "sim", "-q"])
        frames = drain(listener)
    finally:
        listener.shutdown()
    assert rc == 0, capsys.readouterr().err
    assert frames, "no frame on the channel the spec named"


def test_vcas_run_bare_bus_still_parses_as_a_switch():
    args = build_parser().parse_args(["run", "--source", "x.mp4", "--bus", "--pwm", "sim"])
    assert args.bus is True and args.pwm == "sim"
    assert build_parser().parse_args(["run", "--source", "x.mp4"]).bus is False
