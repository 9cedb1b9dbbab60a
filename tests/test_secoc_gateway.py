"""The gateway with ``[can] secoc = true``: every request followed by its authenticator, the sync
frame first, and the brake ECU behind its SecOC filter honouring it; bad key files are one line."""
from __future__ import annotations

import time

import can
import pytest

from actuation.can_requester import BrakeRequester, CanConfig
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from dbc.e2e import protect
from dbc.freshness import FreshnessManager
from dbc.secoc import load_key_file, secoc_layouts
from dbc.secoc_link import SecOCTransmitter
from firmware_sim import BrakeEcu
from firmware_sim.node import EcuNode
from firmware_sim.secoc_rx import EcuSecOC
from firmware_sim.secoc_tx import ecu_secoc
from vcas.cli import main
from vcas.errors import ConfigError

CYCLE_S = 0.010


@pytest.fixture
def keys(tmp_path):
    """A pair provisioned for this test only (nothing is committed)."""
    assert main(["keys", "new", "--out-dir", str(tmp_path / "keys")]) == 0
    return tmp_path / "keys" / "gateway.key", tmp_path / "keys" / "ecu.key"


def full(decel=6.0):
    return BrakeCommand(RequestMode.FULL, decel, 90.0, 0.9, 0.8, BrakeReason.TTC, 0.0)


def assert_paired(db, frames):
    """Every request frame is followed at once by its authenticator; the first frames of the
    request are its sync pair."""
    lay = secoc_layouts(db)["VCAS_BRAKE_REQUEST"]
    ids = [m.arbitration_id for m in frames]
    req = [i for i, x in enumerate(ids) if x == lay.frame_id]
    assert req, ids
    for i in req:
        assert ids[i + 1] == lay.auth_frame_id, ids[max(0, i - 2):i + 3]
    first = min(i for i, x in enumerate(ids) if x in (lay.frame_id, lay.sync_frame_id))
    assert ids[first:first + 2] == [lay.sync_frame_id, lay.auth_frame_id]
    return req


def test_manual_requester_with_secoc_brakes_the_ecu(db, keys, tmp_path, virtual_bus_pair):
    gw_key, ecu_key = keys
    gw_bus, ecu_bus = virtual_bus_pair
    cfg = CanConfig(secoc=True, secoc_key_file=str(gw_key),
                    secoc_freshness_file=str(tmp_path / "gw-fv.json"))
    req = BrakeRequester(gw_bus, cfg, db=db, scheduling="manual")
    ecu = BrakeEcu(db)
    rx_filter, tx_filter = ecu_secoc(db, ecu_key, tmp_path / "ecu-fv.json")
    node = EcuNode(ecu_bus, ecu, rx_filter=rx_filter, tx_filter=tx_filter)
    # the vehicle gateway (ecu.key) sends authenticated dynamics so the ECU arms
    vehicle = SecOCTransmitter(db, load_key_file(ecu_key), FreshnessManager(),
                               ("VEHICLE_DYNAMICS",))
    dyn = db.get_message_by_name("VEHICLE_DYNAMICS")
    req.start(now_s=0.0)
    try:
        for k in range(80):
            t = k * CYCLE_S
            plain = dyn.encode({"CRC": 0, "COUNTER": 0, "EGO_SPEED": 50.0, "EGO_ACCEL": 0.0,
                                "BRAKE_PEDAL": 0.0, "ACCEL_PEDAL": 0.0})
            for fid, data in vehicle.frames("VEHICLE_DYNAMICS", protect(dyn, plain, k % 16), t):
                gw_bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            if k == 20:
                req.set_command(full())  # the immediate frame gets its authenticator too
            req.tick(now_s=t)
            node.tick(now_s=t)
        assert ecu.state == "ACTIVE" and ecu.commanded_decel_mps2 == pytest.approx(6.0, abs=0.01)
        # and the gateway trusts the ECU's authenticated status
        fb = req.poll(now_s=0.8)
        assert fb.state == "ACTIVE" and not fb.lost and fb.request_accepted
        gw = req.stats["rx_secoc"]
        assert gw["accepted"] >= 70 and gw["synced"] == 1 and gw["forged"] == 0
        counts = node.rx_filter.counts
        assert counts["accepted"] >= 2 * 80 and counts["synced"] == 2
        assert sum(v for k, v in counts.items() if k not in ("accepted", "synced")) == 0
    finally:
        req.stop()
    assert (tmp_path / "gw-fv.json").exists() and (tmp_path / "ecu-fv.json").exists()


def test_periodic_requester_sends_each_authenticator_right_after_its_frame(db, keys, virtual_bus_pair):
    gw_key, _ = keys
    gw_bus, mon = virtual_bus_pair
    req = BrakeRequester(gw_bus, CanConfig(secoc=True, secoc_key_file=str(gw_key)), db=db)
    req.start()
    try:
        for k in range(10):
            time.sleep(0.02)
            req.set_command(full() if k % 2 else BrakeCommand.release(BrakeReason.NONE, 0.0))
    finally:
        req.stop()
    frames = []
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and (m := mon.recv(timeout=0.2)) is not None:
        frames.append(m)
    idx = assert_paired(db, frames)
    assert len(idx) >= 10 + 5  # cyclic frames and the immediate ones, each authenticated
    # and they verify: a receiver with the ECU key accepts every one of them
    rx = EcuSecOC(db, load_key_file(keys[1]), messages=("VCAS_BRAKE_REQUEST",))
    used = rx.receiver.receive(0.0, frames)
    lay = secoc_layouts(db)["VCAS_BRAKE_REQUEST"]
    assert rx.counts["accepted"] == len(idx), rx.counts
    assert [m for m in used if m.arbitration_id == lay.frame_id] == [frames[i] for i in idx]
    assert rx.counts["forged"] == rx.counts["unpaired"] == 0


def test_secoc_off_by_default_sends_no_authenticator(db, virtual_bus_pair):
    gw_bus, mon = virtual_bus_pair
    req = BrakeRequester(gw_bus, CanConfig(), db=db, scheduling="manual")
    req.start(now_s=0.0)
    for k in range(5):
        req.tick(now_s=k * CYCLE_S)
    req.stop()
    lay = secoc_layouts(db)["VCAS_BRAKE_REQUEST"]
    ids = {m.arbitration_id for m in iter(lambda: mon.recv(timeout=0.05), None)}
    assert lay.frame_id in ids and not ids & {lay.auth_frame_id, lay.sync_frame_id}


def test_world_readable_gateway_key_is_a_one_line_config_error(db, keys, virtual_bus_pair):
    gw_key, _ = keys
    gw_key.chmod(0o644)
    with pytest.raises(ConfigError) as exc:
        BrakeRequester(virtual_bus_pair[0], CanConfig(secoc=True, secoc_key_file=str(gw_key)), db=db,
                       scheduling="manual")
    assert "accessible by group or others" in str(exc.value) and "\n" not in str(exc.value)


def test_gateway_ignores_forged_ecu_status(db, keys, virtual_bus_pair):
    """A forger claims the ECU is ACTIVE and accepting (valid E2E, counter + 1): with SecOC the
    gateway never takes it, the ECU stays lost."""
    from dbc.e2e import protect as e2e_protect

    gw_key, _ = keys
    gw_bus, evil_bus = virtual_bus_pair
    req = BrakeRequester(gw_bus, CanConfig(secoc=True, secoc_key_file=str(gw_key)), db=db,
                         scheduling="manual")
    st = db.get_message_by_name("BRAKE_ECU_STATUS")
    lay = secoc_layouts(db)["BRAKE_ECU_STATUS"]
    req.start(now_s=0.0)
    try:
        for k in range(30):
            plain = st.encode({"CRC": 0, "COUNTER": 0, "ECU_STATE": "ACTIVE", "ACTUAL_DECEL": 6.0,
                               "BRAKE_PRESSURE": 60.0, "REQUEST_ACCEPTED": 1,
                               "REJECT_REASON": 0, "COMMANDED_DECEL": 6.0, "DTC": 0,
                               "FOREIGN_SENDER": 0, "REQUEST_COUNTER_ECHO": (k + 9) % 16,
                               "REQUEST_ECHO_VALID": 1})  # echoes the round-trip monitor must not use
            evil_bus.send(can.Message(arbitration_id=st.frame_id,
                                      data=e2e_protect(st, plain, k % 16), is_extended_id=False))
            evil_bus.send(can.Message(arbitration_id=lay.auth_frame_id, data=bytes([k % 256, 0x10])
                                      + bytes(6), is_extended_id=False))
            req.tick(now_s=k * CYCLE_S)
        fb = req.poll(now_s=0.3)
        assert fb.lost and fb.state == "UNKNOWN"
        assert req.stats["rx_secoc"]["accepted"] == 0
        assert req.link_monitor.stats["samples"] == 0 and not req.link_monitor.late
        assert req.stats["rx_secoc"]["unsynced"] + req.stats["rx_secoc"]["forged"] == 30
    finally:
        req.stop()
