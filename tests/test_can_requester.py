"""BrakeRequester over python-can ``virtual``: cyclic requests, E2E, immediate frames, heartbeat,
ECU-status monitoring, shutdown, manual scheduling, bus selection and bad input.

Each test uses its own virtual channel and shuts every bus down (conftest fails a test that does
not). Deterministic behaviour is tested with ``scheduling="manual"`` and a simulated clock; only
the timing of the real threads uses wall time, in short windows with generous bounds.
"""
from __future__ import annotations

import itertools
import logging
import math
import statistics
import threading
import time

import can
import conftest
import pytest
from hypothesis import given, settings, strategies as st

from actuation.bus import BusOpenError
from actuation.can_requester import (BrakeRequester, CanConfig, EcuFeedback, HeartbeatState,
                                     decode_request, decode_status, encode_heartbeat,
                                     encode_request, open_bus_for)
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from dbc import DBC_PATH, ContractError
from dbc.e2e import check_crc, protect
from vcas.config import build
from vcas.errors import ConfigError

_ids = itertools.count()


@pytest.fixture
def channel(request):
    return f"req-{request.node.name}-{next(_ids)}"


@pytest.fixture
def buses(channel):
    """(tx, rx): the requester's bus and a second node on the same virtual channel."""
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


@pytest.fixture
def ids(db):
    return {n: db.get_message_by_name(n).frame_id
            for n in ("VCAS_BRAKE_REQUEST", "BRAKE_ECU_STATUS", "VCAS_HEARTBEAT")}


def drain(bus, timeout=0.0):
    return conftest.drain(bus, quiet_s=timeout)


def of(frames, frame_id):
    return [m for m in frames if m.arbitration_id == frame_id]


def counters(frames):
    return [m.data[1] & 0x0F for m in frames]


def consecutive(cs):
    return all((b - a) % 16 == 1 for a, b in zip(cs, cs[1:]))


def cmd(mode=RequestMode.PARTIAL, decel=4.0, pwm=60.0, conf=0.8, ttc=1.25, reason=BrakeReason.TTC):
    return BrakeCommand(mode, decel, pwm, conf, ttc, reason, 0.0)


def status_payload(db, counter, **values):
    msg = db.get_message_by_name("BRAKE_ECU_STATUS")
    sig = {"CRC": 0, "COUNTER": 0, "ECU_STATE": "ACTIVE", "ACTUAL_DECEL": 2.0,
           "BRAKE_PRESSURE": 20.0, "REQUEST_ACCEPTED": "ACCEPTED", "REJECT_REASON": "NONE",
           "COMMANDED_DECEL": 4.0, "DTC": "NONE", "FOREIGN_SENDER": 0,
           "REQUEST_COUNTER_ECHO": 0, "REQUEST_ECHO_VALID": "NONE"}
    sig.update(values)
    return protect(msg, msg.encode(sig, strict=False), counter)


def status_msg(db, counter, corrupt=False, **values):
    data = bytearray(status_payload(db, counter, **values))
    if corrupt:
        data[0] ^= 0xFF
    return can.Message(arbitration_id=db.get_message_by_name("BRAKE_ECU_STATUS").frame_id,
                       is_extended_id=False, data=bytes(data))


# ---------------------------------------------------------------------------------------------
# encoding helpers
# ---------------------------------------------------------------------------------------------
def test_encode_request_by_name(db):
    data = encode_request(db, cmd(ttc=1.25, conf=0.8), 7)
    msg = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    assert check_crc(msg, data) and data[1] & 0x0F == 7
    d = decode_request(db, data)
    assert d["REQUEST_MODE"] == "PARTIAL" and d["REASON"] == "TTC"
    assert d["TARGET_DECEL"] == pytest.approx(4.0)
    assert d["CONFIDENCE"] == pytest.approx(80.0)  # confidence 0..1 -> percent
    assert d["PWM_DUTY"] == pytest.approx(60.0)
    assert d["TTC"] == pytest.approx(1.25)


def test_decode_status_by_name(db):
    d = decode_status(db, status_payload(db, 9, ECU_STATE="OVERRIDE", REJECT_REASON="DRIVER_OVERRIDE",
                                         REQUEST_ACCEPTED="REJECTED", BRAKE_PRESSURE=12.5))
    assert (d["ECU_STATE"], d["REJECT_REASON"], d["REQUEST_ACCEPTED"]) == \
        ("OVERRIDE", "DRIVER_OVERRIDE", "REJECTED")
    assert d["BRAKE_PRESSURE"] == 12.5 and d["COUNTER"] == 9


def test_ttc_none_is_the_dbc_none_value(db):
    d = decode_request(db, encode_request(db, cmd(ttc=None), 0))
    assert d["TTC"] == "NONE"


@pytest.mark.parametrize("ttc", [12.7, 12.74, 12.75, 13.0, 100.0])
def test_large_ttc_clamps_below_none(db, ttc):
    # raw 255 is NONE: a far target must still read as a (maximal) TTC, never as "no target"
    d = decode_request(db, encode_request(db, cmd(ttc=ttc), 0))
    assert d["TTC"] == pytest.approx(12.70)


@pytest.mark.parametrize("decel,expected", [(0.0, 0.0), (11.96, 11.96), (12.0, 12.0), (12.5, 12.0), (500.0, 12.0)])
def test_target_decel_clamps_to_the_dbc_range(db, decel, expected):
    d = decode_request(db, encode_request(db, cmd(decel=decel), 0))
    assert d["TARGET_DECEL"] == pytest.approx(expected, abs=0.011)


@settings(max_examples=150, deadline=None)
@given(mode=st.sampled_from(list(RequestMode)), reason=st.sampled_from(list(BrakeReason)),
       decel=st.floats(0, 12), pwm=st.floats(0, 100), conf=st.floats(0, 1),
       ttc=st.none() | st.floats(0, 12.7), counter=st.integers(0, 40))
def test_encode_request_round_trips(db, mode, reason, decel, pwm, conf, ttc, counter):
    if mode is RequestMode.NONE:
        decel = pwm = 0.0
    c = BrakeCommand(mode, decel, pwm, conf, ttc, reason, 0.0)
    data = encode_request(db, c, counter)
    assert check_crc(db.get_message_by_name("VCAS_BRAKE_REQUEST"), data)
    d = decode_request(db, data)
    assert d["COUNTER"] == counter % 16
    assert d["REQUEST_MODE"] == mode.name and d["REASON"] == reason.name
    assert abs(d["TARGET_DECEL"] - decel) <= 0.01 + 1e-9
    assert abs(d["PWM_DUTY"] - pwm) <= 0.25 + 1e-9
    assert abs(d["CONFIDENCE"] - conf * 100) <= 0.25 + 1e-9
    if ttc is None:
        assert d["TTC"] == "NONE"
    else:
        assert abs(d["TTC"] - ttc) <= 0.025 + 1e-9


def test_encode_heartbeat_by_name(db):
    hb = HeartbeatState("DEGRADED", (True, False, True), 14.5, "CAMERA_LOST", perception_stale=False,
                        ecu_lost=True, can_degraded=True, pwm_active=True)
    data = encode_heartbeat(db, hb, 3)
    assert check_crc(db.get_message_by_name("VCAS_HEARTBEAT"), data)
    d = db.get_message_by_name("VCAS_HEARTBEAT").decode(data)
    assert d["SYSTEM_STATE"] == "DEGRADED" and d["FAULT_CODE"] == "CAMERA_LOST"
    assert (d["CAM_LEFT_OK"], d["CAM_CENTER_OK"], d["CAM_RIGHT_OK"]) == ("OK", "STALE", "OK")
    assert d["PERCEPTION_RATE"] == pytest.approx(14.5)
    assert (d["PERCEPTION_STALE"], d["ECU_LOST"], d["CAN_DEGRADED"], d["PWM_ACTIVE"]) == \
        ("FRESH", "LOST", "DEGRADED", "ON")


def test_state_names_match_the_dbc(db):
    from actuation.can_requester import ECU_STATES, FAULT_CODES, SYSTEM_STATES

    def names(msg, sig):
        return tuple(str(v) for v in db.get_message_by_name(msg).get_signal_by_name(sig).choices.values())

    assert names("VCAS_HEARTBEAT", "SYSTEM_STATE") == SYSTEM_STATES
    assert names("VCAS_HEARTBEAT", "FAULT_CODE") == FAULT_CODES
    assert names("BRAKE_ECU_STATUS", "ECU_STATE") + ("UNKNOWN",) == ECU_STATES


@pytest.mark.parametrize("kwargs", [dict(system_state="RUNNING"), dict(fault_code="OOPS"),
                                    dict(cameras_ok=(True, True)), dict(perception_rate_hz=-1.0),
                                    dict(perception_rate_hz=math.nan)])
def test_heartbeat_state_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        HeartbeatState(**kwargs)


# ---------------------------------------------------------------------------------------------
# periodic scheduling: real threads, wall clock
# ---------------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_cyclic_rates_counters_and_crc(db, buses, ids):
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    t_start = time.monotonic()
    req.start()
    try:
        time.sleep(1.05)
    finally:
        elapsed = time.monotonic() - t_start
        req.stop(final_none=False)
    frames = drain(rx)
    requests, heartbeats = of(frames, ids["VCAS_BRAKE_REQUEST"]), of(frames, ids["VCAS_HEARTBEAT"])
    skipped = req.stats["skipped"]
    # ~100 Hz and ~10 Hz. This VM stalls threads for up to ~100 ms now and then: the requester
    # then skips the missed slots (counted) instead of bursting, so sent + skipped covers the run
    # every 10 ms slot between the first and the last frame was either sent or counted skipped
    # (never more frames than slots; a stall while stop() joins the thread can leave the last
    # slots neither sent nor counted, seen once in CI: up to 20 % of the slots)
    span = requests[-1].timestamp - requests[0].timestamp
    slots = span / 0.010 + 1
    assert 0.8 * slots - 2 <= len(requests) + skipped["VCAS_BRAKE_REQUEST"] <= slots + 2
    hb_span = heartbeats[-1].timestamp - heartbeats[0].timestamp
    hb_slots = hb_span / 0.100 + 1
    assert 0.8 * hb_slots - 1.2 <= len(heartbeats) + skipped["VCAS_HEARTBEAT"] <= hb_slots + 1.2
    assert span > 0.8 * elapsed and len(requests) >= 50  # stalls are the exception
    intervals = [b.timestamp - a.timestamp for a, b in zip(requests, requests[1:])]
    assert statistics.median(intervals) == pytest.approx(0.010, abs=0.0005)
    # never a burst: a 100 ms window holds its 10 frames, +1 when it starts at a frame that was
    # late by almost a period, +1 for a frame sent within the pacing tolerance before its slot.
    # (python-can's own catch-up would put ~20 here after a 100 ms stall; the ECU allows 15)
    ts = [m.timestamp for m in requests]
    assert max(sum(1 for u in ts if t <= u < t + 0.1) for t in ts) <= 12
    hb_intervals = [b.timestamp - a.timestamp for a, b in zip(heartbeats, heartbeats[1:])]
    assert statistics.median(hb_intervals) == pytest.approx(0.100, abs=0.005)
    # one counter sequence 0, 1, ..., 15, 0, ... starting at 0, every CRC valid
    for frames_, name in ((requests, "VCAS_BRAKE_REQUEST"), (heartbeats, "VCAS_HEARTBEAT")):
        cs = counters(frames_)
        assert cs == [i % 16 for i in range(len(cs))]
        m = db.get_message_by_name(name)
        assert all(check_crc(m, f.data) and f.dlc == 8 and not f.is_extended_id for f in frames_)
    assert req.stats["VCAS_BRAKE_REQUEST"] == len(requests)
    assert req.stats["VCAS_HEARTBEAT"] == len(heartbeats)


def test_cyclic_frames_carry_the_current_command(db, buses, ids):
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    req.set_heartbeat(HeartbeatState("OK", (True, True, True), 15.0, "NONE", pwm_active=True))
    req.start()
    try:
        c = cmd(RequestMode.FULL, 9.5, 100.0, 0.97, 0.4, BrakeReason.BRAKE_LIGHT_NEAR)
        req.set_command(c)
        drain(rx)
        time.sleep(0.25)
        frames = drain(rx)
    finally:
        req.stop(final_none=False)
    requests = of(frames, ids["VCAS_BRAKE_REQUEST"])
    assert len(requests) >= 5
    for f in requests:
        d = decode_request(db, f.data)
        assert (d["REQUEST_MODE"], d["REASON"]) == ("FULL", "BRAKE_LIGHT_NEAR")
        assert d["TARGET_DECEL"] == pytest.approx(9.5)
        assert d["CONFIDENCE"] == pytest.approx(97.0, abs=0.25)
        assert d["PWM_DUTY"] == pytest.approx(100.0)
        assert d["TTC"] == pytest.approx(0.4)
    hb = db.get_message_by_name("VCAS_HEARTBEAT")
    hbs = [hb.decode(f.data) for f in of(frames, ids["VCAS_HEARTBEAT"])]
    assert hbs and all(h["SYSTEM_STATE"] == "OK" and h["PERCEPTION_RATE"] == 15.0
                       and h["PWM_ACTIVE"] == "ON" for h in hbs)


def test_mode_change_sends_an_extra_frame_at_once(db, buses, ids):
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    req.start()
    gaps = []

    def next_request(timeout=0.2):
        got = conftest.drain(rx, quiet_s=timeout, within_s=1.0,
                             keep=lambda m: m.arbitration_id == ids["VCAS_BRAKE_REQUEST"],
                             first=True)
        assert got, "request frames stopped"
        return got[0]

    try:
        modes = [RequestMode.WARN, RequestMode.PARTIAL, RequestMode.FULL, RequestMode.PREFILL,
                 RequestMode.NONE, RequestMode.FULL]
        for mode in modes:
            # align to a cyclic frame: the next cycle is then ~10 ms away
            drain(rx)
            f = next_request()
            t0 = time.perf_counter()
            req.set_command(cmd(mode, 0.0 if mode is RequestMode.NONE else 3.0,
                                0.0 if mode is RequestMode.NONE else 30.0))
            before = [f]
            g = next_request()
            deadline = time.monotonic() + 1.0
            while decode_request(db, g.data)["REQUEST_MODE"] != mode.name:
                assert time.monotonic() < deadline, f"{mode.name} never sent"
                before.append(g)  # a cyclic frame already on its way (thread stalled after f)
                g = next_request()
            gaps.append(time.perf_counter() - t0)
            # the frame after it is the next cyclic one: one counter sequence throughout
            h = next_request()
            assert consecutive(counters(before + [g, h]))
            assert decode_request(db, h.data)["REQUEST_MODE"] == mode.name
    finally:
        req.stop(final_none=False)
    assert req.stats["immediate"] == len(modes)
    # it did not wait for the next cycle (~10 ms after the aligned frame)
    assert statistics.median(gaps) < 0.002


def test_same_mode_sends_no_extra_frame(db, buses, ids):
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    req.start()
    try:
        req.set_command(cmd(RequestMode.PARTIAL, 2.0))
        assert req.stats["immediate"] == 1
        sent = req.stats["VCAS_BRAKE_REQUEST"]
        for decel in (2.5, 3.0, 3.5):  # content changes, mode does not
            req.set_command(cmd(RequestMode.PARTIAL, decel))
        assert req.stats["immediate"] == 1 and req.stats["VCAS_BRAKE_REQUEST"] - sent <= 1
        deadline = time.monotonic() + 1.0
        last = None
        while last is None or decode_request(db, last.data)["TARGET_DECEL"] != 3.5:
            assert time.monotonic() < deadline, "the cyclic frames never carried the new content"
            time.sleep(0.02)
            frames = of(drain(rx), ids["VCAS_BRAKE_REQUEST"])
            last = frames[-1] if frames else last
    finally:
        req.stop(final_none=False)
    assert req.stats["immediate"] == 1


def test_counter_stays_one_sequence_under_concurrent_mode_changes(db, buses, ids):
    """The immediate frames come from another thread: cyclic and immediate frames still leave in
    strict counter order (the ECU would otherwise see REPEATED/WRONGSEQUENCE)."""
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    req.start()
    stop = threading.Event()

    def toggle():
        for i in itertools.count():
            if stop.is_set():
                return
            req.set_command(cmd(RequestMode.FULL, 8.0) if i % 2 else BrakeCommand.release())
            time.sleep(0.0007)

    th = threading.Thread(target=toggle)
    th.start()
    try:
        time.sleep(0.4)
    finally:
        stop.set()
        th.join()
        req.stop()
    frames = of(drain(rx), ids["VCAS_BRAKE_REQUEST"])
    assert req.stats["immediate"] > 100
    assert len(frames) == req.stats["VCAS_BRAKE_REQUEST"]
    cs = counters(frames)
    assert cs[0] == 0 and consecutive(cs)
    m = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    assert all(check_crc(m, f.data) for f in frames)


def test_status_through_the_notifier(db, buses):
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    req.start()
    try:
        assert req.feedback.state == "UNKNOWN"
        for c in range(4):
            rx.send(status_msg(db, c, ECU_STATE="ACTIVE", ACTUAL_DECEL=3.3, BRAKE_PRESSURE=41.5))
            time.sleep(0.01)
        deadline = time.monotonic() + 1.0
        while req.feedback.actual_decel_mps2 != pytest.approx(3.3) and time.monotonic() < deadline:
            time.sleep(0.005)
        fb = req.feedback
        assert (fb.state, fb.lost, fb.e2e_status) == ("ACTIVE", False, "OK")
        assert fb.brake_pressure_bar == pytest.approx(41.5) and fb.request_accepted
        time.sleep(0.15)  # silence: the Notifier sees nothing, poll() applies the timeout
        fb = req.poll()
        assert fb.lost and fb.e2e_status == "NODATA"
        assert fb.state == "ACTIVE"  # last known, flagged lost
    finally:
        req.stop(final_none=False)


def test_stop_leaves_a_final_none_request(db, buses, ids):
    tx, rx = buses
    # a slow heartbeat: its thread sleeps ~1 s, the final request must not wait for it
    req = BrakeRequester(tx, CanConfig(heartbeat_period_s=1.0), db=db)
    req.start()
    req.set_command(cmd(RequestMode.FULL, 9.0, 100.0))
    time.sleep(0.05)
    t_stop = time.time()
    req.stop()
    req.stop()  # idempotent: no second final frame
    time.sleep(0.05)  # nothing may follow it
    frames = of(drain(rx), ids["VCAS_BRAKE_REQUEST"])
    last = decode_request(db, frames[-1].data)
    assert (last["REQUEST_MODE"], last["REASON"]) == ("NONE", "SHUTDOWN")
    assert last["TARGET_DECEL"] == 0 and last["PWM_DUTY"] == 0
    # FULL up to stop(); after it only NONE/SHUTDOWN: the final frame, and at most one cyclic
    # frame that the task thread was already preparing when stop() came (it gets the release)
    decoded = [decode_request(db, f.data) for f in frames]
    first_release = next(i for i, d in enumerate(decoded) if d["REASON"] == "SHUTDOWN")
    modes = [d["REQUEST_MODE"] for d in decoded[:first_release]]
    assert "FULL" in modes
    assert set(modes[modes.index("FULL"):]) == {"FULL"} and set(modes[:modes.index("FULL")]) <= {"NONE"}
    assert all((d["REQUEST_MODE"], d["REASON"]) == ("NONE", "SHUTDOWN") for d in decoded[first_release:])
    assert len(decoded) - first_release <= 2
    assert frames[-1].timestamp - t_stop < 0.5
    assert consecutive(counters(frames))
    assert req.stats["final"] == 1
    # after stop nothing is sent any more, whatever the caller does
    req.set_command(cmd(RequestMode.FULL))
    time.sleep(0.02)
    assert drain(rx) == []
    with pytest.raises(RuntimeError):
        req.start()


def test_stop_on_a_broken_bus_logs_one_line(db, channel, caplog):
    tx = can.Bus(interface="virtual", channel=channel)
    req = BrakeRequester(tx, db=db)
    try:
        req.start()
        time.sleep(0.02)
        tx.shutdown()  # the owner closed the bus under us
        with caplog.at_level(logging.WARNING, logger="actuation.can_requester"):
            req.stop()  # must not raise
    finally:
        tx.shutdown()
    ours = [r for r in caplog.records if r.name == "actuation.can_requester"]
    final = [r for r in ours if "final NONE request not sent" in r.getMessage()]
    assert len(final) == 1 and "closed bus" in final[0].getMessage()
    # at most one more line, from the receive side noticing the same dead bus; no tracebacks
    assert len(ours) <= 2 and not any(r.exc_info for r in ours)


def test_stop_before_start_sends_nothing(db, buses):
    tx, rx = buses
    req = BrakeRequester(tx, db=db)
    req.stop()
    assert drain(rx) == []


# ---------------------------------------------------------------------------------------------
# manual scheduling: simulated clock, no threads
# ---------------------------------------------------------------------------------------------
class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


def test_manual_scheduling_sends_exactly_the_due_frames(db, buses, ids):
    tx, rx = buses
    clock = FakeClock(100.0)
    threads_before = threading.active_count()
    req = BrakeRequester(tx, db=db, clock=clock, scheduling="manual")
    req.start()
    sent = []
    for k in range(1001):  # 1 ms ticks over 1 s, time built by summation like a simulator
        sent += req.tick(clock.t)
        clock.t += 0.001
    assert threading.active_count() == threads_before  # no threads at all
    frames = drain(rx)
    requests, hbs = of(frames, ids["VCAS_BRAKE_REQUEST"]), of(frames, ids["VCAS_HEARTBEAT"])
    assert len(requests) == 101 and len(hbs) == 11
    assert [m.timestamp for m in requests] == pytest.approx([100.0 + 0.01 * k for k in range(101)], abs=1e-6)
    assert [m.timestamp for m in hbs] == pytest.approx([100.0 + 0.1 * k for k in range(11)], abs=1e-6)
    assert counters(requests) == [k % 16 for k in range(101)]
    assert len(sent) == len(frames)
    req.stop()
    last = of(drain(rx), ids["VCAS_BRAKE_REQUEST"])
    assert len(last) == 1 and decode_request(db, last[0].data)["REASON"] == "SHUTDOWN"
    assert last[0].timestamp == pytest.approx(clock.t - 0.001)  # stamped with the last tick time


def test_manual_tick_sends_at_most_one_frame_per_message_and_resyncs(db, buses, ids):
    tx, rx = buses
    req = BrakeRequester(tx, db=db, scheduling="manual")
    req.start(now_s=0.0)
    assert len(req.tick(0.0)) == 2  # request + heartbeat due at start
    assert req.tick(0.0099) == []
    assert [m.arbitration_id for m in req.tick(0.010)] == [ids["VCAS_BRAKE_REQUEST"]]
    # 55 ms late: one frame (not a burst), and the grid restarts from this tick
    assert [m.arbitration_id for m in req.tick(0.065)] == [ids["VCAS_BRAKE_REQUEST"]]
    assert req.tick(0.0749) == []
    assert len(req.tick(0.075)) == 1
    assert consecutive(counters(of(drain(rx), ids["VCAS_BRAKE_REQUEST"])))


def test_manual_immediate_frame_uses_the_simulated_time(db, buses, ids):
    tx, rx = buses
    req = BrakeRequester(tx, db=db, scheduling="manual")
    req.set_command(cmd(RequestMode.FULL))  # not started: nothing sent
    assert drain(rx) == []
    req.start(now_s=5.0)
    req.tick(5.0)
    req.tick(5.003)
    drain(rx)
    req.set_command(BrakeCommand.release())
    req.set_command(cmd(RequestMode.PARTIAL))
    frames = of(drain(rx), ids["VCAS_BRAKE_REQUEST"])
    assert [decode_request(db, f.data)["REQUEST_MODE"] for f in frames] == ["NONE", "PARTIAL"]
    assert [f.timestamp for f in frames] == [5.003, 5.003]
    assert counters(frames) == [1, 2]


def test_tick_before_start_is_an_error(db, buses):
    tx, _ = buses
    req = BrakeRequester(tx, db=db, scheduling="manual")
    with pytest.raises(RuntimeError, match="start"):
        req.tick(0.0)


# ---------------------------------------------------------------------------------------------
# status monitoring (manual: deterministic receive times)
# ---------------------------------------------------------------------------------------------
@pytest.fixture
def monitor(db, buses):
    """(requester, ecu_bus, t): a manual requester started at t=0 and a function feeding one
    status frame and ticking at time t."""
    tx, ecu = buses

    def make(config=CanConfig()):
        req = BrakeRequester(tx, config=config, db=db, scheduling="manual")
        req.start(now_s=0.0)
        req.tick(0.0)

        def feed(t, counter, corrupt=False, **values):
            ecu.send(status_msg(db, counter, corrupt=corrupt, **values))
            req.tick(t)
            return req.poll(t)

        return req, feed

    return make


def test_valid_status_frames_become_feedback(monitor):
    req, feed = monitor()
    fb = feed(0.01, 0, ECU_STATE="STANDBY", ACTUAL_DECEL=0.0)
    assert fb.state == "UNKNOWN" and fb.e2e_status == "INITIAL"  # min_ok_init = 2
    fb = feed(0.02, 1, ECU_STATE="ACTIVE", ACTUAL_DECEL=2.5, COMMANDED_DECEL=4.0,
              BRAKE_PRESSURE=31.0, REQUEST_ACCEPTED="ACCEPTED", REJECT_REASON="NONE")
    assert fb == EcuFeedback("ACTIVE", 2.5, 4.0, 31.0, True, "NONE", "OK", False, 0.02, "VALID")
    fb = feed(0.03, 2, ECU_STATE="STANDBY", ACTUAL_DECEL=0.0, REQUEST_ACCEPTED="REJECTED",
              REJECT_REASON="STANDSTILL")
    assert (fb.state, fb.request_accepted, fb.reject_reason) == ("STANDBY", False, "STANDSTILL")
    assert req.stats["status_e2e"]["OK"] == 2


def test_bad_frames_give_their_status_and_no_feedback(monitor):
    req, feed = monitor()
    feed(0.01, 0)
    good = feed(0.02, 1, ACTUAL_DECEL=1.0)
    assert good.actual_decel_mps2 == 1.0
    # corrupted CRC: ERROR, values from it are not used
    fb = feed(0.03, 2, corrupt=True, ACTUAL_DECEL=7.0)
    assert fb.e2e_status == "ERROR" and fb.actual_decel_mps2 == 1.0 and not fb.lost
    # counter repeated: REPEATED, not used
    fb = feed(0.04, 1, ACTUAL_DECEL=7.0)
    assert fb.e2e_status == "REPEATED" and fb.actual_decel_mps2 == 1.0
    # one frame lost (delta 2): tolerated by default
    fb = feed(0.05, 3, ACTUAL_DECEL=1.5)
    assert fb.e2e_status == "OKSOMELOST" and fb.actual_decel_mps2 == 1.5
    # a jump of 3: WRONGSEQUENCE, not used
    fb = feed(0.06, 6, ACTUAL_DECEL=7.0)
    assert fb.e2e_status == "WRONGSEQUENCE" and fb.actual_decel_mps2 == 1.5
    counts = req.stats["status_e2e"]
    assert (counts["ERROR"], counts["REPEATED"], counts["WRONGSEQUENCE"]) == (1, 1, 1)


def test_counter_tolerance_is_configurable(monitor):
    req, feed = monitor(CanConfig(e2e_max_delta_counter=4))
    feed(0.01, 0)
    feed(0.02, 1)
    fb = feed(0.03, 5, ACTUAL_DECEL=2.2)  # delta 4
    assert fb.e2e_status == "OKSOMELOST" and fb.actual_decel_mps2 == 2.2
    fb = feed(0.04, 10, ACTUAL_DECEL=7.0)  # delta 5
    assert fb.e2e_status == "WRONGSEQUENCE" and fb.actual_decel_mps2 == 2.2


def test_error_burst_invalidates_until_recovery(monitor):
    req, feed = monitor()
    feed(0.01, 0)
    feed(0.02, 1, ACTUAL_DECEL=1.0)
    for i, t in enumerate((0.03, 0.04, 0.05)):
        feed(t, 2 + i, corrupt=True)
    # INVALID (AUTOSAR E2E_SMCheck): good frames are not used until the window of 8 holds no
    # more than e2e_max_errors_valid (2) errors and at least min_ok_invalid (3) OKs: the first
    # error has to leave the window, which takes the 6th good frame
    for k in range(5):
        fb = feed(0.06 + k * 0.01, 2 + k, ACTUAL_DECEL=2.0)
        assert fb.e2e_state == "INVALID" and fb.actual_decel_mps2 == 1.0
    fb = feed(0.11, 7, ACTUAL_DECEL=2.0)
    assert fb.e2e_state == "VALID" and fb.actual_decel_mps2 == 2.0


@pytest.mark.parametrize("timeout_s", [0.05, 0.1, 0.3])
def test_silence_marks_the_ecu_lost_after_the_timeout(monitor, timeout_s):
    req, feed = monitor(CanConfig(ecu_timeout_s=timeout_s))
    feed(0.01, 0)
    fb = feed(0.02, 1, ECU_STATE="ACTIVE")
    assert fb.state == "ACTIVE" and not fb.lost
    assert not req.poll(0.02 + timeout_s - 1e-6).lost
    req.tick(0.02 + timeout_s)
    assert not req.poll().lost  # exactly at the timeout: not yet
    fb = req.poll(0.02 + timeout_s + 0.001)
    assert fb.lost and fb.e2e_status == "NODATA" and fb.state == "ACTIVE"
    assert fb.timestamp_s == 0.02  # when it was last heard
    # it comes back: INITIAL, then usable again
    t = 0.03 + timeout_s
    fb = feed(t, 9)
    assert fb.lost and fb.e2e_status == "INITIAL"
    fb = feed(t + 0.01, 10, ECU_STATE="STANDBY")
    assert not fb.lost and fb.state == "STANDBY"


def test_no_status_at_all_is_lost_after_the_timeout_from_start(monitor):
    req, _ = monitor()
    assert not req.poll(0.1).lost and req.poll(0.1).state == "UNKNOWN"
    fb = req.poll(0.1001)
    assert fb.lost and fb.state == "UNKNOWN" and fb.e2e_status == "NODATA"


def test_a_flood_of_corrupted_frames_is_lost_too(monitor):
    req, feed = monitor()
    feed(0.01, 0)
    feed(0.02, 1)
    t = 0.02
    for k in range(20):
        t += 0.01
        fb = feed(t, (2 + k) % 16, corrupt=True)
    assert fb.lost and fb.state == "ACTIVE"
    assert req.stats["status_e2e"]["ERROR"] == 20


def test_other_frames_are_ignored(db, monitor, buses):
    req, feed = monitor()
    _, ecu = buses
    feed(0.01, 0)
    feed(0.02, 1, ACTUAL_DECEL=1.0)
    status_id = db.get_message_by_name("BRAKE_ECU_STATUS").frame_id
    ecu.send(can.Message(arbitration_id=status_id, is_extended_id=True,
                         data=status_payload(db, 2, ACTUAL_DECEL=9.0)))  # 29-bit id: not ours
    ecu.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))
    ecu.send(can.Message(arbitration_id=status_id, is_extended_id=False,
                         data=status_payload(db, 2)[:6]))  # wrong DLC
    req.tick(0.025)
    fb = req.poll(0.025)
    assert fb.actual_decel_mps2 == 1.0 and fb.e2e_status == "ERROR"
    assert req.stats["other_rx"] == 2


# ---------------------------------------------------------------------------------------------
# bus selection and bad input
# ---------------------------------------------------------------------------------------------
def test_open_bus_for_config(channel):
    bus = open_bus_for(CanConfig(interface="virtual", channel=channel))
    try:
        assert bus.channel_info.startswith("Virtual bus channel")
    finally:
        bus.shutdown()


def test_open_bus_for_uses_python_can_environment(monkeypatch, channel):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    bus = open_bus_for(CanConfig())
    try:
        assert channel in bus.channel_info
    finally:
        bus.shutdown()


def test_unknown_interface_is_one_line(monkeypatch):
    with pytest.raises(BusOpenError) as err:
        open_bus_for(CanConfig(interface="vcan", channel="vcan0"))
    assert "unknown CAN interface 'vcan'" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("env, rc_file, fragments", [
    ({"CAN_INTERFACE": "nope"}, None, ('Unknown interface type "nope"', "$CAN_INTERFACE", "known:")),
    ({"CAN_CONFIG": "{bad"}, None, ("cannot read python-can's configuration", "$CAN_CONFIG",
                                    "JSONDecodeError")),
    ({}, "interface = vcan\n", ("cannot read python-can's configuration", "~/.can",
                                 "MissingSectionHeaderError")),
    ({}, "[default]\ninterface = vcan\n", ('Unknown interface type "vcan"', "~/.can")),
])
def test_bad_interface_from_environment_or_can_conf_is_one_line_naming_where(
        monkeypatch, tmp_path, env, rc_file, fragments):
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("HOME", str(tmp_path))
    if rc_file is not None:
        (tmp_path / ".can").write_text(rc_file)
    with pytest.raises(BusOpenError) as err:
        open_bus_for(CanConfig())
    msg = str(err.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_dbc_missing_a_signal_is_rejected(tmp_path, buses):
    text = DBC_PATH.read_text().replace(' SG_ TTC : 42|8@1+ (0.05,0) [0|12.75] "s" BRAKE_ECU\n', "")
    text = "\n".join(l for l in text.splitlines() if "256 TTC" not in l) + "\n"
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ContractError, match="VCAS_BRAKE_REQUEST lacks required signal TTC"):
        BrakeRequester(buses[0], CanConfig(dbc_path=str(bad)))


def test_dbc_missing_an_enum_value_is_rejected(tmp_path, buses):
    text = DBC_PATH.read_text().replace(' 8 "MANUAL"', "")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ContractError, match="REASON lacks value.*MANUAL"):
        BrakeRequester(buses[0], CanConfig(dbc_path=str(bad)))


@pytest.mark.parametrize("key,value", [("ecu_timeout_s", -1.0), ("request_period_s", 0.0),
                                       ("request_period_s", 5.0), ("e2e_max_delta_counter", 0),
                                       ("e2e_max_errors_valid", 8), ("bitrate_bps", 12)])
def test_bad_can_config_is_one_config_error(key, value):
    with pytest.raises(ConfigError) as err:
        build(CanConfig, {key: value}, where="can", source="vcas.toml")
    assert str(err.value).startswith("vcas.toml: [can]") and "\n" not in str(err.value)


def test_unknown_can_config_key_is_named():
    with pytest.raises(ConfigError, match=r"\[can\] unknown key 'ecu_timeout'"):
        build(CanConfig, {"ecu_timeout": 0.2}, where="can", source="vcas.toml")


def test_scheduling_name_is_checked(db, buses):
    with pytest.raises(ValueError, match="scheduling"):
        BrakeRequester(buses[0], db=db, scheduling="cyclic")


def test_set_command_needs_a_brake_command(db, buses):
    req = BrakeRequester(buses[0], db=db, scheduling="manual")
    with pytest.raises(TypeError):
        req.set_command("FULL")


def test_rt_priority_falls_back_with_one_warning(db, buses, ids, monkeypatch, caplog):
    import os

    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    tx, rx = buses
    req = BrakeRequester(tx, CanConfig(rt_priority=10), db=db)
    with caplog.at_level(logging.WARNING, logger="actuation.can_requester"):
        req.start()
        time.sleep(0.05)
        req.stop(final_none=False)
    assert len(of(drain(rx), ids["VCAS_BRAKE_REQUEST"])) >= 2  # still sending, normally scheduled
    lines = [r for r in caplog.records if "SCHED_FIFO" in r.getMessage()]
    assert len(lines) == 1


# ---------------------------------------------------------------------------------------------
# the same on SocketCAN vcan0 (run inside ../shared/tools/run-in-vcan-vm.sh)
# ---------------------------------------------------------------------------------------------
@pytest.mark.socketcan
def test_socketcan_cycle_immediate_frame_and_final_none(db, ids):
    tx = can.Bus(interface="socketcan", channel="vcan0")
    rx = can.Bus(interface="socketcan", channel="vcan0",
                 can_filters=[{"can_id": ids["VCAS_BRAKE_REQUEST"], "can_mask": 0x7FF, "extended": False}])
    try:
        req = BrakeRequester(tx, db=db)
        req.start()
        time.sleep(0.3)
        t0 = time.time()
        req.set_command(cmd(RequestMode.FULL, 9.0, 100.0))
        time.sleep(0.2)
        req.stop()
        frames = drain(rx, 0.05)
    finally:
        tx.shutdown()
        rx.shutdown()
    m = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    assert len(frames) >= 30 and all(check_crc(m, f.data) for f in frames)
    assert counters(frames)[0] == 0 and consecutive(counters(frames))
    modes = [decode_request(db, f.data)["REQUEST_MODE"] for f in frames]
    first_full = modes.index("FULL")
    # kernel receive timestamp of the immediate frame: right after set_command, not a cycle later
    assert frames[first_full].timestamp - t0 < 0.003
    assert (modes[-1], decode_request(db, frames[-1].data)["REASON"]) == ("NONE", "SHUTDOWN")


@pytest.mark.parametrize("key, value, fragment", [
    ("e2e_max_delta_counter", 0, "e2e_max_delta_counter must be an integer within 1..14"),
    ("e2e_window_size", 0, "e2e_window_size"),
    ("send_error_hold_cycles", 0, "send_error_hold_cycles must be an integer in 1..100"),
])
def test_config_errors_name_the_key_the_user_wrote(key, value, fragment):
    with pytest.raises(ValueError) as err:
        CanConfig(**{key: value})
    assert fragment in str(err.value)
    assert "\n" not in str(err.value)
