"""What the gateway puts on and reads from the bus, by DBC signal name.

* the message names (``VCAS_BRAKE_REQUEST``, ``BRAKE_ECU_STATUS``, ``VCAS_HEARTBEAT``,
  ``VEHICLE_DYNAMICS``) and the state / fault names (``ECU_STATES``, ``SYSTEM_STATES``,
  ``FAULT_CODES``);
* the two contents exchanged with the supervisor: :class:`EcuFeedback` (what the ECU last
  reported) and :class:`HeartbeatState` (what VCAS_HEARTBEAT carries);
* encoding and decoding: :func:`request_signals` / :func:`heartbeat_signals` (a command or a
  heartbeat as signal values, clamped to the DBC ranges), :func:`encode_request` /
  :func:`encode_heartbeat` (E2E protected payloads), :func:`decode_message` and friends, and
  :func:`check_enums` (every RequestMode / BrakeReason name exists in the DBC). Also used by the
  HIL bench and the trace tools.

Split out of :mod:`actuation.can_requester`, which re-exports every public name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from cantools.database.namedsignalvalue import NamedSignalValue

from actuation.command import BrakeCommand, BrakeReason, RequestMode
from dbc import ContractError
from dbc.e2e import E2EStatus, protect

__all__ = [
    "DYNAMICS",
    "ECU_STATES",
    "FAULT_CODES",
    "HEARTBEAT",
    "REQUEST",
    "STATUS",
    "SYSTEM_STATES",
    "EcuFeedback",
    "HeartbeatState",
    "check_enums",
    "decode_message",
    "decode_request",
    "decode_status",
    "encode_heartbeat",
    "encode_request",
    "heartbeat_signals",
    "request_signals",
]

REQUEST = "VCAS_BRAKE_REQUEST"
STATUS = "BRAKE_ECU_STATUS"
HEARTBEAT = "VCAS_HEARTBEAT"
DYNAMICS = "VEHICLE_DYNAMICS"  # the ego's speed for perception (read only, optional)

#: ECU_STATE names of the DBC plus "UNKNOWN" (no usable status frame yet).
ECU_STATES = ("INIT", "STANDBY", "ACTIVE", "TIMEOUT", "OVERRIDE", "FAULT", "UNKNOWN")
#: SYSTEM_STATE names of the DBC's VCAS_HEARTBEAT.
SYSTEM_STATES = ("INIT", "OK", "DEGRADED", "FAULT", "SHUTDOWN")
#: FAULT_CODE names of the DBC's VCAS_HEARTBEAT (checked against the DBC when encoding).
FAULT_CODES = ("NONE", "PERCEPTION_STALE", "CAMERA_LOST", "ECU_LOST", "ECU_FAULT", "E2E_ERROR",
               "PWM_FAULT", "CONFIG", "DRIVER_OVERRIDE", "CRASH", "ECU_IMPLAUSIBLE",
               "FOREIGN_SENDER", "LINK_LATENCY")


@dataclass(frozen=True, slots=True)
class EcuFeedback:
    """What the brake ECU last reported in a usable BRAKE_ECU_STATUS, and whether it is still there.

    Values are those of the last usable frame (kept while lost, so a log shows what was last
    known); ``lost`` and ``e2e_status`` say whether they are current.
    """

    state: str = "UNKNOWN"  # DBC ECU_STATE name, "UNKNOWN" before the first usable frame
    actual_decel_mps2: float = 0.0  # ACTUAL_DECEL
    commanded_decel_mps2: float = 0.0  # COMMANDED_DECEL
    brake_pressure_bar: float = 0.0  # BRAKE_PRESSURE
    request_accepted: bool = False  # REQUEST_ACCEPTED == ACCEPTED
    reject_reason: str = "NONE"  # DBC REJECT_REASON name
    e2e_status: str = "NODATA"  # E2EStatus name of the last status frame (or of the timeout)
    lost: bool = False  # no usable frame for more than ecu_timeout_s
    timestamp_s: float | None = None  # requester clock time of the last usable frame
    e2e_state: str = "NODATA"  # E2E state machine: NODATA, INIT, VALID, INVALID
    dtc: str = "NONE"  # DTC: the ECU's latest diagnostic trouble code
    foreign_sender: bool = False  # FOREIGN_SENDER: the ECU sees a second sender on our id

    def __post_init__(self) -> None:
        if self.state not in ECU_STATES:
            raise ValueError(f"state must be one of {', '.join(ECU_STATES)}, got {self.state!r}")
        if self.e2e_status not in E2EStatus.__members__:
            raise ValueError(f"e2e_status must be an E2EStatus name, got {self.e2e_status!r}")
        for name in ("actual_decel_mps2", "commanded_decel_mps2", "brake_pressure_bar"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")

    @property
    def active(self) -> bool:
        """The ECU is present and says it is braking on our request."""
        return not self.lost and self.state == "ACTIVE"


@dataclass(frozen=True, slots=True)
class HeartbeatState:
    """Content of VCAS_HEARTBEAT: the supervisor's view of V-CAS health."""

    system_state: str = "INIT"  # SYSTEM_STATE name
    cameras_ok: tuple[bool, bool, bool] = (False, False, False)  # CAM_LEFT/CENTER/RIGHT_OK
    perception_rate_hz: float = 0.0  # PERCEPTION_RATE, clamped to the DBC range (0..127.5)
    fault_code: str = "NONE"  # FAULT_CODE name
    perception_stale: bool = False  # PERCEPTION_STALE
    ecu_lost: bool = False  # ECU_LOST
    can_degraded: bool = False  # CAN_DEGRADED
    pwm_active: bool = False  # PWM_ACTIVE
    # FCW_ACTIVE: the forward collision warning; the requester sets it from the command in force
    # (BrakeCommand.warning), whatever the supervisor's state says
    fcw_active: bool = False
    ecu_implausible: bool = False  # ECU_IMPLAUSIBLE: the ECU did not follow the request
    foreign_request: bool = False  # FOREIGN_REQUEST: request frames V-CAS did not send seen

    def __post_init__(self) -> None:
        if self.system_state not in SYSTEM_STATES:
            raise ValueError(f"system_state must be one of {', '.join(SYSTEM_STATES)}, "
                             f"got {self.system_state!r}")
        cams = tuple(self.cameras_ok)
        if len(cams) != 3:
            raise ValueError(f"cameras_ok needs 3 entries (left, center, right), got {len(cams)}")
        object.__setattr__(self, "cameras_ok", tuple(bool(c) for c in cams))
        if isinstance(self.perception_rate_hz, bool) or not isinstance(self.perception_rate_hz, (int, float)) \
                or not math.isfinite(self.perception_rate_hz) or self.perception_rate_hz < 0:
            raise ValueError(f"perception_rate_hz must be finite and >= 0, got {self.perception_rate_hz!r}")
        if self.fault_code not in FAULT_CODES:
            raise ValueError(f"fault_code must be one of {', '.join(FAULT_CODES)}, got {self.fault_code!r}")
        for name in ("perception_stale", "ecu_lost", "can_degraded", "pwm_active", "fcw_active",
                     "ecu_implausible", "foreign_request"):
            object.__setattr__(self, name, bool(getattr(self, name)))

# ---------------------------------------------------------------------------------------------
# Encoding / decoding by signal name (also used by the HIL bench and the trace tools)
# ---------------------------------------------------------------------------------------------
def _limits(signal) -> tuple[float, float]:
    """Physical range of a numeric signal, excluding the top raw values that are enum choices.

    TTC's top raw value 255 means NONE: a TTC of 12.75 s must not turn into "no target", so the
    largest sendable TTC is 12.70 s.
    """
    cached = getattr(signal, "_vcas_limits", None)
    if cached is not None:
        return cached
    lo = signal.minimum if signal.minimum is not None else -math.inf
    hi = signal.maximum if signal.maximum is not None else math.inf
    choices = signal.choices or {}
    scale = signal.scale or 1
    while choices and math.isfinite(hi) and round((hi - signal.offset) / scale) in choices:
        hi -= scale
    try:
        signal._vcas_limits = (lo, hi)
    except AttributeError:  # pragma: no cover - slotted Signal in a future cantools
        pass
    return lo, hi


def _clamp(signal, value: float) -> float:
    lo, hi = _limits(signal)
    return min(max(float(value), lo), hi)


def _message(db, name: str):
    return db.get_message_by_name(name)


def request_signals(db, cmd: BrakeCommand) -> dict:
    """The VCAS_BRAKE_REQUEST signal values for ``cmd`` (CRC and COUNTER left 0)."""
    msg = _message(db, REQUEST)
    sig = msg.get_signal_by_name
    ttc = "NONE" if cmd.ttc_s is None else _clamp(sig("TTC"), cmd.ttc_s)
    return {
        "CRC": 0,
        "COUNTER": 0,
        "REQUEST_MODE": cmd.mode.name,
        "TARGET_DECEL": _clamp(sig("TARGET_DECEL"), cmd.target_decel_mps2),
        "CONFIDENCE": _clamp(sig("CONFIDENCE"), cmd.confidence * 100.0),
        "PWM_DUTY": _clamp(sig("PWM_DUTY"), cmd.pwm_duty_pct),
        "TTC": ttc,
        "REASON": cmd.reason.name,
    }


def heartbeat_signals(db, hb: HeartbeatState) -> dict:
    """The VCAS_HEARTBEAT signal values for ``hb`` (CRC and COUNTER left 0)."""
    msg = _message(db, HEARTBEAT)
    left, center, right = hb.cameras_ok
    return {
        "CRC": 0,
        "COUNTER": 0,
        "SYSTEM_STATE": hb.system_state,
        "CAM_LEFT_OK": int(left),
        "CAM_CENTER_OK": int(center),
        "CAM_RIGHT_OK": int(right),
        "PERCEPTION_RATE": _clamp(msg.get_signal_by_name("PERCEPTION_RATE"), hb.perception_rate_hz),
        "FAULT_CODE": hb.fault_code,
        "PERCEPTION_STALE": int(hb.perception_stale),
        "ECU_LOST": int(hb.ecu_lost),
        "CAN_DEGRADED": int(hb.can_degraded),
        "PWM_ACTIVE": int(hb.pwm_active),
        "FCW_ACTIVE": int(hb.fcw_active),
        "ECU_IMPLAUSIBLE": int(hb.ecu_implausible),
        "FOREIGN_REQUEST": int(hb.foreign_request),
    }


def _encode_plain(db, name: str, signals: dict) -> bytes:
    try:
        return bytes(_message(db, name).encode(signals, strict=False))
    except (KeyError, ValueError) as exc:  # an enum name the DBC does not know
        raise ValueError(f"{name}: cannot encode {signals}: {exc}") from None


def encode_request(db, cmd: BrakeCommand, counter: int) -> bytes:
    """An E2E-protected VCAS_BRAKE_REQUEST payload for ``cmd`` with COUNTER ``counter`` (mod 16)."""
    return protect(_message(db, REQUEST), _encode_plain(db, REQUEST, request_signals(db, cmd)), counter)


def encode_heartbeat(db, hb: HeartbeatState, counter: int) -> bytes:
    """An E2E-protected VCAS_HEARTBEAT payload for ``hb`` with COUNTER ``counter`` (mod 16)."""
    return protect(_message(db, HEARTBEAT), _encode_plain(db, HEARTBEAT, heartbeat_signals(db, hb)), counter)


def decode_message(db, name: str, data: bytes | bytearray) -> dict:
    """Decode a payload of message ``name``: enum signals as their DBC names (str), others as numbers."""
    decoded = _message(db, name).decode(bytes(data), decode_choices=True)
    return {k: (str(v) if isinstance(v, NamedSignalValue) else v) for k, v in decoded.items()}


def decode_request(db, data: bytes | bytearray) -> dict:
    return decode_message(db, REQUEST, data)


def decode_status(db, data: bytes | bytearray) -> dict:
    return decode_message(db, STATUS, data)


def check_enums(db) -> None:
    """Every RequestMode / BrakeReason name must exist in the DBC's value tables."""
    req = _message(db, REQUEST)
    for sig_name, enum_cls in (("REQUEST_MODE", RequestMode), ("REASON", BrakeReason)):
        choices = {str(v) for v in (req.get_signal_by_name(sig_name).choices or {}).values()}
        missing = [m.name for m in enum_cls if m.name not in choices]
        if missing:
            raise ContractError(f"{REQUEST}.{sig_name} lacks value(s) {', '.join(missing)}")
    if "NONE" not in {str(v) for v in (req.get_signal_by_name("TTC").choices or {}).values()}:
        raise ContractError(f"{REQUEST}.TTC has no NONE value")
