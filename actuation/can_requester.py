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

Modules (every name is importable from here, as before the split)
    * :mod:`actuation.can_requester` (this one): :class:`CanConfig` (``[can]``),
      :func:`open_bus_for`, and :class:`BrakeRequester`: construction, start / stop with the
      final NONE frame, ``set_command`` / ``set_heartbeat``, ``stats``;
    * :mod:`actuation.can_messages`: message and state names, :class:`EcuFeedback`,
      :class:`HeartbeatState`, encoding / decoding by signal name;
    * :mod:`actuation.can_cyclic`: cyclic frames, pacing, the send gate, periodic tasks and
      manual ``tick``;
    * :mod:`actuation.can_receive`: status / dynamics / foreign-frame reception, the ECU timeout.
"""
from __future__ import annotations

import logging
import re
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

import can

from actuation.bus import open_bus
from actuation.can_cyclic import _CyclicFrame, _CyclicSender, _SendGate  # noqa: F401 - re-export
from actuation.can_messages import (DYNAMICS, ECU_STATES, FAULT_CODES, HEARTBEAT, REQUEST,  # noqa: F401
                                    STATUS, SYSTEM_STATES, EcuFeedback, HeartbeatState,
                                    _encode_plain, _message, check_enums, decode_message,
                                    decode_request, decode_status, encode_heartbeat,
                                    encode_request, heartbeat_signals, request_signals)
from actuation.can_receive import _EcuMonitor
from actuation.command import BrakeCommand, BrakeReason
from actuation.link_monitor import RoundTripMonitor
from dbc import ContractError, load_database, validate_contract
from dbc.e2e import E2EConfig, data_id_list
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

_NOTIFIER_TIMEOUT_S = 0.05  # how often the Notifier thread re-checks for stop(); no effect on latency


# ---------------------------------------------------------------------------------------------
# The [can] section (vcas.config.SECTIONS names it here)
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


def open_bus_for(config: CanConfig, **kwargs) -> can.BusABC:
    """Open the bus ``config`` names, python-can style (unset values from CAN_INTERFACE/CAN_CHANNEL
    or can.conf). Raises :class:`actuation.bus.BusOpenError` (one line) when it cannot."""
    return open_bus(config.interface, config.channel, config.bitrate_bps, **kwargs)


# ---------------------------------------------------------------------------------------------
# The requester
# ---------------------------------------------------------------------------------------------
class BrakeRequester(_CyclicSender, _EcuMonitor, can.Listener):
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
        self._init_ecu_monitor(db, config, st, req)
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
        if hb.fcw_active != self._command.warning:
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
        if self._request.secoc is not None:  # [can] secoc: the verdicts on the frames the
            # gateway verifies (BRAKE_ECU_STATUS and VEHICLE_DYNAMICS, one receiver)
            with self._secoc_rx_lock:
                out["rx_secoc"] = dict(self._request.secoc.rx.counts)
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

    def _log_error_once(self, what: str, exc: Exception) -> None:
        if not self._error_logged:
            self._error_logged = True
            log.warning("%s (%s): %s", what, type(exc).__name__, exc)

    @staticmethod
    def _check_enums(db) -> None:
        """Every RequestMode / BrakeReason name must exist in the DBC's value tables."""
        check_enums(db)
