"""The brake module the gateway's 40-pin PWM line drives: the bench's second actuator.

Where this sits: between the gateway's PWM pin (:class:`actuation.pwm.SimulatedPwm`, set by the
real :class:`actuation.supervisor.Supervisor`) and the world (:mod:`hil.world`). The CAN channel
brakes the ego with the ACTUAL_DECEL the brake ECU reports on the bus; this module is the
independent channel the paper's PWM output stands for. It has its own actuator, unlike the ECU's
(``--bench`` keys of :class:`hil.runner.BenchConfig`, defaults in brackets)::

    demand  u(t) = duty_to_decel(duty(t))   when armed, else 0
    duty_to_decel(d) = 0                                   d <  pwm_brake_min_duty_pct [50 %]
                     = pwm_brake_max_decel_mps2 * d / 100  d >= pwm_brake_min_duty_pct
                                                            (d clipped to 100 %; [10 m/s^2])
    a_pwm(t) = lag(u(t - pwm_brake_dead_time_s [0.05 s]), tau = pwm_brake_tau_s [0.15 s]),
               saturated at pwm_brake_max_decel_mps2

so a duty is proportional to the deceleration it asks for, as the paper's pulse width is
proportional to the collision confidence: the policy's braking duties (60..100 %, never below
``100 * brake_confidence``) give 6..10 m/s^2, and anything under 50 % (a released pin at 0 %, a
line that floats or rings) brakes nothing. The dead time and lag are the module's own, slower than
the ECU's hydraulics (30 ms, 120 ms): a second, simpler actuator.

When the module is armed (``--bench pwm_brake=MODE``):

* ``backup`` (default): only while the gateway's supervisor says the CAN path is degraded
  (``Supervisor.status.can_degraded``: ECU lost, FAULT or TIMEOUT, our frames rejected as
  damaged, ECU implausible, a CAN send error). The decision is the supervisor's own, read after
  each of its steps, not re-implemented here; on the vehicle it is the heartbeat's CAN_DEGRADED.
* ``both``: always; the PWM line brakes alongside the CAN request.
* ``none``: never (no module; the ego brakes with the CAN channel alone, as before the module).

The ego's deceleration (:func:`combine`) is the larger of the two channels, capped by the tyres::

    a_ego = min(max(a_can, a_pwm), tyre_limit_mps2 [10 m/s^2])

(two brake systems acting on the same wheels do not add beyond what the tyre can transmit, and
neither may take away the other's braking). The default tyre limit is the ECU's own saturation,
so with ``none`` the ego brakes exactly as before.

:class:`BrakeChannels` records, per channel, when it first and last applied (deceleration above
:data:`APPLIED_MPS2`), its peak, how long it was the one that decided the ego's deceleration, and
(``backup``) when the module was first armed; the report's ``brake_channels``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_sim.core import HydraulicModel
from firmware_sim.limits import HydraulicParams

__all__ = ["APPLIED_MPS2", "PWM_BRAKE_MODES", "BrakeChannels", "PwmBrakeModule",
           "PwmBrakeParams", "combine", "duty_to_decel", "is_armed"]

#: ``--bench pwm_brake=`` values
PWM_BRAKE_MODES = ("backup", "both", "none")

#: a channel "applies" while its deceleration is above this (m/s^2)
APPLIED_MPS2 = 0.1


@dataclass(frozen=True, slots=True)
class PwmBrakeParams:
    """The module's actuator (see the module docstring); units in the names."""

    dead_time_s: float = 0.05
    tau_s: float = 0.15
    min_duty_pct: float = 50.0
    max_decel_mps2: float = 10.0

    def __post_init__(self) -> None:
        for name in ("dead_time_s", "tau_s", "min_duty_pct", "max_decel_mps2"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"pwm_brake_{name} must be a finite number, got {v!r}")
        if not 0.0 <= self.dead_time_s <= 1.0:
            raise ValueError("pwm_brake_dead_time_s must lie in 0..1 s")
        if not 0.001 <= self.tau_s <= 2.0:
            raise ValueError("pwm_brake_tau_s must lie in 0.001..2 s")
        if not 0.0 < self.min_duty_pct <= 100.0:
            raise ValueError("pwm_brake_min_duty_pct must lie in (0, 100] %: at 0 % a released "
                             "pin would brake")
        if not 0.0 < self.max_decel_mps2 <= 20.0:
            raise ValueError("pwm_brake_max_decel_mps2 must lie in (0, 20] m/s^2")


def duty_to_decel(duty_pct: float, p: PwmBrakeParams) -> float:
    """The deceleration (m/s^2) a PWM duty asks the module for; 0 below the minimum duty and for
    a duty that is not a finite number (fail safe: an undefined line brakes nothing)."""
    d = float(duty_pct)
    if not math.isfinite(d) or d < p.min_duty_pct:
        return 0.0
    return p.max_decel_mps2 * min(d, 100.0) / 100.0


def is_armed(mode: str, can_degraded: bool) -> bool:
    """Whether the module applies the PWM duty: ``both`` always, ``backup`` while the supervisor
    says the CAN path is degraded, ``none`` never."""
    return mode == "both" or (mode == "backup" and bool(can_degraded))


def combine(can_mps2: float, pwm_mps2: float, tyre_limit_mps2: float) -> float:
    """The ego's deceleration from both channels: the larger one, capped by the tyres."""
    return min(max(can_mps2, pwm_mps2, 0.0), tyre_limit_mps2)


class PwmBrakeModule:
    """Dead time + first-order lag + saturation (the exact piecewise model the brake ECU's
    hydraulics use, :class:`firmware_sim.core.HydraulicModel`, with this module's parameters),
    driven by the PWM duty while armed. ``command`` sets the input from ``t_s`` on;
    ``decel_at`` advances to ``t_s`` (non-decreasing) and returns the output."""

    def __init__(self, params: PwmBrakeParams | None = None) -> None:
        self.params = p = params or PwmBrakeParams()
        self._model = HydraulicModel(HydraulicParams(dead_time_s=p.dead_time_s, tau_s=p.tau_s,
                                                     max_decel_mps2=p.max_decel_mps2))
        self.demand_mps2 = 0.0
        self.armed = False
        self.first_armed_s: float | None = None
        self.armed_s = 0.0  # how long it was armed, up to the last command
        self._armed_since: float | None = None
        self._idle = True  # demand 0 in force and output 0: decel_at is 0 without integrating
        self._t_s = 0.0
        self._changed_s = -math.inf  # when the demand last changed

    def command(self, t_s: float, duty_pct: float, armed: bool) -> None:
        """The pin's duty and whether the module is armed, from ``t_s`` on."""
        armed = bool(armed)
        if armed and self.first_armed_s is None:
            self.first_armed_s = t_s
        if self.armed and self._armed_since is not None:
            self.armed_s += max(0.0, t_s - self._armed_since)
        self._armed_since = t_s if armed else None
        self.armed = armed
        demand = duty_to_decel(duty_pct, self.params) if armed else 0.0
        if demand == self.demand_mps2:
            return
        t = max(t_s, self._t_s)
        self.demand_mps2 = demand
        self._idle = False
        self._model.update(t, demand)
        self._t_s = self._changed_s = t

    def decel_at(self, t_s: float) -> float:
        """The module's deceleration at ``t_s`` (m/s^2)."""
        if self._idle:
            return 0.0
        t = max(t_s, self._t_s)
        m = self._model
        m.update(t, self.demand_mps2)
        self._t_s = t
        out = m.decel_mps2
        if out == 0.0 and self.demand_mps2 == 0.0 and t >= self._changed_s + self.params.dead_time_s:
            self._idle = True  # released and the release is in force: nothing left to integrate
        return out


class _Channel:
    __slots__ = ("first_s", "last_s", "peak_mps2", "deciding_s")

    def __init__(self) -> None:
        self.first_s: float | None = None
        self.last_s: float | None = None
        self.peak_mps2 = 0.0
        self.deciding_s = 0.0

    def record(self, t_s: float, a: float) -> None:
        if a > APPLIED_MPS2:
            if self.first_s is None:
                self.first_s = t_s
            self.last_s = t_s
        if a > self.peak_mps2:
            self.peak_mps2 = a

    def summary(self) -> dict:
        r = (lambda x: None if x is None else round(x, 3))
        return {"first_applied_t_s": r(self.first_s), "last_applied_t_s": r(self.last_s),
                "peak_decel_mps2": round(self.peak_mps2, 3),
                "deciding_s": round(self.deciding_s, 3)}


class BrakeChannels:
    """Both channels of one run: what each applied when, and the ego's deceleration from them
    (:func:`combine`). ``module`` is None with ``pwm_brake=none`` (the CAN channel alone)."""

    def __init__(self, mode: str, module: PwmBrakeModule | None, tyre_limit_mps2: float) -> None:
        if mode not in PWM_BRAKE_MODES:
            raise ValueError(f"pwm_brake must be one of {', '.join(PWM_BRAKE_MODES)}, got {mode!r}")
        self.mode = mode
        self.module = module
        self.tyre_limit_mps2 = tyre_limit_mps2
        self.can = _Channel()
        self.pwm = _Channel()
        self.last_pwm_mps2 = 0.0

    def pwm_at(self, t_s: float) -> float:
        return self.module.decel_at(t_s) if self.module is not None else 0.0

    def applied_now(self, can_mps2: float, pwm_mps2: float) -> float:
        """What the ego gets from these two channel values (nothing recorded)."""
        if self.module is None:
            return can_mps2
        return combine(can_mps2, pwm_mps2, self.tyre_limit_mps2)

    def applied(self, t_s: float, can_mps2: float, dt_s: float) -> float:
        """The ego's deceleration over the step [t_s, t_s + dt_s), recorded per channel."""
        if self.module is None:
            self.can.record(t_s, can_mps2)
            if can_mps2 > APPLIED_MPS2:
                self.can.deciding_s += dt_s
            return can_mps2
        a_pwm = self.last_pwm_mps2 = self.module.decel_at(t_s)
        self.can.record(t_s, can_mps2)
        self.pwm.record(t_s, a_pwm)
        a = combine(can_mps2, a_pwm, self.tyre_limit_mps2)
        if a > APPLIED_MPS2:
            (self.pwm if a_pwm > can_mps2 else self.can).deciding_s += dt_s
        return a

    def braked_by(self) -> str:
        """``can``, ``pwm``, ``can+pwm`` or ``none``: the channels that applied during the run."""
        names = [n for n, c in (("can", self.can), ("pwm", self.pwm)) if c.first_s is not None]
        return "+".join(names) or "none"

    def report(self, gateway_first_brake_t_s: float | None = None) -> dict:
        """The report's ``brake_channels``; ``gateway_first_brake_t_s``: when the gateway's
        policy first commanded braking (its PWM duty first above 0: duty and CAN mode follow the
        same stage), so a channel that applied earlier braked on nobody's command."""
        m = self.module
        g = gateway_first_brake_t_s
        out = {"pwm_brake": self.mode, "braked_by": self.braked_by(),
               "gateway_first_brake_command_t_s": None if g is None else round(g, 4),
               "tyre_limit_mps2": self.tyre_limit_mps2,
               "can": self.can.summary(), "pwm": self.pwm.summary()}
        if m is not None:
            out["pwm"]["first_armed_t_s"] = None if m.first_armed_s is None \
                else round(m.first_armed_s, 3)
            out["pwm"]["armed_s"] = round(m.armed_s, 3)
            p = m.params
            out["pwm_module"] = {"dead_time_s": p.dead_time_s, "tau_s": p.tau_s,
                                 "min_duty_pct": p.min_duty_pct,
                                 "max_decel_mps2": p.max_decel_mps2}
        return out
