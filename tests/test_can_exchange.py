"""The requester against the simulated brake ECU, on a bus: request -> ACTIVE -> braking -> release.

Over python-can ``virtual`` (in process), with a simulated clock (deterministic) and in real time
(threads); and, marked ``socketcan``, on vcan0 in the guest: the same exchange, the ECU in its own
process (``vcas ecu``), and ``candump -L`` recording the bus for ``cantools decode`` plus an E2E
check of every recorded frame against the DBC's ``E2E_DataIDList``.
"""
from __future__ import annotations

import itertools
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import can
import pytest
from conftest import read_lines

from actuation.can_requester import BrakeRequester
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from dbc.e2e import check_crc, data_id_list, protect

REPO = Path(__file__).resolve().parents[1]
_ids = itertools.count()

EGO_SPEED_KMH = 50.0


def brake(mode=RequestMode.PARTIAL, decel=4.0):
    return BrakeCommand(mode, decel, 50.0, 0.8, 1.0, BrakeReason.TTC, 0.0)


def dynamics_payload(db, counter, speed_kmh=EGO_SPEED_KMH, brake_pct=0.0, accel_pct=10.0):
    msg = db.get_message_by_name("VEHICLE_DYNAMICS")
    plain = msg.encode({"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed_kmh, "EGO_ACCEL": 0.0,
                        "BRAKE_PEDAL": brake_pct, "ACCEL_PEDAL": accel_pct}, strict=False)
    return protect(msg, plain, counter)


class VehicleSender:
    """VEHICLE_DYNAMICS every 10 ms through send_periodic, E2E protected per frame like ours."""

    def __init__(self, bus, db, speed_kmh=EGO_SPEED_KMH):
        self.db = db
        self.msg = db.get_message_by_name("VEHICLE_DYNAMICS")
        self.speed_kmh = speed_kmh
        self._counter = 0
        template = can.Message(arbitration_id=self.msg.frame_id, is_extended_id=False, data=bytes(8))
        with warnings.catch_warnings():  # socketcan: "falls back to a thread-based task"
            warnings.simplefilter("ignore", UserWarning)
            self.task = bus.send_periodic(template, self.msg.cycle_time / 1000.0,
                                          modifier_callback=self._modify)

    def _modify(self, m):
        m.data[:] = dynamics_payload(self.db, self._counter, self.speed_kmh)
        self._counter = (self._counter + 1) % 16

    def stop(self):
        self.task.stop()
        thread = getattr(self.task, "thread", None)
        if thread is not None:
            thread.join(1.0)


def wait_for(pred, timeout_s, step_s=0.005):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step_s)
    return pred()


def _bus_factory(open_bus):
    """A fixture body: yields ``make(**kw)`` opening buses with ``open_bus``; shuts them all down."""
    opened = []

    def make(**kwargs):
        bus = open_bus(**kwargs)
        opened.append(bus)
        return bus

    try:
        yield make
    finally:
        for b in opened:
            b.shutdown()


@pytest.fixture
def virtual_buses():
    channel = f"exchange-{next(_ids)}"
    yield from _bus_factory(lambda: can.Bus(interface="virtual", channel=channel,
                                            preserve_timestamps=True))


# ---------------------------------------------------------------------------------------------
# simulated clock: requester (manual), ECU node (tick) and vehicle on one virtual channel
# ---------------------------------------------------------------------------------------------
class SimBench:
    """1 ms steps of simulated time; every node ticks in turn, frames stamped with sim time."""

    def __init__(self, make_bus, db):
        from firmware_sim.node import EcuNode

        self.db = db
        self.t = 0.0
        self.k = 0
        self.requester = BrakeRequester(make_bus(), db=db, scheduling="manual")
        self.ecu = EcuNode(make_bus())
        self.vehicle_bus = make_bus()
        self.speed_kmh = EGO_SPEED_KMH
        self._dyn_counter = 0
        self.trace = []  # (t, feedback)
        self.requester.start(now_s=0.0)

    def run(self, duration_s):
        for _ in range(int(round(duration_s * 1000))):
            if self.k % 10 == 0:
                msg = can.Message(arbitration_id=self.db.get_message_by_name("VEHICLE_DYNAMICS").frame_id,
                                  is_extended_id=False, timestamp=self.t,
                                  data=dynamics_payload(self.db, self._dyn_counter, self.speed_kmh))
                self.vehicle_bus.send(msg)
                self._dyn_counter = (self._dyn_counter + 1) % 16
            self.requester.tick(self.t)
            self.ecu.tick(self.t)
            self.trace.append((self.t, self.requester.poll(self.t)))
            self.k += 1
            self.t = self.k / 1000.0
        return self.requester.poll(self.t)

    def since(self, t0):
        return [(t, fb) for t, fb in self.trace if t >= t0]


def test_sim_exchange_request_active_release(db, virtual_buses):
    sim = SimBench(virtual_buses, db)
    fb = sim.run(0.3)
    assert fb.state == "STANDBY" and not fb.lost and fb.e2e_status == "OK"
    assert fb.actual_decel_mps2 == 0.0

    t_req = sim.t
    sim.requester.set_command(brake(RequestMode.PARTIAL, 4.0))
    fb = sim.run(0.6)
    trace = sim.since(t_req)
    t_active = next(t for t, f in trace if f.state == "ACTIVE")
    # the immediate frame plus one status cycle: ACTIVE is reported within ~2 cycles
    assert t_active - t_req <= 0.025
    assert all(f.request_accepted for t, f in trace if t >= t_active)
    decel = [f.actual_decel_mps2 for _, f in trace]
    assert decel[-1] > 3.0 and fb.commanded_decel_mps2 == pytest.approx(4.0)
    assert all(b >= a - 1e-9 for a, b in zip(decel, decel[1:]))  # it rises, never dips
    assert fb.brake_pressure_bar > 0

    t_rel = sim.t
    sim.requester.set_command(BrakeCommand.release(BrakeReason.NONE))
    fb = sim.run(1.0)
    trace = sim.since(t_rel)
    t_standby = next(t for t, f in trace if f.state == "STANDBY")
    assert t_standby - t_rel <= 0.025
    assert fb.state == "STANDBY" and fb.actual_decel_mps2 < 0.05 and fb.commanded_decel_mps2 == 0.0
    stats = sim.requester.stats
    assert stats["immediate"] == 2 and stats["status_e2e"]["ERROR"] == 0
    assert sim.ecu.ecu.counters["ACCEPTED"] > 50
    # nothing the ECU received from us failed a check
    assert all(sim.ecu.ecu.counters[k] == 0 for k in ("CRC", "DLC", "SECOND_SENDER"))
    assert sim.ecu.ecu.counters["COUNTER"] <= 1  # only the first frame, before E2E is VALID


def test_sim_exchange_not_armed_at_standstill(db, virtual_buses):
    sim = SimBench(virtual_buses, db)
    sim.speed_kmh = 0.0
    sim.run(0.3)
    sim.requester.set_command(brake(RequestMode.FULL, 8.0))
    fb = sim.run(0.3)
    assert fb.state != "ACTIVE" and not fb.request_accepted
    assert fb.reject_reason in ("STANDSTILL", "NOT_ARMED") and fb.actual_decel_mps2 == 0.0


def test_sim_ecu_that_stops_answering_is_lost(db, virtual_buses):
    sim = SimBench(virtual_buses, db)
    sim.requester.set_command(brake())
    fb = sim.run(0.4)
    assert fb.state == "ACTIVE" and not fb.lost
    sim.ecu.mute(True)
    t_mute = sim.t
    fb = sim.run(0.3)
    t_lost = next(t for t, f in sim.since(t_mute) if f.lost)
    # lost after ecu_timeout_s (0.1 s) counted from the last status frame (<= 10 ms before mute)
    assert 0.09 <= t_lost - t_mute <= 0.111
    assert fb.lost and fb.e2e_status == "NODATA" and fb.state == "ACTIVE"
    sim.ecu.mute(False)
    fb = sim.run(0.1)
    assert not fb.lost and fb.state == "ACTIVE"


def test_sim_second_requester_makes_the_ecu_fault(db, virtual_buses):
    sim = SimBench(virtual_buses, db)
    sim.requester.set_command(brake())
    sim.run(0.3)
    intruder = BrakeRequester(virtual_buses(), db=db, scheduling="manual")
    intruder.start(now_s=sim.t + 0.004)  # interleaved counters on the request id
    for _ in range(100):
        intruder.tick(sim.t)
        sim.run(0.001)
    fb = sim.run(0.05)
    assert fb.state == "FAULT" and fb.reject_reason == "SECOND_SENDER" and not fb.request_accepted
    intruder.stop(final_none=False)


def test_sim_shutdown_releases_the_brake(db, virtual_buses):
    sim = SimBench(virtual_buses, db)
    sim.requester.set_command(brake(RequestMode.FULL, 8.0))
    sim.run(0.5)
    assert sim.ecu.ecu.state == "ACTIVE"
    sim.requester.stop()  # final NONE/SHUTDOWN frame
    for _ in range(20):
        sim.ecu.tick(sim.t)
        sim.t += 0.001
    assert sim.ecu.ecu.state == "STANDBY"  # released by the request, not by a timeout


# ---------------------------------------------------------------------------------------------
# real time over virtual: threads on every node
# ---------------------------------------------------------------------------------------------
def run_realtime_exchange(db, req_bus, vehicle_bus, ecu_bus=None):
    """Requester (periodic) + VEHICLE_DYNAMICS sender (+ an in-process ECU node when ecu_bus)."""
    node = None
    if ecu_bus is not None:
        from firmware_sim.node import EcuNode

        node = EcuNode(ecu_bus)
        node.start()
    vehicle = VehicleSender(vehicle_bus, db)
    req = BrakeRequester(req_bus, db=db)
    req.start()
    try:
        fb = wait_for(lambda: (f := req.poll()).state == "STANDBY" and not f.lost and f, 3.0)
        assert fb and fb.state == "STANDBY", req.poll()
        req.set_command(brake(RequestMode.PARTIAL, 4.0))
        # commanded reaches the request (rate-limited ramp; a thread stall on this VM can make
        # the ECU time out and ramp again), the hydraulics follow
        fb = wait_for(lambda: (f := req.poll()).state == "ACTIVE" and f.request_accepted
                      and f.commanded_decel_mps2 == pytest.approx(4.0, abs=0.011)
                      and f.actual_decel_mps2 > 2.5 and f, 3.0)
        assert fb, req.poll()
        req.set_command(BrakeCommand.release())
        fb = wait_for(lambda: (f := req.poll()).state == "STANDBY" and f.actual_decel_mps2 < 0.05 and f, 3.0)
        assert fb, req.poll()
        assert req.stats["immediate"] == 2, req.stats
    finally:
        req.stop()
        vehicle.stop()
        if node is not None:
            node.stop()
    return req, node


@pytest.mark.realtime
def test_realtime_exchange_over_virtual(db, virtual_buses):
    req, node = run_realtime_exchange(db, virtual_buses(), virtual_buses(), virtual_buses())
    c = node.ecu.counters
    assert c["ACCEPTED"] > 20 and c["CRC"] == 0 and c["SECOND_SENDER"] == 0
    assert req.stats["status_e2e"]["ERROR"] == 0


# ---------------------------------------------------------------------------------------------
# SocketCAN vcan0 (run inside ../shared/tools/run-in-vcan-vm.sh)
# ---------------------------------------------------------------------------------------------
def vcan_bus(**kwargs):
    return can.Bus(interface="socketcan", channel="vcan0", **kwargs)


@pytest.fixture
def vcan():
    yield from _bus_factory(vcan_bus)


@pytest.mark.socketcan
def test_socketcan_exchange(db, vcan):
    req, node = run_realtime_exchange(db, vcan(), vcan(), vcan())
    assert node.ecu.counters["ACCEPTED"] > 20 and node.ecu.counters["CRC"] == 0


@pytest.mark.socketcan
def test_socketcan_ecu_in_its_own_process(db, vcan):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "vcas", "ecu", "-i", "socketcan", "-c", "vcan0"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        banner = read_lines(proc, "brake ECU on", 60)
        assert any("brake ECU on" in line for line in banner), banner
        req, _ = run_realtime_exchange(db, vcan(), vcan())
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "requests honoured" in out and "error" not in err.lower()


CANDUMP_LINE = re.compile(r"^\((?P<ts>[\d.]+)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]+)#(?P<data>[0-9A-Fa-f]*)\s*$")


@pytest.mark.socketcan
def test_candump_recording_decodes_and_verifies(db, vcan, tmp_path):
    candump = shutil.which("candump")
    assert candump, "candump (can-utils) missing in the guest"
    log_path = tmp_path / "exchange.log"
    with log_path.open("w") as out:
        dump = subprocess.Popen([candump, "-L", "vcan0"], stdout=out, stderr=subprocess.PIPE)
    try:
        time.sleep(0.3)  # candump bound to vcan0 before the first frame
        run_realtime_exchange(db, vcan(), vcan(), vcan())
        time.sleep(0.05)
    finally:
        dump.terminate()
        dump.wait(5)
    text = log_path.read_text()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) > 100

    # cantools decodes our request frames, with the modes we sent, from the file on stdin
    with log_path.open() as fh:
        res = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(REPO / "dbc" / "vcas.dbc")], stdin=fh, capture_output=True,
                             text=True, cwd=REPO, timeout=60)
    assert res.returncode == 0, res.stderr
    requests = [ln for ln in res.stdout.splitlines() if "VCAS_BRAKE_REQUEST(" in ln]
    modes = [re.search(r"REQUEST_MODE: (\w+)", ln).group(1) for ln in requests]
    assert "PARTIAL" in modes
    assert "NONE" in modes[modes.index("PARTIAL"):]  # released after the request
    assert "REQUEST_MODE: NONE" in requests[-1] and "REASON: SHUTDOWN" in requests[-1]
    assert "BRAKE_ECU_STATUS(" in res.stdout and "ECU_STATE: ACTIVE" in res.stdout

    # every recorded frame of a DBC message: CRC over its data id, counters in sequence
    by_id = {m.frame_id: m for m in db.messages if data_id_list(m) is not None}  # not SecOC's
    seq: dict[int, list[int]] = {}
    for ln in lines:
        m = CANDUMP_LINE.match(ln)
        assert m, ln
        frame_id, data = int(m["id"], 16), bytes.fromhex(m["data"])
        msg = by_id.get(frame_id)
        assert msg is not None, f"frame of unknown id 0x{frame_id:X} on the bus: {ln}"
        assert len(data) == msg.length and check_crc(msg, data), f"bad frame: {ln}"
        seq.setdefault(frame_id, []).append(data[1] & 0x0F)
    assert set(seq) == set(by_id)  # all four messages were on the bus
    for frame_id, cs in seq.items():
        deltas = {(b - a) % 16 for a, b in zip(cs, cs[1:])}
        assert deltas == {1}, f"{by_id[frame_id].name}: counter deltas {sorted(deltas)}"
