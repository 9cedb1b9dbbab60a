"""Brake ECU: power-up and construction (the default DBC, the contract's error lines, INIT says
nothing is accepted and builds no pressure), the receive FIFO, and the hydraulic model's edges
(released reads exactly 0, the instant a zero demand takes effect, prefill at any step size,
several demand changes inside one dead time). Written against the survivors of the mutation
run of ``firmware_sim/core.py`` (docs/mutation-report.md)."""
from __future__ import annotations

import math

import pytest

from dbc import ContractError
from dbc.e2e import E2EConfig
from firmware_sim import BrakeEcu, Frame, HydraulicModel
from conftest import fresh_dbc
from test_ecu_core import Sim

DEAD_S = 0.030
TAU_S = 0.120


# -- construction --------------------------------------------------------------------------------
def test_without_a_database_the_ecu_loads_the_contract_itself():
    ecu = BrakeEcu()
    assert ecu.db.get_message_by_name("BRAKE_ECU_STATUS").frame_id == 0x101
    assert ecu.step(1.0, None)  # None: nothing received; the first status frame goes out


def test_construction_errors_name_what_is_wrong(db):
    with pytest.raises(TypeError, match="^limits must be an EcuLimits$"):
        BrakeEcu(db, limits={"request_timeout_s": 0.03})
    no_cycle = fresh_dbc()
    no_cycle.get_message_by_name("BRAKE_ECU_STATUS").cycle_time = None
    with pytest.raises(ContractError, match="^BRAKE_ECU_STATUS has no GenMsgCycleTime$"):
        BrakeEcu(no_cycle)
    short = fresh_dbc()
    sig = short.get_message_by_name("VCAS_BRAKE_REQUEST").get_signal_by_name("REQUEST_MODE")
    sig.choices = {k: v for k, v in sig.choices.items() if str(v) not in ("PARTIAL", "FULL")}
    with pytest.raises(ContractError,
                       match=r"^VCAS_BRAKE_REQUEST\.REQUEST_MODE lacks the value\(s\) PARTIAL, FULL$"):
        BrakeEcu(short)


def test_the_request_receivers_cycle_tolerance_reaches_the_sequence_tracker(db):
    ecu = BrakeEcu(db, e2e=E2EConfig(cycle_tolerance=0.2))
    assert ecu._sequences.cycle_tolerance == 0.2


# -- power-up ------------------------------------------------------------------------------------
def test_during_init_nothing_is_accepted_and_no_pressure_builds(db):
    s = Sim(db)
    s.ecu.step(s.t, [])
    assert s.ecu.request_accepted is False
    for _ in range(4):  # 40 ms of INIT, requests arriving
        s.step([s.dynamics(), s.request("FULL", 8.0)])
        assert s.ecu.state == "INIT" and s.ecu.request_accepted is False
        assert s.ecu.brake_pressure_bar == 0.0 and s.ecu.actual_decel_mps2 == 0.0
    assert all(s.status.decode(f.data)["REQUEST_ACCEPTED"] == "REJECTED" for _, f in s.tx)


def test_a_receive_backlog_beyond_the_fifo_keeps_the_newest_frames(db):
    """rx_fifo_depth_frames (256): of 300 frames in one step the oldest 44 are RX_OVERFLOW and
    the newest 256 are handled (here: all on a foreign id, so IGNORED)."""
    s = Sim(db)
    s.boot()
    c0 = dict(s.ecu.counters)
    s.step([Frame(0x555, bytes(8)) for _ in range(300)])
    assert s.ecu.counters["RX_OVERFLOW"] - c0["RX_OVERFLOW"] == 44
    assert s.ecu.counters["IGNORED"] - c0["IGNORED"] == 256


# -- hydraulic model edges -----------------------------------------------------------------------
def test_a_new_model_is_released_until_its_first_demand_acts():
    hyd = HydraulicModel()
    assert hyd.pressure_bar == 0.0 and hyd.decel_mps2 == 0.0
    for k in range(100):  # 100 ms of zero demand
        hyd.update(k * 0.001, 0.0)
        assert hyd.pressure_bar == 0.0 and hyd.decel_mps2 == 0.0


def test_prefill_builds_and_releases_to_exactly_zero_at_any_step_size():
    for dt in (0.001, 0.01):
        hyd = HydraulicModel()
        n_on, n = int(round(0.6 / dt)), int(round(1.6 / dt))
        for k in range(n):
            hyd.update(k * dt, 0.0, 3.0 if k < n_on else 0.0)
            if k == n_on - 1:  # 0.6 s of 3 bar, acting from 30 ms on
                t_act = (n_on - 1) * dt - DEAD_S
                assert hyd.prefill_bar == pytest.approx(3.0 * (1 - math.exp(-t_act / TAU_S)),
                                                        rel=1e-9), dt
        assert hyd.prefill_bar == 0.0 and hyd.pressure_bar == 0.0, dt  # 1 s after: exactly 0


def _converged(value=0.0, prefill=0.0, t_end=2.0, dt=0.01):
    """A model that held this demand for t_end, its output set to exactly the demand (where the
    exponential would end up; in floating point it stops a few ulp short)."""
    hyd = HydraulicModel()
    k = 0
    while k * dt < t_end:
        hyd.update(k * dt, value, prefill)
        k += 1
    hyd.decel_mps2, hyd.prefill_bar = value, prefill
    return hyd, k * dt


@pytest.mark.parametrize("value, snapped", [(0.004, True), (0.005, False)])
def test_at_the_instant_a_zero_demand_acts_a_deceleration_below_the_release_threshold_snaps(
        value, snapped):
    """Then the demand goes to 0: at exactly t + dead time the zero demand is in force and what
    is left is snapped to 0 only below 0.005 m/s^2 (half the DBC resolution of ACTUAL_DECEL,
    so "released" reads 0), never at it."""
    hyd, t1 = _converged(value)
    hyd.update(t1, 0.0)
    hyd.update(t1 + DEAD_S, 0.0)
    assert hyd.decel_mps2 == (0.0 if snapped else value)


@pytest.mark.parametrize("value, snapped", [(0.04, True), (0.05, False)])
def test_at_the_instant_a_zero_prefill_acts_below_the_release_threshold_snaps(value, snapped):
    hyd, t1 = _converged(prefill=value)
    hyd.update(t1, 0.0, 0.0)
    hyd.update(t1 + DEAD_S, 0.0, 0.0)
    assert hyd.prefill_bar == (0.0 if snapped else value)


def test_several_demand_changes_inside_one_dead_time_at_a_coarse_step():
    """Four demand steps 5 ms apart (all pending in the dead time at once), then one update
    75 ms later: the same as a model updated every millisecond."""
    changes = {0.000: 2.0, 0.005: 4.0, 0.010: 6.0, 0.015: 8.0}
    coarse, fine = HydraulicModel(), HydraulicModel()
    for t, u in changes.items():
        coarse.update(t, u)
    coarse.update(0.09, 8.0)
    u = 0.0
    for k in range(91):
        t = round(k * 0.001, 6)
        u = changes.get(t, u)
        fine.update(t, u)
    assert coarse.decel_mps2 == pytest.approx(fine.decel_mps2, rel=1e-12)


@pytest.mark.parametrize("cycle_ms, cycle_s, expect_s", [(10, None, 0.010), (20, None, 0.020),
                                                     (None, 0.02, 0.020), (10, 0.02, 0.020)])
def test_the_sequence_tracker_counts_the_request_cycles_as_its_e2e_receiver_does(
        cycle_ms, cycle_s, expect_s):
    """How far one sender's counter may step depends on the cycles that passed: the E2E
    configuration's cycle_s when given, else the request message's GenMsgCycleTime (the E2E
    receiver counts missed cycles the same way)."""
    db = fresh_dbc()
    db.get_message_by_name("VCAS_BRAKE_REQUEST").cycle_time = cycle_ms
    ecu = BrakeEcu(db, e2e=E2EConfig(cycle_s=cycle_s))
    assert ecu._sequences.cycle_s == expect_s


def test_a_request_message_without_a_cycle_time_is_a_contract_error():
    db = fresh_dbc()
    db.get_message_by_name("VCAS_BRAKE_REQUEST").cycle_time = None
    with pytest.raises(ContractError, match=r"^VCAS_BRAKE_REQUEST has no GenMsgCycleTime \(or give "
                                            r"E2EConfig\.cycle_s\)$"):
        BrakeEcu(db)


def test_the_package_exports_the_node_lazily_and_names_a_missing_attribute():
    import firmware_sim
    from firmware_sim.node import EcuNode

    assert firmware_sim.EcuNode is EcuNode
    with pytest.raises(AttributeError, match=r"^module 'firmware_sim' has no attribute 'EcuNod'$"):
        firmware_sim.EcuNod  # noqa: B018
