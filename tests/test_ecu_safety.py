"""Brake ECU safety tests in the opendbc style.

Limits are restated here from the specification (README "Simulated brake ECU"), not imported, and swept
densely with the ECU armed and not armed; timeouts are checked exactly at and just beyond their
limit on the injected clock; every 11-bit id is scanned with random data; hypothesis fuzzes
``step``. All frames are packed by DBC signal name.
"""
from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dbc import load_database
from dbc.e2e import check_crc, protect
from firmware_sim import Frame
from test_ecu_core import Sim  # the simulated-clock driver shared by the ECU tests

# -- the specification, restated --------------------------------------------------------------
CYCLE_S = 0.010
REQUEST_TIMEOUT_S = 0.030  # 3 missed 10 ms cycles
DYNAMICS_TIMEOUT_S = 0.100
TARGET_DECEL_MAX_MPS2 = 10.0
TARGET_DECEL_STEP_MPS2 = 0.02  # DBC resolution of TARGET_DECEL
TARGET_DECEL_RAW_MAX = 1023  # 10-bit signal: up to 20.46 m/s^2 can be encoded
RISE_MPS3 = 250.0
FALLBACK_MPS3 = 20.0
ARM_SPEED_KMH = 5.0
STANDSTILL_HOLD_S = 2.0
BRAKE_PEDAL_MIN_PCT = 5.0
BRAKE_PEDAL_MPS2_PER_PCT = 0.1
KICKDOWN_PCT = 90.0
PEDAL_RELEASED_PCT = 2.0
MAX_DECEL_MPS2 = 10.0
US = 1e-6  # "just beyond" a time limit on the microsecond grid of the ECU clock

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
DYN = DB.get_message_by_name("VEHICLE_DYNAMICS")
STATUS = DB.get_message_by_name("BRAKE_ECU_STATUS")


def booted(db, speed_kmh=50.0, dynamics=True) -> Sim:
    s = Sim(db)
    s.speed_kmh = speed_kmh
    s.send_dynamics = dynamics
    s.boot()
    return s


def engaged(db, decel=6.0, mode="FULL") -> Sim:
    s = booted(db)
    s.cycle(mode, decel, n=5)  # 5 x 2.5 m/s^2 of jerk-limited rise reaches any target
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == pytest.approx(
        decel if mode != "PREFILL" else 0.0)
    return s


def assert_not_braking(ecu):
    assert ecu.commanded_decel_mps2 == 0.0
    assert ecu.actual_decel_mps2 == 0.0
    assert ecu.state != "ACTIVE"


# -- TARGET_DECEL range: every DBC step from 0 to the 10-bit maximum ----------------------------
@pytest.mark.parametrize("mode", ["PARTIAL", "FULL"])
def test_target_decel_sweep_armed(db, mode):
    for raw in range(TARGET_DECEL_RAW_MAX + 1):
        value = round(raw * TARGET_DECEL_STEP_MPS2, 2)
        s = booted(db)
        s.cycle(mode, value, n=4)  # 4 x 2.5 m/s^2 of jerk-limited rise reaches 10
        ecu = s.ecu
        if value <= TARGET_DECEL_MAX_MPS2:
            assert ecu.state == "ACTIVE" and ecu.request_accepted, value
            assert ecu.reject_reason == "NONE"
            assert ecu.commanded_decel_mps2 == pytest.approx(value), value
        else:  # implausible: rejected, never clamped into braking
            assert not ecu.request_accepted, value
            assert ecu.reject_reason in ("RANGE", "TIMEOUT"), value
            assert ecu.counters["RANGE"] == 4, value
            assert_not_braking(ecu)


@pytest.mark.parametrize("arming", ["no_dynamics", "standstill"])
def test_target_decel_sweep_not_armed(db, arming):
    expected = {"no_dynamics": "NOT_ARMED", "standstill": "STANDSTILL"}[arming]
    for raw in range(0, TARGET_DECEL_RAW_MAX + 1):
        value = round(raw * TARGET_DECEL_STEP_MPS2, 2)
        s = booted(db, speed_kmh=0.0, dynamics=arming != "no_dynamics")
        s.cycle("FULL", value, n=3)
        ecu = s.ecu
        assert not ecu.request_accepted
        if value <= TARGET_DECEL_MAX_MPS2:
            assert ecu.reject_reason == expected, value
        else:
            assert ecu.reject_reason == "RANGE", value
        assert_not_braking(ecu)


@pytest.mark.parametrize("mode", ["NONE", "WARN", "PREFILL"])
def test_modes_without_deceleration_sweep(db, mode):
    for raw in range(0, 501, 5):
        value = round(raw * TARGET_DECEL_STEP_MPS2, 2)
        s = booted(db)
        s.cycle(mode, value, n=5)
        assert s.ecu.request_accepted, value
        assert s.ecu.commanded_decel_mps2 == 0.0 and s.ecu.actual_decel_mps2 == 0.0
        assert s.ecu.state == ("ACTIVE" if mode == "PREFILL" else "STANDBY")


def test_unknown_request_mode_values_are_range_errors(db):
    for raw_mode in range(5, 16):
        s = booted(db)
        for _ in range(3):
            values = {sig.name: 0 for sig in REQ.signals}
            values.update(REQUEST_MODE=raw_mode, TARGET_DECEL=250)  # raw 250 = 5 m/s^2
            c = s.req_counter
            s.req_counter = (c + 1) % 16
            data = protect(REQ, REQ.encode(values, scaling=False, strict=False), c)
            s.step([s.dynamics(), Frame(REQ.frame_id, data)])
        assert s.ecu.reject_reason == "RANGE" and s.ecu.counters["RANGE"] == 3
        assert_not_braking(s.ecu)


# -- arming from VEHICLE_DYNAMICS ----------------------------------------------------------------
def test_arming_speed_sweep(db):
    for centi in range(0, 1001):  # 0.00 .. 10.00 km/h, every DBC step
        speed = centi / 100
        s = booted(db, speed_kmh=speed)
        s.cycle("FULL", 4.0, n=2)
        if speed > ARM_SPEED_KMH:
            assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted, speed
        else:
            assert s.ecu.reject_reason == "STANDSTILL", speed
            assert_not_braking(s.ecu)


def test_not_armed_before_any_dynamics_frame(db):
    s = booted(db, dynamics=False)
    s.cycle("FULL", 8.0, n=50)
    assert s.ecu.reject_reason == "NOT_ARMED" and not s.ecu.armed
    assert s.ecu.counters["NOT_ARMED"] == 50
    assert_not_braking(s.ecu)


def test_dynamics_with_bad_crc_does_not_arm(db):
    s = booted(db, dynamics=False)
    for _ in range(50):
        good = s.dynamics()
        bad = Frame(good.can_id, bytes([good.data[0] ^ 0x5A]) + good.data[1:])
        s.step([bad, s.request("FULL", 8.0)])
    assert s.ecu.reject_reason == "NOT_ARMED"
    assert_not_braking(s.ecu)


def test_implausible_ego_speed_disarms_at_once(db):
    s = engaged(db)
    values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": 40000, "EGO_ACCEL": 0, "BRAKE_PEDAL": 0,
              "ACCEL_PEDAL": 0}  # raw 40000 = 400 km/h, outside the DBC range 0..300
    c = s.dyn_counter
    s.dyn_counter = (c + 1) % 16
    bogus = Frame(DYN.frame_id, protect(DYN, DYN.encode(values, scaling=False, strict=False), c))
    s.step([bogus, s.request("FULL", 6.0)])
    assert s.ecu.state == "STANDBY" and s.ecu.reject_reason == "NOT_ARMED"
    assert s.ecu.commanded_decel_mps2 == pytest.approx(6.0 - FALLBACK_MPS3 * CYCLE_S)


def test_corrupted_dynamics_stream_disarms_before_the_timeout(db):
    s = engaged(db)
    for k in range(3):  # 3 CRC errors in the E2E window of VEHICLE_DYNAMICS -> INVALID
        good = s.dynamics()
        s.step([Frame(good.can_id, bytes([good.data[0] ^ 0xFF]) + good.data[1:]),
                s.request("FULL", 6.0)])
        if k < 2:
            assert s.ecu.state == "ACTIVE"  # single errors are tolerated
    assert s.ecu.state == "STANDBY" and s.ecu.reject_reason == "NOT_ARMED"


def test_dynamics_timeout_exactly_at_and_beyond(db):
    s = engaged(db)
    t_dyn = s.t
    s.send_dynamics = False
    s.cycle("FULL", 6.0, n=10)  # requests keep coming every 10 ms
    assert round(s.t - t_dyn, 6) == DYNAMICS_TIMEOUT_S
    assert s.ecu.state == "ACTIVE" and s.ecu.armed
    s.step([], dt=US)
    assert s.ecu.state == "STANDBY" and s.ecu.reject_reason == "NOT_ARMED"
    c0 = s.ecu.commanded_decel_mps2
    s.cycle("FULL", 6.0, n=10)
    assert s.ecu.commanded_decel_mps2 == pytest.approx(c0 - FALLBACK_MPS3 * 0.1)


# -- standstill ----------------------------------------------------------------------------------
def test_request_started_while_moving_holds_at_standstill_for_the_hold_time(db):
    s = engaged(db, decel=8.0)
    s.speed_kmh = 0.0
    s.cycle("FULL", 8.0)
    t_stop = s.t
    while round(s.t - t_stop, 6) < STANDSTILL_HOLD_S:
        s.cycle("FULL", 8.0)
        assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted
        assert s.ecu.commanded_decel_mps2 == pytest.approx(8.0)
    assert round(s.t - t_stop, 6) == STANDSTILL_HOLD_S
    s.dyn_counter = (s.dyn_counter - 1) % 16  # same instant + 1 us: no new dynamics frame
    s.step([s.request("FULL", 8.0)], dt=US)
    assert s.ecu.state == "STANDBY" and s.ecu.reject_reason == "STANDSTILL"
    s.cycle("FULL", 8.0, n=10)
    assert s.ecu.commanded_decel_mps2 == pytest.approx(8.0 - FALLBACK_MPS3 * (0.1 + US), abs=1e-6)


def _brake_cut_by_a_timeout_at_crawl_speed(db, speed_kmh=3.0):
    """Braking to a stop, below the arm speed, when the requests stop for longer than the
    request timeout. Returns the Sim and the time the ECU declared the TIMEOUT."""
    s = engaged(db, decel=6.0)
    s.speed_kmh = speed_kmh
    s.cycle("FULL", 6.0, n=3)
    assert s.ecu.state == "ACTIVE"  # started while moving: holds below the arm speed
    for _ in range(10):
        s.cycle()  # dynamics only
        if s.ecu.state == "TIMEOUT":
            return s, s.t
    raise AssertionError("no TIMEOUT")


def test_brake_cut_by_a_request_timeout_resumes_below_the_arm_speed(db):
    # a short gap in the requests is not a new request: the car must not roll on at 3 km/h
    s, t_cut = _brake_cut_by_a_timeout_at_crawl_speed(db)
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted and s.ecu.reject_reason == "NONE"
    assert s.ecu.commanded_decel_mps2 > 0.0


@pytest.mark.parametrize("gap_s, resumes", [(STANDSTILL_HOLD_S - 0.02, True),
                                            (STANDSTILL_HOLD_S + 0.02, False)])
def test_resuming_after_a_timeout_is_bounded_by_the_hold_time(db, gap_s, resumes):
    s, t_cut = _brake_cut_by_a_timeout_at_crawl_speed(db)
    while round(s.t + CYCLE_S - t_cut, 6) < gap_s:
        s.cycle()
    s.cycle("FULL", 6.0, n=3)
    if resumes:
        assert s.ecu.state == "ACTIVE" and s.ecu.request_accepted
    else:  # that long after the brake was cut, it is a new request at standstill
        assert s.ecu.reject_reason == "STANDSTILL"
        assert_not_braking(s.ecu)


def test_a_brake_the_driver_took_over_after_a_timeout_is_not_resumed(db):
    # timeout cuts the brake, the driver overrides and releases, the requests stop again and
    # come back, all within the hold time: that is a new request at standstill
    s, t_cut = _brake_cut_by_a_timeout_at_crawl_speed(db)
    s.brake_pct = 80.0  # the driver demands 8 m/s^2 > the requested 6
    s.cycle("FULL", 6.0, n=3)
    assert s.ecu.state == "OVERRIDE"
    s.brake_pct = 0.0
    s.cycle("NONE")  # released: OVERRIDE -> STANDBY, and at once the requests stop again
    assert s.ecu.state == "STANDBY"
    s.cycle(n=5)
    assert s.ecu.state == "TIMEOUT" and s.t - t_cut < STANDSTILL_HOLD_S
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.reject_reason == "STANDSTILL" and s.ecu.state != "ACTIVE"
    s.cycle("FULL", 6.0, n=100)  # what is left of the old brake ramps out; nothing new builds
    assert s.ecu.reject_reason == "STANDSTILL"
    assert_not_braking(s.ecu)


def test_timeout_from_standby_at_crawl_speed_is_still_a_new_request(db):
    s = booted(db, speed_kmh=3.0)
    s.cycle(n=5)  # requests stop: TIMEOUT, never having braked
    assert s.ecu.state == "TIMEOUT"
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.reject_reason == "STANDSTILL"
    assert_not_braking(s.ecu)


def test_new_request_at_standstill_after_release_is_rejected(db):
    s = engaged(db)
    s.speed_kmh = 0.0
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.state == "ACTIVE"  # holding
    s.cycle("NONE", n=150)  # released and decayed
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.reject_reason == "STANDSTILL"
    assert_not_braking(s.ecu)


# -- request timeout -----------------------------------------------------------------------------
def test_request_timeout_exactly_at_and_beyond(db):
    s = engaged(db, decel=6.0)
    t_last = s.t
    s.cycle(n=3)  # dynamics only: 3 cycles without a request
    assert round(s.t - t_last, 6) == REQUEST_TIMEOUT_S
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == pytest.approx(6.0)
    s.step([], dt=US)
    assert s.ecu.state == "TIMEOUT" and s.ecu.reject_reason == "TIMEOUT"
    assert not s.ecu.request_accepted and s.ecu.counters["TIMEOUT"] == 1
    trace = []
    for _ in range(40):
        s.cycle()
        trace.append(s.ecu.commanded_decel_mps2)
    # ramps down at the fallback rate: no sudden release, no braking left after 0.3 s
    assert trace[9] == pytest.approx(6.0 - FALLBACK_MPS3 * (0.1 + US), abs=1e-6)
    assert all(b <= a for a, b in zip(trace, trace[1:]))
    assert trace[-1] == 0.0 and s.ecu.state == "TIMEOUT"


def test_invalid_frames_do_not_refresh_the_timeout(db):
    s = engaged(db)
    t_last = s.t
    for k in range(3):
        good = s.request("FULL", 6.0)
        bad_crc = Frame(good.can_id, bytes([good.data[0] ^ 1]) + good.data[1:])
        short = Frame(good.can_id, good.data[:7])
        remote = Frame(good.can_id, b"", is_remote=True)
        extended = Frame(good.can_id, good.data, is_extended=True)
        s.step([s.dynamics(), bad_crc, short, remote, extended])
        assert s.ecu.state == "ACTIVE" and not s.ecu.request_accepted
    assert round(s.t - t_last, 6) == REQUEST_TIMEOUT_S
    s.step([], dt=US)
    assert s.ecu.state == "TIMEOUT"
    assert s.ecu.counters["CRC"] == 3 and s.ecu.counters["DLC"] == 6
    assert s.ecu.counters["IGNORED"] >= 3  # extended id 0x100 is another message


def test_timeout_from_standby_and_recovery(db):
    s = booted(db)
    s.cycle("NONE", n=5)
    s.cycle(n=4)
    assert s.ecu.state == "TIMEOUT"
    s.cycle("FULL", 5.0, n=10)  # the sender is back: E2E re-syncs, braking resumes
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == pytest.approx(5.0)


# -- driver override -----------------------------------------------------------------------------
def _override_expected(brake_pct, accel_pct, requested_mps2):
    brake = brake_pct > BRAKE_PEDAL_MIN_PCT and brake_pct * BRAKE_PEDAL_MPS2_PER_PCT > requested_mps2 + 1e-9
    return brake or accel_pct > KICKDOWN_PCT


@pytest.mark.parametrize("mode,decel,requested", [("FULL", 6.0, 6.0), ("PARTIAL", 2.0, 2.0),
                                                  ("PREFILL", 0.0, 0.0)])
def test_brake_pedal_override_sweep(db, mode, decel, requested):
    for half_pct in range(0, 201):
        pedal = half_pct / 2
        s = engaged(db, decel=decel, mode=mode)
        s.brake_pct = pedal
        s.cycle(mode, decel)
        if _override_expected(pedal, 0.0, requested):
            assert s.ecu.state == "OVERRIDE" and s.ecu.reject_reason == "DRIVER_OVERRIDE", pedal
            assert s.ecu.commanded_decel_mps2 == 0.0, "override releases at once"
        else:
            assert s.ecu.state == "ACTIVE", pedal


def test_accelerator_kickdown_sweep(db):
    for half_pct in range(0, 201):
        pedal = half_pct / 2
        s = engaged(db, decel=10.0)
        s.accel_pct = pedal
        s.cycle("FULL", 10.0)
        if pedal > KICKDOWN_PCT:
            assert s.ecu.state == "OVERRIDE" and s.ecu.commanded_decel_mps2 == 0.0, pedal
        else:
            assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == 10.0, pedal


def test_override_is_left_only_after_pedals_released_and_request_none(db):
    s = engaged(db, decel=3.0)
    s.brake_pct = 80.0
    s.cycle("FULL", 3.0)
    assert s.ecu.state == "OVERRIDE"
    s.cycle("NONE", n=10)  # request back to NONE but the driver still brakes
    assert s.ecu.state == "OVERRIDE"
    s.brake_pct = 3.0  # light foot: below the override threshold, yet not released
    s.cycle("NONE", n=10)
    assert s.ecu.state == "OVERRIDE"
    s.brake_pct = PEDAL_RELEASED_PCT
    s.cycle("FULL", 3.0, n=10)  # released, but V-CAS still asks for braking
    assert s.ecu.state == "OVERRIDE" and s.ecu.reject_reason == "DRIVER_OVERRIDE"
    assert s.ecu.commanded_decel_mps2 == 0.0
    s.cycle(n=10)  # request timeout does not leave OVERRIDE either
    assert s.ecu.state == "OVERRIDE"
    s.cycle("NONE", n=3)
    assert s.ecu.state == "STANDBY" and s.ecu.request_accepted
    s.cycle("FULL", 3.0, n=20)
    assert s.ecu.state == "ACTIVE" and s.ecu.commanded_decel_mps2 == pytest.approx(3.0)


def test_kickdown_during_new_request_enters_override_without_braking(db):
    s = booted(db)
    s.accel_pct = 95.0
    s.cycle("NONE", n=5)
    assert s.ecu.state == "STANDBY"  # no request, nothing to override
    s.cycle("FULL", 8.0, n=10)
    assert s.ecu.state == "OVERRIDE"
    assert_not_braking(s.ecu)


def test_override_release_leaves_hydraulics_to_decay(db):
    s = engaged(db, decel=8.0)
    s.cycle("FULL", 8.0, n=40)
    a0 = s.ecu.actual_decel_mps2
    assert a0 > 7.0
    s.accel_pct = 100.0
    s.cycle("FULL", 8.0)
    assert s.ecu.commanded_decel_mps2 == 0.0
    s.cycle("FULL", 8.0, n=2)
    assert s.ecu.actual_decel_mps2 > 0.5 * a0  # dead time: the calliper is not yet released
    s.cycle("FULL", 8.0, n=100)
    assert s.ecu.actual_decel_mps2 < 0.01


# -- second sender -------------------------------------------------------------------------------
@pytest.mark.parametrize("offset, dtc, cycles", [
    (0, "FOREIGN_FLOOD", 9), (1, "FOREIGN_FLOOD", 9),  # lock-step with ours: only the rate shows it
    (2, "FOREIGN_SEQUENCE", 3), (3, "FOREIGN_SEQUENCE", 3), (8, "FOREIGN_SEQUENCE", 3),
    (15, "FOREIGN_SEQUENCE", 3)])
def test_second_sender_interleaving_counters_latches_fault(db, offset, dtc, cycles):
    s = engaged(db, decel=6.0)
    other = (s.req_counter + offset) % 16
    for k in range(12):
        s.step([s.dynamics(), s.request("FULL", 6.0), s.request("FULL", 10.0, counter=other)])
        other = (other + 1) % 16
        if s.ecu.state == "FAULT":
            break
    assert s.ecu.state == "FAULT", f"not detected within {k + 1} cycles"
    assert k < cycles
    assert s.ecu.reject_reason == "SECOND_SENDER" and s.ecu.counters["SECOND_SENDER"] == 1
    assert s.ecu.dtc == dtc and s.ecu.foreign_sender
    rep = s.ecu.foreign
    assert rep["dtc"] == dtc and rep["action"] == "latch" and rep["frames"] >= 1
    assert rep["first_seen_s"] <= s.t
    c0 = s.ecu.commanded_decel_mps2
    s.cycle("FULL", 6.0, n=5)  # the genuine sender alone again: FAULT stays latched
    assert s.ecu.state == "FAULT" and not s.ecu.request_accepted
    assert s.ecu.commanded_decel_mps2 == pytest.approx(max(0.0, c0 - FALLBACK_MPS3 * 0.05))
    s.cycle("FULL", 6.0, n=100)
    assert s.ecu.state == "FAULT" and s.ecu.commanded_decel_mps2 == 0.0
    assert s.ecu.counters["FAULT_LATCHED"] >= 105  # every later request frame is discarded
    s.ecu.reset()  # power cycle
    s.boot()
    s.cycle("FULL", 6.0, n=5)
    assert s.ecu.state == "ACTIVE"


def test_second_sender_from_standby_never_brakes_much(db):
    s = booted(db)
    other = 9
    for _ in range(10):
        s.step([s.dynamics(), s.request("NONE"), s.request("FULL", 10.0, counter=other)])
        other = (other + 1) % 16
    assert s.ecu.state == "FAULT"
    s.cycle("NONE", n=100)
    assert_not_braking(s.ecu)


def test_frames_faster_than_the_cycle_allows_latch_fault(db):
    s = engaged(db, decel=4.0)
    for k in range(40):  # one sender, correct counters, but every 5 ms
        frames = [s.dynamics()] if k % 2 == 0 else []
        s.step(frames + [s.request("FULL", 4.0)], dt=0.005)
        if s.ecu.state == "FAULT":
            break
    assert s.ecu.state == "FAULT" and s.ecu.reject_reason == "SECOND_SENDER"
    assert 0.05 <= (k + 1) * 0.005 <= 0.1


def test_nominal_rate_plus_mode_change_frames_is_not_a_second_sender(db):
    s = booted(db)
    modes = ["NONE", "PREFILL", "PARTIAL", "FULL"]
    for k in range(300):  # 3 s: cyclic frame every 10 ms + an immediate one on each mode change
        mode = modes[(k // 5) % 4]
        frames = [s.dynamics(), s.request(mode, 3.0)]
        if k % 5 == 0:
            frames.append(s.request(mode, 3.0))
        s.step(frames)
    assert s.ecu.state != "FAULT" and s.ecu.counters["SECOND_SENDER"] == 0


def test_single_sender_with_rare_loss_and_repeat_is_not_a_second_sender(db):
    s = booted(db)
    for k in range(300):
        if k % 37 == 0:
            s.req_counter = (s.req_counter + 1) % 16  # one frame lost
        frames = [s.dynamics(), s.request("FULL", 3.0)]
        if k % 53 == 0:
            frames.append(s.request("FULL", 3.0, counter=(s.req_counter - 1) % 16))  # a repeat
        s.step(frames)
    assert s.ecu.state == "ACTIVE" and s.ecu.counters["SECOND_SENDER"] == 0


def test_burst_drained_late_uses_bus_timestamps_not_arrival_in_one_step(db):
    s = booted(db)
    t_bus = 5000.0  # another clock: only differences matter
    burst = []
    for i in range(30):  # 300 ms of genuine 10 ms traffic, drained by one late step
        f = s.request("NONE")
        burst.append(Frame(f.can_id, f.data, timestamp_s=t_bus + i * CYCLE_S))
    s.step([s.dynamics()] + burst, dt=0.3)
    assert s.ecu.state != "FAULT"
    flood = [s.request("NONE") for _ in range(30)]  # the same without timestamps: too fast
    s.step([s.dynamics()] + flood)
    assert s.ecu.state == "FAULT"


# -- any frame on any id -----------------------------------------------------------------------
@pytest.mark.parametrize("with_valid_none_requests", [False, True])
def test_every_11bit_id_with_random_data_leaves_the_ecu_safe(db, with_valid_none_requests):
    rng = random.Random(0x7FF)
    s = booted(db)
    for can_id in range(0x800):
        frames = [s.dynamics()]
        if with_valid_none_requests:
            frames.append(s.request("NONE"))
        for _ in range(3):
            dlc = rng.choice([8, 8, 8, rng.randint(0, 8)])
            frames.append(Frame(can_id, bytes(rng.getrandbits(8) for _ in range(dlc)),
                                is_remote=rng.random() < 0.05))
        s.step(frames)
        assert_not_braking(s.ecu)
    assert s.ecu.counters["IGNORED"] >= 3 * (0x800 - 2)
    if with_valid_none_requests:
        assert s.ecu.state == "STANDBY" and s.ecu.counters["ACCEPTED"] >= 0x800
    else:
        assert s.ecu.state == "TIMEOUT"


def test_valid_request_frames_on_extended_ids_are_ignored(db):
    s = booted(db)
    for _ in range(20):
        f = s.request("FULL", 8.0)
        s.step([s.dynamics(), Frame(f.can_id, f.data, is_extended=True),
                Frame(f.can_id | 0x1000_0000, f.data, is_extended=True)])
    assert s.ecu.counters["IGNORED"] == 40
    assert_not_braking(s.ecu)


def test_flood_of_thousands_of_frames_in_one_step(db):
    rng = random.Random(1)
    s = booted(db)
    flood = [Frame(rng.choice([REQ.frame_id, DYN.frame_id, rng.randrange(0x800)]),
                   bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8))),
                   is_remote=rng.random() < 0.01) for _ in range(5000)]
    flood += [Frame(REQ.frame_id, b""), Frame(REQ.frame_id, bytes(64)), Frame(0x7FF, b"")]
    for _ in range(5):
        s.step([s.dynamics()] + flood)
        assert_not_braking(s.ecu)
    assert s.ecu.counters["RX_OVERFLOW"] == 5 * (len(flood) + 1 - 256)


def test_flood_of_valid_brake_requests_is_a_fault_not_braking(db):
    s = booted(db)
    s.step([s.dynamics()] + [s.request("FULL", 10.0) for _ in range(3000)])
    assert s.ecu.state == "FAULT"
    s.cycle("FULL", 10.0, n=20)
    assert_not_braking(s.ecu)


def test_objects_that_are_not_frames_never_raise(db):
    s = booted(db)
    junk = [None, 42, "frame", (0x100,), Frame("0x100", b"\x00" * 8), Frame(0x100, 8),
            Frame(0x100, None), Frame(None, b""), Frame(-1, b"\x00"), Frame(1 << 40, b"\x00"),
            Frame(REQ.frame_id, bytearray(8)), Frame(REQ.frame_id, memoryview(bytes(8)))]
    for _ in range(10):
        s.step([s.dynamics()] + junk)
        assert_not_braking(s.ecu)
    assert s.ecu.counters["MALFORMED"] == 10 * 8  # all but the ids out of range and the bytes-likes
    assert s.ecu.counters["CRC"] == 10 * 2


# -- hypothesis fuzz of step ---------------------------------------------------------------------
_random_frame = st.builds(
    lambda can_id, data, ext, rtr: ("raw", Frame(can_id, data, ext, rtr)),
    st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans(),
    st.sampled_from([False] * 9 + [True]))
_request_garbage = st.builds(lambda d: ("raw", Frame(REQ.frame_id, d)), st.binary(max_size=9))
# mostly well-formed sequences (so the fuzz reaches ACTIVE), plus every raw value and counter
_sequence_counter = st.one_of(st.none(), st.none(), st.none(), st.integers(0, 15))  # None: next
_protected_request = st.tuples(
    st.just("req"),
    st.one_of(st.sampled_from([3, 4]), st.sampled_from([0, 1, 2, 3, 4]), st.integers(0, 15)),
    st.one_of(st.integers(0, 500), st.integers(0, TARGET_DECEL_RAW_MAX)),  # TARGET_DECEL raw
    _sequence_counter)
_protected_dynamics = st.tuples(
    st.just("dyn"), st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 255),
    _sequence_counter)


def _steps(kinds):
    return st.lists(st.tuples(st.integers(1, 25), st.lists(st.one_of(*kinds), max_size=4)),
                    min_size=1, max_size=30)


class _Fuzzer:
    """Builds frames from drawn specs and keeps what a valid request needs (the oracle)."""

    def __init__(self, sim):
        self.sim = sim
        self.last_valid_counter = (sim.req_counter - 1) % 16  # boot's last NONE request
        self.last_valid_t = sim.t
        self.honourable: list[tuple[float, float]] = []  # (time, target) of possible requests

    def build(self, spec, t):
        s = self.sim
        if spec[0] == "raw":
            frame = spec[1]
        elif spec[0] == "req":
            _, mode, target, counter = spec
            if counter is None:
                counter, s.req_counter = s.req_counter, (s.req_counter + 1) % 16
            values = {sig.name: 0 for sig in REQ.signals}
            values.update(REQUEST_MODE=mode, TARGET_DECEL=target)
            frame = Frame(REQ.frame_id,
                          protect(REQ, REQ.encode(values, scaling=False, strict=False), counter))
        else:
            _, speed, brake, accel, counter = spec
            if counter is None:
                counter, s.dyn_counter = s.dyn_counter, (s.dyn_counter + 1) % 16
            values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed, "EGO_ACCEL": 0,
                      "BRAKE_PEDAL": brake, "ACCEL_PEDAL": accel}
            frame = Frame(DYN.frame_id,
                          protect(DYN, DYN.encode(values, scaling=False, strict=False), counter))
        self._note(frame, t)
        return frame

    def _note(self, f, t):
        if f.can_id != REQ.frame_id or f.is_extended or f.is_remote or len(f.data) != 8:
            return
        if not check_crc(REQ, f.data):
            return
        counter = f.data[1] & 0x0F
        delta = (counter - self.last_valid_counter) % 16
        # AUTOSAR E2E P02: MaxDeltaCounter = 2 + the 10 ms cycles that passed without new data
        missed = max(0, int((t - self.last_valid_t) / 0.01 + 0.5) - 1)
        self.last_valid_counter = counter
        if delta:
            self.last_valid_t = t
        raw = REQ.decode(f.data, decode_choices=False, scaling=False)
        if 1 <= delta <= 2 + missed and raw["REQUEST_MODE"] in (3, 4) and raw["TARGET_DECEL"] <= 500:
            self.honourable.append((t, raw["TARGET_DECEL"] * TARGET_DECEL_STEP_MPS2))


def _run_fuzz(steps, armed):
    s = booted(DB, dynamics=armed)
    fz = _Fuzzer(s)
    statuses = []
    prev = s.ecu.commanded_decel_mps2
    for dt_ms, specs in steps:
        t = round(s.t + dt_ms / 1000, 6)
        frames = [s.dynamics()] if armed else []
        frames += [fz.build(spec, t) for spec in specs]
        tx = s.step(frames, dt=dt_ms / 1000)
        statuses += tx
        c = s.ecu.commanded_decel_mps2
        assert 0.0 <= c <= MAX_DECEL_MPS2 and 0.0 <= s.ecu.actual_decel_mps2 <= MAX_DECEL_MPS2
        if c > prev + 1e-12:
            assert c - prev <= RISE_MPS3 * dt_ms / 1000 + 1e-9
            recent = [tgt for tf, tgt in fz.honourable if t - tf <= REQUEST_TIMEOUT_S + 1e-9]
            assert recent and max(recent) >= c - 1e-9, "decel rose without a valid brake request"
        if not armed:
            assert c == 0.0 and s.ecu.actual_decel_mps2 == 0.0 and s.ecu.state != "ACTIVE"
        prev = c
    for f in statuses:
        assert check_crc(STATUS, f.data)
        STATUS.decode(f.data)
    counters = [f.data[1] & 0x0F for f in statuses]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))


_FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_FUZZ
@given(_steps([_random_frame, _request_garbage, _protected_request, _protected_request,
               _protected_dynamics]))
def test_fuzz_step_brakes_only_after_a_valid_request_while_armed(steps):
    _run_fuzz(steps, armed=True)


def _not_dynamics(spec):
    kind, frame = spec
    if frame.can_id == DYN.frame_id:
        return ("raw", frame._replace(can_id=DYN.frame_id + 1))
    return spec


@_FUZZ
@given(_steps([_random_frame.map(_not_dynamics), _request_garbage, _protected_request,
               _protected_request]))
def test_fuzz_step_never_brakes_while_not_armed(steps):
    _run_fuzz(steps, armed=False)
