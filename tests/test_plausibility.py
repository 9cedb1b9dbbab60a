"""Gateway plausibility: the ECU's ECU_STATE / COMMANDED_DECEL must follow the request within
plausibility_time_s, else ECU_IMPLAUSIBLE (latched), heartbeat flag, PWM path only, logged.
A foreign node on the request id is reported at once (FOREIGN_REQUEST, how many, since when).
"""
from __future__ import annotations

import logging

import can
import pytest

from actuation.can_requester import BrakeRequester
from actuation.command import RequestMode as M
from actuation.plausibility import PlausibilityConfig, PlausibilityMonitor
from actuation.policy import BrakePolicy
from actuation.pwm import SimulatedPwm
from actuation.supervisor import Supervisor, SupervisorConfig
from dbc.e2e import protect
from test_supervisor import Clock, EcuStandIn, decode_all, drain, ra, scripted_ramp

T = 0.15
TOL = 0.5
FALL = 20.0


def mon():
    m = PlausibilityMonitor(PlausibilityConfig(T, TOL, FALL, 0.02))
    return m


# -- the monitor, boundary by boundary -----------------------------------------------------------
def test_too_early_to_judge():
    m = mon()
    m.record(0.0, M.FULL, 8.0)
    assert m.mismatch(T - 0.001, "STANDBY", 0.0, True, "NONE") is None
    assert m.mismatch(T, "STANDBY", 0.0, True, "NONE") is not None


def test_unrequested_braking_envelope_decays_at_the_fall_rate():
    m = mon()
    m.record(0.0, M.FULL, 8.0)
    m.record(1.0, M.NONE, 0.0)
    # within T of the release the old target is allowed in full ...
    assert m.mismatch(1.0 + T, "STANDBY", 8.0 + TOL, True, "NONE") is None
    # ... then it decays at FALL m/s^3
    t = 1.0 + T + 0.1
    assert m.mismatch(t, "STANDBY", 8.0 - FALL * 0.1 + TOL - 0.01, True, "NONE") is None
    why = m.mismatch(t, "STANDBY", 8.0 - FALL * 0.1 + TOL + 0.01, True, "NONE")
    assert why is not None and "allows at most" in why
    assert m.mismatch(3.0, "STANDBY", TOL + 0.01, True, "NONE") is not None  # no request at all
    assert m.mismatch(3.0, "STANDBY", TOL, True, "NONE") is None


@pytest.mark.parametrize("state", ["INIT", "UNKNOWN", "TIMEOUT", "OVERRIDE", "FAULT"])
def test_reported_reasons_explain_not_braking(state):
    m = mon()
    m.record(0.0, M.FULL, 8.0)
    assert m.mismatch(1.0, state, 0.0, False, "NONE") is None


@pytest.mark.parametrize("reason", ["NOT_ARMED", "STANDSTILL", "DRIVER_OVERRIDE", "RANGE"])
def test_a_reject_reason_explains_not_braking(reason):
    m = mon()
    m.record(0.0, M.PARTIAL, 4.0)
    assert m.mismatch(1.0, "STANDBY", 0.0, False, reason) is None


def test_active_without_a_request():
    m = mon()
    m.record(0.0, M.WARN, 0.0)
    why = m.mismatch(1.0, "ACTIVE", 0.0, True, "NONE")
    assert why is not None and "no braking was requested" in why
    m.record(1.0, M.PREFILL, 0.0)  # a braking request in the window: ACTIVE is fine
    assert m.mismatch(1.0 + T, "ACTIVE", 0.0, True, "NONE") is None


def test_not_following_a_braking_request():
    m = mon()
    m.record(0.0, M.NONE, 0.0)
    m.record(1.0, M.FULL, 8.0)
    assert m.mismatch(1.0 + T - 0.001, "STANDBY", 0.0, True, "NONE") is None  # NONE in window
    why = m.mismatch(1.0 + T + 0.001, "STANDBY", 0.0, True, "NONE")
    assert why is not None and "accepts a braking request" in why
    assert m.mismatch(1.2, "ACTIVE", 8.0 - TOL, True, "NONE") is None
    why = m.mismatch(1.2, "ACTIVE", 8.0 - TOL - 0.01, True, "NONE")
    assert why is not None and "was requested" in why
    m.record(1.2, M.PARTIAL, 4.0)  # lowered: the smaller target of the window is what counts
    assert m.mismatch(1.25, "ACTIVE", 4.0 - TOL, True, "NONE") is None


def test_check_needs_the_mismatch_to_last_confirm_s():
    m = mon()
    m.record(0.0, M.FULL, 8.0)
    assert m.check(1.0, "STANDBY", 0.0, True, "NONE") is None
    assert m.check(1.01, "STANDBY", 0.0, True, "NONE") is None
    assert m.check(1.02, "STANDBY", 0.0, True, "NONE") is not None
    assert m.check(1.03, "ACTIVE", 8.0, True, "NONE") is None  # plausible again: restarts
    assert m.check(1.04, "STANDBY", 0.0, True, "NONE") is None


def test_history_is_bounded():
    m = mon()
    for k in range(1000):
        m.record(k * 0.1, M.FULL if k % 2 else M.NONE, 5.0)
    assert len(m._hist) <= (T + 20.0 / FALL) / 0.1 + 2


# -- in the supervisor ------------------------------------------------------------------------
class LyingEcu(EcuStandIn):
    """Reports ACTIVE and 9 m/s^2 whatever is asked."""

    def tick(self, now):
        if now < self.next_s - 1e-9:
            return
        self.next_s += 0.01
        values = {s.name: 0 for s in self.msg.signals}
        values.update(ECU_STATE="ACTIVE", REQUEST_ACCEPTED="ACCEPTED", COMMANDED_DECEL=9.0)
        data = protect(self.msg, self.msg.encode(values, strict=False), self.counter)
        self.counter = (self.counter + 1) % 16
        self.bus.send(can.Message(arbitration_id=self.msg.frame_id, data=data, timestamp=now,
                                  is_extended_id=False))


def _gateway(db, channel, ecu_cls, **follow):
    clock = Clock()
    bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    ecu_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel=channel)
    requester = BrakeRequester(bus, db=db, clock=clock, scheduling="manual")
    pwm = SimulatedPwm(clock)
    sup = Supervisor(BrakePolicy(), pwm, requester, SupervisorConfig(frame_rate_hz=20.0), clock)
    ecu = ecu_cls(db, ecu_bus, **follow)
    return clock, (bus, ecu_bus, listener), requester, pwm, sup, ecu


def test_ecu_braking_unrequested_latches_implausible_and_leaves_pwm_only(db, caplog):
    clock, buses, requester, pwm, sup, ecu = _gateway(db, "plaus-lie", LyingEcu)
    try:
        with caplog.at_level(logging.ERROR, logger="actuation.supervisor"), sup:
            scripted_ramp(lambda t: 0.1 if t < 1.0 else 0.95, 2.0, sup, ecu, clock)
            st = sup.status
        frames = drain(buses[2])
    finally:
        for b in buses:
            b.shutdown()
    assert st.ecu_implausible and "allows at most" in st.ecu_implausible
    assert st.fault_code == "ECU_IMPLAUSIBLE" and st.can_degraded and st.system_state == "DEGRADED"
    assert st.command.mode is M.FULL and st.pwm_duty_pct > 0  # the PWM path still brakes
    assert st.can_command.mode is M.NONE  # the CAN path is released
    assert sum("brake ECU implausible" in r.message for r in caplog.records) == 1  # logged once
    hbs = [d for _, d in decode_all(db, frames, "VCAS_HEARTBEAT")]
    assert hbs[-1]["ECU_IMPLAUSIBLE"] == "IMPLAUSIBLE" and hbs[-1]["FAULT_CODE"] == "ECU_IMPLAUSIBLE"
    reqs = [d for _, d in decode_all(db, frames, "VCAS_BRAKE_REQUEST")]
    assert all(d["REQUEST_MODE"] == "NONE" for d in reqs[-50:])


def test_a_plausible_ecu_is_never_flagged(db):
    clock, buses, requester, pwm, sup, ecu = _gateway(
        db, "plaus-ok", EcuStandIn, follow=None)
    ecu.follow = lambda: sup.status.can_command
    try:
        with sup:
            scripted_ramp(lambda t: min(1.0, t / 1.5) if t < 2.0 else 0.0, 3.0, sup, ecu, clock)
            st = sup.status
    finally:
        for b in buses:
            b.shutdown()
    assert st.ecu_implausible is None and st.fault_code == "NONE"


def test_foreign_request_frames_are_reported_at_once(db, caplog):
    clock, buses, requester, pwm, sup, ecu = _gateway(db, "plaus-foreign", EcuStandIn)
    ecu.follow = lambda: sup.status.can_command
    rogue = can.Bus(interface="virtual", channel="plaus-foreign")
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    values = {s.name: 0 for s in req.signals}
    values.update(REQUEST_MODE="FULL", TARGET_DECEL=9.0)
    seen = {}

    def inject():
        for c in range(3):
            rogue.send(can.Message(arbitration_id=req.frame_id, is_extended_id=False,
                                   data=protect(req, req.encode(values, strict=False), c + 8)))

    def snap(name):
        def f():
            seen[name] = sup.status
        return f

    try:
        with caplog.at_level(logging.ERROR, logger="actuation.supervisor"), sup:
            scripted_ramp(lambda t: 0.1, 2.5, sup, ecu, clock,
                          events={500: inject, 502: snap("st"), 1600: snap("late")})
            st_late = sup.status
        frames = drain(buses[2])
    finally:
        for b in buses + (rogue,):
            b.shutdown()
    rep = requester.foreign_requests
    assert rep["frames"] == 3 and rep["mode"] == "FULL" and rep["counter"] == 10
    assert rep["first_s"] == pytest.approx(0.5, abs=0.002)
    assert seen["st"].fault_code == "FOREIGN_SENDER"  # within 2 ms
    assert any("foreign node on VCAS_BRAKE_REQUEST: 3 frame(s)" in r.message for r in caplog.records)
    assert seen["late"].fault_code == "NONE"  # foreign_hold_s (1 s) after the last foreign frame
    assert st_late.foreign_request["frames"] == 3
    hbs = [d for _, d in decode_all(db, frames, "VCAS_HEARTBEAT")]
    assert any(d["FOREIGN_REQUEST"] == "SEEN" for d in hbs)
    assert hbs[-1]["FOREIGN_REQUEST"] == "NONE"
