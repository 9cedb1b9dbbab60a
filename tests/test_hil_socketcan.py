"""The bench on a real SocketCAN bus (vcan0) with the brake ECU as a separate `vcas ecu` process.

Run in the guest: ../shared/tools/run-in-vcan-vm.sh .venv/bin/python -m pytest -m socketcan \
tests/test_hil_socketcan.py -q
"""
from __future__ import annotations

import pytest
from cantools.autosar import compute_profile2_crc

from hil.faults import parse_faults
from hil.runner import BusSpec, RunOptions, run
from hil.scenarios import apply_overrides, get_scenario
from hil.trace import read_trace

pytestmark = pytest.mark.socketcan


def test_ccrs_on_vcan0_with_the_ecu_as_its_own_process(tmp_path, db):
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=20", "ttc_start_s=2.5",
                                                 "duration_s=5"])
    rep = run(RunOptions(scn, tmp_path, bus=BusSpec("socketcan", "vcan0"), plot=False))
    assert rep["bus"] == "socketcan:vcan0"
    assert rep["realtime_factor"] <= 1.05  # the ECU runs on the wall clock: so must we
    # the separate ECU process answered and braked the car through the bus
    assert rep["ecu_internal_final_state"] is None  # no ECU inside this process
    assert "ACTIVE" in rep["ecu_states_seen"] and rep["max_actual_decel_mps2"] > 3.0
    assert rep["collision"] is False
    # every frame every sender put on vcan0 (the ECU process by its own count) is in the trace
    assert rep["frames_sent_by_node"]["ecu (vcas ecu process)"]["0x101"] > 100
    assert rep["frames_recorded"] == rep["frames_sent"]
    frames = read_trace(rep["trace"])
    assert len(frames) == sum(rep["frames_sent"].values())
    for m in frames:
        msg = db.get_message_by_frame_id(m.arbitration_id)
        ids = [int(x, 16) for x in msg.dbc.attributes["E2E_DataIDList"].value.split(",")]
        d = bytes(m.data)
        assert compute_profile2_crc(d, ids[d[1] & 0x0F]) == d[0]
    assert rep["e2e_errors"] == 0


def test_ecu_process_stopped_is_detected_on_vcan0(tmp_path):
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=20", "ttc_start_s=2.5",
                                                 "duration_s=2.5"])
    rep = run(RunOptions(scn, tmp_path, bus=BusSpec("socketcan", "vcan0"), plot=False,
                         faults=parse_faults(["ecu-silent:0.8"])))
    assert rep["heartbeat_flags_seen"].get("ECU_LOST", 0) > 0
    assert rep["gateway_final_fault_code"] == "ECU_LOST"
    assert rep["frames_recorded"] == rep["frames_sent"]


@pytest.mark.parametrize("faults,late", [([], False), (["delay:50ms"], True)])
def test_round_trip_monitor_on_vcan0_with_the_ecu_process(tmp_path, faults, late):
    """On a real bus, with the ECU's own 10 ms real-time loop and scheduling jitter: no fault ->
    no late echo; delay:50ms -> the gateway reports LINK_LATENCY and arms the PWM backup."""
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=20", "ttc_start_s=2.5",
                                                 "duration_s=2.5"])
    rep = run(RunOptions(scn, tmp_path, bus=BusSpec("socketcan", "vcan0"), plot=False,
                         faults=parse_faults(faults)))
    lrt = rep["link_round_trip"]
    assert lrt["samples"] > 100
    codes = [v for _, v in rep["state_changes"]["FAULT_CODE"]]
    if late:
        assert lrt["late_events"] >= 1 and lrt["first_late_t_s"] < 0.5
        assert lrt["max_round_trip_s"] >= 0.05 and "LINK_LATENCY" in codes
        assert rep["brake_channels"]["pwm"]["first_armed_t_s"] is not None
    else:
        assert lrt["late_events"] == 0 and lrt["stale_echoes"] == 0
        assert lrt["max_round_trip_s"] < lrt["threshold_s"] and "LINK_LATENCY" not in codes
