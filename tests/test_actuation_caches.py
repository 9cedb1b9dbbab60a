"""The gateway's per-tick shortcuts give exactly what computing everything afresh gives.

Three things are remembered instead of recomputed every tick (bench/hil_speed.py, issue 14):
the E2E-protected request/heartbeat payload per counter while the signals stay the same
(actuation.can_cyclic), the decoded BRAKE_ECU_STATUS / VEHICLE_DYNAMICS per payload
(actuation.can_receive), and the supervisor's heartbeat while none of its fields changed
(actuation.supervisor_health). Each test drives random sequences and compares every output with
the reference computation.
"""
from __future__ import annotations

import itertools

import can
import conftest
from hypothesis import given, settings, strategies as st

from actuation.can_requester import (BrakeRequester, EcuFeedback, HeartbeatState, decode_status,
                                     encode_request)
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from actuation.policy import BrakePolicy
from actuation.pwm import SimulatedPwm
from actuation.supervisor import Supervisor, SupervisorConfig
from dbc.e2e import protect
from vcas.types import RiskAssessment, RiskReason

_ids = itertools.count()


def _bus_pair():
    channel = f"caches-{next(_ids)}"
    return (can.Bus(interface="virtual", channel=channel, preserve_timestamps=True),
            can.Bus(interface="virtual", channel=channel))


# one step: the command's deceleration (PARTIAL, or NONE for 0) and how many 10 ms ticks follow
_STEPS = st.lists(st.tuples(st.sampled_from([0.0, 3.0, 4.5, 6.0]), st.integers(1, 40)),
                  min_size=1, max_size=8)


@settings(max_examples=25, deadline=None)
@given(steps=_STEPS)
def test_every_request_frame_is_the_command_in_force_encoded_afresh(db, steps):
    """Cyclic and immediate frames alike: byte for byte encode_request(command, counter), over
    runs longer than the 16 counters, with the command changing at random points."""
    tx, rx = _bus_pair()
    req_id = db.get_message_by_name("VCAS_BRAKE_REQUEST").frame_id
    try:
        req = BrakeRequester(tx, db=db, scheduling="manual", clock=lambda: 0.0)
        t = 0.0
        req.start(now_s=t)
        frames = 0
        for decel, ticks in steps:
            mode = RequestMode.PARTIAL if decel else RequestMode.NONE
            cmd = BrakeCommand(mode, decel, 60.0 if decel else 0.0, 0.7 if decel else 0.0,
                               1.5 if decel else None, BrakeReason.TTC, t)
            req.set_command(cmd)
            for _ in range(ticks):
                req.tick(t)
                t = round(t + 0.01, 9)
            got = [m for m in conftest.drain(rx) if m.arbitration_id == req_id]
            assert got, "no request frame in a step of >= 1 tick"
            for m in got:
                assert bytes(m.data) == encode_request(db, cmd, m.data[1] & 0x0F)
            frames += len(got)
        assert frames == req.stats["VCAS_BRAKE_REQUEST"]  # cyclic and immediate: none missed
        req.stop()
    finally:
        tx.shutdown()
        rx.shutdown()


def _status(db, counter, state, decel):
    msg = db.get_message_by_name("BRAKE_ECU_STATUS")
    sig = {"CRC": 0, "COUNTER": 0, "ECU_STATE": state, "ACTUAL_DECEL": decel,
           "BRAKE_PRESSURE": 10.0 * decel, "REQUEST_ACCEPTED": "ACCEPTED", "REJECT_REASON": "NONE",
           "COMMANDED_DECEL": decel, "DTC": "NONE", "FOREIGN_SENDER": 0,
           "REQUEST_COUNTER_ECHO": counter, "REQUEST_ECHO_VALID": "VALID"}
    return can.Message(arbitration_id=msg.frame_id, is_extended_id=False,
                       data=protect(msg, msg.encode(sig, strict=False), counter))


@settings(max_examples=25, deadline=None)
@given(values=st.lists(st.tuples(st.sampled_from(["STANDBY", "ACTIVE", "OVERRIDE"]),
                                 st.sampled_from([0.0, 2.0, 4.0, 8.0])), min_size=1, max_size=60))
def test_feedback_of_every_status_frame_is_its_payload_decoded_afresh(db, values):
    """Payloads repeat (few values, 16 counters): the feedback after each frame still carries
    exactly what decode_status makes of that frame."""
    tx, rx = _bus_pair()
    try:
        req = BrakeRequester(tx, db=db, scheduling="manual", clock=lambda: 0.0)
        req.start(now_s=0.0)
        for k, (state, decel) in enumerate(values):
            now = 0.01 * (k + 1)
            msg = _status(db, k % 16, state, decel)
            req._receive(msg, now)
            fb = req.poll(now)
            if fb.timestamp_s != now:  # not usable yet (E2E INIT): nothing to compare
                continue
            d = decode_status(db, bytes(msg.data))
            assert (fb.state, fb.actual_decel_mps2, fb.commanded_decel_mps2,
                    fb.brake_pressure_bar) == (d["ECU_STATE"], d["ACTUAL_DECEL"],
                                               d["COMMANDED_DECEL"], d["BRAKE_PRESSURE"])
        req.stop()
    finally:
        tx.shutdown()
        rx.shutdown()


def test_the_decoded_payloads_kept_stay_bounded(db):
    """A long run of ever new payloads (a braking ECU) does not grow memory without bound."""
    tx, rx = _bus_pair()
    try:
        req = BrakeRequester(tx, db=db, scheduling="manual", clock=lambda: 0.0)
        req.start(now_s=0.0)
        for k in range(300):
            now = 0.01 * (k + 1)
            req._receive(_status(db, k % 16, "ACTIVE", 0.05 * k), now)
            assert req.poll(now).actual_decel_mps2 == decode_status(
                db, bytes(_status(db, k % 16, "ACTIVE", 0.05 * k).data))["ACTUAL_DECEL"]
        assert len(req._status_decoded) <= 64
        req.stop()
    finally:
        tx.shutdown()
        rx.shutdown()


class _Recorder:
    """A manual requester stand-in that keeps every heartbeat the supervisor hands over."""

    scheduling = "manual"

    def __init__(self) -> None:
        self.heartbeats: list[HeartbeatState] = []
        self.feedback = EcuFeedback(state="STANDBY", timestamp_s=0.0)

    def start(self, now_s=None):
        pass

    def set_command(self, cmd):
        pass

    def set_heartbeat(self, hb):
        self.heartbeats.append(hb)

    def tick(self, now_s=None):
        return []

    def poll(self, now_s=None):
        return self.feedback

    def stop(self, final_none=True):
        pass


_EVENTS = st.lists(st.one_of(
    st.tuples(st.just("tick"), st.integers(1, 30)),
    st.tuples(st.just("frame"), st.floats(0.0, 1.0)),
    st.tuples(st.just("cameras"), st.tuples(st.booleans(), st.booleans(), st.booleans())),
    st.tuples(st.just("ecu"), st.sampled_from(["STANDBY", "ACTIVE", "FAULT", "OVERRIDE", "lost"])),
), min_size=1, max_size=25)


@settings(max_examples=40, deadline=None)
@given(events=_EVENTS)
def test_the_heartbeat_handed_over_is_always_the_one_built_afresh(events):
    """After every tick or frame the last heartbeat given to the requester equals the one the
    supervisor builds from scratch for that moment, and it is handed over again only when it
    changed."""
    t = [0.0]
    req = _Recorder()
    sup = Supervisor(BrakePolicy(), SimulatedPwm(lambda: t[0]), req, SupervisorConfig(), lambda: t[0])

    def check():
        sup._hb_fields = sup._hb_last = None  # forget the remembered one: build it anew
        assert req.heartbeats[-1] == sup._heartbeat(t[0])
        assert all(a != b for a, b in zip(req.heartbeats, req.heartbeats[1:]))

    with sup:
        for kind, arg in events:
            if kind == "tick":
                for _ in range(arg):
                    t[0] = round(t[0] + 0.01, 9)
                    req.feedback = EcuFeedback(state=req.feedback.state, lost=req.feedback.lost,
                                               timestamp_s=t[0])
                    sup.tick(t[0])
                    check()
            elif kind == "frame":
                sup.update(RiskAssessment(arg, 1.2, 3, RiskReason.TTC, True, t[0]), t[0])
                check()
            elif kind == "cameras":
                sup.set_camera_health(list(arg))
            else:
                req.feedback = (EcuFeedback(lost=True, e2e_status="NODATA") if arg == "lost"
                                else EcuFeedback(state=arg, timestamp_s=t[0]))
