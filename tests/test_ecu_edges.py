"""Edges of the ECU firmware, the DBC contract and E2E that the behaviour suites do not reach:
configuration errors, malformed DBCs, a node whose bus fails. Part of the 100 % line and branch
coverage gate of firmware_sim/ and dbc/ (.ci/run)."""
from __future__ import annotations

import logging
import threading

import can
import cantools
import pytest

import firmware_sim
from dbc import ContractError, DBC_PATH, load_database, out_of_range, validate_contract
from dbc.e2e import check_crc, protect
from firmware_sim import BrakeEcu, EcuLimits, EcuNode, Frame, HydraulicParams
from test_ecu_core import Sim

DB = load_database()


def _db_text(edit):
    text = DBC_PATH.read_text()
    return edit(text)


def _load(tmp_path, text, validate=True):
    p = tmp_path / "x.dbc"
    p.write_text(text)
    return load_database(p, validate=validate)


def test_malformed_dbc_is_one_line_error(tmp_path):
    with pytest.raises(ContractError, match="cannot load DBC"):
        _load(tmp_path, "BO_ nonsense\n")


def test_unvalidated_load_and_contract_errors(tmp_path):
    short = _db_text(lambda t: t.replace("BO_ 257 BRAKE_ECU_STATUS: 8 BRAKE_ECU",
                                         "BO_ 257 BRAKE_ECU_STATUS: 7 BRAKE_ECU"))
    short = short.replace(" SG_ FOREIGN_SENDER : 54|1@1+", " SG_ FOREIGN_SENDER : 54|1@1+")
    db = cantools.database.load_string(short.replace("COMMANDED_DECEL : 40|10", "COMMANDED_DECEL : 40|10"),
                                       strict=False)
    with pytest.raises(ContractError, match="must be 8 bytes"):
        validate_contract(db)
    nocycle = _db_text(lambda t: t.replace('BA_ "GenMsgCycleTime" BO_ 257 10;\n', ""))
    db = _load(tmp_path, nocycle, validate=False)
    with pytest.raises(ContractError, match="no GenMsgCycleTime"):
        validate_contract(db)
    with pytest.raises(ContractError, match="BRAKE_ECU_STATUS has no GenMsgCycleTime"):
        BrakeEcu(db)


def test_ecu_rejects_a_dbc_without_its_enum_values(tmp_path):
    text = _db_text(lambda t: t.replace(' 2 "FOREIGN_FLOOD"', ""))
    db = _load(tmp_path, text, validate=False)
    with pytest.raises(ContractError, match="DTC lacks the value"):
        BrakeEcu(db)


def test_ecu_argument_errors():
    with pytest.raises(TypeError, match="EcuLimits"):
        BrakeEcu(DB, limits=HydraulicParams())
    with pytest.raises(ValueError, match="finite"):
        BrakeEcu(DB).step(float("nan"), [])
    with pytest.raises(ValueError, match="must be > 0"):
        EcuLimits(request_timeout_s=0)
    with pytest.raises(ValueError, match="0..100"):
        EcuLimits(accel_pedal_kickdown_pct=101)


def test_out_of_range_below_minimum():
    dyn = DB.get_message_by_name("VEHICLE_DYNAMICS")
    values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": 0, "EGO_ACCEL": -25000, "BRAKE_PEDAL": 0,
              "ACCEL_PEDAL": 0}
    data = protect(dyn, dyn.encode(values, scaling=False, strict=False), 0)
    assert out_of_range(dyn, data) == ["EGO_ACCEL"]


def test_e2e_needs_two_bytes():
    req = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
    with pytest.raises(ValueError, match="2 bytes"):
        protect(req, b"\x00", 0)
    assert not check_crc(req, b"\x00")


def test_lazy_node_import():
    assert firmware_sim.EcuNode is EcuNode
    with pytest.raises(AttributeError):
        firmware_sim.nothing_here  # noqa: B018


# -- the node on a failing bus -----------------------------------------------------------------
class FlakyBus(can.BusABC):
    def __init__(self, frames=(), send_exc=None):
        self.frames = list(frames)
        self.send_exc = send_exc
        self.sent = []
        super().__init__(channel="flaky")

    def send(self, msg, timeout=None):
        if self.send_exc is not None:
            raise self.send_exc
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return (self.frames.pop(0) if self.frames else None), False


def test_node_mute_twice_and_error_frames():
    bus = FlakyBus([can.Message(is_error_frame=True)])
    try:
        node = EcuNode(bus, BrakeEcu(DB))
        node.mute(False)  # no change: nothing logged
        assert not node.muted
        node.tick(0.0)
        assert node.stats["rx_frames"] == 0
    finally:
        bus.shutdown()


def test_node_send_to_a_gone_bus_stops_sending_and_receiving():
    import errno
    err = OSError(errno.ENODEV, "No such device")
    bus = FlakyBus(send_exc=err)
    try:
        ecu = BrakeEcu(DB)
        ecu.status_period_s  # noqa: B018
        node = EcuNode(bus, ecu)
        node.tick(0.0)
        assert node.bus_lost and "send" in node.bus_lost
        node._bus_error("receive", err)  # a second error: the first reason stays
        assert "send" in node.bus_lost
        assert node._drain(False) == []  # nothing received from a lost bus
    finally:
        bus.shutdown()


def test_node_logs_reason_changes_and_overruns(caplog):
    s = Sim(DB)
    s.boot()
    bus = FlakyBus([can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=False)
                    for f in [s.request("NONE"), s.request("NONE")]])
    try:
        node = EcuNode(bus, s.ecu, max_rx_per_tick=1)  # one frame per tick: the rest waits
        node._last_reason = "CRC"
        with caplog.at_level(logging.DEBUG, logger="firmware_sim.node"):
            node.tick(s.t + 0.01)
        assert any("reject reason" in r.message for r in caplog.records)
        assert bus.frames and node.stats["rx_frames"] == 1
        t = {"now": 0.0}

        def clock():  # every reading 25 ms later: each tick overruns by two periods
            t["now"] += 0.025
            return t["now"]

        node.clock = clock
        node.run(duration_s=0.2)
        assert node.stats["overruns"] >= 1
        with node:
            node.start()  # already running: no second thread
            assert node.running and threading.active_count() >= 2
        assert not node.running
        node.stop()  # not running: nothing to join
    finally:
        bus.shutdown()


# -- tests added for surviving mutants (docs/mutation-report.md, firmware_sim/core.py) ----------
def test_remote_vehicle_dynamics_frames_never_arm_the_ecu(db):
    """A remote frame on the VEHICLE_DYNAMICS id carries no data, whatever its payload bytes
    say: the ECU stays unarmed and refuses to brake."""
    s = Sim(db)
    s.send_dynamics = False
    s.boot()
    for _ in range(10):
        good = s.dynamics()
        s.step([Frame(good.can_id, good.data, is_remote=True), s.request("FULL", 6.0)])
    assert s.ecu.reject_reason == "NOT_ARMED" and s.ecu.commanded_decel_mps2 == 0.0


def test_driver_braking_overrides_prefill_whatever_target_decel_it_carries(db):
    """PREFILL asks for no deceleration: a driver braking above the override minimum takes over
    even when the PREFILL frame carries a TARGET_DECEL the driver's braking does not reach."""
    sim = Sim(db)
    sim.boot()
    sim.cycle("PREFILL", 8.0, n=5)
    assert sim.ecu.state == "ACTIVE"
    sim.brake_pct = 20.0  # 2 m/s^2 of driver braking, less than the 8 m/s^2 in the frame
    sim.cycle("PREFILL", 8.0, n=3)
    assert sim.ecu.state == "OVERRIDE" and sim.ecu.reject_reason == "DRIVER_OVERRIDE"
