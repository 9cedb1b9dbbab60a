"""What the supervisor hands back: the :class:`SupervisorStatus` snapshot of what it drives and
why, and :class:`SupervisorStopped`, raised by ``update`` after shutdown.

Split out of :mod:`actuation.supervisor`, which re-exports both names.
"""
from __future__ import annotations

from dataclasses import dataclass

from actuation.can_messages import EcuFeedback
from actuation.command import BrakeCommand

__all__ = ["SupervisorStatus", "SupervisorStopped"]


@dataclass(frozen=True, slots=True)
class SupervisorStatus:
    """A snapshot of what the supervisor drives and why."""

    command: BrakeCommand  # what both outputs were last told (CAN may get NONE, see can_command)
    pwm_duty_pct: float
    can_degraded: bool
    perception_stale: bool
    driver_override: bool
    ecu_feedback: EcuFeedback | None
    fault_code: str  # FAULT_CODE name of the heartbeat
    system_state: str = "INIT"  # SYSTEM_STATE name of the heartbeat
    ecu_lost: bool = False
    perception_rate_hz: float = 0.0
    cameras_ok: tuple[bool, bool, bool] = (True, True, True)
    can_command: BrakeCommand | None = None  # what the CAN requester was last given
    policy_problem: str | None = None  # why the policy released (stale, invalid, ...)
    timestamp_s: float = 0.0
    ecu_implausible: str | None = None  # why the ECU's report did not follow the request
    foreign_request: dict | None = None  # request-id frames another node sent (requester)


class SupervisorStopped(RuntimeError):
    """update() after shutdown: the outputs are released and stay so."""


