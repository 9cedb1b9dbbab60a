"""The CAN brake path: BrakeCommand -> cyclic ``VCAS_BRAKE_REQUEST`` + heartbeat, ECU status -> feedback.

Position in the data flow::

    policy -> BrakeCommand -> Supervisor -> BrakeRequester.set_command() --(CAN)--> brake ECU
                                         <- BrakeRequester.poll() <- BRAKE_ECU_STATUS --(CAN)--'

Everything on the bus is packed and unpacked by signal name from ``dbc/vcas.dbc``; ids, cycle
times, ranges and the E2E data ids all come from there.

Transmit side
    * ``VCAS_BRAKE_REQUEST`` every ``request_period_s`` (10 ms) and ``VCAS_HEARTBEAT`` every
      ``heartbeat_period_s`` (100 ms), each through python-can ``bus.send_periodic`` with a
      ``modifier_callback`` that, before every frame, writes the current signals and applies
      AUTOSAR E2E Profile 2 (:func:`dbc.e2e.protect`: COUNTER, then CRC-8H2F by
      :mod:`cantools.autosar`).
    * When ``REQUEST_MODE`` changes, :meth:`BrakeRequester.set_command` sends one extra frame at
      once from the caller's thread, so a new brake request never waits for the next cycle.
    * One counter per message, behind one lock. The cyclic thread holds that lock from the
      modifier callback until its ``bus.send`` has returned (the task's send lock is wrapped, see
      :class:`_SendGate`), so cyclic and immediate frames leave in strict counter order.
    * No catch-up bursts: python-can's thread-based task sends all missed periods at once after
      a stall; the modifier keeps the frames on the cycle grid instead and skips (and counts)
      whole missed periods (:meth:`_CyclicFrame.pace`). A burst would look like a flood or a
      second sender to the brake ECU.
    * :meth:`BrakeRequester.stop` stops the request task, waits for its thread, sends one last
      request ``NONE`` / decel 0 / PWM 0 / reason ``SHUTDOWN``, then stops the heartbeat.

Receive side
    ``BRAKE_ECU_STATUS`` goes through :class:`dbc.e2e.E2EReceiver` (status OK, INITIAL,
    OKSOMELOST, REPEATED, WRONGSEQUENCE, ERROR, NODATA; tolerances from :class:`CanConfig`).
    Feedback values are taken only from frames the receiver declares usable. The ECU is *lost*
    when no usable frame arrived for more than ``ecu_timeout_s`` (counted from :meth:`start`
    before the first one). A python-can Notifier never calls listeners on silence, so
    :meth:`BrakeRequester.poll` applies the timeout with the requester's own clock.

Scheduling
    ``"periodic"``: python-can cyclic tasks plus a ``can.Notifier`` (threads; real time).
    ``"manual"``: no threads at all. :meth:`BrakeRequester.tick` sends every cyclic frame that is
    due by ``now_s`` (at most one per message per call: call it at least once per period, the HIL
    bench ticks every 1 ms), drains ``bus.recv(timeout=0)`` and applies the timeout. Frames carry
    the simulated time as ``msg.timestamp`` (a virtual bus opened with
    ``preserve_timestamps=True`` passes it on).
"""
from __future__ import annotations

import logging
import math
import os
import re
import threading
import time
import warnings
from dataclasses import dataclass, replace
from typing import Callable

import can
from cantools.database.namedsignalvalue import NamedSignalValue

from actuation.bus import open_bus
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from actuation.link_monitor import RoundTripMonitor
from dbc import ContractError, load_database, validate_contract
from dbc.e2e import COUNTER_MODULO, E2EConfig, E2EReceiver, E2EStatus, data_id_list, protect
from vcas.config import check_range

__all__ = [
    "ECU_STATES",
    "FAULT_CODES",
    "SYSTEM_STATES",
    "BrakeRequester",
    "CanConfig",
    "EcuFeedback",
    "HeartbeatState",
    "decode_message",
    "decode_request",
    "decode_status",
    "encode_heartbeat",
    "encode_request",
    "open_bus_for",
]

log = logging.getLogger(__name__)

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

_NOTIFIER_TIMEOUT_S = 0.05  # how often the Notifier thread re-checks for stop(); no effect on latency
_MAX_DRAIN_PER_TICK = 1000  # manual mode: a flood cannot keep tick() from returning
_PACE_TOLERANCE_S = 0.0005  # cyclic frame earlier than its grid slot by more: wait for the slot
_EPS_S = 1e-9  # simulated clocks summed from 1 ms steps are off by ~1e-16 s per step


# ---------------------------------------------------------------------------------------------
# Data passed to and from the supervisor
# ---------------------------------------------------------------------------------------------
#: Plausible ranges (s) of the [can] times. ecu_timeout_s: at least two 10 ms status cycles, at
#: most 1 s (beyond it, a lost ECU goes unnoticed while the car covers metres).
CAN_TIME_RANGES_S = {"request_period_s": (0.001, 1.0), "heartbeat_period_s": (0.001, 10.0),
                     "ecu_timeout_s": (0.02, 1.0), "send_timeout_s": (0.0001, 0.1),
                     "round_trip_max_s": (0.005, 0.15)}  # below the 160 ms counter wrap


@dataclass(frozen=True, slots=True)
class CanConfig:
    """``[can]`` section: bus selection, cycle times and the ECU-status E2E tolerances."""

    interface: str | None = None  # python-can interface; None -> CAN_INTERFACE / can.conf
    channel: str | None = None  # None -> CAN_CHANNEL / can.conf
    bitrate_bps: int = 500000  # the DBC's Baudrate; ignored by virtual/vcan
    request_period_s: float = 0.01  # VCAS_BRAKE_REQUEST cycle (DBC GenMsgCycleTime 10 ms)
    heartbeat_period_s: float = 0.1  # VCAS_HEARTBEAT cycle (DBC GenMsgCycleTime 100 ms)
    ecu_timeout_s: float = 0.1  # no usable BRAKE_ECU_STATUS for longer -> ECU lost (10 cycles)
    round_trip_max_s: float = 0.03  # request -> its echo in BRAKE_ECU_STATUS (actuation.link_monitor)
    e2e_max_delta_counter: int = 2  # counter jump still accepted (2 = one lost frame tolerated)
    e2e_window_size: int = 8  # E2E state machine: statuses remembered
    e2e_max_errors_valid: int = 2  # more errors than this in the window -> INVALID
    e2e_min_ok_init: int = 1  # OK frames after the INITIAL one (never used) before data is used
    e2e_min_ok_invalid: int = 3  # consecutive good frames to recover from INVALID
    send_timeout_s: float = 0.005  # bus.send timeout for immediate and final frames
    send_error_hold_cycles: int = 3  # send_failing stays set this many request cycles
    dbc_path: str | None = None  # None -> the packaged dbc/vcas.dbc
    # > 0: run the cyclic send threads SCHED_FIFO at this priority (Linux; needs root or
    # CAP_SYS_NICE, else one warning and normal scheduling). 0 = normal scheduling.
    rt_priority: int = 0
    # SecOC (dbc/secoc.py): true -> every VCAS_BRAKE_REQUEST is followed by its authenticator
    # frame and the sync frame goes out at start and every second. Needs secoc_key_file.
    secoc: bool = False
    secoc_key_file: str | None = None  # written by `vcas keys new` (gateway.key), mode 0600
    # freshness store (dbc/freshness.py); None -> memory only: values repeat after a restart
    secoc_freshness_file: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.secoc, bool):
            raise ValueError(f"secoc must be true or false, got {self.secoc!r}")
        if self.secoc and not self.secoc_key_file:
            raise ValueError("secoc = true needs secoc_key_file (vcas keys new --out-dir DIR)")
        for name, (lo, hi) in CAN_TIME_RANGES_S.items():
            check_range(name, getattr(self, name), lo, hi, "s")
        if isinstance(self.rt_priority, bool) or not isinstance(self.rt_priority, int) \
                or not 0 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority must be an integer in 0..99, got {self.rt_priority!r}")
        if isinstance(self.bitrate_bps, bool) or not isinstance(self.bitrate_bps, int) \
                or not 10_000 <= self.bitrate_bps <= 8_000_000:
            raise ValueError(f"bitrate_bps must be an integer in 10000..8000000, got {self.bitrate_bps!r}")
        if isinstance(self.send_error_hold_cycles, bool) or not isinstance(
                self.send_error_hold_cycles, int) or not 1 <= self.send_error_hold_cycles <= 100:
            raise ValueError(f"send_error_hold_cycles must be an integer in 1..100, got "
                             f"{self.send_error_hold_cycles!r}")
        try:
            self.e2e_config()  # E2EConfig validates the tolerances
        except ValueError as exc:  # name our keys ([can] e2e_*), not E2EConfig's fields
            msg = str(exc)
            for field, key in (("max_delta_counter", "e2e_max_delta_counter"),
                               ("window_size", "e2e_window_size"),
                               ("max_errors_valid", "e2e_max_errors_valid"),
                               ("min_ok_init", "e2e_min_ok_init"),
                               ("min_ok_invalid", "e2e_min_ok_invalid"),
                               ("timeout_s", "ecu_timeout_s")):
                msg = re.sub(rf"(?<![\w]){field}\b", key, msg)
            raise ValueError(msg) from None

    def e2e_config(self) -> E2EConfig:
        """The receiver configuration for BRAKE_ECU_STATUS (its NODATA timeout = ecu_timeout_s)."""
        return E2EConfig(
            max_delta_counter=self.e2e_max_delta_counter,
            timeout_s=self.ecu_timeout_s,
            window_size=self.e2e_window_size,
            max_errors_valid=self.e2e_max_errors_valid,
            min_ok_init=self.e2e_min_ok_init,
            min_ok_invalid=self.e2e_min_ok_invalid,
        )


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


def open_bus_for(config: CanConfig, **kwargs) -> can.BusABC:
    """Open the bus ``config`` names, python-can style (unset values from CAN_INTERFACE/CAN_CHANNEL
    or can.conf). Raises :class:`actuation.bus.BusOpenError` (one line) when it cannot."""
    return open_bus(config.interface, config.channel, config.bitrate_bps, **kwargs)


# ---------------------------------------------------------------------------------------------
# Cyclic frames
# ---------------------------------------------------------------------------------------------
class _CyclicFrame:
    """One transmitted message: current payload, its E2E counter, and the lock that orders it."""

    def __init__(self, message, period_s: float, payload: bytes) -> None:
        self.message = message
        self.name = message.name
        self.period_s = period_s
        self.lock = threading.Lock()
        self.payload = payload  # signals encoded, CRC/COUNTER not yet applied
        self.counter = 0  # counter of the next frame
        self.sent = 0
        self.template = can.Message(arbitration_id=message.frame_id,
                                    is_extended_id=message.is_extended_frame,
                                    data=bytes(message.length))
        self.task = None
        self.gated = False  # True once the task's send lock releases self.lock after bus.send
        self.send_lock: threading.Lock | None = None  # the bus's lock for cyclic sends
        # manual scheduling: due time of frame n is t0 + n * period_s
        self.t0_s: float | None = None
        self.n = 0
        # periodic scheduling: our own grid (perf_counter), see pace()
        self.next_due_s: float | None = None
        self.skipped = 0
        self.secoc = None  # actuation.secoc_tx.GatewaySecOC when [can] secoc = true
        self.secoc_after: list[can.Message] = []  # sent by _SendGate right after the frame
        self.on_counter: Callable[[int], None] | None = None  # told each counter it assigns

    def pace(self, now: float) -> None:
        """Keep the cyclic thread on the DBC cycle time: no catch-up bursts.

        python-can's thread-based task sends every missed period at once after a stall (it
        keeps its due time and stops sleeping). On a CAN bus that is a flood: the brake ECU
        counts more than its allowed frames per window and latches a second-sender FAULT. So
        a stall of whole periods restarts the grid at the stall's end (the missed frames are
        skipped and counted, as AUTOSAR COM does), and a call that comes early because
        python-can is still catching up waits here for the grid.
        """
        due = self.next_due_s
        if due is None:
            due = now
        late = now - due
        if late >= self.period_s:
            self.skipped += int(late // self.period_s)
            due = now
        elif late < -_PACE_TOLERANCE_S:
            time.sleep(-late)
        self.next_due_s = due + self.period_s

    def next_data(self) -> bytes:
        """Protect the current payload with the next counter. Caller holds ``self.lock``."""
        data = protect(self.message, self.payload, self.counter)
        if self.on_counter is not None:
            self.on_counter(self.counter)
        self.counter = (self.counter + 1) % COUNTER_MODULO
        return data

    def make(self, now_s: float | None) -> can.Message:
        """A fresh frame with the next counter. Caller holds ``self.lock``."""
        msg = can.Message(arbitration_id=self.template.arbitration_id,
                          is_extended_id=self.template.is_extended_id, data=self.next_data())
        if now_s is not None:
            msg.timestamp = now_s
        return msg


class _SendGate:
    """Replaces a python-can cyclic task's send lock: takes the bus lock like the original and,
    on leaving, also releases the message lock the modifier callback took.

    So "counter assigned" and "frame on the bus" form one critical section: an immediate frame
    from another thread can never overtake a cyclic frame that already holds an older counter.
    """

    __slots__ = ("_bus_lock", "_frame", "_bus")

    def __init__(self, bus_lock, frame: _CyclicFrame, bus=None) -> None:
        self._bus_lock = bus_lock
        self._frame = frame
        self._bus = bus  # SecOC: the authenticator frames follow under the same lock

    def __enter__(self):
        self._bus_lock.acquire()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._frame.sent += 1
                after, self._frame.secoc_after = self._frame.secoc_after, []
                for m in after:
                    self._bus.send(m)
        finally:
            self._bus_lock.release()
            self._frame.lock.release()


# ---------------------------------------------------------------------------------------------
# The requester
# ---------------------------------------------------------------------------------------------
class BrakeRequester(can.Listener):
    """Sends brake requests and the heartbeat, monitors the brake ECU's status. See module doc.

    ``bus`` is owned by the caller: :meth:`stop` never shuts it down. ``notifier``: an existing
    ``can.Notifier`` on ``bus`` to join (the requester adds itself as a listener) instead of
    starting its own; note that stopping such a notifier calls :meth:`stop` (python-can calls
    ``listener.stop()``), which sends the final NONE request, the fail-safe outcome.
    """

    def __init__(self, bus: can.BusABC, config: CanConfig = CanConfig(), db=None,
                 clock: Callable[[], float] = time.monotonic, scheduling: str = "periodic",
                 notifier: can.Notifier | None = None) -> None:
        if scheduling not in ("periodic", "manual"):
            raise ValueError(f"scheduling must be 'periodic' or 'manual', got {scheduling!r}")
        if scheduling == "manual" and notifier is not None:
            raise ValueError("a manual requester runs no threads: do not pass a notifier")
        if db is None:
            db = load_database(config.dbc_path)
        else:
            validate_contract(db, source="database")
        self._check_enums(db)
        self.bus = bus
        self.config = config
        self.db = db
        self.scheduling = scheduling
        self._clock = clock
        self._ext_notifier = notifier
        self._notifier: can.Notifier | None = None

        req, hb, st = (_message(db, n) for n in (REQUEST, HEARTBEAT, STATUS))
        for m in (req, hb, st):
            try:
                ids = data_id_list(m)
            except ValueError as exc:
                raise ContractError(str(exc)) from None
            if ids is None:
                raise ContractError(f"{m.name} has no E2E_DataIDList attribute: not E2E protected")
        self._command = BrakeCommand.release(BrakeReason.NONE, 0.0)
        self._heartbeat = HeartbeatState()
        self._request = _CyclicFrame(req, config.request_period_s,
                                     _encode_plain(db, REQUEST, request_signals(db, self._command)))
        self._hb = _CyclicFrame(hb, config.heartbeat_period_s,
                                _encode_plain(db, HEARTBEAT, heartbeat_signals(db, self._heartbeat)))
        self._frames = (self._request, self._hb)
        # round trip request -> echo in BRAKE_ECU_STATUS, on the clock that stamps receptions
        self.link_monitor = RoundTripMonitor(config.round_trip_max_s)
        self._request.on_counter = lambda c: self.link_monitor.sent(c, self._now(None))
        if config.secoc:  # SecOC authenticator frames in every request send path
            from actuation.secoc_tx import GatewaySecOC

            self._request.secoc = GatewaySecOC.from_config(db, config)
        self._secoc_rx_lock = threading.Lock()

        self._status_msg = st
        self._status_id = (st.frame_id, st.is_extended_frame)
        self._request_id = (req.frame_id, req.is_extended_frame)
        self._foreign: dict | None = None  # request-id frames this node did not send
        self._rx_lock = threading.Lock()
        self._receiver = E2EReceiver(st, config.e2e_config())
        # VEHICLE_DYNAMICS (optional: a DBC without it, or without its E2E ids, gives no ego
        # speed): E2E-checked like the status, with the same timeout; its EGO_SPEED goes to
        # perception (ego_speed_mps), nothing here acts on it. With [can] secoc only frames whose
        # authenticator verified reach it (GatewaySecOC.rx verifies VEHICLE_DYNAMICS too): an
        # unauthenticated speed must not shape a brake decision
        self._dyn_msg = self._dyn_id = self._dyn_receiver = None
        try:
            dyn = db.get_message_by_name(DYNAMICS)
            if data_id_list(dyn) is not None:
                self._dyn_msg, self._dyn_id = dyn, (dyn.frame_id, dyn.is_extended_frame)
                self._dyn_receiver = E2EReceiver(dyn, config.e2e_config())
        except (KeyError, ValueError):
            pass
        self._ego: tuple[float, float] | None = None  # (speed m/s, arrival) of the last usable frame
        self._fb = EcuFeedback()
        self._last_usable_s: float | None = None
        self._started_s: float | None = None
        self._present_s: float | None = None  # manual mode: time of the latest tick

        self._state_lock = threading.Lock()
        self._running = False
        self._stopped = False
        self._last_send_error_s: float | None = None  # requester clock, see send_failing
        self._counts = {"immediate": 0, "final": 0, "send_errors": 0, "status_rx": 0,
                        "status_usable": 0, "other_rx": 0, "rx_errors": 0, "dynamics_rx": 0}
        self._error_logged = False

    # -- lifecycle -------------------------------------------------------------------------
    def start(self, now_s: float | None = None) -> None:
        """Begin sending. Periodic: start the cyclic tasks and the Notifier. Manual: set t0
        (``now_s`` or the clock); the first frames go out on the first :meth:`tick`."""
        with self._state_lock:
            if self._stopped:
                raise RuntimeError("BrakeRequester was stopped; create a new one")
            if self._running:
                return
            self._running = True
        now = self._now(now_s)
        self._started_s = now
        if self.scheduling == "manual":
            self._present_s = now
            for f in self._frames:
                f.t0_s, f.n = now, 0
            return
        try:
            if self._ext_notifier is not None:
                self._ext_notifier.add_listener(self)
            else:
                try:
                    self._notifier = can.Notifier(self.bus, [self], timeout=_NOTIFIER_TIMEOUT_S)
                except ValueError as exc:  # python-can allows one active Notifier per bus
                    raise RuntimeError(f"{exc} Pass it as BrakeRequester(..., notifier=...)") from None
            for f in self._frames:
                self._start_task(f)
        except BaseException:
            self.stop(final_none=False)
            raise

    def _start_task(self, frame: _CyclicFrame) -> None:
        rt_pending = [self.config.rt_priority > 0]

        def modifier(msg: can.Message, frame=frame) -> None:
            if rt_pending[0]:  # first call runs in the cyclic thread: set its policy there
                rt_pending[0] = False
                self._set_realtime(frame)
            frame.pace(time.perf_counter())
            frame.lock.acquire()  # released by _SendGate after bus.send (or below)
            try:
                if self._stopped:
                    # stop() is waiting for this thread: whatever still leaves is a release
                    frame.payload = self._release_payload() if frame is self._request else frame.payload
                msg.data[:] = frame.next_data()
                msg.timestamp = time.time()
                if frame.secoc is not None:
                    before, frame.secoc_after = frame.secoc.split(
                        msg.arbitration_id, bytes(msg.data), self._now(None), msg.timestamp)
                    for m in before:
                        self._send(frame, m, secoc=False)
            except BaseException:
                frame.lock.release()
                raise
            if not frame.gated:
                frame.sent += 1
                frame.lock.release()

        with warnings.catch_warnings():
            # socketcan warns that a modifier_callback means a thread instead of the kernel BCM:
            # intended, the BCM cannot compute a CRC per frame.
            warnings.simplefilter("ignore", UserWarning)
            task = self.bus.send_periodic(frame.template, frame.period_s, autostart=False,
                                          modifier_callback=modifier)
        bus_lock = getattr(task, "send_lock", None)
        if bus_lock is not None and hasattr(task, "thread"):
            task.send_lock = _SendGate(bus_lock, frame, self.bus)
            frame.send_lock = bus_lock
            frame.gated = True
        else:  # pragma: no cover - a backend with its own modifier-capable scheduler
            log.warning("%s: cyclic task %s cannot be gated; immediate frames may reorder",
                        frame.name, type(task).__name__)
        if hasattr(task, "on_error"):
            task.on_error = self._on_cyclic_error
        frame.task = task
        if hasattr(task, "start"):
            task.start()

    def stop(self, final_none: bool = True) -> None:
        """Stop cyclic sending, then (``final_none``) send one last request NONE / decel 0 / PWM 0 /
        reason SHUTDOWN. Idempotent; never raises because the bus is broken (logs one line).
        The bus itself is left open: its owner shuts it down."""
        with self._state_lock:
            if self._stopped:
                return
            self._stopped = True
            was_running = self._running
            self._running = False
        # the request stream first, so the final NONE follows the last cyclic request within
        # one period (the heartbeat thread may sleep up to 100 ms before it notices the stop)
        self._stop_task(self._request)
        if final_none and was_running:
            self._send_final()
        self._stop_task(self._hb)
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)  # calls self.stop() again: a no-op now
        elif self._ext_notifier is not None and was_running:
            try:
                self._ext_notifier.remove_listener(self)
            except ValueError:
                pass

    @staticmethod
    def _stop_task(f: _CyclicFrame) -> None:
        task = f.task
        if task is None:
            return
        try:
            task.stop()
        except Exception as exc:  # noqa: BLE001 - stopping must go on
            log.debug("stopping %s task: %s", f.name, exc)
        thread = getattr(task, "thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=f.period_s + 0.5)

    def _send_final(self) -> None:
        cmd = BrakeCommand.release(BrakeReason.SHUTDOWN, self._now(None))
        f = self._request
        # a cyclic thread stuck in a blocking bus.send must not hang shutdown
        if not f.lock.acquire(timeout=1.0):
            log.warning("final NONE request not sent: %s transmit path is blocked", f.name)
            return
        try:
            self._command = cmd
            f.payload = self._release_payload()
            msg = f.make(self._stamp())
            self._send(f, msg)
            self._counts["final"] += 1
        except Exception as exc:  # noqa: BLE001 - a broken bus must not break shutdown
            self._send_failed()
            log.warning("final NONE request not sent (%s): %s", type(exc).__name__, exc)
        finally:
            f.lock.release()

    def _release_payload(self) -> bytes:
        return _encode_plain(self.db, REQUEST,
                             request_signals(self.db, BrakeCommand.release(BrakeReason.SHUTDOWN)))

    def __enter__(self) -> "BrakeRequester":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- inputs ----------------------------------------------------------------------------
    def set_command(self, cmd: BrakeCommand) -> None:
        """Make ``cmd`` the content of every following request frame. When its REQUEST_MODE
        differs from the previous command's, one extra frame goes out now, from this thread."""
        if not isinstance(cmd, BrakeCommand):
            raise TypeError(f"set_command needs a BrakeCommand, got {type(cmd).__name__}")
        payload = _encode_plain(self.db, REQUEST, request_signals(self.db, cmd))
        f = self._request
        with f.lock:
            if self._stopped:
                return  # after stop() the last frame on the bus stays the NONE/SHUTDOWN one
            changed = cmd.mode != self._command.mode
            self._command = cmd
            f.payload = payload
            if cmd.warning != self._heartbeat.fcw_active:
                self._set_heartbeat(self._heartbeat)
            if not (changed and self._running):
                return
            try:
                msg = f.make(self._stamp())
                self._send(f, msg)
                self._counts["immediate"] += 1
            except Exception as exc:  # noqa: BLE001 - the cyclic frames still carry cmd
                self._send_failed()
                self._log_error_once(f"immediate {cmd.mode.name} request not sent", exc)

    def set_heartbeat(self, hb: HeartbeatState) -> None:
        """Make ``hb`` the content of every following VCAS_HEARTBEAT frame."""
        if not isinstance(hb, HeartbeatState):
            raise TypeError(f"set_heartbeat needs a HeartbeatState, got {type(hb).__name__}")
        self._set_heartbeat(hb)

    def _set_heartbeat(self, hb: HeartbeatState) -> None:
        # FCW_ACTIVE follows the command in force, the rest is the caller's
        hb = replace(hb, fcw_active=self._command.warning)
        payload = _encode_plain(self.db, HEARTBEAT, heartbeat_signals(self.db, hb))
        with self._hb.lock:
            self._heartbeat = hb
            self._hb.payload = payload

    @property
    def command(self) -> BrakeCommand:
        return self._command

    @property
    def heartbeat(self) -> HeartbeatState:
        return self._heartbeat

    # -- manual scheduling -----------------------------------------------------------------
    def tick(self, now_s: float | None = None) -> list[can.Message]:
        """Manual mode: send the cyclic frames due by ``now_s`` (at most one per message per
        call), drain received frames, apply the ECU timeout. Returns the frames sent.
        Periodic mode: only applies the timeout (the threads do the rest)."""
        now = self._now(now_s)
        if self.scheduling != "manual":
            self.poll(now)
            return []
        if not self._running:
            if self._stopped:
                return []
            raise RuntimeError("call start() before tick()")
        self._present_s = now
        sent: list[can.Message] = []
        for f in self._frames:
            due = f.t0_s + f.n * f.period_s
            if now + _EPS_S < due:
                continue
            with f.lock:
                msg = f.make(now)
                try:
                    self._send(f, msg)
                    sent.append(msg)
                except Exception as exc:  # noqa: BLE001 - keep the schedule; report it
                    self._send_failed()
                    self._log_error_once(f"{f.name} not sent", exc)
            f.n += 1
            if now + _EPS_S >= f.t0_s + f.n * f.period_s:
                # more than a whole period late: skip the missed frames, restart the grid here
                f.t0_s, f.n = now + f.period_s, 0
        for _ in range(_MAX_DRAIN_PER_TICK):
            try:
                msg = self.bus.recv(timeout=0)
            except Exception as exc:  # noqa: BLE001
                self.on_error(exc)
                break
            if msg is None:
                break
            self._receive(msg, now)
        self.poll(now)
        return sent

    # -- receive side ----------------------------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        """Listener entry point (Notifier thread, or a caller feeding frames by hand)."""
        self._receive(msg, self._now(None))

    def on_error(self, exc: Exception) -> None:
        """Notifier: the bus failed while receiving. Count, log once, and slow the retry loop;
        the ECU timeout turns a dead bus into ``lost``."""
        self._counts["rx_errors"] += 1
        self._log_error_once("CAN receive failed", exc)
        if self.scheduling == "periodic":
            time.sleep(0.01)

    def _receive(self, msg: can.Message, now: float) -> None:
        if not msg.is_error_frame and (msg.arbitration_id, msg.is_extended_id) == self._request_id:
            self._on_foreign_request(msg, now)
        secoc = self._request.secoc
        if secoc is not None and not msg.is_error_frame:
            # [can] secoc: only authenticated status and dynamics frames reach the E2E receivers
            with self._secoc_rx_lock:
                msgs = secoc.rx.receive(now, [msg])
            for m in msgs:
                self._receive_verified(m, now)
            return
        self._receive_verified(msg, now)

    def _receive_verified(self, msg: can.Message, now: float) -> None:
        if not msg.is_error_frame and self._dyn_id is not None \
                and (msg.arbitration_id, msg.is_extended_id) == self._dyn_id:
            self._on_dynamics(bytes(msg.data) if not msg.is_remote_frame else b"", now)
            return
        if msg.is_error_frame or (msg.arbitration_id, msg.is_extended_id) != self._status_id:
            self._counts["other_rx"] += 1
            return
        data = bytes(msg.data) if not msg.is_remote_frame else b""
        with self._rx_lock:
            self._counts["status_rx"] += 1
            status = self._receiver.receive(data, now)
            if not self._receiver.usable:
                self._fb = self._snapshot(status.name, now)
                return
            try:
                d = decode_status(self.db, data)
            except Exception:  # noqa: BLE001 - a CRC-valid frame cantools cannot decode
                self._fb = self._snapshot(status.name, now)
                return
            state = d["ECU_STATE"] if d["ECU_STATE"] in ECU_STATES else "UNKNOWN"
            reject = d["REJECT_REASON"] if isinstance(d["REJECT_REASON"], str) else f"RAW_{d['REJECT_REASON']}"
            self._counts["status_usable"] += 1
            self._last_usable_s = now
            self._fb = EcuFeedback(
                state=state,
                actual_decel_mps2=float(d["ACTUAL_DECEL"]),
                commanded_decel_mps2=float(d["COMMANDED_DECEL"]),
                brake_pressure_bar=float(d["BRAKE_PRESSURE"]),
                request_accepted=d["REQUEST_ACCEPTED"] in ("ACCEPTED", 1),
                reject_reason=reject,
                e2e_status=status.name,
                lost=False,
                timestamp_s=now,
                e2e_state=self._receiver.state.name,
                dtc=str(d.get("DTC", "NONE")),
                foreign_sender=d.get("FOREIGN_SENDER") in ("SEEN", 1),
            )
            echo_valid = d.get("REQUEST_ECHO_VALID") in ("VALID", 1)
            self.link_monitor.echo(int(d["REQUEST_COUNTER_ECHO"]) if echo_valid else None, now)

    def _on_dynamics(self, data: bytes, now: float) -> None:
        """VEHICLE_DYNAMICS: the ego speed of a frame the E2E receiver finds usable, else none."""
        with self._rx_lock:
            self._counts["dynamics_rx"] += 1
            self._dyn_receiver.receive(data, now)
            if not self._dyn_receiver.usable:
                self._ego = None
                return
            try:
                v_kmh = float(self._dyn_msg.decode(data, decode_choices=False)["EGO_SPEED"])
            except Exception:  # noqa: BLE001 - a CRC-valid frame cantools cannot decode
                self._ego = None
                return
            self._ego = (v_kmh / 3.6, now) if math.isfinite(v_kmh) and v_kmh >= 0 else None

    def ego_speed_mps(self, now_s: float | None = None) -> float | None:
        """The ego's speed (m/s) from the last usable VEHICLE_DYNAMICS, None when there is none
        or it is older than ``ecu_timeout_s`` (requester clock; perception then works without
        it). Read only: nothing in the gateway acts on it."""
        now = self._now(now_s)
        with self._rx_lock:
            ego = self._ego
            if ego is None or not 0.0 <= now - ego[1] <= self.config.ecu_timeout_s:
                return None
            return ego[0]

    def _on_foreign_request(self, msg: can.Message, now: float) -> None:
        """A VCAS_BRAKE_REQUEST frame on the bus: a bus does not hand a node its own frames, so
        another node sent it. Recorded at once: how many, since when, the latest counter/mode."""
        data = bytes(msg.data)
        mode = counter = None
        if len(data) == self._request.message.length:
            try:
                d = self._request.message.decode(data, decode_choices=True)
                mode, counter = str(d["REQUEST_MODE"]), int(d["COUNTER"])
            except Exception:  # noqa: BLE001 - undecodable: still a foreign frame
                pass
        with self._rx_lock:
            rep = self._foreign
            if rep is None:
                rep = self._foreign = {"frames": 0, "first_s": now, "last_s": now,
                                       "counter": None, "mode": None}
                log.warning("foreign node on %s: a frame V-CAS did not send (counter %s, mode %s)",
                            REQUEST, counter, mode)
            rep["frames"] += 1
            rep["last_s"] = now
            rep["counter"], rep["mode"] = counter, mode

    @property
    def foreign_requests(self) -> dict | None:
        """Request-id frames another node sent (``frames``, ``first_s``, ``last_s`` on the
        requester clock, latest ``counter`` and ``mode``), None while there were none."""
        with self._rx_lock:
            return dict(self._foreign) if self._foreign is not None else None

    def _snapshot(self, e2e_status: str, now: float) -> EcuFeedback:
        """Previous values, new E2E status and loss flag. Caller holds ``self._rx_lock``."""
        fb = self._fb
        return EcuFeedback(fb.state, fb.actual_decel_mps2, fb.commanded_decel_mps2,
                           fb.brake_pressure_bar, fb.request_accepted, fb.reject_reason,
                           e2e_status, self._is_lost(now), fb.timestamp_s,
                           self._receiver.state.name, fb.dtc, fb.foreign_sender)

    def _is_lost(self, now: float) -> bool:
        ref = self._last_usable_s if self._last_usable_s is not None else self._started_s
        if ref is None:
            return False  # not started: nothing is expected yet
        return now - ref > self.config.ecu_timeout_s

    def poll(self, now_s: float | None = None) -> EcuFeedback:
        """The ECU feedback with the timeout applied at ``now_s`` (default: the requester's clock,
        in manual mode the latest tick time)."""
        now = self._now(now_s)
        with self._rx_lock:
            status = self._receiver.poll(now)
            name = status.name if status is not None else self._fb.e2e_status
            lost = self._is_lost(now)
            if lost != self._fb.lost or name != self._fb.e2e_status:
                if lost and not self._fb.lost:
                    log.info("brake ECU lost: no usable %s for %.3f s", STATUS, self.config.ecu_timeout_s)
                self._fb = self._snapshot(name, now)
            return self._fb

    @property
    def feedback(self) -> EcuFeedback:
        """Same as :meth:`poll` with the requester's clock."""
        return self.poll()

    @property
    def stats(self) -> dict:
        """Frames sent per message, immediate/final frames, errors, and the status receiver's
        E2E status counts (a fresh dict)."""
        with self._rx_lock:
            e2e = dict(self._receiver.counts)
            e2e_state = self._receiver.state.name
        out = {f.name: f.sent for f in self._frames}
        out.update(self._counts)
        out["skipped"] = {f.name: f.skipped for f in self._frames}
        out["status_e2e"] = e2e
        out["status_e2e_state"] = e2e_state
        if self._request.secoc is not None:  # [can] secoc: the status frames' SecOC verdicts
            with self._secoc_rx_lock:
                out["status_secoc"] = dict(self._request.secoc.rx.counts)
        return out

    # -- helpers ---------------------------------------------------------------------------
    def _now(self, now_s: float | None) -> float:
        if now_s is not None:
            return float(now_s)
        if self.scheduling == "manual" and self._present_s is not None:
            return self._present_s
        return self._clock()

    def _stamp(self) -> float:
        """msg.timestamp for a frame sent outside the cyclic thread."""
        return self._now(None) if self.scheduling == "manual" else time.time()

    def _send(self, frame: _CyclicFrame, msg: can.Message, *, secoc: bool = True) -> None:
        """bus.send under the bus's cyclic-send lock. Caller holds ``frame.lock``. With SecOC,
        the sync frames (when due) go first and the authenticator right after, same lock."""
        before: list[can.Message] = []
        after: list[can.Message] = []
        if secoc and frame.secoc is not None:
            before, after = frame.secoc.split(msg.arbitration_id, bytes(msg.data),
                                              self._now(None), msg.timestamp)
        lock = frame.send_lock
        if lock is None:
            for m in (*before, msg, *after):
                self.bus.send(m, timeout=self.config.send_timeout_s)
        else:
            with lock:
                for m in (*before, msg, *after):
                    self.bus.send(m, timeout=self.config.send_timeout_s)
        if secoc:
            frame.sent += 1

    def _set_realtime(self, frame: _CyclicFrame) -> None:
        prio = self.config.rt_priority
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # 0 = this thread
        except (AttributeError, OSError) as exc:
            self._log_error_once(f"{frame.name}: SCHED_FIFO {prio} not available, normal scheduling", exc)

    def _on_cyclic_error(self, exc: Exception) -> bool:
        """python-can cyclic task error: keep trying (transient, e.g. a full tx queue) unless the
        bus is shut down or we are stopping."""
        self._send_failed()
        self._log_error_once("cyclic CAN send failed", exc)
        return not (self._stopped or getattr(self.bus, "_is_shutdown", False))

    def _send_failed(self) -> None:
        self._counts["send_errors"] += 1
        self._last_send_error_s = self._now(None)

    @property
    def send_failing(self) -> bool:
        """A frame failed to go out within the last ``send_error_hold_cycles`` request cycles.

        The supervisor reads this each tick: frames that cannot be sent (bus-off, a full
        transmit queue, an unplugged adapter) mark the CAN path degraded at once, before the
        ECU's timeout makes it visible from the other end. Stays set while failures repeat and
        clears that many cycles after the last one."""
        t = self._last_send_error_s
        if t is None:
            return False
        hold = self.config.send_error_hold_cycles * self.config.request_period_s
        return self._now(None) - t <= hold + 1e-9

    def _log_error_once(self, what: str, exc: Exception) -> None:
        if not self._error_logged:
            self._error_logged = True
            log.warning("%s (%s): %s", what, type(exc).__name__, exc)

    @staticmethod
    def _check_enums(db) -> None:
        """Every RequestMode / BrakeReason name must exist in the DBC's value tables."""
        req = _message(db, REQUEST)
        for sig_name, enum_cls in (("REQUEST_MODE", RequestMode), ("REASON", BrakeReason)):
            choices = {str(v) for v in (req.get_signal_by_name(sig_name).choices or {}).values()}
            missing = [m.name for m in enum_cls if m.name not in choices]
            if missing:
                raise ContractError(f"{REQUEST}.{sig_name} lacks value(s) {', '.join(missing)}")
        if "NONE" not in {str(v) for v in (req.get_signal_by_name("TTC").choices or {}).values()}:
            raise ContractError(f"{REQUEST}.TTC has no NONE value")
