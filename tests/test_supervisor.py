"""Supervisor: watchdog, ECU feedback reactions, heartbeat, crash and SIGTERM paths, and the whole
policy -> PWM + CAN chain over a real BrakeRequester on python-can ``virtual`` (and on vcan0)."""
from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest
from conftest import drain, read_lines

from actuation.can_requester import BrakeRequester, EcuFeedback
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from actuation.policy import BrakePolicy, PolicyConfig
from actuation.pwm import SimulatedPwm
from actuation.supervisor import (CanLinkError, Supervisor, SupervisorConfig, SupervisorStopped,
                                  Terminated, can_link, check_can_link, install_signal_handlers)
from dbc.e2e import check_crc, protect
from vcas.config import AppConfig
from vcas.errors import ConfigError, UserError
from vcas.types import RiskAssessment, RiskReason

M = RequestMode
REPO = Path(__file__).resolve().parents[1]
WATCHDOG_S = SupervisorConfig().watchdog_timeout_s  # 3 periods at 15 Hz = 0.2 s


class Clock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def ra(c: float, t: float, reason=RiskReason.TTC) -> RiskAssessment:
    return RiskAssessment(c, 1.2, 3, reason, True, t)


class FakeRequester:
    """Same methods as BrakeRequester; ``frames`` is what would have gone on the bus."""

    scheduling = "manual"

    def __init__(self) -> None:
        self.feedback_value = EcuFeedback(state="ACTIVE", timestamp_s=0.0)
        self.commands: list[BrakeCommand] = []
        self.heartbeats = []
        self.ticks: list[float] = []
        self.started_at = None
        self.started = False
        self.polls = 0
        self.stopped = False
        self.final_sent = False
        self.fail_start: Exception | None = None

    def start(self, now_s=None):
        if self.fail_start:
            raise self.fail_start
        self.started = True
        self.started_at = now_s

    def set_command(self, cmd):
        if not self.stopped:
            self.commands.append(cmd)

    def set_heartbeat(self, hb):
        self.heartbeats.append(hb)

    def tick(self, now_s=None):
        self.ticks.append(now_s)
        return []

    def poll(self, now_s=None):
        self.polls += 1
        return self.feedback_value

    def stop(self, final_none=True):
        if self.stopped:
            return
        self.stopped = True
        if final_none and self.started:
            self.final_sent = True
            self.commands.append(BrakeCommand.release(BrakeReason.SHUTDOWN))

    @property
    def last_mode(self):
        return self.commands[-1].mode


@pytest.fixture
def rig():
    clock = Clock()
    req = FakeRequester()
    pwm = SimulatedPwm(clock)
    sup = Supervisor(BrakePolicy(), pwm, req, SupervisorConfig(), clock)
    return sup, req, pwm, clock


def drive(sup, clock, conf, t_end, frame_dt=1 / 15, tick_dt=0.01, reason=RiskReason.TTC):
    """Tick every ``tick_dt`` and deliver a frame every ``frame_dt`` until ``t_end``."""
    next_frame = clock.t
    status = None
    while clock.t < t_end - 1e-12:
        if clock.t >= next_frame - 1e-12:
            c = conf(clock.t) if callable(conf) else conf
            sup.update(ra(c, clock.t, reason))
            next_frame += frame_dt
        status = sup.tick()
        clock.t = round(clock.t + tick_dt, 9)
    return status


# -- normal operation ---------------------------------------------------------------------------
def test_ramp_drives_both_outputs_through_every_stage(rig):
    sup, req, pwm, clock = rig
    with sup:
        drive(sup, clock, lambda t: min(1.0, t / 2.0), 2.5)
    modes = [k for k, _ in itertools.groupby(c.mode for c in req.commands)]
    assert modes == [M.NONE, M.WARN, M.PREFILL, M.PARTIAL, M.FULL, M.NONE]
    assert req.commands[-1].reason is BrakeReason.SHUTDOWN and req.final_sent
    duties = [d for _, d in pwm.trace]
    assert duties[0] == 0.0 and duties[-1] == 0.0 and max(duties) == 100.0
    # every non-zero duty is the confidence in percent, never below the 60 % braking floor
    assert all(d == 0.0 or d >= 60.0 for d in duties)
    assert pwm.closed


def test_heartbeat_reports_ok_rate_and_cameras(rig):
    sup, req, pwm, clock = rig
    with sup:
        st = drive(sup, clock, 0.1, 2.0)
        hb = req.heartbeats[-1]
        assert (hb.system_state, hb.fault_code, hb.perception_stale) == ("OK", "NONE", False)
        assert hb.perception_rate_hz == pytest.approx(15.0, rel=0.05)
        assert st.perception_rate_hz == hb.perception_rate_hz
        sup.set_camera_health([True, False, True])
        sup.tick()
        hb = req.heartbeats[-1]
        assert hb.cameras_ok == (True, False, True)
        assert (hb.system_state, hb.fault_code) == ("DEGRADED", "CAMERA_LOST")
        sup.set_camera_health([True])  # a sequence is the whole rig: the others are lost
        sup.tick()
        assert req.heartbeats[-1].cameras_ok == (True, False, False)
        assert req.heartbeats[-1].system_state == "DEGRADED"
        sup.set_camera_health({"center": True})  # a one-camera rig: nothing else is fitted
        sup.tick()
        hb = req.heartbeats[-1]
        assert hb.cameras_ok == (False, True, False)
        assert (hb.system_state, hb.fault_code) == ("OK", "NONE")
        sup.set_camera_health({"center": False})  # its one camera lost: that is a fault
        sup.tick()
        assert (req.heartbeats[-1].system_state, req.heartbeats[-1].fault_code) == (
            "DEGRADED", "CAMERA_LOST")
        sup.set_camera_health({"left": True, "center": True})
        sup.tick()
        assert req.heartbeats[-1].system_state == "OK"
        with pytest.raises(ValueError):
            sup.set_camera_health([True] * 4)
        with pytest.raises(ValueError, match="camera positions"):
            sup.set_camera_health({"front": True})
    assert req.heartbeats[-1].system_state == "SHUTDOWN"


def test_manual_requester_is_ticked_with_the_supervisor_clock(rig):
    sup, req, _, clock = rig
    clock.t = 5.0
    with sup:
        for k in range(5):
            sup.tick(5.0 + k * 0.001)
    assert req.started_at == 5.0
    assert req.ticks == [5.0, 5.001, 5.002, 5.003, 5.004]


# -- perception watchdog --------------------------------------------------------------------------
@pytest.mark.parametrize("after,stale", [(WATCHDOG_S - 1e-6, False), (WATCHDOG_S, False),
                                         (WATCHDOG_S + 1e-6, True), (1.0, True)])
def test_watchdog_boundary(rig, after, stale):
    sup, req, pwm, clock = rig
    with sup:
        for k in range(10):
            sup.update(ra(0.95, k * 0.05), k * 0.05)
            sup.tick(k * 0.05)
        t_last = 0.45
        st = sup.tick(t_last + after)
        assert st.perception_stale is stale
        if stale:
            assert st.command.mode is M.NONE and st.command.reason is BrakeReason.PERCEPTION_STALE
            assert pwm.duty_pct == 0.0 and req.last_mode is M.NONE
            hb = req.heartbeats[-1]
            assert (hb.perception_stale, hb.fault_code, hb.system_state) == (True, "PERCEPTION_STALE", "FAULT")
        else:
            assert st.command.mode is M.FULL and pwm.duty_pct > 0 and req.last_mode is M.FULL


def test_invalid_assessments_do_not_feed_the_watchdog(rig):
    sup, req, pwm, clock = rig
    with sup:
        drive(sup, clock, 0.95, 0.5)
        for k in range(10):  # perception alive but invalid (e.g. all cameras frozen)
            clock.t = 0.5 + k * 0.05
            sup.update(RiskAssessment.invalid(clock.t))
            st = sup.tick()
        assert st.perception_stale and st.command.mode is M.NONE and pwm.duty_pct == 0.0
        assert st.perception_rate_hz > 0  # the rate still shows the pipeline runs


def test_recovery_after_stale_restarts_from_zero(rig):
    sup, req, pwm, clock = rig
    with sup:
        drive(sup, clock, 0.95, 1.0)
        clock.t = 2.0
        assert sup.tick().perception_stale
        st = sup.update(ra(0.95, 2.0))
        assert st.mode is M.FULL and st.target_decel_mps2 == 0.0  # jerk-limited restart


def test_init_then_fault_without_any_assessment(rig):
    sup, req, pwm, clock = rig
    cfg = SupervisorConfig()
    with sup:
        st = sup.tick()
        assert (st.system_state, st.fault_code, st.command.mode) == ("INIT", "NONE", M.NONE)
        st = sup.tick(cfg.startup_timeout_s)
        assert st.system_state == "INIT"
        st = sup.tick(cfg.startup_timeout_s + 0.01)
        assert (st.system_state, st.fault_code) == ("FAULT", "PERCEPTION_STALE")
        assert pwm.duty_pct == 0.0


def test_restamp_uses_arrival_time_for_foreign_timestamps():
    clock = Clock(1000.0)
    req = FakeRequester()
    sup = Supervisor(BrakePolicy(), SimulatedPwm(clock), req,
                     SupervisorConfig(restamp_assessments=True), clock)
    with sup:
        cmd = sup.update(ra(0.7, 3.0))  # a video-file timestamp, far from the supervisor clock
        assert cmd.mode is M.PARTIAL
    plain = Supervisor(BrakePolicy(), SimulatedPwm(clock), FakeRequester(), SupervisorConfig(), clock)
    with plain:
        assert plain.update(ra(0.7, 3.0)).mode is M.NONE  # stale by the policy's age check


# -- ECU feedback ---------------------------------------------------------------------------------
def test_driver_override_releases_both_outputs_and_restarts_cleanly(rig):
    sup, req, pwm, clock = rig
    with sup:
        drive(sup, clock, 0.95, 1.0)
        assert pwm.duty_pct > 0
        req.feedback_value = EcuFeedback(state="OVERRIDE", timestamp_s=1.0)
        st = drive(sup, clock, 0.95, 1.5)
        assert st.driver_override and st.command.reason is BrakeReason.DRIVER_OVERRIDE
        assert pwm.duty_pct == 0.0 and req.last_mode is M.NONE
        assert req.commands[-1].reason is BrakeReason.DRIVER_OVERRIDE
        assert req.heartbeats[-1].fault_code == "DRIVER_OVERRIDE"
        assert req.heartbeats[-1].system_state == "OK"  # the driver in control is not a fault
        req.feedback_value = EcuFeedback(state="ACTIVE", timestamp_s=1.5)
        sup.update(ra(0.95, clock.t))
        st = sup.tick()
        assert st.command.mode is M.FULL
        assert st.command.target_decel_mps2 <= PolicyConfig().decel_rise_mps3 * 0.01 + 1e-9


@pytest.mark.parametrize("fb,fault", [
    (EcuFeedback(state="ACTIVE", lost=True), "ECU_LOST"),
    (EcuFeedback(state="UNKNOWN", lost=True), "ECU_LOST"),
    (EcuFeedback(state="FAULT"), "ECU_FAULT"),
    (EcuFeedback(state="TIMEOUT"), "E2E_ERROR"),
    (EcuFeedback(state="OVERRIDE", lost=True), "ECU_LOST"),  # a lost ECU's last state is not trusted
])
def test_degraded_can_path_keeps_the_pwm_channel_acting(rig, fb, fault):
    sup, req, pwm, clock = rig
    with sup:
        req.feedback_value = fb
        st = drive(sup, clock, 0.95, 1.0)
        assert st.can_degraded and not st.driver_override
        assert st.command.mode is M.FULL and pwm.duty_pct == 95.0  # PWM follows the policy
        assert req.last_mode is M.FULL  # CAN keeps carrying the request for a listening ECU
        hb = req.heartbeats[-1]
        assert hb.can_degraded and hb.ecu_lost is fb.lost and hb.pwm_active
        assert (hb.fault_code, hb.system_state) == (fault, "DEGRADED")
        req.feedback_value = EcuFeedback(state="ACTIVE")
        st = sup.tick()
        assert not st.can_degraded and req.heartbeats[-1].system_state == "OK"


@pytest.mark.parametrize("reject", ["CRC", "COUNTER", "DLC"])
def test_ecu_rejecting_our_frames_as_damaged_degrades_the_can_path(rig, reject):
    """The ECU hears us and is healthy, but every request arrives damaged (e.g. CRCs corrupted on
    the way): the CAN brake path does not work, so the heartbeat must say so."""
    sup, req, pwm, clock = rig
    persist = SupervisorConfig().reject_persist_s
    with sup:
        drive(sup, clock, 0.95, 0.5)
        req.feedback_value = EcuFeedback(state="STANDBY", reject_reason=reject)
        t0 = clock.t
        st = drive(sup, clock, 0.95, t0 + persist - 0.02)
        assert not st.can_degraded  # a short burst of rejects (e.g. the very first frame) is normal
        st = drive(sup, clock, 0.95, t0 + persist + 0.02)
        assert st.can_degraded and st.fault_code == "E2E_ERROR"
        assert req.heartbeats[-1].can_degraded and req.heartbeats[-1].system_state == "DEGRADED"
        assert pwm.duty_pct == 95.0  # the PWM channel keeps acting
        req.feedback_value = EcuFeedback(state="ACTIVE", reject_reason="NONE")
        assert not sup.tick().can_degraded


def test_rejects_that_are_not_about_frame_integrity_do_not_degrade(rig):
    sup, req, pwm, clock = rig
    with sup:
        req.feedback_value = EcuFeedback(state="STANDBY", reject_reason="NOT_ARMED")
        st = drive(sup, clock, 0.95, 1.0)
        assert not st.can_degraded and st.fault_code == "NONE"


def test_release_can_when_degraded_option():
    clock = Clock()
    req = FakeRequester()
    pwm = SimulatedPwm(clock)
    sup = Supervisor(BrakePolicy(), pwm, req, SupervisorConfig(release_can_when_degraded=True), clock)
    req.feedback_value = EcuFeedback(state="FAULT")
    with sup:
        st = drive(sup, clock, 0.95, 1.0)
        assert pwm.duty_pct == 95.0 and req.last_mode is M.NONE
        assert st.can_command.mode is M.NONE and st.command.mode is M.FULL


def test_can_errors_degrade_the_can_path_without_stopping_pwm(rig):
    sup, req, pwm, clock = rig

    def broken(cmd):
        raise can.CanOperationError("Network is down [Error Code 100]")

    with sup:
        drive(sup, clock, 0.95, 0.5)
        req.set_command = broken
        sup.update(ra(0.2, clock.t))  # a changed command reaches the broken bus
        st = sup.tick()
        assert st.can_degraded and pwm.duty_pct > 0  # still held in FULL on the PWM channel


def test_pwm_only_supervisor_reports_no_can_path():
    clock = Clock()
    pwm = SimulatedPwm(clock)
    with Supervisor(BrakePolicy(), pwm, None, SupervisorConfig(), clock) as sup:
        st = drive(sup, clock, 0.7, 0.5)
        assert st.can_degraded and st.ecu_feedback is None and pwm.duty_pct == 70.0
    assert pwm.trace[-1][1] == 0.0


# -- crash and shutdown ------------------------------------------------------------------------------
def assert_safe(req, pwm):
    assert pwm.closed and pwm.trace[-1][1] == 0.0 and pwm.duty_pct == 0.0
    assert req.stopped and req.final_sent
    assert req.commands[-1].mode is M.NONE and req.commands[-1].reason is BrakeReason.SHUTDOWN


def test_exception_inside_the_with_block(rig):
    sup, req, pwm, clock = rig
    with pytest.raises(ZeroDivisionError):
        with sup:
            drive(sup, clock, 0.95, 1.0)
            assert pwm.duty_pct > 0
            1 / 0
    assert_safe(req, pwm)
    assert sup.status.fault_code == "CRASH" and sup.status.system_state == "SHUTDOWN"
    assert req.heartbeats[-1].fault_code == "CRASH"
    assert "ZeroDivisionError" in sup.shutdown_reason


class ExplodingPolicy(BrakePolicy):
    def __init__(self, after: int):
        super().__init__()
        self.calls = 0
        self.after = after

    def update(self, assessment, now_s):
        self.calls += 1
        if self.calls > self.after:
            raise RuntimeError("policy bug")
        return super().update(assessment, now_s)


def test_policy_exception_shuts_down_without_a_with_block():
    clock = Clock()
    req = FakeRequester()
    pwm = SimulatedPwm(clock)
    sup = Supervisor(ExplodingPolicy(after=40), pwm, req, SupervisorConfig(), clock)
    with pytest.raises(RuntimeError, match="policy bug"):
        drive(sup, clock, 0.95, 2.0)
    assert_safe(req, pwm)
    assert sup.status.fault_code == "CRASH"
    with pytest.raises(SupervisorStopped):
        sup.update(ra(0.95, clock.t))
    assert sup.tick().command.mode is M.NONE  # tick after shutdown: final status, no output
    assert pwm.trace[-1][1] == 0.0


class FlakyPwm(SimulatedPwm):
    """Fails on a braking duty above 90 %, like a pin whose driver died mid-run."""

    def _set_duty(self, duty_pct):
        if duty_pct > 90:
            raise OSError(5, "Input/output error")
        super()._set_duty(duty_pct)


def test_pwm_failure_forces_zero_via_close_and_still_sends_none():
    clock = Clock()
    req = FakeRequester()
    pwm = FlakyPwm(clock)
    sup = Supervisor(BrakePolicy(), pwm, req, SupervisorConfig(), clock)
    with pytest.raises(OSError):
        with sup:
            drive(sup, clock, lambda t: min(1.0, t), 2.0)
    assert_safe(req, pwm)
    assert pwm.applied[-1] == 0.0
    assert sup.status.fault_code == "PWM_FAULT" and req.heartbeats[-1].fault_code == "PWM_FAULT"


def test_every_shutdown_step_runs_even_if_one_fails(rig):
    sup, req, pwm, clock = rig

    def bad_close():
        raise OSError("sysfs gone")

    with sup:
        drive(sup, clock, 0.95, 0.3)
        pwm.close = bad_close
    assert req.final_sent and req.commands[-1].mode is M.NONE
    assert any("pwm close" in e for e in sup.shutdown_errors)
    sup.shutdown("again")  # idempotent
    assert len(sup.shutdown_errors) == 1


def test_ctrl_c_during_shutdown_still_runs_every_step(rig):
    sup, req, pwm, clock = rig

    def interrupted_close():
        raise KeyboardInterrupt

    sup.start()
    pwm.close = interrupted_close
    with pytest.raises(KeyboardInterrupt):
        sup.shutdown("test")
    assert req.final_sent and sup.is_shut_down


def test_requester_start_failure_leaves_pwm_at_zero():
    clock = Clock()
    req = FakeRequester()
    req.fail_start = can.CanOperationError("Network is down")
    pwm = SimulatedPwm(clock)
    sup = Supervisor(BrakePolicy(), pwm, req, SupervisorConfig(), clock)
    with pytest.raises(can.CanOperationError):
        with sup:
            pass  # pragma: no cover
    assert pwm.closed and [d for _, d in pwm.trace] == [0.0, 0.0]


def test_sigterm_handler_unwinds_and_shuts_down(rig):
    sup, req, pwm, clock = rig
    restore = install_signal_handlers(sup)
    try:
        with pytest.raises(SystemExit) as exc:
            with sup:
                drive(sup, clock, 0.95, 0.5)
                assert pwm.duty_pct > 0
                os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(1000):  # the handler runs at the next bytecode boundary
                    time.sleep(0.001)
                pytest.fail("SIGTERM did not interrupt")  # pragma: no cover
        assert isinstance(exc.value, Terminated) and exc.value.code == 0
        assert_safe(req, pwm)
        assert sup.status.fault_code != "CRASH"
        os.kill(os.getpid(), signal.SIGTERM)  # arrives while shut down: ignored, no exception
        time.sleep(0.01)
    finally:
        restore()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL or callable(signal.getsignal(signal.SIGTERM))


def test_ticker_thread_runs_and_is_joined_on_shutdown():
    req = FakeRequester()
    req.scheduling = "periodic"
    pwm = SimulatedPwm()
    sup = Supervisor(BrakePolicy(), pwm, req, SupervisorConfig(tick_rate_hz=500.0))
    with sup:
        thread = sup.start_ticker()
        sup.update(RiskAssessment(0.7, 1.0, 1, RiskReason.TTC, True, time.monotonic()))
        time.sleep(0.05)
        assert pwm.duty_pct == 70.0
    assert not thread.is_alive()
    assert req.polls >= 10  # ~25 ticks in 50 ms at 500 Hz, with margin for a loaded machine
    assert req.final_sent and pwm.trace[-1][1] == 0.0


# -- from_config and bad input -----------------------------------------------------------------------
def app(**sections):
    return AppConfig(sections, source="test.toml")


def test_from_config_owns_and_closes_the_bus():
    cfg = app(can={"interface": "virtual", "channel": "sup-own"}, pwm={"backend": "sim"},
              policy={"min_hold_s": 0.2}, supervisor={"frame_rate_hz": 30.0})
    sup = Supervisor.from_config(cfg, scheduling="manual", clock=Clock())
    assert sup.policy.config.min_hold_s == 0.2 and sup.config.watchdog_timeout_s == pytest.approx(0.1)
    bus = sup.requester.bus
    with sup:
        sup.tick(0.0)
    assert bus._is_shutdown


def test_from_config_with_a_given_bus_leaves_it_open():
    bus = can.Bus(interface="virtual", channel="sup-given")
    try:
        with Supervisor.from_config(app(), bus=bus, scheduling="manual", clock=Clock()) as sup:
            sup.tick(0.0)
        assert not bus._is_shutdown
    finally:
        bus.shutdown()


def test_real_requester_send_failures_degrade_the_can_path_at_once(db):
    """BrakeRequester counts send errors instead of raising: the supervisor must still see a bus
    that takes no frames (bus-off, a full transmit queue) within a few cycles, not only once
    the ECU's timeout shows it from the other end, and clear it when frames go out again."""
    clock = Clock()
    bus = can.Bus(interface="virtual", channel="sup-send-fail", preserve_timestamps=True)
    ecu_bus = can.Bus(interface="virtual", channel="sup-send-fail", preserve_timestamps=True)
    real_send = bus.send
    broken = {"on": False}

    def send(msg, timeout=None):
        if broken["on"]:
            raise can.CanOperationError("Transmit buffer full [Error Code 105]")
        return real_send(msg, timeout)

    bus.send = send
    try:
        requester, pwm, sup, ecu = _manual_gateway(db, bus, ecu_bus, clock)
        seen = {}

        def snap(name):
            def f():
                seen[name] = (sup.status, pwm.duty_pct, requester.stats["send_errors"])
            return f

        def set_broken(on):
            def f():
                broken["on"] = on
            return f

        events = {490: snap("before"), 500: set_broken(True), 525: snap("broken"),
                  800: set_broken(False), 900: snap("repaired")}
        with sup:
            scripted_ramp(lambda t: 0.95, 1.0, sup, ecu, clock, events=events)
    finally:
        for b in (bus, ecu_bus):
            b.shutdown()
    st, duty, errors = seen["before"]
    assert not st.can_degraded and errors == 0
    st, duty, errors = seen["broken"]  # 25 ms after the bus stopped taking frames
    assert errors > 0 and st.can_degraded and st.fault_code == "E2E_ERROR"
    assert duty == 95.0  # the independent PWM channel keeps braking
    st, duty, errors = seen["repaired"]
    assert not st.can_degraded and st.fault_code == "NONE"


def test_config_typo_fails_before_any_output(monkeypatch):
    opened = []
    monkeypatch.setattr("actuation.supervisor.make_pwm", lambda *a, **k: opened.append(1))
    with pytest.raises(ConfigError, match=r"\[policy\] unknown key 'brake_confidance' \(did you mean 'brake_confidence'\?\)"):
        Supervisor.from_config(app(policy={"brake_confidance": 0.7}))
    with pytest.raises(ConfigError, match="no hardware PWM"):
        Supervisor.from_config(app(pwm={"backend": "jetson", "pin": 12}))
    with pytest.raises(ConfigError, match="emergency_duty_pct"):
        Supervisor.from_config(app(policy={"emergency_duty_pct": 120.0}))
    assert opened == []


def fake_net(root: Path, name: str, up: bool, operstate: str) -> None:
    d = root / name
    d.mkdir(parents=True)
    (d / "flags").write_text("0x1003\n" if up else "0x1002\n")
    (d / "operstate").write_text(operstate + "\n")


def test_can_channel_down_is_one_line_and_nothing_is_driven(tmp_path, monkeypatch):
    fake_net(tmp_path, "can0", up=False, operstate="down")
    opened = []
    monkeypatch.setattr("actuation.supervisor.make_pwm", lambda *a, **k: opened.append(1))
    cfg = app(can={"interface": "socketcan", "channel": "can0"})
    with pytest.raises(CanLinkError) as err:
        Supervisor.from_config(cfg, sysfs_net=tmp_path)
    assert str(err.value) == "CAN channel 'can0' is down -> fix: sudo deploy/setup-can.sh can0"
    with pytest.raises(CanLinkError, match="'can1' does not exist"):
        Supervisor.from_config(app(can={"interface": "socketcan", "channel": "can1"}), sysfs_net=tmp_path)
    assert opened == []


def test_can_link_reads_sysfs(tmp_path):
    fake_net(tmp_path, "vcan0", up=True, operstate="unknown")  # what vcan reports when up
    fake_net(tmp_path, "can0", up=True, operstate="down")  # up but no carrier (bus-off)
    assert can_link("vcan0", tmp_path, ip_cmd=None).up
    assert not can_link("can0", tmp_path, ip_cmd=None).up
    assert not can_link("can9", tmp_path, ip_cmd=None).exists
    check_can_link("socketcan", "vcan0", tmp_path)
    check_can_link("virtual", "whatever", tmp_path)  # not a kernel interface: not checked


def test_bus_open_failure_closes_the_pwm_it_opened():
    pwm = SimulatedPwm(Clock())
    cfg = app(can={"interface": "nosuchbus", "channel": "x"})
    with pytest.raises(UserError) as err:
        Supervisor.from_config(cfg, pwm=pwm)
    assert "unknown CAN interface 'nosuchbus'" in str(err.value)
    assert pwm.closed and pwm.trace == [(0.0, 0.0)]


@pytest.mark.parametrize("changes", [{"frame_rate_hz": 0.0}, {"watchdog_periods": 0},
                                     {"tick_rate_hz": 50.0}, {"startup_timeout_s": float("nan")},
                                     {"watchdog_periods": 2.5}])
def test_supervisor_config_rejects_bad_values(changes):
    with pytest.raises(ValueError):
        SupervisorConfig(**changes)


# -- integration: real BrakeRequester over python-can virtual -----------------------------------------
def decode_all(db, frames, name):
    msg = db.get_message_by_name(name)
    out = []
    for f in frames:
        if f.arbitration_id == msg.frame_id:
            assert check_crc(msg, f.data), f"{name}: bad CRC"
            d = {k: (str(v) if hasattr(v, "name") else v) for k, v in msg.decode(f.data).items()}
            out.append((f.timestamp, d))
    return out




class EcuStandIn:
    """Sends BRAKE_ECU_STATUS by DBC signal name every 10 ms of the simulated clock.

    ``follow``: a callable giving the request in force (a BrakeCommand); while ``state`` is
    "ACTIVE" (the default) the stand-in then reports what a plausible ECU would: ACTIVE with
    COMMANDED_DECEL = the target for a braking request, STANDBY otherwise."""

    def __init__(self, db, bus, follow=None):
        self.msg = db.get_message_by_name("BRAKE_ECU_STATUS")
        self.bus = bus
        self.follow = follow
        self.counter = 0
        self.state = "ACTIVE"
        self.next_s = 0.0
        self.muted = False

    def tick(self, now):
        if self.muted or now < self.next_s - 1e-9:
            return
        self.next_s += 0.01
        values = {s.name: 0 for s in self.msg.signals}
        values.update(ECU_STATE=self.state, REQUEST_ACCEPTED="ACCEPTED")
        cmd = self.follow() if self.follow is not None else None
        if cmd is not None and self.state == "ACTIVE":
            braking = cmd.mode >= M.PREFILL
            values.update(ECU_STATE="ACTIVE" if braking else "STANDBY",
                          COMMANDED_DECEL=cmd.target_decel_mps2 if cmd.mode >= M.PARTIAL else 0.0)
        data = protect(self.msg, self.msg.encode(values, strict=False), self.counter)
        self.counter = (self.counter + 1) % 16
        m = can.Message(arbitration_id=self.msg.frame_id, is_extended_id=False, data=data, timestamp=now)
        self.bus.send(m)


def _manual_gateway(db, bus, ecu_bus, clock):
    """(requester, pwm, supervisor, ECU stand-in): the real gateway on ``bus``, manually
    scheduled on ``clock``, with a stand-in ECU answering on ``ecu_bus``."""
    requester = BrakeRequester(bus, db=db, clock=clock, scheduling="manual")
    pwm = SimulatedPwm(clock)
    sup = Supervisor(BrakePolicy(), pwm, requester, SupervisorConfig(frame_rate_hz=20.0), clock)
    return requester, pwm, sup, EcuStandIn(db, ecu_bus, follow=lambda: sup.status.can_command)


def scripted_ramp(c_of_t, t_end, sup, ecu, clock, frame_dt=0.05, tick_dt=0.001, events=None,
                  listener=None, frames=None):
    n = int(round(t_end / tick_dt))
    every = int(round(frame_dt / tick_dt))
    for k in range(n):
        if listener is not None and k % 20 == 0:  # a socket's rx buffer holds a few hundred frames
            frames.extend(drain(listener))
        clock.t = k * tick_dt
        if events and k in events:
            events[k]()
        ecu.tick(clock.t)
        sup.tick(clock.t)
        if k % every == 0:
            sup.update(ra(c_of_t(clock.t), clock.t))


def expected_escalations(c_of_t, t_end, frame_dt=0.05):
    """First frame time of each stage for a rising ramp, restated from the thresholds."""
    out = {}
    for k in range(int(round(t_end / frame_dt))):
        t = k * round(frame_dt * 1000) * 0.001  # the same float times as scripted_ramp
        c = c_of_t(t)
        for mode, thr in ((M.WARN, 0.4), (M.PREFILL, 0.5), (M.PARTIAL, 0.6), (M.FULL, 0.8)):
            if c > thr and mode not in out:
                out[mode] = t
    return out


def ramp(t):
    # 1.53 s, not 1.5: no frame lands exactly on a threshold, where float rounding would decide
    return min(1.0, t / 1.53) if t < 2.0 else 0.0


def run_ramp_scenario(db, interface, channel):
    clock = Clock()
    kwargs = {"preserve_timestamps": True} if interface == "virtual" else {}
    bus = can.Bus(interface=interface, channel=channel, **kwargs)
    ecu_bus = can.Bus(interface=interface, channel=channel, **kwargs)
    listener = can.Bus(interface=interface, channel=channel)
    try:
        requester = BrakeRequester(bus, db=db, clock=clock, scheduling="manual")
        pwm = SimulatedPwm(clock)
        sup = Supervisor(BrakePolicy(), pwm, requester, SupervisorConfig(frame_rate_hz=20.0), clock)
        ecu = EcuStandIn(db, ecu_bus, follow=lambda: sup.status.can_command)
        frames: list[can.Message] = []
        with sup:
            scripted_ramp(ramp, 3.5, sup, ecu, clock, listener=listener, frames=frames)
        time.sleep(0.05 if interface == "socketcan" else 0)
        frames += drain(listener)
        return frames, pwm, sup
    finally:
        for b in (bus, ecu_bus, listener):
            b.shutdown()


def check_ramp_frames(db, frames, pwm, sup, timestamps=True):
    req = decode_all(db, frames, "VCAS_BRAKE_REQUEST")
    modes = [d["REQUEST_MODE"] for _, d in req]
    changes = [k for k, _ in itertools.groupby(modes)]
    assert changes == ["NONE", "WARN", "PREFILL", "PARTIAL", "FULL", "PARTIAL", "NONE"]
    last_t, last = req[-1]
    assert (last["REQUEST_MODE"], last["REASON"], last["TARGET_DECEL"], last["PWM_DUTY"]) == \
        ("NONE", "SHUTDOWN", 0.0, 0.0)
    counters = [d["COUNTER"] for _, d in req]
    assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))
    # 10 ms cycle plus one immediate frame per mode change, plus the final one
    assert len(req) == pytest.approx(3.5 / 0.01 + 6 + 1, abs=3)
    if timestamps:  # simulated time travels in msg.timestamp on virtual (preserve_timestamps)
        firsts = {}
        for t, d in req:
            firsts.setdefault(d["REQUEST_MODE"], t)
        for mode, t in expected_escalations(ramp, 2.0).items():
            assert firsts[mode.name] == pytest.approx(t, abs=1e-9), mode
        # the two channels agree: every frame's PWM_DUTY is the duty driven at that moment. A
        # cyclic frame sent by the tick just before a frame's update still shows the old duty,
        # and a manual requester stamps an immediate frame with its previous tick (1 ms early).
        trace = pwm.trace

        def duty_at(t):
            return ([dd for tt, dd in trace if tt <= t + 1e-12][-1:] or [0.0])[0]

        for t, d in req[:-1]:
            candidates = (duty_at(t - 1e-6), duty_at(t), duty_at(t + 0.001))
            assert min(abs(d["PWM_DUTY"] - c) for c in candidates) <= 0.5, t
        # release: the hold counts from the last evaluation that still demanded FULL (the tick at
        # 1.999 s, just before the c = 0 frame at 2.0 s), then the full_decel / decel_fall ramp
        t_stage_none = 1.999 + PolicyConfig().min_hold_s
        assert [t for t, d in req if d["PWM_DUTY"] == 0 and t > 2.0][0] == pytest.approx(t_stage_none, abs=1e-9)
        ramp_end = [t for t, d in req if d["REQUEST_MODE"] == "NONE" and t > 2.0][0]
        pc = PolicyConfig()
        assert ramp_end == pytest.approx(t_stage_none + pc.full_decel_mps2 / pc.decel_fall_mps3,
                                         abs=0.002)
    duties = [d for _, d in pwm.trace]
    assert duties[-1] == 0.0 and max(duties) == 100.0
    hb = decode_all(db, frames, "VCAS_HEARTBEAT")
    assert len(hb) >= 30 and {d["SYSTEM_STATE"] for _, d in hb} >= {"OK"}
    assert sup.status.system_state == "SHUTDOWN"


def test_integration_virtual_ramp_frames_and_pwm_trace(db):
    frames, pwm, sup = run_ramp_scenario(db, "virtual", "sup-ramp")
    check_ramp_frames(db, frames, pwm, sup)


def test_integration_virtual_ecu_override_and_loss(db):
    clock = Clock()
    bus = can.Bus(interface="virtual", channel="sup-fb", preserve_timestamps=True)
    ecu_bus = can.Bus(interface="virtual", channel="sup-fb", preserve_timestamps=True)
    listener = can.Bus(interface="virtual", channel="sup-fb")
    try:
        requester, pwm, sup, ecu = _manual_gateway(db, bus, ecu_bus, clock)
        seen = {}

        def snap(name):
            def f():
                seen[name] = (sup.status, pwm.duty_pct)
            return f

        def set_state(s):
            def f():
                ecu.state = s
            return f

        def mute():
            ecu.muted = True

        events = {500: set_state("OVERRIDE"), 800: snap("override"), 900: set_state("ACTIVE"),
                  1400: snap("active"), 1500: mute, 1800: snap("lost")}
        with sup:
            scripted_ramp(lambda t: 0.9, 2.0, sup, ecu, clock, events=events)
        frames = drain(listener)
    finally:
        for b in (bus, ecu_bus, listener):
            b.shutdown()
    st, duty = seen["override"]
    assert st.driver_override and duty == 0.0 and st.command.reason is BrakeReason.DRIVER_OVERRIDE
    st, duty = seen["active"]
    assert not st.driver_override and st.command.mode is M.FULL and duty == 90.0
    st, duty = seen["lost"]
    assert st.can_degraded and st.ecu_lost and duty == 90.0  # PWM channel keeps braking
    req = decode_all(db, frames, "VCAS_BRAKE_REQUEST")
    at = {round(t, 3): d for t, d in req}
    assert at[0.79]["REQUEST_MODE"] == "NONE" and at[0.79]["REASON"] == "DRIVER_OVERRIDE"
    assert at[1.79]["REQUEST_MODE"] == "FULL"  # CAN still carries the policy while degraded
    hb = {round(t, 3): d for t, d in decode_all(db, frames, "VCAS_HEARTBEAT")}
    assert hb[0.7]["FAULT_CODE"] == "DRIVER_OVERRIDE"
    assert (hb[1.8]["ECU_LOST"], hb[1.8]["CAN_DEGRADED"], hb[1.8]["FAULT_CODE"]) == \
        ("LOST", "DEGRADED", "ECU_LOST")
    assert hb[1.8]["SYSTEM_STATE"] == "DEGRADED" and hb[1.8]["PWM_ACTIVE"] == "ON"
    assert hb[1.4]["ECU_LOST"] == "PRESENT" and hb[1.4]["SYSTEM_STATE"] == "OK"
    assert req[-1][1]["REQUEST_MODE"] == "NONE" and req[-1][1]["REASON"] == "SHUTDOWN"


def test_integration_virtual_sigterm_periodic_leaves_none_last(db):
    """Real time, periodic requester (python-can cyclic tasks): SIGTERM while braking."""
    bus = can.Bus(interface="virtual", channel="sup-term")
    listener = can.Bus(interface="virtual", channel="sup-term")
    pwm = SimulatedPwm()
    try:
        sup = Supervisor(BrakePolicy(), pwm, BrakeRequester(bus, db=db),
                         SupervisorConfig(tick_rate_hz=200.0))
        restore = install_signal_handlers(sup)
        try:
            with pytest.raises(Terminated):
                with sup:
                    sup.start_ticker()
                    t_end = time.monotonic() + 0.3
                    while time.monotonic() < t_end:
                        sup.update(ra(0.95, time.monotonic()))
                        time.sleep(0.02)
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(1.0)
        finally:
            restore()
        time.sleep(0.02)
        req = decode_all(db, drain(listener), "VCAS_BRAKE_REQUEST")
    finally:
        bus.shutdown()
        listener.shutdown()
    modes = [d["REQUEST_MODE"] for _, d in req]
    assert "FULL" in modes and len(req) >= 20
    assert req[-1][1]["REQUEST_MODE"] == "NONE" and req[-1][1]["REASON"] == "SHUTDOWN"
    assert pwm.trace[-1][1] == 0.0 and max(d for _, d in pwm.trace) == 95.0


# -- socketcan (run inside ../shared/tools/run-in-vcan-vm.sh) -----------------------------------------
@pytest.mark.socketcan
def test_socketcan_ramp_frames_and_pwm_trace(db):
    frames, pwm, sup = run_ramp_scenario(db, "socketcan", "vcan0")
    check_ramp_frames(db, frames, pwm, sup, timestamps=False)


CHILD = textwrap.dedent("""
    import json, sys, time
    from actuation.supervisor import run_supervised
    from vcas.config import load_app_config
    from vcas.types import RiskAssessment, RiskReason

    cfg = load_app_config(sys.argv[1], validate=False)
    sup = None
    try:
        with run_supervised(cfg) as sup:
            n = 0
            while True:
                sup.update(RiskAssessment(0.95, 0.8, 1, RiskReason.TTC, True, time.monotonic()))
                n += 1
                if n == 15:
                    print("READY", flush=True)
                time.sleep(1 / 30)
    finally:
        if sup is not None:
            with open(sys.argv[2], "w") as fh:
                json.dump({"trace": sup.pwm.trace, "reason": sup.shutdown_reason}, fh)
""")


@pytest.mark.socketcan
def test_socketcan_sigterm_to_a_separate_process_leaves_none_last(db, tmp_path):
    cfg = tmp_path / "bench.toml"
    cfg.write_text('[can]\ninterface = "socketcan"\nchannel = "vcan0"\n[pwm]\nbackend = "sim"\n')
    out = tmp_path / "child.json"
    listener = can.Bus(interface="socketcan", channel="vcan0")
    reader = can.BufferedReader()
    notifier = can.Notifier(listener, [reader])  # keeps the socket drained while the child runs
    try:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(cfg), str(out)], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            lines = read_lines(proc, "READY", 60)
            assert "READY\n" in lines, (lines, proc.stderr.read() if proc.poll() is not None else "")
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:  # pragma: no cover
                proc.kill()
        assert rc == 0, proc.stderr.read()
        time.sleep(0.1)
    finally:
        notifier.stop()
        listener.shutdown()
    frames = []
    while (m := reader.get_message(0)) is not None:
        frames.append(m)
    req = decode_all(db, frames, "VCAS_BRAKE_REQUEST")
    assert "FULL" in [d["REQUEST_MODE"] for _, d in req]
    assert req[-1][1]["REQUEST_MODE"] == "NONE" and req[-1][1]["REASON"] == "SHUTDOWN"
    child = json.loads(out.read_text())
    assert child["trace"][-1][1] == 0.0 and max(d for _, d in child["trace"]) == 95.0
    assert "Terminated" in child["reason"]


@pytest.mark.socketcan
def test_socketcan_channel_down_is_refused_before_any_output(tmp_path):
    subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
    try:
        pwm = SimulatedPwm()
        with pytest.raises(CanLinkError, match="'vcan0' is down"):
            Supervisor.from_config(app(can={"interface": "socketcan", "channel": "vcan0"}), pwm=pwm)
        assert pwm.trace == []
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    link = can_link("vcan0")
    assert link.up and link.kind == "vcan"
