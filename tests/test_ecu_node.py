"""The brake ECU on a real python-can bus: EcuNode over ``virtual`` and (marked) SocketCAN vcan0,
the ``vcas ecu`` command in-process and as a separate process answering frames sent by the test.

Every frame is packed by DBC signal name. Virtual channels are unique per test; the socketcan
variants run inside ../shared/tools/run-in-vcan-vm.sh.
"""
from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from conftest import drain, read_lines

from dbc import load_database
from dbc.e2e import check_crc, protect
from firmware_sim import BrakeEcu
from firmware_sim.node import EcuNode

REPO = Path(__file__).resolve().parents[1]
DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
DYN = DB.get_message_by_name("VEHICLE_DYNAMICS")
STATUS = DB.get_message_by_name("BRAKE_ECU_STATUS")
CYCLE_S = 0.010


class Peer:
    """The test's side of the bus: V-CAS requests and vehicle dynamics, packed by signal name."""

    def __init__(self, bus):
        self.bus = bus
        self.req_counter = 0
        self.dyn_counter = 0

    def request(self, mode="NONE", decel=0.0):
        values = {s.name: 0 for s in REQ.signals}
        values.update(REQUEST_MODE=mode, TARGET_DECEL=decel)
        data = protect(REQ, REQ.encode(values, strict=False), self.req_counter)
        self.req_counter = (self.req_counter + 1) % 16
        return can.Message(arbitration_id=REQ.frame_id, data=data, is_extended_id=False)

    def dynamics(self, speed_kmh=50.0):
        values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed_kmh, "EGO_ACCEL": 0.0,
                  "BRAKE_PEDAL": 0.0, "ACCEL_PEDAL": 0.0}
        data = protect(DYN, DYN.encode(values, strict=False), self.dyn_counter)
        self.dyn_counter = (self.dyn_counter + 1) % 16
        return can.Message(arbitration_id=DYN.frame_id, data=data, is_extended_id=False)

    def send_cycle(self, mode="NONE", decel=0.0):
        self.bus.send(self.dynamics())
        self.bus.send(self.request(mode, decel))

    def send_realtime(self, duration_s, schedule, stop=None):
        """Send one cycle every 10 ms on absolute deadlines (late slots skipped, never bursts).
        ``schedule(elapsed_s) -> (mode, decel)``."""
        t0 = time.monotonic()
        k = 0
        while True:
            now = time.monotonic()
            if now - t0 >= duration_s or (stop is not None and stop.is_set()):
                return
            deadline = t0 + k * CYCLE_S
            if now < deadline:
                time.sleep(deadline - now)
                continue
            self.send_cycle(*schedule(now - t0))
            k = max(k + 1, int((time.monotonic() - t0) / CYCLE_S))

    def statuses(self, quiet_s=0.05, within_s=2.0):
        """Status frames until ``quiet_s`` without a frame, ``within_s`` at the latest: a live
        ECU sends every 10 ms and never leaves the bus quiet."""
        return drain(self.bus, quiet_s=quiet_s, within_s=within_s,
                     keep=lambda m: m.arbitration_id == STATUS.frame_id and not m.is_extended_id)


def decode_all(msgs):
    for m in msgs:
        assert len(m.data) == 8 and check_crc(STATUS, bytes(m.data)), m
    return [STATUS.decode(bytes(m.data)) for m in msgs]


def assert_consecutive(decoded):
    counters = [d["COUNTER"] for d in decoded]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:])), counters


def _open(kind, channel):
    if kind == "virtual":
        return can.Bus(interface="virtual", channel=channel)
    return can.Bus(interface="socketcan", channel=channel)


@pytest.fixture(params=["virtual", pytest.param("socketcan", marks=pytest.mark.socketcan)])
def buses(request):
    """(kind, ECU-side bus, test-side bus) on one channel."""
    kind = request.param
    channel = f"ecu-{uuid.uuid4().hex[:12]}" if kind == "virtual" else "vcan0"
    ecu_bus = _open(kind, channel)
    try:
        peer_bus = _open(kind, channel)
    except Exception:
        ecu_bus.shutdown()
        raise
    try:
        yield kind, ecu_bus, peer_bus
    finally:
        ecu_bus.shutdown()
        peer_bus.shutdown()


# -- simulated clock over a real bus -----------------------------------------------------------
def test_tick_answers_requests_over_the_bus(buses):
    _, ecu_bus, peer_bus = buses
    peer = Peer(peer_bus)
    node = EcuNode(ecu_bus, BrakeEcu(DB), clock=lambda: pytest.fail("tick(now_s) given"))
    for k in range(80):
        peer.send_cycle("NONE" if k < 10 else "FULL", 6.0)
        sent = node.tick(now_s=50.0 + k * CYCLE_S)
        assert len(sent) == 1  # one BRAKE_ECU_STATUS per 10 ms tick
    decoded = decode_all(peer.statuses())
    assert len(decoded) == 80
    assert_consecutive(decoded)
    states = [d["ECU_STATE"] for d in decoded]
    assert states[0] == "INIT" and "STANDBY" in states and states[-1] == "ACTIVE"
    last = decoded[-1]
    assert last["REQUEST_ACCEPTED"] == "ACCEPTED" and last["REJECT_REASON"] == "NONE"
    assert last["COMMANDED_DECEL"] == pytest.approx(6.0, abs=0.01)
    assert 4.0 < last["ACTUAL_DECEL"] <= 6.0
    assert last["BRAKE_PRESSURE"] == pytest.approx(10.0 * last["ACTUAL_DECEL"], abs=0.5)
    assert node.stats["tx_frames"] == 80 and node.stats["rx_frames"] == 160


def test_remote_extended_and_foreign_frames_never_brake(buses):
    kind, ecu_bus, peer_bus = buses
    peer = Peer(peer_bus)
    ecu = BrakeEcu(DB)
    node = EcuNode(ecu_bus, ecu)
    for k in range(60):
        peer_bus.send(peer.dynamics())
        good = peer.request("FULL", 9.0)
        peer_bus.send(can.Message(arbitration_id=REQ.frame_id, is_remote_frame=True, dlc=8,
                                  is_extended_id=False))
        peer_bus.send(can.Message(arbitration_id=REQ.frame_id, data=good.data, is_extended_id=True))
        peer_bus.send(can.Message(arbitration_id=REQ.frame_id, data=good.data[:6],
                                  is_extended_id=False))
        peer_bus.send(can.Message(arbitration_id=0x7FF, data=good.data, is_extended_id=False))
        if kind == "virtual":
            peer_bus.send(can.Message(is_error_frame=True, arbitration_id=0x20000004))
        node.tick(now_s=k * CYCLE_S)
        assert ecu.commanded_decel_mps2 == 0.0 and ecu.state != "ACTIVE"
    c = ecu.counters
    assert c["DLC"] >= 2 * 50 and c["IGNORED"] >= 2 * 50 and c["ACCEPTED"] == 0


def test_mute_stops_transmitting_while_the_ecu_keeps_running(buses):
    _, ecu_bus, peer_bus = buses
    peer = Peer(peer_bus)
    node = EcuNode(ecu_bus, BrakeEcu(DB))
    t = 0.0
    for _ in range(10):
        peer.send_cycle()
        node.tick(now_s=t)
        t += CYCLE_S
    before = decode_all(peer.statuses())
    node.mute(True)
    for _ in range(20):
        peer.send_cycle("FULL", 5.0)
        assert node.tick(now_s=t) == []
        t += CYCLE_S
    assert peer.statuses() == []
    assert node.ecu.state == "ACTIVE"  # silent, not dead: "ECU stops answering"
    node.mute(False)
    peer.send_cycle("FULL", 5.0)
    node.tick(now_s=t)
    after = decode_all(peer.statuses())
    assert len(after) == 1 and after[0]["ECU_STATE"] == "ACTIVE"
    assert (after[0]["COUNTER"] - before[-1]["COUNTER"]) % 16 == 21 % 16


def test_state_changes_are_logged(buses, caplog):
    _, ecu_bus, peer_bus = buses
    peer = Peer(peer_bus)
    node = EcuNode(ecu_bus, BrakeEcu(DB))
    with caplog.at_level(logging.INFO, logger="firmware_sim"):
        for k in range(20):
            peer.send_cycle("NONE" if k < 8 else "PARTIAL", 2.0)
            node.tick(now_s=k * CYCLE_S)
    text = caplog.text
    assert "ECU state INIT -> STANDBY" in text and "ECU state STANDBY -> ACTIVE" in text


# -- real-time loop --------------------------------------------------------------------------
@pytest.mark.realtime
def test_background_thread_answers_in_real_time(buses):
    _, ecu_bus, peer_bus = buses
    peer = Peer(peer_bus)
    node = EcuNode(ecu_bus, BrakeEcu(DB))
    node.start()
    try:
        assert node.running
        t0 = time.monotonic()
        peer.send_realtime(0.6, lambda e: ("NONE", 0.0) if e < 0.15 else ("FULL", 8.0))
        elapsed = time.monotonic() - t0
    finally:
        node.stop()
    assert not node.running
    decoded = decode_all(peer.statuses())
    assert len(decoded) >= 0.5 * elapsed / CYCLE_S  # ~100 Hz even on a loaded machine
    assert len(decoded) <= elapsed / CYCLE_S + 5
    assert_consecutive(decoded)
    states = [d["ECU_STATE"] for d in decoded]
    assert "ACTIVE" in states and "FAULT" not in states
    assert max(d["ACTUAL_DECEL"] for d in decoded) > 1.0
    assert node.ecu.counters["SECOND_SENDER"] == 0


def test_run_stops_when_the_bus_is_gone(caplog):
    bus = can.Bus(interface="virtual", channel=f"gone-{uuid.uuid4().hex[:8]}")
    node = EcuNode(bus, BrakeEcu(DB))
    with caplog.at_level(logging.WARNING, logger="firmware_sim"):
        node.start()
        time.sleep(0.05)
        bus.shutdown()
        deadline = time.monotonic() + 2.0
        while node.running and time.monotonic() < deadline:
            time.sleep(0.01)
    assert not node.running and node.bus_lost is not None
    assert sum("CAN bus gone" in r.getMessage() for r in caplog.records) == 1
    node.stop()


class FlakyBus:
    """Duck-typed bus whose receive and send fail now and then, like an overloaded adapter."""

    def __init__(self, fail_every=3):
        self.fail_every = fail_every
        self.calls = 0
        self.sent = []

    def recv(self, timeout=None):
        self.calls += 1
        if self.calls % self.fail_every == 0:
            raise can.CanOperationError("Error receiving: No buffer space available", 105)
        return None

    def send(self, msg, timeout=None):
        if len(self.sent) % 2:
            self.sent.append(None)
            raise can.CanOperationError("Transmit buffer full")
        self.sent.append(msg)


def test_bus_errors_are_logged_once_and_the_node_goes_on(caplog):
    bus = FlakyBus()
    node = EcuNode(bus, BrakeEcu(DB))
    with caplog.at_level(logging.WARNING, logger="firmware_sim"):
        for k in range(30):
            node.tick(now_s=k * CYCLE_S)
    assert node.bus_lost is None and node.stats["ticks"] == 30
    assert node.stats["rx_errors"] == 10 and node.stats["tx_errors"] == 15
    lines = [r.getMessage() for r in caplog.records]
    assert sum("receive error" in m for m in lines) == 1  # not one line per failure
    assert sum("send error" in m for m in lines) == 1


# -- the command ---------------------------------------------------------------------------------
@pytest.mark.realtime  # a 100 Hz peer on the wall clock: a VM stall > 30 ms times the ECU out
def test_vcas_ecu_in_process_answers_on_a_virtual_bus(capsys):
    from vcas.cli import main

    channel = f"cli-{uuid.uuid4().hex[:8]}"
    peer_bus = can.Bus(interface="virtual", channel=channel)
    rc: list[int] = []
    try:
        cli = threading.Thread(target=lambda: rc.append(main(
            ["ecu", "-i", "virtual", "-c", channel, "--duration-s", "0.8", "--verbose"])))
        cli.start()
        time.sleep(0.1)  # let it open its bus; frames sent before that are simply not seen
        peer = Peer(peer_bus)
        peer.send_realtime(0.6, lambda e: ("NONE", 0.0) if e < 0.15 else ("FULL", 5.0))
        cli.join(5.0)
        decoded = decode_all(peer.statuses())
    finally:
        peer_bus.shutdown()
    assert rc == [0]
    out = capsys.readouterr().out
    assert out.startswith("vcas ecu: brake ECU on ")
    # ACTIVE from STANDBY, or from TIMEOUT when a stall of the peer's thread timed it out first
    assert re.search(r"ECU state (STANDBY|TIMEOUT) -> ACTIVE", out) and "stopped after" in out
    assert "ACTIVE" in [d["ECU_STATE"] for d in decoded]


@pytest.mark.parametrize("argv,needle", [
    (["ecu", "-i", "nope", "-c", "vcan0"], "unknown CAN interface 'nope'"),
    (["ecu", "-i", "virtual", "--duration-s", "0"], "--duration-s must be a positive"),
])
def test_vcas_ecu_bad_input_is_one_line_and_nonzero(capsys, argv, needle):
    from vcas.cli import main

    assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vcas ecu: error:") and needle in err[0]


def test_vcas_ecu_takes_its_bus_from_the_config_file(tmp_path, capsys):
    """Bench and gateway share one TOML file: `vcas ecu --config` uses its [can] bus."""
    from vcas.cli import main

    channel = f"cfg-{uuid.uuid4().hex[:8]}"
    cfg = tmp_path / "bench.toml"
    cfg.write_text(f'[can]\ninterface = "virtual"\nchannel = "{channel}"\n')
    peer_bus = can.Bus(interface="virtual", channel=channel)
    try:
        assert main(["ecu", "--config", str(cfg), "--duration-s", "0.3"]) == 0
        statuses = drain(peer_bus, keep=lambda m: m.arbitration_id == STATUS.frame_id)
    finally:
        peer_bus.shutdown()
    assert len(statuses) >= 20  # 10 ms cycle for 0.3 s, seen on the configured channel
    assert f"Virtual bus channel {channel}" in capsys.readouterr().out


@pytest.mark.parametrize("text, needle", [
    ('[can]\ninterfce = "virtual"\n', "[can] unknown key 'interfce'"),
    ('[can]\nbitrate_bps = -5\n', "bitrate_bps"),
])
def test_vcas_ecu_bad_config_is_one_line(tmp_path, capsys, text, needle):
    from vcas.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["ecu", "--config", str(cfg), "--duration-s", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vcas ecu: error:") and needle in err[0]


@pytest.mark.parametrize("value", ["-5", "0", "9999999999", "fast"])
def test_vcas_ecu_bitrate_must_be_a_can_bitrate(capsys, value):
    from vcas.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["ecu", "-i", "virtual", "-b", value])
    assert exc.value.code == 2
    assert "argument -b/--bitrate" in capsys.readouterr().err


def test_vcas_ecu_bus_that_cannot_be_opened_is_one_line(capsys):
    from conftest import socketcan_available
    from vcas.cli import main

    channel = "vcan0" if not socketcan_available() else "vcas-no-such-if0"
    assert main(["ecu", "-i", "socketcan", "-c", channel]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vcas ecu: error: cannot open CAN bus"), err


def _spawn_ecu(*args):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "vcas", "ecu", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc, sig):
    proc.send_signal(sig)
    try:
        # generous: the 1-CPU guest may be busy with the rest of the suite's processes
        rest, _ = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=10)
        pytest.fail("vcas ecu did not stop on the signal")
    return rest


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_vcas_ecu_process_stops_cleanly_on_signal(sig):
    proc = _spawn_ecu("-i", "virtual", "-c", "solo", "--verbose")
    try:
        lines = read_lines(proc, "STANDBY", 60)
        assert any(line.startswith("vcas ecu: brake ECU on") for line in lines), lines
        rest = _stop(proc, sig)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    assert proc.returncode == 0, rest
    assert "stopped after" in rest and "Traceback" not in rest


@pytest.mark.socketcan
@pytest.mark.realtime
def test_vcas_ecu_process_on_vcan0_answers_requests_and_candump_decodes(tmp_path):
    candump = None
    log_path = tmp_path / "vcan0.log"
    if shutil.which("candump"):
        candump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=log_path.open("w"),
                                   stderr=subprocess.DEVNULL)
    proc = _spawn_ecu("-i", "socketcan", "-c", "vcan0", "--verbose")
    bus = can.Bus(interface="socketcan", channel="vcan0")
    try:
        lines = read_lines(proc, "INIT -> STANDBY", 60)
        assert any("brake ECU on" in line for line in lines), lines
        peer = Peer(bus)
        peer.send_realtime(0.8, lambda e: ("NONE", 0.0) if e < 0.2 else ("FULL", 7.0))
        # Stop the ECU first: then the bus does fall quiet and every status it sent is read.
        rest = _stop(proc, signal.SIGTERM)
        decoded = decode_all(peer.statuses(quiet_s=0.1, within_s=5.0))
    finally:
        bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
        if candump is not None:
            candump.terminate()
            candump.wait(5)
    assert proc.returncode == 0, rest
    text = "".join(lines) + rest  # ACTIVE from STANDBY, or from TIMEOUT after a stall
    assert re.search(r"ECU state (STANDBY|TIMEOUT) -> ACTIVE", text) and "stopped after" in rest
    assert len(decoded) >= 40
    assert_consecutive(decoded)
    states = [d["ECU_STATE"] for d in decoded]
    assert "ACTIVE" in states and "FAULT" not in states
    active = [d for d in decoded if d["ECU_STATE"] == "ACTIVE"]
    assert active[-1]["COMMANDED_DECEL"] == pytest.approx(7.0, abs=0.01)
    assert active[-1]["ACTUAL_DECEL"] > 3.0
    if candump is not None:
        text = log_path.read_text()
        assert " vcan0 101#" in text and " vcan0 100#" in text
        decoded_log = subprocess.run([sys.executable, "-m", "cantools", "decode",
                                      str(REPO / "dbc" / "vcas.dbc")], input=text,
                                     capture_output=True, text=True, timeout=60, cwd=REPO)
        assert decoded_log.returncode == 0, decoded_log.stderr
        assert "BRAKE_ECU_STATUS(" in decoded_log.stdout
        assert "ECU_STATE: ACTIVE" in decoded_log.stdout
