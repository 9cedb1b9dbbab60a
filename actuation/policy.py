"""Brake policy: one :class:`~vcas.types.RiskAssessment` -> one :class:`~actuation.command.BrakeCommand`.

Data flow: perception (``vcas.risk``) -> **policy** -> supervisor -> PWM pin + CAN requester.
The policy is a small state machine driven only by the ``now_s`` it is given (no clock of its own,
no sleeps), so the HIL bench can run it on a simulated clock. The supervisor calls it once per
perception frame and again on every tick, so the jerk limit is applied at the tick rate.

Algorithm (all numbers are fields of :class:`PolicyConfig`; defaults in brackets):

1. **Input check, fail-safe.** ``None``, ``valid=False``, a timestamp older than ``max_age_s``
   [0.3 s] relative to ``now_s`` or newer than ``now_s + future_tolerance_s`` [1 ms] -> NONE,
   deceleration 0 at once (no ramp), PWM 0, reason PERCEPTION_STALE; all state is reset, so
   braking restarts from NONE when good data returns.
2. **Staging with hysteresis.** Thresholds T_WARN < T_PREFILL < T_BRAKE < T_FULL
   [0.4, 0.5, 0.6, 0.8] and hysteresis h [0.05]. With the current stage S_cur, the demanded
   stage is ::

       S_dem = max{ S : c > T_S - (h if S <= S_cur else 0) }        (NONE if no S qualifies)

   i.e. a stage is entered when c rises strictly above its threshold (the paper brakes at
   "> 60 %") and left only once c falls to T_S - h or below.
   A valid assessment that carries the forward collision warning (``warning``, vcas.risk step 9,
   its own timing ahead of the brake) demands at least WARN, whatever its confidence.
3. **Emergency.** A valid assessment with reason BRAKE_LIGHT_NEAR and c > emergency_min_confidence
   [0.5] demands FULL at once (the paper skips speed estimation for a braking vehicle close ahead).
4. **Hold.** Escalation (S_dem > S) is immediate. Every frame with S_dem >= S refreshes the
   stage's demand time t_dem; de-escalation to S_dem happens only when
   ``now_s - t_dem >= min_hold_s`` [1.0 s] (a re-triggerable off-delay), so a confidence that
   dips for less than the hold time never releases the brake.
5. **Target deceleration** per stage: NONE/WARN 0; PREFILL ``prefill_decel_mps2`` [0];
   PARTIAL linear in c from ``partial_min_decel_mps2`` [3] at T_BRAKE to ``partial_max_decel_mps2``
   [6] at T_FULL (clipped); FULL ``full_decel_mps2`` [10, the brake ECU's TARGET_DECEL limit].
6. **Jerk limit** on the requested deceleration a (m/s^2) with dt = now_s - previous now_s::

       a_k = a_{k-1} + clip(a_target - a_{k-1}, -J_fall*dt, +J_rise*dt)

   J_rise = ``decel_rise_mps3`` [100: 0 -> 10 m/s^2 in 100 ms, on top of the actuator's own lag;
   the risk stage counts half of it in its brake delay], J_fall = ``decel_fall_mps3`` [20]. While a is still ramping
   down after the stage left PARTIAL, the CAN mode stays PARTIAL (a NONE request never carries a
   deceleration). Only step 1 releases without a ramp: on bad data, releasing at once is the
   fail-safe choice.
7. **PWM duty** (the paper: pulse width proportional to the confidence) follows the stage, not
   the ramp::

       duty = 100 * clip(c, T_BRAKE, 1)   in PARTIAL
       duty = 100 * clip(c, T_FULL, 1)    in FULL (max with emergency_duty_pct [100] for an emergency)
       duty = 0                           otherwise

   So duty / 100 is the confidence itself, as in the paper, and a braking duty is never below
   100 * T_BRAKE = 60 %: a receiver can tell "brake" from "no brake" with a wide margin, and a
   confidence that dips while the hold keeps the stage does not drop the duty under that floor.
8. **Warning output.** ``BrakeCommand.warning`` is True exactly when the held stage or the CAN
   mode is WARN or above (the warning is held like any stage, ``min_hold_s``); False on any
   release by step 1.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from actuation.command import BrakeCommand, BrakeReason, RequestMode
from vcas.config import check_range
from vcas.types import RiskAssessment, RiskReason

__all__ = [
    "MAX_DECEL_MPS2",
    "BrakePolicy",
    "PolicyConfig",
    "assessment_problem",
    "rate_limit",
    "stage_for",
]

#: Upper end of ``TARGET_DECEL`` in ``VCAS_BRAKE_REQUEST`` (vcas.dbc); tests check it against the DBC.
MAX_DECEL_MPS2 = 12.0

_STAGES = (RequestMode.WARN, RequestMode.PREFILL, RequestMode.PARTIAL, RequestMode.FULL)

#: Plausible ranges (s) of the policy's times. Beyond them a value switches a fail-safe off: an
#: assessment 1e300 s old would still brake; a hold of hours would keep a stage on after the
#: demand is gone. max_age_s >= 10 ms (less than one camera frame apart is never fresh).
POLICY_TIME_RANGES_S = {"max_age_s": (0.01, 1.0), "future_tolerance_s": (0.0, 0.1),
                        "min_hold_s": (0.0, 5.0)}


@dataclass(frozen=True, slots=True)
class PolicyConfig:
    """Every number of the brake policy. Confidences are fractions 0..1."""

    warn_confidence: float = 0.4  # WARN above this (driver warning, no braking)
    prefill_confidence: float = 0.5  # PREFILL above this (brake pressure pre-fill)
    brake_confidence: float = 0.6  # PARTIAL above this: the paper's "> 60 % -> brake"
    full_confidence: float = 0.8  # FULL above this
    hysteresis_confidence: float = 0.05  # a stage is left only at <= threshold - hysteresis
    min_hold_s: float = 1.0  # a stage stays at least this long after it was last demanded;
    # 1.0 s, not 0.5: with 0.5 s the brake let go while TTC recovered and the ego rolled into the
    # target below the ECU's 5 km/h re-arm speed (HIL sweep: CCRs 50, CCRm 75/80 offset)
    emergency_min_confidence: float = 0.5  # BRAKE_LIGHT_NEAR above this -> FULL at once
    max_age_s: float = 0.3  # an assessment older than this (vs now_s) is stale -> NONE
    future_tolerance_s: float = 0.001  # a timestamp later than now_s + this is rejected -> NONE
    prefill_decel_mps2: float = 0.0  # PREFILL asks for pressure, not deceleration
    partial_min_decel_mps2: float = 3.0  # PARTIAL at brake_confidence
    partial_max_decel_mps2: float = 6.0  # PARTIAL at full_confidence
    full_decel_mps2: float = 10.0  # FULL: what the actuator gives on dry asphalt (UN R152 >= 5)
    decel_rise_mps3: float = 100.0  # jerk limit while the requested deceleration rises
    decel_fall_mps3: float = 20.0  # jerk limit while it falls (not on invalid/stale input)
    emergency_duty_pct: float = 100.0  # PWM duty of a brake-light emergency (FULL band)

    def __post_init__(self) -> None:
        for name, (lo, hi) in POLICY_TIME_RANGES_S.items():
            check_range(name, getattr(self, name), lo, hi, "s")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        thresholds = (self.warn_confidence, self.prefill_confidence, self.brake_confidence,
                      self.full_confidence)
        if not (0.0 < thresholds[0] < thresholds[1] < thresholds[2] < thresholds[3] < 1.0):
            raise ValueError("thresholds must satisfy 0 < warn_confidence < prefill_confidence < "
                             f"brake_confidence < full_confidence < 1, got {thresholds}")
        gaps = [thresholds[0]] + [b - a for a, b in zip(thresholds, thresholds[1:])]
        if not (0.0 <= self.hysteresis_confidence < min(gaps)):
            raise ValueError(f"hysteresis_confidence must lie in [0, {min(gaps):.3g}) (below the "
                             f"smallest gap between thresholds), got {self.hysteresis_confidence}")
        if not 0.0 <= self.emergency_min_confidence < 1.0:
            raise ValueError(f"emergency_min_confidence must lie in [0, 1), got {self.emergency_min_confidence}")
        decels = (self.prefill_decel_mps2, self.partial_min_decel_mps2, self.partial_max_decel_mps2,
                  self.full_decel_mps2)
        if not (0.0 <= decels[0] <= decels[1] <= decels[2] <= decels[3] <= MAX_DECEL_MPS2
                and decels[1] > 0.0):
            raise ValueError("decelerations must satisfy 0 <= prefill_decel_mps2 <= partial_min_decel_mps2 "
                             f"<= partial_max_decel_mps2 <= full_decel_mps2 <= {MAX_DECEL_MPS2} "
                             f"(TARGET_DECEL range) with partial_min_decel_mps2 > 0, got {decels}")
        if self.decel_rise_mps3 <= 0 or self.decel_fall_mps3 <= 0:
            raise ValueError("decel_rise_mps3 and decel_fall_mps3 must be > 0, got "
                             f"{self.decel_rise_mps3}, {self.decel_fall_mps3}")
        if not 100.0 * self.full_confidence <= self.emergency_duty_pct <= 100.0:
            raise ValueError(f"emergency_duty_pct must lie in {100 * self.full_confidence:g}..100 "
                             f"(the FULL duty band), got {self.emergency_duty_pct}")

    def threshold(self, stage: RequestMode) -> float:
        return {RequestMode.WARN: self.warn_confidence, RequestMode.PREFILL: self.prefill_confidence,
                RequestMode.PARTIAL: self.brake_confidence,
                RequestMode.FULL: self.full_confidence}[RequestMode(stage)]


# -- pure building blocks ---------------------------------------------------------------------
def stage_for(confidence: float, current: RequestMode, config: PolicyConfig) -> RequestMode:
    """Demanded stage for ``confidence`` given the current stage (hysteresis, no hold)."""
    demanded = RequestMode.NONE
    for stage in _STAGES:
        entry = config.threshold(stage)
        if stage <= current:
            entry -= config.hysteresis_confidence
        if confidence > entry:
            demanded = stage
    return demanded


def rate_limit(previous: float, target: float, dt_s: float, rise_per_s: float,
               fall_per_s: float) -> float:
    """Move ``previous`` toward ``target`` by at most ``rise_per_s*dt_s`` up / ``fall_per_s*dt_s`` down."""
    if target >= previous:
        return min(target, previous + rise_per_s * dt_s)
    return max(target, previous - fall_per_s * dt_s)


def assessment_problem(assessment: RiskAssessment | None, now_s: float,
                       config: PolicyConfig) -> str | None:
    """Why an assessment must not be acted on (None if it may)."""
    if assessment is None:
        return "no assessment"
    if not assessment.valid:
        return "invalid assessment"
    age_s = now_s - assessment.timestamp_s
    if age_s < -config.future_tolerance_s:
        return f"assessment timestamp {-age_s:.3f} s in the future"
    if age_s > config.max_age_s:
        return f"assessment stale ({age_s:.3f} s old > max_age_s {config.max_age_s})"
    return None


class BrakePolicy:
    """Stateful policy; see the module docstring for the algorithm."""

    def __init__(self, config: PolicyConfig = PolicyConfig()) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Back to NONE with no deceleration, as after start-up."""
        self._stage = RequestMode.NONE
        self._decel_mps2 = 0.0
        self._last_now_s: float | None = None
        self._demand_s: float | None = None
        self._emergency = False
        self.last_problem: str | None = None  # why the last update released, for logs/status

    @property
    def stage(self) -> RequestMode:
        """The held stage (before the release ramp maps it onto a CAN mode)."""
        return self._stage

    @property
    def decel_mps2(self) -> float:
        return self._decel_mps2

    def _target_decel(self, stage: RequestMode, confidence: float) -> float:
        cfg = self.config
        if stage is RequestMode.FULL:
            return cfg.full_decel_mps2
        if stage is RequestMode.PARTIAL:
            span = cfg.full_confidence - cfg.brake_confidence
            frac = min(1.0, max(0.0, (confidence - cfg.brake_confidence) / span))
            return cfg.partial_min_decel_mps2 + frac * (cfg.partial_max_decel_mps2 - cfg.partial_min_decel_mps2)
        if stage is RequestMode.PREFILL:
            return cfg.prefill_decel_mps2
        return 0.0

    def _duty(self, stage: RequestMode, confidence: float) -> float:
        cfg = self.config
        if stage is RequestMode.FULL:
            duty = 100.0 * min(1.0, max(confidence, cfg.full_confidence))
            return max(duty, cfg.emergency_duty_pct) if self._emergency else duty
        if stage is RequestMode.PARTIAL:
            return 100.0 * min(1.0, max(confidence, cfg.brake_confidence))
        return 0.0

    def update(self, assessment: RiskAssessment | None, now_s: float) -> BrakeCommand:
        """The command for ``now_s`` given the latest assessment (call per frame and per tick)."""
        if isinstance(now_s, bool) or not isinstance(now_s, (int, float)) or not math.isfinite(now_s):
            raise ValueError(f"now_s must be a finite number, got {now_s!r}")
        cfg = self.config
        # A clock that steps back gives dt 0: the ramp waits rather than jumping.
        dt_s = 0.0 if self._last_now_s is None else max(0.0, now_s - self._last_now_s)
        problem = assessment_problem(assessment, now_s, cfg)
        if problem is not None:
            self.reset()
            self._last_now_s = now_s
            self.last_problem = problem
            return BrakeCommand.release(BrakeReason.PERCEPTION_STALE, now_s)
        self._last_now_s = now_s
        self.last_problem = None
        c = float(assessment.confidence)
        emergency = (assessment.reason is RiskReason.BRAKE_LIGHT_NEAR
                     and c > cfg.emergency_min_confidence)
        demanded = RequestMode.FULL if emergency else stage_for(c, self._stage, cfg)
        if assessment.warning and demanded < RequestMode.WARN:
            demanded = RequestMode.WARN

        if demanded >= self._stage:
            self._stage = demanded
            self._demand_s = now_s
            self._emergency = emergency or (self._emergency and demanded is RequestMode.FULL)
        elif self._demand_s is None or now_s - self._demand_s >= cfg.min_hold_s:
            self._stage = demanded
            self._demand_s = now_s
            self._emergency = False
        # else: below threshold - hysteresis, but still inside the hold time: keep the stage.

        target = self._target_decel(self._stage, c)
        self._decel_mps2 = rate_limit(self._decel_mps2, target, dt_s, cfg.decel_rise_mps3,
                                      cfg.decel_fall_mps3)
        mode = self._stage
        if mode < RequestMode.PARTIAL and self._decel_mps2 > target:
            mode = RequestMode.PARTIAL  # still ramping the brake off; never NONE with a decel
        reason = BrakeReason(int(assessment.reason))
        return BrakeCommand(mode, self._decel_mps2, self._duty(self._stage, c), c,
                            assessment.ttc_s, reason, float(now_s),
                            warning=mode >= RequestMode.WARN)
