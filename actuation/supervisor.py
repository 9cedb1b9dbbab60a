"""The gateway supervisor: policy -> PWM pin + CAN requester, with watchdogs and a safe shutdown.

Data flow::

    perception --update(assessment)--> Supervisor --policy--> BrakeCommand --+--> PwmOutput.set_duty
                                          ^  tick(now) >= 100 Hz            '--> BrakeRequester.set_command
                                          '------ requester.poll(): EcuFeedback <-- BRAKE_ECU_STATUS

Every time comes from the injected clock (or the ``now_s`` passed in); nothing here sleeps, so the
HIL bench drives it with a simulated clock: requester ``scheduling="manual"``, ``tick(now_s)``
every 1 ms, ``update(assessment, now_s)`` per frame.

Reactions (see README "Actuation" for the table):

* **Perception watchdog.** No *valid* assessment for ``watchdog_periods`` frame periods -> the
  policy is fed ``None``: NONE on CAN, PWM 0, heartbeat PERCEPTION_STALE, system FAULT.
  Before the first valid assessment the system is INIT (outputs released) for up to
  ``startup_timeout_s`` (model loading), then FAULT.
* **Driver override** (ECU_STATE OVERRIDE): both outputs released, reason DRIVER_OVERRIDE, the
  policy reset (braking restarts from NONE, jerk-limited, once the driver lets go).
* **ECU lost / FAULT / TIMEOUT**: CAN path degraded (heartbeat CAN_DEGRADED, ECU_LOST,
  FAULT_CODE), system DEGRADED; the PWM path, the independent second channel, keeps acting on the
  policy. The CAN requests keep carrying the policy's command (an ECU whose status frames are lost
  may still be listening) unless ``release_can_when_degraded``.
* **ECU implausible** (:mod:`actuation.plausibility`): the ECU's ECU_STATE or COMMANDED_DECEL
  does not follow the request within ``plausibility_time_s`` -> fault ECU_IMPLAUSIBLE, latched
  until restart: heartbeat ECU_IMPLAUSIBLE, CAN sends NONE, PWM path only, logged once.
* **Request path late** (:mod:`actuation.link_monitor`): the round trip request -> its echo in
  BRAKE_ECU_STATUS above ``[can] round_trip_max_s`` for 3 status frames -> CAN path degraded,
  FAULT_CODE LINK_LATENCY, PWM backup armed, logged; clears after 10 on-time status frames.
* **Foreign node on the request id**: a VCAS_BRAKE_REQUEST frame this node did not send (a bus
  never hands a node its own frames) or the ECU's FOREIGN_SENDER flag -> heartbeat
  FOREIGN_REQUEST and FAULT_CODE FOREIGN_SENDER while it lasts (``foreign_hold_s``), logged at
  once with how many frames, since when and the latest counter/mode.
* **Shutdown** on exit, SIGTERM (:func:`install_signal_handlers`) or any exception in
  ``update``/``tick`` or in a ``with`` block: PWM closed at 0 %, one last NONE request
  (reason SHUTDOWN), requester stopped, the bus shut down when the supervisor owns it.

Modules (every name is importable from here, as before the split):

* :mod:`actuation.supervisor` (this one): :class:`SupervisorConfig` (``[supervisor]``) and
  :class:`Supervisor`: construction, lifecycle and shutdown, ``update`` / ``tick`` and the step
  that drives the PWM pin and the CAN requester, the real-time tick loop;
* :mod:`actuation.supervisor_health`: the fault detectors (watchdog, CAN path flags,
  plausibility, foreign sender, cameras) and the heartbeat they make;
* :mod:`actuation.supervisor_status`: :class:`SupervisorStatus`, :class:`SupervisorStopped`;
* :mod:`actuation.supervisor_run`: SIGTERM handling, :func:`run_supervised`, :func:`supervised`;
* :mod:`actuation.can_link`: CAN interface state (:func:`can_link`, :func:`check_can_link`).
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can

from actuation.can_link import CanLink, CanLinkError, can_link, check_can_link  # noqa: F401 - re-export
from actuation.can_requester import BrakeRequester, EcuFeedback, HeartbeatState
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from actuation.plausibility import PlausibilityConfig, PlausibilityMonitor
from actuation.policy import BrakePolicy
from actuation.pwm import PwmOutput, make_pwm
from actuation.supervisor_health import CAMERA_POSITIONS, REQUEST_INTEGRITY_REJECTS, _HealthMonitor
from actuation.supervisor_run import Terminated, install_signal_handlers, run_supervised, supervised  # noqa: F401
from actuation.supervisor_status import SupervisorStatus, SupervisorStopped
from vcas.config import check_range
from vcas.types import RiskAssessment

__all__ = [
    "CAMERA_POSITIONS",
    "CanLink",
    "CanLinkError",
    "Supervisor",
    "SupervisorConfig",
    "SupervisorStatus",
    "SupervisorStopped",
    "Terminated",
    "can_link",
    "check_can_link",
    "install_signal_handlers",
    "run_supervised",
    "supervised",
]

log = logging.getLogger(__name__)

#: Exceptions a CAN path call may raise without it being a bug in the supervisor.
_CAN_ERRORS = (can.CanError, OSError)


#: Plausible ranges of the [supervisor] numbers, (low, high, unit). Each one drives a fail-safe:
#: a watchdog of a billion periods or a start-up of 1e300 s would never fire.
SUPERVISOR_RANGES = {"frame_rate_hz": (1.0, 240.0, "Hz"), "watchdog_periods": (1, 30, ""),
                     "startup_timeout_s": (1.0, 300.0, "s"), "tick_rate_hz": (100.0, 10000.0, "Hz"),
                     "rate_window_s": (0.1, 10.0, "s"), "reject_persist_s": (0.01, 1.0, "s"),
                     "plausibility_time_s": (0.03, 1.0, "s"),
                     "plausibility_tolerance_mps2": (0.05, 5.0, "m/s^2"),
                     "plausibility_fall_mps3": (1.0, 1000.0, "m/s^3"),
                     "foreign_hold_s": (0.1, 60.0, "s")}
#: the stale-perception timeout watchdog_periods / frame_rate_hz must not exceed this
MAX_WATCHDOG_TIMEOUT_S = 1.0


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """The ``[supervisor]`` section."""

    frame_rate_hz: float = 15.0  # expected perception rate (the paper: 15.6 FPS on an Orin Nano)
    watchdog_periods: int = 3  # no valid assessment for this many frame periods -> stale
    startup_timeout_s: float = 30.0  # INIT may last this long (model load) before FAULT
    tick_rate_hz: float = 100.0  # rate of the real-time tick loop (run / start_ticker)
    rate_window_s: float = 1.0  # window of the measured perception rate
    restamp_assessments: bool = False  # True: use arrival time (perception on another clock)
    release_can_when_degraded: bool = False  # True: CAN sends NONE while the ECU is lost/FAULT
    reject_persist_s: float = 0.05  # ECU rejecting our frames (CRC/COUNTER/DLC) this long -> degraded
    plausibility_time_s: float = 0.15  # ECU state/COMMANDED_DECEL must follow the request within
    plausibility_tolerance_mps2: float = 0.5  # COMMANDED_DECEL vs the requested TARGET_DECEL
    plausibility_fall_mps3: float = 20.0  # slowest ramp-down the ECU may use (its fallback ramp)
    foreign_hold_s: float = 1.0  # FOREIGN_REQUEST stays set this long after the last foreign frame

    def __post_init__(self) -> None:
        for name, (lo, hi, unit) in SUPERVISOR_RANGES.items():
            check_range(name, getattr(self, name), lo, hi, unit, integer=name == "watchdog_periods")
        if self.watchdog_timeout_s > MAX_WATCHDOG_TIMEOUT_S:
            raise ValueError(f"watchdog_periods / frame_rate_hz (the stale-perception timeout) must "
                             f"be at most {MAX_WATCHDOG_TIMEOUT_S:g} s, got {self.watchdog_periods} / "
                             f"{self.frame_rate_hz:g} Hz = {self.watchdog_timeout_s:.3g} s")

    @property
    def watchdog_timeout_s(self) -> float:
        return self.watchdog_periods / self.frame_rate_hz

    def plausibility(self) -> PlausibilityConfig:
        return PlausibilityConfig(self.plausibility_time_s, self.plausibility_tolerance_mps2,
                                  self.plausibility_fall_mps3)



# -- the supervisor --------------------------------------------------------------------------
def _same_command(a: BrakeCommand | None, b: BrakeCommand) -> bool:
    return a is not None and (a.mode, a.target_decel_mps2, a.pwm_duty_pct, a.confidence, a.ttc_s,
                              a.reason) == (b.mode, b.target_decel_mps2, b.pwm_duty_pct,
                                            b.confidence, b.ttc_s, b.reason)


class Supervisor(_HealthMonitor):
    """Wires :class:`BrakePolicy` to a :class:`PwmOutput` and a :class:`BrakeRequester`.

    ``requester`` may be None (PWM only). ``owned_bus``: a bus this supervisor shuts down at
    :meth:`shutdown` (:meth:`from_config` passes the bus it opened). Thread-safe: ``update`` from
    the perception thread and ``tick`` from a ticker thread may run concurrently.
    """

    def __init__(self, policy: BrakePolicy, pwm: PwmOutput, requester=None,
                 config: SupervisorConfig = SupervisorConfig(),
                 clock: Callable[[], float] = time.monotonic, *, owned_bus: can.BusABC | None = None) -> None:
        self.policy = policy
        self.pwm = pwm
        self.requester = requester
        self.config = config
        self._clock = clock
        self._owned_bus = owned_bus
        self._manual = getattr(requester, "scheduling", "periodic") == "manual"
        self._lock = threading.RLock()
        self._started = False
        self._stopping = False
        self._shut = False
        self._start_s: float | None = None
        self._latest: RiskAssessment | None = None
        self._last_fresh_s: float | None = None
        self._arrivals: collections.deque[float] = collections.deque()
        self._cameras_ok: tuple[bool, bool, bool] = (True, True, True)
        # positions with a camera; a one-camera rig has only the centre one, and the positions
        # it lacks are reported 0 in the heartbeat without making the system DEGRADED
        self._cameras_fitted: tuple[bool, bool, bool] = (True, True, True)
        self._feedback: EcuFeedback | None = None
        self._can_error = False
        self._rejected_since: float | None = None  # since when the ECU rejects our frames as damaged
        self._failing: set[str] = set()  # requester methods whose last call raised a CAN error
        self._latched_fault: str | None = None  # CRASH / PWM_FAULT, kept into the final heartbeat
        self._last_now: float | None = None
        self._pwm_driven = False
        self._plausibility = PlausibilityMonitor(config.plausibility())
        self._implausible: str | None = None  # latched ECU_IMPLAUSIBLE: why
        self._checked_fb_s: float | None = None  # timestamp of the last feedback checked
        self._foreign: dict | None = None
        self._foreign_logged = False
        self._sent_can: BrakeCommand | None = None
        self._sent_hb: HeartbeatState | None = None
        self._ticker: threading.Thread | None = None
        self._ticker_stop = threading.Event()
        self.shutdown_reason: str | None = None
        self.shutdown_errors: list[str] = []
        release = BrakeCommand.release(BrakeReason.NONE, 0.0)
        self._status = SupervisorStatus(release, 0.0, requester is None, True, False, None, "NONE",
                                        can_command=release)

    # -- construction from a config file -------------------------------------------------
    @classmethod
    def from_config(cls, app_config, *, bus: can.BusABC | None = None,
                    clock: Callable[[], float] = time.monotonic, scheduling: str = "periodic",
                    pwm: PwmOutput | None = None, db=None,
                    sysfs_net: str | os.PathLike = "/sys/class/net") -> "Supervisor":
        """Build everything from an :class:`vcas.config.AppConfig`. Opens (and owns) the bus
        named by ``[can]`` when ``bus`` is None. On any failure whatever was opened is closed
        again (PWM driven 0) before the one-line error propagates."""
        policy_cfg, pwm_cfg, can_cfg, sup_cfg = (app_config.policy, app_config.pwm, app_config.can,
                                                 app_config.supervisor)  # ConfigError before any I/O
        if bus is None:
            check_can_link(can_cfg.interface, can_cfg.channel, sysfs_net)
        out = pwm if pwm is not None else make_pwm(pwm_cfg, clock)
        owned = None
        try:
            if bus is None:
                from actuation.bus import open_bus

                bus = owned = open_bus(can_cfg.interface, can_cfg.channel, can_cfg.bitrate_bps)
            requester = BrakeRequester(bus, can_cfg, db=db, clock=clock, scheduling=scheduling)
        except BaseException:
            out.close()
            if owned is not None:
                owned.shutdown()
            raise
        return cls(BrakePolicy(policy_cfg), out, requester, sup_cfg, clock, owned_bus=owned)

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def shutting_down(self) -> bool:
        return self._stopping or self._shut

    @property
    def is_shut_down(self) -> bool:
        return self._shut

    def start(self, now_s: float | None = None) -> None:
        """PWM to 0 and the requester started. Called by ``with`` and by the first update/tick."""
        with self._lock:
            if self._started:
                return
            if self._shut:
                raise SupervisorStopped(f"supervisor was shut down ({self.shutdown_reason})")
            now = self._now(now_s)
            self._started = True
            self._start_s = now
            self._last_now = now
            try:
                self._drive_pwm(0.0)
                if self.requester is not None:
                    if self._manual:
                        self.requester.start(now_s=now)
                    else:
                        self.requester.start()
            except BaseException as exc:
                self._crash(exc)
                raise

    def __enter__(self) -> "Supervisor":
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.shutdown("exit")
        else:
            if not isinstance(exc, (Terminated, KeyboardInterrupt, SupervisorStopped)):
                self._latched_fault = self._latched_fault or "CRASH"
            self.shutdown(f"{exc_type.__name__}: {exc}" if str(exc) else exc_type.__name__)
        return False

    def shutdown(self, reason: str = "shutdown") -> None:
        """PWM 0 (closed), one last NONE request, requester stopped, owned bus shut down.

        Idempotent; each step runs even if an earlier one failed (failures are logged and kept in
        ``shutdown_errors``, never raised; a KeyboardInterrupt during a step is re-raised only
        after all steps ran)."""
        self._stopping = True
        self._ticker_stop.set()
        ticker = self._ticker
        if ticker is not None and ticker is not threading.current_thread():
            ticker.join(timeout=2.0)
        with self._lock:
            if self._shut:
                return
            self._shut = True
            self.shutdown_reason = reason
            # the last time the supervisor was driven with: a simulated clock stays consistent
            now = self._last_now if self._last_now is not None else self._now(None)
            final = BrakeCommand.release(BrakeReason.SHUTDOWN, now)
            steps: list[tuple[str, Callable[[], object]]] = [("pwm close", self.pwm.close)]
            if self.requester is not None:
                hb = self._heartbeat(now, system_state="SHUTDOWN")
                steps += [("heartbeat", lambda: self.requester.set_heartbeat(hb)),
                          ("NONE request", lambda: self.requester.set_command(final)),
                          ("requester stop", lambda: self.requester.stop(final_none=True))]
            if self._owned_bus is not None:
                steps.append(("bus shutdown", self._owned_bus.shutdown))
            interrupted: BaseException | None = None
            for what, step in steps:
                try:
                    step()
                except BaseException as exc:  # noqa: BLE001 - the remaining steps must still run
                    self.shutdown_errors.append(f"{what}: {type(exc).__name__}: {exc}")
                    log.error("shutdown: %s failed: %s: %s", what, type(exc).__name__, exc)
                    if not isinstance(exc, Exception) and interrupted is None:
                        interrupted = exc  # e.g. Ctrl-C during shutdown: finish, then re-raise
            self._status = dataclasses.replace(
                self._status, command=final, can_command=final, pwm_duty_pct=self.pwm.duty_pct,
                system_state="SHUTDOWN", fault_code=self._fault_code(now), timestamp_s=now)
            log.info("supervisor shut down (%s)", reason)
            if interrupted is not None:
                raise interrupted

    def _crash(self, exc: BaseException) -> None:
        if not isinstance(exc, (Terminated, KeyboardInterrupt, SupervisorStopped)):
            self._latched_fault = self._latched_fault or "CRASH"
            log.error("supervisor: %s: %s -> shutting down", type(exc).__name__, exc)
        self.shutdown(f"{type(exc).__name__}: {exc}")

    # -- inputs ------------------------------------------------------------------------------
    def ego_speed_mps(self, now_s: float | None = None) -> float | None:
        """The ego's speed (m/s) the vehicle reports on the bus (VEHICLE_DYNAMICS, via the
        requester), None without a requester or a fresh usable frame. For perception's risk
        stage; nothing here acts on it."""
        req = self.requester
        fn = getattr(req, "ego_speed_mps", None)
        return None if fn is None else fn(self._now(now_s))

    def update(self, assessment: RiskAssessment | None, now_s: float | None = None) -> BrakeCommand:
        """One perception frame: evaluate the policy now and drive both outputs."""
        with self._lock:
            if self._shut:
                raise SupervisorStopped(f"supervisor was shut down ({self.shutdown_reason})")
            now = self._now(now_s)
            try:
                self.start(now)
                if assessment is not None and self.config.restamp_assessments:
                    assessment = dataclasses.replace(assessment, timestamp_s=now)
                self._latest = assessment
                self._arrivals.append(now)
                if assessment is not None and assessment.valid:
                    self._last_fresh_s = now
                return self._step(now, tick=False).command
            except BaseException as exc:
                self._crash(exc)
                raise

    def tick(self, now_s: float | None = None) -> SupervisorStatus:
        """Periodic work (>= 100 Hz): ECU feedback, watchdog, policy at ``now``, outputs,
        heartbeat, and ``requester.tick`` for a manual requester. After shutdown: the final status."""
        with self._lock:
            if self._shut:
                return self._status
            now = self._now(now_s)
            try:
                self.start(now)
                return self._step(now, tick=True)
            except BaseException as exc:
                self._crash(exc)
                raise

    @property
    def status(self) -> SupervisorStatus:
        return self._status

    # -- the step (fault detectors and heartbeat: actuation.supervisor_health) ---------------
    def _now(self, now_s: float | None) -> float:
        if now_s is None:
            return float(self._clock())
        if isinstance(now_s, bool) or not isinstance(now_s, (int, float)) or not math.isfinite(now_s):
            raise ValueError(f"now_s must be a finite number, got {now_s!r}")
        return float(now_s)

    def _drive_pwm(self, duty_pct: float) -> None:
        if self._pwm_driven and duty_pct == self.pwm.duty_pct:
            return  # unchanged: no sysfs write every tick
        try:
            self.pwm.set_duty(duty_pct)
            self._pwm_driven = True
        except BaseException:
            self._latched_fault = "PWM_FAULT"
            raise

    def _can_call(self, fn, *args) -> tuple[bool, object]:
        """Call a requester method; a CAN error marks the CAN path degraded until that same
        method succeeds again (so a broken send is not hidden by a working poll)."""
        name = getattr(fn, "__name__", repr(fn))
        try:
            result = fn(*args)
        except _CAN_ERRORS as exc:
            if name not in self._failing:
                log.warning("CAN path error in %s (%s): %s", name, type(exc).__name__, exc)
            self._failing.add(name)
            self._can_error = True
            return False, None
        self._failing.discard(name)
        self._can_error = bool(self._failing)
        return True, result

    def _step(self, now: float, tick: bool) -> SupervisorStatus:
        self._last_now = now
        req = self.requester
        if req is not None and tick:
            ok, fb = self._can_call(req.poll, now)
            if ok:
                self._feedback = fb
                rejected = (fb is not None and not fb.lost
                            and fb.reject_reason in REQUEST_INTEGRITY_REJECTS)
                if not rejected:
                    self._rejected_since = None
                elif self._rejected_since is None:
                    self._rejected_since = now
        if req is not None and tick:
            self._check_plausibility(now)
            self._watch_foreign(now)
        fb = self._feedback
        override = fb is not None and not fb.lost and fb.state == "OVERRIDE"
        stale = self._perception_stale(now)
        if override:
            self.policy.reset()  # braking restarts from NONE after the driver lets go
            cmd = BrakeCommand.release(BrakeReason.DRIVER_OVERRIDE, now)
        else:
            cmd = self.policy.update(None if stale else self._latest, now)
        self._drive_pwm(cmd.pwm_duty_pct)

        degraded, lost, _, _ = self._can_flags()
        can_cmd = cmd
        if degraded and self.config.release_can_when_degraded and cmd.mode is not RequestMode.NONE:
            can_cmd = BrakeCommand.release(cmd.reason, now)
        if self._implausible and cmd.mode is not RequestMode.NONE:
            can_cmd = BrakeCommand.release(cmd.reason, now)  # PWM path only
        if req is not None:
            if not _same_command(self._sent_can, can_cmd):
                if self._can_call(req.set_command, can_cmd)[0]:
                    self._sent_can = can_cmd  # else: retried on the next step
            sent = self._sent_can if self._sent_can is not None else can_cmd
            self._plausibility.record(now, sent.mode, sent.target_decel_mps2)
            hb = self._heartbeat(now)
            if hb != self._sent_hb:
                if self._can_call(req.set_heartbeat, hb)[0]:
                    self._sent_hb = hb
            if tick and self._manual:
                self._can_call(req.tick, now)
        flags = self._can_flags()  # after the requester calls above, which may have failed
        self._status = SupervisorStatus(
            command=cmd, pwm_duty_pct=self.pwm.duty_pct, can_degraded=degraded,
            perception_stale=stale, driver_override=override, ecu_feedback=fb,
            fault_code=self._fault_code(now, flags), system_state=self._system_state(now, flags),
            ecu_lost=lost,
            perception_rate_hz=self._rate_hz(now), cameras_ok=self._cameras_ok,
            can_command=can_cmd, policy_problem=self.policy.last_problem, timestamp_s=now,
            ecu_implausible=self._implausible, foreign_request=self._foreign)
        return self._status

    # -- real-time loop ------------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Tick at ``tick_rate_hz`` in this thread until ``stop_event`` is set, ``duration_s`` has
        passed or the supervisor shuts down. Pacing uses the wall clock; ``tick`` uses ``clock``."""
        period = 1.0 / self.config.tick_rate_hz
        stop_event = stop_event or self._ticker_stop
        t_end = None if duration_s is None else time.monotonic() + duration_s
        next_t = time.monotonic()
        while not (stop_event.is_set() or self._ticker_stop.is_set() or self._shut):
            self.tick()
            next_t += period
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if next_t < now - period:  # overran by more than a period: do not try to catch up
                next_t = now
            stop_event.wait(max(0.0, next_t - now))

    def start_ticker(self) -> threading.Thread:
        """Run :meth:`run` in a daemon thread (stopped and joined by :meth:`shutdown`)."""
        with self._lock:
            if self._ticker is not None:
                return self._ticker
            self.start()

            def loop() -> None:
                try:
                    self.run(self._ticker_stop)
                except BaseException:  # noqa: BLE001 - tick() already shut everything down
                    log.debug("ticker stopped by an exception", exc_info=True)

            self._ticker = threading.Thread(target=loop, name="vcas-supervisor-tick", daemon=True)
            self._ticker.start()
            return self._ticker

