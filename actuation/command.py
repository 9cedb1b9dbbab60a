"""The brake command the policy produces and both outputs (PWM and CAN) carry."""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

__all__ = ["BrakeCommand", "BrakeReason", "RequestMode"]


class RequestMode(enum.IntEnum):
    """Braking stage. Names and values equal the DBC's ``REQUEST_MODE`` value table."""

    NONE = 0
    WARN = 1
    PREFILL = 2
    PARTIAL = 3
    FULL = 4


class BrakeReason(enum.IntEnum):
    """What triggered a command. Names and values equal the DBC's ``REASON`` value table
    (the first five equal :class:`vcas.types.RiskReason`)."""

    NONE = 0
    TTC = 1
    CLOSING_ACCEL = 2
    ACCEL_TREND = 3
    BRAKE_LIGHT_NEAR = 4
    PERCEPTION_STALE = 5
    DRIVER_OVERRIDE = 6
    SHUTDOWN = 7
    MANUAL = 8


@dataclass(frozen=True, slots=True)
class BrakeCommand:
    """What both outputs are told to do at ``timestamp_s``."""

    mode: RequestMode
    target_decel_mps2: float  # >= 0, positive = braking
    pwm_duty_pct: float  # 0..100
    confidence: float  # 0..1, the confidence that produced it
    ttc_s: float | None
    reason: BrakeReason
    timestamp_s: float
    # forward collision warning to the driver (VCAS_HEARTBEAT FCW_ACTIVE); True in every stage
    # from WARN up, so a brake request always comes with a warning
    warning: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", RequestMode(self.mode))
        object.__setattr__(self, "warning", bool(self.warning))
        object.__setattr__(self, "reason", BrakeReason(self.reason))
        if not (math.isfinite(self.target_decel_mps2) and self.target_decel_mps2 >= 0):
            raise ValueError(f"target_decel_mps2 must be finite and >= 0, got {self.target_decel_mps2}")
        if not (math.isfinite(self.pwm_duty_pct) and 0 <= self.pwm_duty_pct <= 100):
            raise ValueError(f"pwm_duty_pct must lie in 0..100, got {self.pwm_duty_pct}")
        if not (math.isfinite(self.confidence) and 0 <= self.confidence <= 1):
            raise ValueError(f"confidence must lie in 0..1, got {self.confidence}")
        if self.ttc_s is not None and not (math.isfinite(self.ttc_s) and self.ttc_s >= 0):
            raise ValueError(f"ttc_s must be None or >= 0, got {self.ttc_s}")
        if self.mode is RequestMode.NONE and (self.target_decel_mps2 or self.pwm_duty_pct):
            raise ValueError("a NONE command must request no deceleration and PWM 0")

    @classmethod
    def release(cls, reason: BrakeReason = BrakeReason.NONE, timestamp_s: float = 0.0) -> "BrakeCommand":
        """The safe command: no request, PWM 0."""
        return cls(RequestMode.NONE, 0.0, 0.0, 0.0, None, reason, timestamp_s)

    @property
    def braking(self) -> bool:
        return self.mode >= RequestMode.PREFILL and self.target_decel_mps2 > 0
