"""The supervisor's fault detectors: what the gateway's health is and what the heartbeat says.

:class:`_HealthMonitor`, a mixin of :class:`actuation.supervisor.Supervisor`, derives from the
supervisor's inputs

* the perception watchdog (stale after ``watchdog_periods`` frame periods without a valid
  assessment; INIT during ``startup_timeout_s``) and the measured perception rate;
* the CAN path flags: ECU lost / FAULT / TIMEOUT, frames the ECU keeps rejecting as damaged
  (``reject_persist_s``), requester errors, ``send_failing``;
* ECU plausibility (:mod:`actuation.plausibility`, latched ECU_IMPLAUSIBLE);
* a foreign node on the request id (``foreign_hold_s``);
* camera health (:meth:`_HealthMonitor.set_camera_health`);

and from them the heartbeat's FAULT_CODE, SYSTEM_STATE and :class:`HeartbeatState`. Its state
is set up in ``Supervisor.__init__`` (``_feedback``, ``_last_fresh_s``, ``_arrivals``,
``_implausible``, ``_foreign``, ...); every method runs under the supervisor's lock.

Split out of :mod:`actuation.supervisor`, which re-exports the public names.
"""
from __future__ import annotations

import logging
from typing import Mapping, Sequence

from actuation.can_messages import HeartbeatState

__all__ = ["CAMERA_POSITIONS", "REQUEST_INTEGRITY_REJECTS"]

# one logger for the whole supervisor, named as before the split (log filters rely on it)
log = logging.getLogger("actuation.supervisor")

#: heartbeat camera positions (CAM_LEFT_OK, CAM_CENTER_OK, CAM_RIGHT_OK), in rig order
CAMERA_POSITIONS = ("left", "center", "right")

#: BRAKE_ECU_STATUS.REJECT_REASON values that mean our request frames arrive damaged
REQUEST_INTEGRITY_REJECTS = frozenset({"CRC", "COUNTER", "DLC"})


class _HealthMonitor:
    """Mixin of :class:`actuation.supervisor.Supervisor`: watchdogs, CAN path flags, fault code,
    system state and heartbeat. See the module docstring."""

    _cams_lost = False  # set_camera_health; until then every position is fitted and ok
    # the last heartbeat _heartbeat built and the field values it was built from
    _hb_fields: tuple | None = None
    _hb_last: HeartbeatState | None = None

    def set_camera_health(self, cameras_ok: Sequence[bool] | Mapping[str, bool]) -> None:
        """Which cameras deliver fresh frames.

        A sequence is the full rig in order left, center, right; missing entries count as lost.
        A mapping ``{"center": True}`` names the positions that have a camera: the others are
        not fitted, so they are reported 0 (CAM_*_OK) but do not make the system DEGRADED, as
        a one- or two-camera rig is a supported set-up."""
        if isinstance(cameras_ok, Mapping):
            unknown = set(cameras_ok) - set(CAMERA_POSITIONS)
            if unknown:
                raise ValueError(f"camera positions are {', '.join(CAMERA_POSITIONS)}, got "
                                 f"{', '.join(sorted(map(str, unknown)))}")
            fitted = tuple(pos in cameras_ok for pos in CAMERA_POSITIONS)
            flags = [bool(cameras_ok.get(pos, False)) for pos in CAMERA_POSITIONS]
        else:
            flags = [bool(c) for c in cameras_ok]
            if len(flags) > 3:
                raise ValueError(f"at most 3 cameras (left, center, right), got {len(flags)}")
            flags += [False] * (3 - len(flags))
            fitted = (True, True, True)
        with self._lock:
            self._cameras_ok = (flags[0], flags[1], flags[2])
            self._cameras_fitted = fitted  # type: ignore[assignment]
            self._cams_lost = any(f and not ok for ok, f in zip(self._cameras_ok, fitted))

    def _cameras_lost(self) -> bool:
        """A fitted camera delivers no fresh frames (worked out once per set_camera_health)."""
        return self._cams_lost

    def _perception_stale(self, now: float) -> bool:
        if self._last_fresh_s is None:
            return True
        return now - self._last_fresh_s > self.config.watchdog_timeout_s

    def _in_init(self, now: float) -> bool:
        return (self._last_fresh_s is None and self._start_s is not None
                and now - self._start_s <= self.config.startup_timeout_s)

    def _rate_hz(self, now: float) -> float:
        window = self.config.rate_window_s
        while self._arrivals and self._arrivals[0] < now - window:
            self._arrivals.popleft()
        if len(self._arrivals) < 2 or self._arrivals[-1] <= self._arrivals[0]:
            return 0.0
        return (len(self._arrivals) - 1) / (self._arrivals[-1] - self._arrivals[0])

    def _can_bad(self) -> bool:
        """A requester call raised, or the requester could not send its frames lately (it
        counts send errors itself instead of raising: see BrakeRequester.send_failing)."""
        return self._can_error or bool(getattr(self.requester, "send_failing", False))

    def _can_flags(self) -> tuple[bool, bool, bool, bool]:
        """(can_degraded, ecu_lost, ecu_fault, ecu_timeout) from the latest feedback."""
        if self.requester is None:
            return True, False, False, False
        fb = self._feedback
        if fb is None:
            return self._can_bad(), False, False, False
        lost = fb.lost
        fault = not lost and fb.state == "FAULT"
        timeout = not lost and fb.state == "TIMEOUT"  # the ECU is not receiving our requests
        # the ECU hears us but keeps refusing our frames as damaged: the request path is broken
        # even though the ECU itself is fine (a single reject, e.g. the first frame, is normal)
        mangled = (self._rejected_since is not None
                   and self._last_now - self._rejected_since >= self.config.reject_persist_s)
        degraded = (lost or fault or timeout or mangled or self._can_bad() or bool(self._implausible)
                    or self._link_late())
        return degraded, lost, fault, timeout or mangled

    def _link_late(self) -> bool:
        """The request path's round trip is late (actuation.link_monitor, debounced)."""
        return bool(getattr(getattr(self.requester, "link_monitor", None), "late", False))

    def _fault_code(self, now: float, flags: tuple[bool, bool, bool, bool] | None = None) -> str:
        """FAULT_CODE now; ``flags``: :meth:`_can_flags` already computed for this state."""
        if self._latched_fault:
            return self._latched_fault
        degraded, lost, fault, timeout = flags if flags is not None else self._can_flags()
        fb = self._feedback
        if self._perception_stale(now) and not self._in_init(now):
            return "PERCEPTION_STALE"
        if self._implausible:
            return "ECU_IMPLAUSIBLE"
        if fault:
            return "ECU_FAULT"
        if lost:
            return "ECU_LOST"
        if self._foreign_now(now):
            return "FOREIGN_SENDER"
        if self._link_late():
            return "LINK_LATENCY"
        if timeout or self._can_bad() or (fb is not None and fb.e2e_status in
                                          ("ERROR", "WRONGSEQUENCE", "REPEATED")):
            return "E2E_ERROR"
        if self._cameras_lost():
            return "CAMERA_LOST"
        if fb is not None and not fb.lost and fb.state == "OVERRIDE":
            return "DRIVER_OVERRIDE"
        return "NONE"

    def _system_state(self, now: float, flags: tuple[bool, bool, bool, bool] | None = None) -> str:
        """SYSTEM_STATE now; ``flags``: :meth:`_can_flags` already computed for this state."""
        if self._shut:
            return "SHUTDOWN"
        if self._latched_fault or (self._perception_stale(now) and not self._in_init(now)):
            return "FAULT"
        if self._in_init(now):
            return "INIT"
        degraded = (flags if flags is not None else self._can_flags())[0]
        if degraded or self._cameras_lost():
            return "DEGRADED"
        return "OK"

    def _heartbeat(self, now: float, system_state: str | None = None) -> HeartbeatState:
        """The heartbeat for the current state. The same (equal) object as last time while no
        field changed: most ticks change nothing, and a HeartbeatState validates every field."""
        flags = self._can_flags()
        degraded, lost, _, _ = flags
        fields = (system_state or self._system_state(now, flags), self._cameras_ok,
                  self._rate_hz(now), self._fault_code(now, flags), self._perception_stale(now),
                  lost, degraded, self.pwm.duty_pct > 0.0, bool(self._implausible),
                  self._foreign_now(now))
        if fields == self._hb_fields:
            return self._hb_last
        hb = HeartbeatState(
            system_state=fields[0],
            cameras_ok=fields[1],
            perception_rate_hz=fields[2],
            fault_code=fields[3],
            perception_stale=fields[4],
            ecu_lost=lost,
            can_degraded=degraded,
            pwm_active=fields[7],
            ecu_implausible=fields[8],
            foreign_request=fields[9],
        )
        self._hb_fields, self._hb_last = fields, hb
        return hb

    def _foreign_now(self, now: float) -> bool:
        """Foreign frames on the request id lately: seen by the requester or by the ECU."""
        fb = self._feedback
        if fb is not None and not fb.lost and fb.foreign_sender:
            return True
        rep = self._foreign
        return rep is not None and now - rep["last_s"] <= self.config.foreign_hold_s

    def _watch_foreign(self, now: float) -> None:
        rep = getattr(self.requester, "foreign_requests", None)
        if not isinstance(rep, dict):
            return
        self._foreign = rep
        active = now - rep["last_s"] <= self.config.foreign_hold_s
        if active and not self._foreign_logged:
            log.error("foreign node on VCAS_BRAKE_REQUEST: %d frame(s) V-CAS did not send since "
                      "t=%.3f s (latest counter %s, mode %s)", rep["frames"], rep["first_s"],
                      rep["counter"], rep["mode"])
            self._foreign_logged = True
        elif not active and self._foreign_logged:
            log.warning("foreign node on VCAS_BRAKE_REQUEST silent since t=%.3f s (%d frames "
                        "in all)", rep["last_s"], rep["frames"])
            self._foreign_logged = False

    def _check_plausibility(self, now: float) -> None:
        """Latch ECU_IMPLAUSIBLE when a fresh ECU status does not follow our request."""
        fb = self._feedback
        if self._implausible or fb is None or fb.lost or fb.timestamp_s is None \
                or fb.timestamp_s == self._checked_fb_s:
            return
        self._checked_fb_s = fb.timestamp_s
        why = self._plausibility.check(fb.timestamp_s, fb.state, fb.commanded_decel_mps2,
                                       fb.request_accepted, fb.reject_reason)
        if why is not None:
            self._implausible = why
            log.error("brake ECU implausible: %s -> CAN path released, PWM path only", why)
