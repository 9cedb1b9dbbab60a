"""Calibration of the simulated brake ECU: every safety limit and the hydraulic model numbers.

Sits below :mod:`firmware_sim.core`, which reads nothing but these dataclasses and the DBC. Like
the limit constants in a real ECU (or opendbc's ``safety/modes/*.h``), each field carries its
unit in its name and a comment naming the DBC signal it guards, so a reviewer can check a limit
against the contract in ``dbc/vcas.dbc`` without reading the state machine.

Comparison convention used by the core: "above X" is strict (``> X``), "at or below X" is
``<= X``; timeouts fire when the age is strictly greater than the limit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["FOREIGN_ACTIONS", "EcuLimits", "HydraulicParams"]

#: What the ECU does once a foreign sender is on the request id (README "Safety: foreign sender").
FOREIGN_ACTIONS = ("latch", "keep")


def _check_fields(obj) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if f.type in ("str", str):
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{type(obj).__name__}.{f.name} must be a number, got {value!r}")
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{type(obj).__name__}.{f.name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class EcuLimits:
    """Safety limits of the brake ECU. Defaults are the documented V-CAS calibration."""

    # -- start-up and freshness ----------------------------------------------------------------
    # ECU_STATE: INIT (self-test, all frames ignored) lasts this long after power-up / reset().
    init_duration_s: float = 0.05
    # VCAS_BRAKE_REQUEST: no valid, usable frame for longer than this -> TIMEOUT, braking ramps
    # down (3 x the 10 ms GenMsgCycleTime).
    request_timeout_s: float = 0.03
    # VEHICLE_DYNAMICS: no usable frame for longer than this -> EGO_SPEED and the pedals are stale,
    # the ECU is not armed (10 x the 10 ms GenMsgCycleTime).
    dynamics_timeout_s: float = 0.1

    # -- request range check (reject, never clamp) --------------------------------------------
    # TARGET_DECEL: a request above this is implausible -> REJECT_REASON RANGE. 10 m/s^2 is what
    # the actuator can deliver on dry asphalt; the DBC range (0..12) leaves room for encoding only.
    target_decel_max_mps2: float = 10.0

    # -- command shaping (jerk limits on COMMANDED_DECEL) --------------------------------------
    # COMMANDED_DECEL: fastest build-up, 0 -> 10 m/s^2 in 40 ms, so the lag of the hydraulics
    # (tau 120 ms), not this limit, dominates an emergency stop.
    decel_rise_rate_max_mps3: float = 250.0
    # COMMANDED_DECEL: release rate when the request itself lowers TARGET_DECEL or returns to
    # NONE/WARN (10 -> 0 m/s^2 in 0.2 s).
    decel_fall_rate_max_mps3: float = 50.0
    # COMMANDED_DECEL: ramp-down when the ECU drops a request on its own (TIMEOUT, FAULT,
    # NOT_ARMED, STANDSTILL hold expired): 10 -> 0 m/s^2 in 0.5 s, no sudden release on a glitch.
    fallback_ramp_down_mps3: float = 20.0

    # -- arming from VEHICLE_DYNAMICS ---------------------------------------------------------
    # EGO_SPEED: braking requests are honoured only while the vehicle moves faster than this.
    arm_speed_min_kmh: float = 5.0
    # EGO_SPEED: a request that was already ACTIVE when the speed fell to or below
    # arm_speed_min_kmh keeps braking (brings the car to rest and holds it) for at most this long.
    standstill_hold_max_s: float = 2.0

    # -- driver override from VEHICLE_DYNAMICS ------------------------------------------------
    # BRAKE_PEDAL: travel at or below this is sensor noise / a resting foot, never an override.
    brake_pedal_override_min_pct: float = 5.0
    # BRAKE_PEDAL: the driver's own demand, travel x this (100 % -> 10 m/s^2). Above the requested
    # deceleration -> OVERRIDE.
    brake_pedal_decel_per_pct_mps2: float = 0.1
    # ACCEL_PEDAL: kick-down, travel above this -> OVERRIDE (the driver wants to pull away).
    accel_pedal_kickdown_pct: float = 90.0
    # BRAKE_PEDAL and ACCEL_PEDAL: both at or below this = driver input ended (OVERRIDE exit).
    pedal_released_max_pct: float = 2.0

    # -- foreign sender on the request id (firmware_sim.sequences) ---------------------------
    # COUNTER of VCAS_BRAKE_REQUEST: a counter sequence needs this many frames before it counts
    # as a sender (a single frame that fits no sequence is a jump, not yet a node) ...
    foreign_confirm_frames: int = 2
    # ... and is still sending while its last frame is at most this old (3 cycles + jitter);
    # two such sequences that interleave = a foreign sender (DTC FOREIGN_SEQUENCE).
    foreign_alive_s: float = 0.035
    # A sequence without a frame for longer than this is forgotten.
    foreign_sequence_live_s: float = 0.1
    # latch: FAULT, latched until power cycle (AEB on CAN lost, never spoofed); keep: keep
    # honouring the sequence qualified before the intruder, reject the others (README).
    foreign_sender_action: str = "latch"
    # VCAS_BRAKE_REQUEST rate of one counter sequence: window over the frames' bus timestamps ...
    request_rate_window_s: float = 0.1
    # ... more CRC-valid request frames than this inside it -> DTC FOREIGN_FLOOD (one sender: 10 cyclic + 1 at
    # the window edge + one extra per REQUEST_MODE change; two senders: 20).
    request_rate_max_frames: int = 15

    # -- receive path -------------------------------------------------------------------------
    # Frames handled per step (a CAN controller's receive FIFO). In a flood the newest are kept
    # and the rest counted as RX_OVERFLOW; at 500 kbit/s at most ~45 frames fit in 10 ms.
    rx_fifo_depth_frames: int = 256

    def __post_init__(self) -> None:
        _check_fields(self)
        for name in ("request_timeout_s", "dynamics_timeout_s", "target_decel_max_mps2",
                     "decel_rise_rate_max_mps3", "decel_fall_rate_max_mps3",
                     "fallback_ramp_down_mps3", "brake_pedal_decel_per_pct_mps2",
                     "request_rate_window_s", "foreign_alive_s", "foreign_sequence_live_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EcuLimits.{name} must be > 0")
        for name in ("foreign_confirm_frames", "request_rate_max_frames", "rx_fifo_depth_frames"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"EcuLimits.{name} must be an integer >= 1, got {value!r}")
        if self.foreign_sender_action not in FOREIGN_ACTIONS:
            raise ValueError(f"EcuLimits.foreign_sender_action must be one of "
                             f"{', '.join(FOREIGN_ACTIONS)}, got {self.foreign_sender_action!r}")
        if self.foreign_alive_s > self.foreign_sequence_live_s:
            raise ValueError("EcuLimits.foreign_alive_s must not exceed foreign_sequence_live_s")
        for name in ("brake_pedal_override_min_pct", "accel_pedal_kickdown_pct",
                     "pedal_released_max_pct"):
            if getattr(self, name) > 100:
                raise ValueError(f"EcuLimits.{name} must lie within 0..100 %")
        if not (self.pedal_released_max_pct <= self.brake_pedal_override_min_pct
                and self.pedal_released_max_pct < self.accel_pedal_kickdown_pct):
            raise ValueError("EcuLimits.pedal_released_max_pct must not exceed the override "
                             "thresholds, or OVERRIDE could never be left")


@dataclass(frozen=True, slots=True)
class HydraulicParams:
    """The brake actuator model: dead time, first-order lag, saturation, pressure gain.

    ``ACTUAL_DECEL(t) = lag(COMMANDED_DECEL(t - dead_time_s))`` with time constant ``tau_s``,
    saturated at ``max_decel_mps2``; ``BRAKE_PRESSURE = pressure_bar_per_mps2 * ACTUAL_DECEL``
    plus the lagged pre-fill pressure in PREFILL.
    """

    # ACTUAL_DECEL: transport delay valve -> calliper (typical 20..50 ms).
    dead_time_s: float = 0.03
    # ACTUAL_DECEL: first-order lag of the pressure build-up (63 % after tau, ~95 % after 3 tau).
    tau_s: float = 0.12
    # ACTUAL_DECEL / COMMANDED_DECEL: what tyres and brakes deliver on dry asphalt.
    max_decel_mps2: float = 10.0
    # BRAKE_PRESSURE: line pressure per m/s^2 of deceleration (10 m/s^2 -> 100 bar).
    pressure_bar_per_mps2: float = 10.0
    # BRAKE_PRESSURE in PREFILL: pads laid against the discs, no measurable deceleration.
    prefill_pressure_bar: float = 3.0

    def __post_init__(self) -> None:
        _check_fields(self)
        for name in ("tau_s", "max_decel_mps2", "pressure_bar_per_mps2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HydraulicParams.{name} must be > 0")
