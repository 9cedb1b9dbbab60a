"""The gateway's round-trip monitor (actuation.link_monitor): request -> its counter echoed in
BRAKE_ECU_STATUS. Boundaries of the threshold and the debounce, the counter wrap, the echo that is
not there yet, stale and out-of-order echoes, recovery; then the chain requester -> brake ECU ->
requester -> supervisor, and the closed loop (delay:50ms detected, no fault never).

Numbers restated on purpose (a changed default must break a test): threshold 30 ms, 3 late
samples to confirm, 10 good ones to recover, 16 counters x 10 ms = 160 ms unambiguous.
"""
from __future__ import annotations

import logging
from collections import deque

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actuation.can_requester import BrakeRequester, CanConfig
from actuation.link_monitor import CONFIRM_SAMPLES, RECOVER_SAMPLES, RoundTripMonitor
from actuation.policy import BrakePolicy
from actuation.pwm import SimulatedPwm
from actuation.supervisor import Supervisor, SupervisorConfig
from firmware_sim import BrakeEcu, Frame

MAX_S = 0.030
CYCLE_S = 0.010
MS = 0.001


def test_defaults_restated():
    assert RoundTripMonitor().max_s == MAX_S == CanConfig().round_trip_max_s
    assert (CONFIRM_SAMPLES, RECOVER_SAMPLES) == (3, 10)


class Stream:
    """A requester sending counter k at k x 10 ms, and an ECU echoing each one ``rtt`` later."""

    def __init__(self, mon: RoundTripMonitor) -> None:
        self.mon = mon
        self.k = 0  # the next counter to send (unwrapped)
        self.k_echo = -1  # the last one echoed

    def send(self, t=None):
        t = self.k * CYCLE_S if t is None else t
        self.mon.sent(self.k % 16, t)
        self.k += 1
        return self.k - 1

    def round(self, rtt_s):
        """The echo of the request after the last one echoed, ``rtt_s`` after it was sent (the
        requester sending on meanwhile); returns the measurement."""
        k = self.k_echo + 1
        t_echo = k * CYCLE_S + rtt_s
        while self.k <= k or self.k * CYCLE_S <= t_echo - 1e-12:
            self.send()
        self.k_echo = k
        return self.mon.echo(k % 16, t_echo)


def fresh(**kw):
    mon = RoundTripMonitor(MAX_S, **kw)
    return mon, Stream(mon)


# -- threshold and debounce ------------------------------------------------------------------
@pytest.mark.parametrize("rtt_ms,late", [(29, False), (30, False), (31, True)])
def test_threshold_boundary_plus_minus_one_ms(rtt_ms, late):
    mon, s = fresh()
    for _ in range(CONFIRM_SAMPLES):
        rtt = s.round(rtt_ms * MS)
        assert rtt == pytest.approx(rtt_ms * MS)
    assert mon.late is late
    assert mon.stats["late_samples"] == (CONFIRM_SAMPLES if late else 0)


def test_debounce_needs_exactly_three_late_samples_in_a_row():
    mon, s = fresh()
    for rtt in (50, 50, 10, 50, 50):  # a good sample in between restarts the count
        s.round(rtt * MS)
        assert not mon.late
    s.round(50 * MS)
    assert mon.late and mon.why == "round trip 50.0 ms > 30.0 ms"
    assert mon.stats["late_events"] == 1 and mon.stats["first_late_t_s"] == pytest.approx(
        s.k_echo * CYCLE_S + 0.05)


def test_recovery_after_exactly_ten_good_samples_and_a_late_one_restarts_it(caplog):
    mon, s = fresh()
    with caplog.at_level(logging.WARNING, logger="actuation.link_monitor"):
        for _ in range(3):
            s.round(60 * MS)
        assert mon.late
        for _ in range(9):
            s.round(5 * MS)
        assert mon.late
        s.round(60 * MS)  # one late sample: the good count starts again, still late
        for _ in range(9):
            s.round(5 * MS)
        assert mon.late
        s.round(5 * MS)
        assert not mon.late and mon.why is None
    assert mon.stats["late_events"] == 1
    msgs = [r.getMessage() for r in caplog.records]
    assert any("CAN request path late: round trip 60.0 ms" in m for m in msgs)
    assert any("on time again" in m for m in msgs)
    s.round(60 * MS), s.round(60 * MS), s.round(60 * MS)
    assert mon.late and mon.stats["late_events"] == 2  # nothing latches; it can come back


# -- the 4-bit counter ----------------------------------------------------------------------
def test_measurement_is_exact_through_the_counter_wrap():
    mon, s = fresh()
    got = [s.round(20 * MS) for _ in range(40)]  # counters 0..15 two and a half times
    assert got == pytest.approx([0.02] * 40)
    assert not mon.late and mon.stats["stale_echoes"] == 0


@pytest.mark.parametrize("rtt_ms,reads_ms", [(150, 150), (159, 159), (170, 10), (200, 40)])
def test_unambiguous_below_16_cycles_beyond_reads_short_by_the_wrap(rtt_ms, reads_ms):
    """16 counters x 10 ms: a round trip of 160 ms or more reads 160 ms short, never long."""
    mon, s = fresh()
    assert s.round(rtt_ms * MS) == pytest.approx(reads_ms * MS)


def test_event_frames_shorten_the_wrap_by_one_cycle_each():
    mon = RoundTripMonitor(MAX_S)
    mon.sent(0, 0.0)
    mon.sent(1, 0.001)  # an immediate frame on a REQUEST_MODE change
    for k in range(2, 17):  # then the cycle: counter 0 comes round again at 0.15 s
        mon.sent(k % 16, 0.001 + (k - 1) * CYCLE_S)
    assert mon.echo(0, 0.155) == pytest.approx(0.004)  # a 155 ms round trip reads 4 ms


# -- echo none yet, repeated, stale ---------------------------------------------------------
def test_no_echo_yet_is_no_measurement_and_never_late():
    mon, s = fresh()
    for k in range(100):
        s.send()
        assert mon.echo(None, k * CYCLE_S + 0.5) is None
    assert not mon.late and mon.stats["samples"] == 0


def test_no_echo_between_late_samples_neither_confirms_nor_clears():
    mon, s = fresh()
    s.round(60 * MS), s.round(60 * MS)
    mon.echo(None, s.k * CYCLE_S)
    assert not mon.late
    s.round(60 * MS)
    assert mon.late


def test_the_same_echo_again_is_no_new_measurement():
    mon, s = fresh()
    assert s.round(10 * MS) == pytest.approx(0.01)
    for j in range(20):  # the ECU accepted nothing new: the echo stays, time goes on
        s.send()
        assert mon.echo(s.k_echo % 16, s.k * CYCLE_S + 1.0) is None
    assert not mon.late and mon.stats["samples"] == 1


def test_an_echo_going_back_is_stale_and_three_in_a_row_are_late():
    mon, s = fresh()
    for _ in range(5):
        s.round(10 * MS)
    newest = s.k_echo
    t = s.k * CYCLE_S
    for back in (2, 1, 3):  # counters sent before the one already echoed
        assert mon.echo((newest - back) % 16, t) is None
        t += CYCLE_S
    assert mon.stats["stale_echoes"] == 3 and mon.late and mon.why.startswith("stale echo")
    # the genuine sequence goes on from the request echoed before: measured again at once
    k = s.send()
    assert k == newest + 1 and mon.echo(k % 16, t) == pytest.approx(t - k * CYCLE_S)


def test_an_echo_of_a_counter_never_sent_is_stale():
    mon = RoundTripMonitor(MAX_S)
    mon.sent(0, 0.0), mon.sent(1, 0.01)
    assert mon.echo(9, 0.02) is None and mon.stats["stale_echoes"] == 1
    assert mon.echo(1, 0.03) == pytest.approx(0.02)  # no echo before: not held against it


def test_a_send_after_the_arrival_is_not_the_echoed_one():
    mon = RoundTripMonitor(MAX_S)
    for k in range(17):
        mon.sent(k % 16, k * CYCLE_S)  # counter 0 at 0 s and again at 0.16 s
    assert mon.echo(0, 0.155) == pytest.approx(0.155)  # the one sent at 0 s


def test_bad_arguments():
    with pytest.raises(ValueError, match="> 0"):
        RoundTripMonitor(0.0)
    with pytest.raises(ValueError, match="at least 1"):
        RoundTripMonitor(MAX_S, confirm=0)


@pytest.mark.parametrize("value,ok", [(0.004, False), (0.005, True), (0.15, True), (0.151, False)])
def test_config_range_keeps_the_threshold_below_the_wrap(value, ok):
    if ok:
        assert CanConfig(round_trip_max_s=value).round_trip_max_s == value
    else:
        with pytest.raises(ValueError, match="round_trip_max_s"):
            CanConfig(round_trip_max_s=value)


# -- properties -------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, MAX_S), st.booleans(), st.booleans()),
                min_size=1, max_size=120))
def test_on_time_echoes_never_report_late_whatever_is_lost(steps):
    """Any round trip within the threshold, any loss of requests (the echo skips) or of status
    frames (no sample), extra event frames: never late, never a stale echo."""
    mon = RoundTripMonitor(MAX_S)
    t, k, sends = 0.0, 0, deque()
    for rtt, lost, event in steps:
        for _ in range(2 if event else 1):
            mon.sent(k % 16, t)
            sends.append((k, t))
            k += 1
            t += 0.001 if event else CYCLE_S
        if not lost:
            kk, ts = sends[-1]
            mon.echo(kk % 16, ts + rtt)
    assert not mon.late and mon.stats["stale_echoes"] == 0 and mon.stats["late_samples"] == 0


@settings(max_examples=200, deadline=None)
@given(st.floats(MAX_S + 0.0011, 0.150), st.integers(CONFIRM_SAMPLES, 30))
def test_a_steady_delay_above_the_threshold_is_late_after_exactly_three(rtt, n):
    mon, s = fresh()
    for i in range(n):
        s.round(rtt)
        assert mon.late is (i + 1 >= CONFIRM_SAMPLES)


# -- the chain: requester -> brake ECU core -> requester -> supervisor ----------------------
class DelayedEcu:
    """A BrakeEcu on the far end of a virtual bus whose request path is ``delay_s`` late."""

    def __init__(self, db, channel: str, delay_s: float) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self.ecu = BrakeEcu(db)
        self.delay_s = delay_s
        self.held: deque = deque()
        self.next_s = 0.0

    def tick(self, now: float) -> None:
        while (msg := self.bus.recv(timeout=0)) is not None:
            self.held.append((now + self.delay_s, Frame(msg.arbitration_id, bytes(msg.data))))
        if now + 1e-9 < self.next_s:
            return
        self.next_s += CYCLE_S
        due = []
        while self.held and self.held[0][0] <= now + 1e-9:
            due.append(self.held.popleft()[1])
        for f in self.ecu.step(now, due):
            self.bus.send(can.Message(arbitration_id=f.can_id, data=f.data, timestamp=now,
                                      is_extended_id=False))


def run_chain(db, channel, delay_s, t_end=0.6):
    clock_t = [0.0]
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    ecu = DelayedEcu(db, channel, delay_s)
    req = BrakeRequester(bus, db=db, clock=lambda: clock_t[0], scheduling="manual")
    sup = Supervisor(BrakePolicy(), SimulatedPwm(lambda: clock_t[0]), req, SupervisorConfig(),
                     lambda: clock_t[0])
    states = []
    try:
        with sup:
            for i in range(int(round(t_end / MS))):
                clock_t[0] = i * MS
                st_ = sup.tick(clock_t[0])
                ecu.tick(clock_t[0])
                states.append((clock_t[0], st_.can_degraded, st_.fault_code))
    finally:
        bus.shutdown()
        ecu.bus.shutdown()
    return req, states


def test_chain_without_delay_measures_one_ecu_cycle_at_most_and_never_degrades(db):
    req, states = run_chain(db, "rtt-chain-0", 0.0)
    stats = req.link_monitor.stats
    assert stats["samples"] > 40 and stats["late_samples"] == 0
    assert stats["max_round_trip_s"] <= CYCLE_S + 2 * MS
    assert not any(deg for _, deg, _ in states)


def test_chain_with_a_50ms_request_delay_degrades_the_can_path_with_link_latency(db):
    req, states = run_chain(db, "rtt-chain-50", 0.050)
    mon = req.link_monitor
    assert mon.late and 0.05 <= mon.last_s <= 0.05 + CYCLE_S + 2 * MS
    first = next(t for t, deg, _ in states if deg)
    # frames reach the ECU 50 ms late, it re-qualifies (2 frames), then 3 late echoes
    assert first <= 0.05 + 2 * CYCLE_S + CONFIRM_SAMPLES * CYCLE_S + 2 * CYCLE_S
    assert states[-1][1:] == (True, "LINK_LATENCY")


# -- closed loop (hil.runner) ----------------------------------------------------------------
def _hil(tmp_path, faults):
    from hil.faults import parse_faults
    from hil.runner import RunOptions, run
    from hil.scenarios import apply_overrides, get_scenario

    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=20", "ttc_start_s=2.5"])
    return run(RunOptions(scn, tmp_path, plot=False, faults=parse_faults(faults)))


def test_hil_delay_50ms_is_detected_by_the_gateway_and_the_pwm_backup_arms(tmp_path):
    from hil import fault_suite as fs

    rep = _hil(tmp_path, ["delay:50ms"])
    lrt = rep["link_round_trip"]
    assert lrt["late_events"] == 1 and lrt["late_at_end"] and lrt["threshold_s"] == MAX_S
    # the first frames reach the ECU 50 ms late; re-qualification and 3 late echoes later
    assert 0.05 < lrt["first_late_t_s"] <= 0.15
    assert 0.05 <= lrt["max_round_trip_s"] <= 0.05 + CYCLE_S + 2 * MS
    assert [v for _, v in rep["state_changes"]["FAULT_CODE"]][-1] == "LINK_LATENCY"
    # the PWM brake module reads the supervisor's decision on its own 10 ms cycle
    armed = rep["brake_channels"]["pwm"]["first_armed_t_s"]
    assert lrt["first_late_t_s"] <= armed <= lrt["first_late_t_s"] + CYCLE_S + MS
    row = fs.fault_row(rep, "delay:50ms", "can")
    assert row["detected"] and "round trip late" in row["detected_by"]
    assert row["detection_delay_s"] <= 0.15 and row["meets_target"]
    assert rep["outcome"] == "avoided"


def test_hil_without_a_fault_the_round_trip_stays_within_one_ecu_cycle(tmp_path):
    rep = _hil(tmp_path, [])
    lrt = rep["link_round_trip"]
    assert lrt["samples"] > 200 and lrt["late_samples"] == 0 and lrt["late_events"] == 0
    assert lrt["stale_echoes"] == 0 and lrt["max_round_trip_s"] <= CYCLE_S + 1 * MS
    assert "LINK_LATENCY" not in [v for _, v in rep["state_changes"]["FAULT_CODE"]]
    assert rep["brake_channels"]["pwm"]["first_armed_t_s"] is None
