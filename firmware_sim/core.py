"""The brake ECU's firmware core: ``BrakeEcu.step(now_s, rx_frames) -> tx_frames``.

Where it sits: the other node on the bus. V-CAS (``actuation``) sends ``VCAS_BRAKE_REQUEST``,
the vehicle sends ``VEHICLE_DYNAMICS``; this core decides what to brake and answers with
``BRAKE_ECU_STATUS`` every 10 ms. It is pure: the clock is injected as ``now_s``, there is no
sleep, no thread, no I/O, so tests and the HIL bench drive it with simulated time, and
:mod:`firmware_sim.node` attaches it to any python-can bus. Every frame is packed and unpacked by
signal name through the DBC; limits come from :class:`firmware_sim.limits.EcuLimits`.

One step, in firmware order:

1. Receive FIFO: at most ``rx_fifo_depth_frames`` frames (newest kept, rest counted RX_OVERFLOW).
   In INIT every frame is ignored.
2. Message checks per frame. Only standard-id frames with the DBC id of VCAS_BRAKE_REQUEST or
   VEHICLE_DYNAMICS are looked at. A request must have DLC 8 and no RTR (else DLC), pass the E2E
   Profile 2 CRC (else CRC), come from the one sender on the request id (else the foreign-sender
   action, below), be usable by the E2E state machine (else REQUALIFYING for the first frames of a
   sequence, COUNTER otherwise) and hold every signal within its DBC range, enumerations at a
   defined value, and TARGET_DECEL within 0..target_decel_max_mps2 (else RANGE: an out-of-range
   value is never clamped into braking).

   Foreign sender (:mod:`firmware_sim.sequences`): a second counter sequence interleaved with
   ours (DTC FOREIGN_SEQUENCE) or more frames than one sender can send (DTC FOREIGN_FLOOD) is
   reported at once (FOREIGN_SENDER = 1, DTC, :attr:`BrakeEcu.foreign`). Then, per
   ``EcuLimits.foreign_sender_action``: ``latch`` (default): FAULT, latched until reset(), braking
   ramps down; ``keep``: only the sequence qualified before the intruder appeared is honoured,
   every other frame is rejected FOREIGN_SENDER, nothing latches. Frame loss never looks like
   either (see the README, "Safety: foreign sender").
3. Decision (per valid request and once per step), first match wins:
   FAULT (latched) > request stale (TIMEOUT) > OVERRIDE exit rule > NONE/WARN (STANDBY) >
   not armed (NOT_ARMED) > driver override (OVERRIDE) > standstill (hold or STANDSTILL) > ACTIVE.
4. Command shaping: COMMANDED_DECEL moves towards its target at most ``decel_rise_rate_max_mps3``
   up, over the time elapsed since that target was commanded (a late step after a gap never
   spans the gap), and down at the request's own ``decel_fall_rate_max_mps3``, the ECU's
   ``fallback_ramp_down_mps3`` (timeout, fault, disarm) or at once (driver override).
5. Hydraulics: dead time + first-order lag (:class:`HydraulicModel`).
6. BRAKE_ECU_STATUS when due (every GenMsgCycleTime of ``now_s``), E2E protected. It echoes
   the E2E COUNTER of the request in force (REQUEST_COUNTER_ECHO, REQUEST_ECHO_VALID), so the
   gateway can time the round trip of its requests (:mod:`actuation.link_monitor`).

State machine (ECU_STATE)::

    INIT --init_duration_s--> STANDBY --valid PREFILL/PARTIAL/FULL, armed--> ACTIVE
    ACTIVE --NONE/WARN--> STANDBY          ACTIVE/STANDBY --no valid request--> TIMEOUT
    TIMEOUT --valid request--> STANDBY/ACTIVE
    any --driver demands more / kick-down (with a braking request)--> OVERRIDE
    OVERRIDE --pedals released AND request NONE--> STANDBY
    any --foreign sender on the request id (action latch)--> FAULT (latched until reset())

Standstill decision: a request that was ACTIVE while the vehicle moved keeps braking when
EGO_SPEED falls to or below ``arm_speed_min_kmh`` (it brings the car to rest and holds it) for at
most ``standstill_hold_max_s``; a new braking request at standstill is rejected (STANDSTILL).
A brake that a request timeout interrupted is not a new request: valid braking requests that
resume within ``standstill_hold_max_s`` of that timeout resume it below ``arm_speed_min_kmh``
too (otherwise a short gap in the requests at 3 km/h would let the car roll into what it was
stopping for).
"""
from __future__ import annotations

import math
import operator
from collections import deque
from typing import NamedTuple, Sequence

from dbc import ContractError, load_database, out_of_range
from dbc.e2e import E2EConfig, E2EReceiver, E2EState, E2EStatus, check_crc, counter_of, protect

from .limits import FOREIGN_ACTIONS, EcuLimits, HydraulicParams
from .sequences import SequenceTracker

__all__ = [
    "BrakeEcu",
    "Frame",
    "HydraulicModel",
    "first_order_lag",
    "rate_limit",
]

#: Float tolerance for comparisons of decoded physical values against limits.
_EPS = 1e-9
#: Below these, with zero demand in force, the hydraulics count as released (see update()).
_RELEASED_MPS2 = 0.005
_RELEASED_BAR = 0.05

_MODES = ("NONE", "WARN", "PREFILL", "PARTIAL", "FULL")
_BRAKING_MODES = ("PREFILL", "PARTIAL", "FULL")
_DECEL_MODES = ("PARTIAL", "FULL")
_STATES = ("INIT", "STANDBY", "ACTIVE", "TIMEOUT", "OVERRIDE", "FAULT")
_REJECTS = ("NONE", "CRC", "COUNTER", "TIMEOUT", "RANGE", "NOT_ARMED", "DRIVER_OVERRIDE",
            "SECOND_SENDER", "DLC", "STANDSTILL", "FAULT_LATCHED", "FOREIGN_SENDER",
            "REQUALIFYING")
#: Counter keys besides the reject reasons: frames honoured, frames of other ids (or any frame
#: in INIT), frames dropped by the receive FIFO, objects that are not frames at all, and
#: VEHICLE_DYNAMICS frames with a signal outside its DBC range.
_EXTRA_COUNTERS = ("ACCEPTED", "IGNORED", "RX_OVERFLOW", "MALFORMED", "DYNAMICS_RANGE")
#: BRAKE_ECU_STATUS.DTC: the diagnostic trouble codes, one per reason the ECU can latch FAULT.
#: FOREIGN_SEQUENCE: a second counter sequence interleaved with ours on the request id;
#: FOREIGN_FLOOD: more request frames than one sender can send.
_DTCS = ("NONE", "FOREIGN_SEQUENCE", "FOREIGN_FLOOD")

# How COMMANDED_DECEL is allowed to fall towards a lower target.
_RELEASE_NORMAL = "normal"  # the request asked for less: decel_fall_rate_max_mps3
_RELEASE_FALLBACK = "fallback"  # the ECU dropped the request: fallback_ramp_down_mps3
_RELEASE_IMMEDIATE = "immediate"  # driver override: released at once


class Frame(NamedTuple):
    """One classic CAN frame as the core sees it (the node converts python-can messages).

    ``timestamp_s`` is the bus receive time when the interface provides one; only its
    differences are used (request rate check), so any single clock will do. None -> ``now_s``.
    """

    can_id: int
    data: bytes
    is_extended: bool = False
    is_remote: bool = False
    timestamp_s: float | None = None


def first_order_lag(x: float, u: float, dt_s: float, tau_s: float) -> float:
    """Exact response of ``tau * dx/dt = u - x`` after ``dt_s`` with ``u`` held constant."""
    if dt_s <= 0:
        return x
    return u + (x - u) * math.exp(-dt_s / tau_s)


def rate_limit(current: float, target: float, dt_s: float, rise_per_s: float,
               fall_per_s: float) -> float:
    """Move ``current`` towards ``target`` by at most ``rise_per_s``/``fall_per_s`` x ``dt_s``.

    ``fall_per_s = math.inf`` releases at once.
    """
    if dt_s <= 0 or target == current:
        return current
    if target > current:
        return min(target, current + rise_per_s * dt_s)
    if math.isinf(fall_per_s):
        return target
    return max(target, current - fall_per_s * dt_s)


class HydraulicModel:
    """Brake actuator: pure dead time followed by a first-order lag, saturated.

    The demand (deceleration in m/s^2 and pre-fill pressure in bar) is held constant between
    :meth:`update` calls (zero-order hold). Integration is exact piecewise over the instants at
    which delayed demand changes, so the response does not depend on the caller's step size.
    """

    def __init__(self, params: HydraulicParams | None = None) -> None:
        self.params = params or HydraulicParams()
        self.reset()

    def reset(self) -> None:
        # (time the demand was applied, decel demand, prefill demand); -inf = "before power-up"
        self._history: deque[tuple[float, float, float]] = deque([(-math.inf, 0.0, 0.0)])
        self._t_s: float | None = None
        self.decel_mps2 = 0.0
        self.prefill_bar = 0.0

    @property
    def pressure_bar(self) -> float:
        return self.params.pressure_bar_per_mps2 * self.decel_mps2 + self.prefill_bar

    def update(self, now_s: float, decel_demand_mps2: float, prefill_demand_bar: float = 0.0) -> None:
        """Advance the model to ``now_s``, then apply the new demand from ``now_s`` on."""
        p = self.params
        demand = min(max(float(decel_demand_mps2), 0.0), p.max_decel_mps2)
        prefill = max(float(prefill_demand_bar), 0.0)
        if self._t_s is None:
            self._t_s = now_s
        t = self._t_s
        now_s = max(now_s, t)
        hist = self._history
        while t < now_s:
            # the demand in force at (t - dead) is the last entry applied at or before it
            idx = 0
            while idx + 1 < len(hist) and hist[idx + 1][0] + p.dead_time_s <= t:
                idx += 1
            _, u_decel, u_prefill = hist[idx]
            t_end = now_s
            if idx + 1 < len(hist):
                t_end = min(t_end, hist[idx + 1][0] + p.dead_time_s)
            dt = t_end - t
            self.decel_mps2 = first_order_lag(self.decel_mps2, u_decel, dt, p.tau_s)
            self.prefill_bar = first_order_lag(self.prefill_bar, u_prefill, dt, p.tau_s)
            t = t_end
        self._t_s = now_s
        # forget entries superseded before (now - dead): hist[0] is the demand in force now
        while len(hist) > 1 and hist[1][0] + p.dead_time_s <= now_s:
            hist.popleft()
        # A released calliper reaches zero in finite time; the exponential never does. Once the
        # demand in force is zero, snap below half the DBC resolution of ACTUAL_DECEL (0.02) and
        # BRAKE_PRESSURE (0.5), so "released" reads as exactly 0 everywhere.
        _, u_decel, u_prefill = hist[0]
        if u_decel == 0.0 and self.decel_mps2 < _RELEASED_MPS2:
            self.decel_mps2 = 0.0
        if u_prefill == 0.0 and self.prefill_bar < _RELEASED_BAR:
            self.prefill_bar = 0.0
        last = hist[-1]
        if (last[1], last[2]) != (demand, prefill):
            hist.append((now_s, demand, prefill))


class _Request(NamedTuple):
    mode: str
    target_decel_mps2: float
    t_us: int
    counter: int  # its E2E COUNTER: BRAKE_ECU_STATUS.REQUEST_COUNTER_ECHO while it is in force


class _Dynamics(NamedTuple):
    speed_kmh: float
    brake_pedal_pct: float
    accel_pedal_pct: float
    t_us: int


def _us(seconds: float) -> int:
    return int(round(seconds * 1_000_000))


class BrakeEcu:
    """The brake ECU. Call :meth:`step` with the current time and whatever arrived on the bus.

    ``db``: the loaded DBC (default ``dbc.load_database()``); ``limits``: :class:`EcuLimits`;
    ``e2e``: the :class:`dbc.e2e.E2EConfig` tolerances of the request receiver (default
    ``E2EConfig()``); ``hydraulics``: :class:`HydraulicParams`. A DBC lacking a message or an
    enum value the ECU relies on raises :class:`dbc.ContractError` naming it.
    """

    def __init__(self, db=None, limits: EcuLimits | None = None, e2e: E2EConfig | None = None,
                 hydraulics: HydraulicParams | None = None) -> None:
        self.db = db if db is not None else load_database()
        self.limits = limits if limits is not None else EcuLimits()
        self.hydraulics_params = hydraulics if hydraulics is not None else HydraulicParams()
        if not isinstance(self.limits, EcuLimits):
            raise TypeError("limits must be an EcuLimits")
        try:
            self._req_msg = self.db.get_message_by_name("VCAS_BRAKE_REQUEST")
            self._dyn_msg = self.db.get_message_by_name("VEHICLE_DYNAMICS")
            self._status_msg = self.db.get_message_by_name("BRAKE_ECU_STATUS")
        except KeyError as exc:
            raise ContractError(f"DBC lacks message {exc}") from None
        self._check_choices(self._req_msg, "REQUEST_MODE", _MODES)
        self._check_choices(self._status_msg, "ECU_STATE", _STATES)
        self._check_choices(self._status_msg, "REJECT_REASON", _REJECTS)
        self._check_choices(self._status_msg, "DTC", _DTCS)
        self._mode_by_value = {int(v): str(n) for v, n in
                               self._req_msg.get_signal_by_name("REQUEST_MODE").choices.items()}
        self._req_id = self._req_msg.frame_id
        self._dyn_id = self._dyn_msg.frame_id
        self._target_sig = self._req_msg.get_signal_by_name("TARGET_DECEL")
        self._target_max = min(self.limits.target_decel_max_mps2,
                               self._target_sig.maximum if self._target_sig.maximum is not None
                               else math.inf)
        self._status_sigs = {s.name: s for s in self._status_msg.signals}
        if not self._status_msg.cycle_time:
            raise ContractError("BRAKE_ECU_STATUS has no GenMsgCycleTime")
        self.status_period_s = self._status_msg.cycle_time / 1000.0
        self._req_e2e = e2e if e2e is not None else E2EConfig()
        self._dyn_e2e = E2EConfig(timeout_s=self.limits.dynamics_timeout_s)
        L = self.limits
        self._status_period_us = _us(self.status_period_s)
        self._init_us = _us(L.init_duration_s)
        self._req_timeout_us = _us(L.request_timeout_s)
        self._dyn_timeout_us = _us(L.dynamics_timeout_s)
        self._hold_max_us = _us(L.standstill_hold_max_s)
        self._foreign_alive_us = _us(L.foreign_alive_s)
        # the sequence tracker counts the request's cycles as its E2E receiver does: the
        # configured cycle_s, else the DBC's GenMsgCycleTime (the receiver needs one of them)
        cycle_ms = self._req_msg.cycle_time
        self._req_cycle_s = (self._req_e2e.cycle_s if self._req_e2e.cycle_s is not None
                             else cycle_ms / 1000.0 if cycle_ms else None)
        if self._req_cycle_s is None:
            raise ContractError("VCAS_BRAKE_REQUEST has no GenMsgCycleTime (or give "
                                "E2EConfig.cycle_s)")
        self.reset()

    @staticmethod
    def _check_choices(msg, signal: str, names: Sequence[str]) -> None:
        choices = msg.get_signal_by_name(signal).choices or {}
        have = {str(n) for n in choices.values()}
        missing = [n for n in names if n not in have]
        if missing:
            raise ContractError(f"{msg.name}.{signal} lacks the value(s) {', '.join(missing)}")

    # -- power cycle ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Power cycle: back to INIT, every latch (FAULT included) and every history cleared."""
        L = self.limits
        self._req_rx = E2EReceiver(self._req_msg, self._req_e2e)
        self._dyn_rx = E2EReceiver(self._dyn_msg, self._dyn_e2e)
        self._hyd = HydraulicModel(self.hydraulics_params)
        self._state = "INIT"
        self._t0_us: int | None = None
        self._last_us = 0
        self._next_status_us = 0
        self._tx_counter = 0
        self._req: _Request | None = None
        self._dyn: _Dynamics | None = None
        self._frame_reject: str | None = None  # latest request frame failed a message check
        self._decision_reason = "NONE"
        self._decision_accepted = False
        self._hold_start_us: int | None = None
        self._interrupted_active_us: int | None = None  # an ACTIVE brake a timeout cut, when
        self._cmd_target_mps2 = 0.0
        self._release = _RELEASE_NORMAL
        self._prefill = False
        self._commanded_mps2 = 0.0
        self._now_us = 0
        self._rise_from_us = 0  # when the command target last rose (the rise limiter's origin)
        self._sequences = SequenceTracker(
            self._req_cycle_s, self._req_e2e.max_delta_counter, L.foreign_sequence_live_s,
            L.foreign_confirm_frames, L.foreign_alive_s, self._req_e2e.cycle_tolerance)
        self._qualified_seq: int | None = None  # the sequence of the last usable request
        self._foreign: dict | None = None  # the foreign-sender report (see .foreign)
        self._foreign_active_us: int | None = None  # last time foreign evidence was seen
        self._dtc = "NONE"
        self._rate_ts: dict[int, deque[float]] = {}  # per counter sequence: frame times
        self._counters = {name: 0 for name in _REJECTS[1:] + _EXTRA_COUNTERS}

    # -- read-only view ------------------------------------------------------------------------
    @property
    def state(self) -> str:
        """ECU_STATE as its DBC name."""
        return self._state

    @property
    def actual_decel_mps2(self) -> float:
        return self._hyd.decel_mps2

    @property
    def brake_pressure_bar(self) -> float:
        return self._hyd.pressure_bar

    @property
    def commanded_decel_mps2(self) -> float:
        return self._commanded_mps2

    @property
    def request_accepted(self) -> bool:
        return self._state != "FAULT" and self._frame_reject is None and self._decision_accepted

    @property
    def reject_reason(self) -> str:
        """REJECT_REASON as its DBC name: why the latest request frame is not being honoured."""
        if self._state == "FAULT":
            return "SECOND_SENDER"
        return self._frame_reject or self._decision_reason

    @property
    def request_counter_echo(self) -> int | None:
        """BRAKE_ECU_STATUS.REQUEST_COUNTER_ECHO: the E2E COUNTER of the request in force (the
        last one that passed every message check, at most ``request_timeout_s`` old), None
        (REQUEST_ECHO_VALID 0) without one: none since power-up, or it has timed out."""
        req = self._req
        if req is None or self._last_us - req.t_us > self._req_timeout_us:
            return None
        return req.counter

    @property
    def dtc(self) -> str:
        """BRAKE_ECU_STATUS.DTC: the latest diagnostic trouble code since power-up (NONE)."""
        return self._dtc

    @property
    def foreign_sender(self) -> bool:
        """FOREIGN_SENDER: foreign frames on the request id now (or FAULT latched for them)."""
        if self._state == "FAULT" and self._dtc != "NONE":
            return True
        active = self._foreign_active_us
        return active is not None and self._last_us - active <= self._foreign_alive_us

    @property
    def foreign(self) -> dict | None:
        """The foreign-sender report, None while there was none since power-up: ``dtc``,
        ``first_seen_s`` / ``last_seen_s`` (step time), ``frames`` (foreign request frames seen),
        ``sequence`` (the foreign counter sequence, numbered in order of appearance),
        ``counter`` and ``mode`` (its latest frame), ``action`` (latch or keep)."""
        return dict(self._foreign) if self._foreign is not None else None

    @property
    def counters(self) -> dict:
        """Request frames rejected per REJECT_REASON name, plus ACCEPTED, IGNORED, RX_OVERFLOW
        and MALFORMED. SECOND_SENDER and TIMEOUT count events; the others count frames."""
        return dict(self._counters)

    @property
    def e2e_counts(self) -> dict:
        """E2E receiver status counts per checked message."""
        return {self._req_msg.name: dict(self._req_rx.counts),
                self._dyn_msg.name: dict(self._dyn_rx.counts)}

    @property
    def armed(self) -> bool:
        """True while fresh, valid VEHICLE_DYNAMICS would let a braking request through."""
        return self._dynamics_at(self._last_us) is not None

    # -- the firmware task -----------------------------------------------------------------------
    def step(self, now_s: float, rx: Sequence[Frame] = ()) -> list[Frame]:
        """Process ``rx`` (received since the last step) at time ``now_s``; return frames to send.

        Never raises for anything in ``rx``. Time that goes backwards is held at the last value.
        """
        now_s = float(now_s)
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s!r}")
        now_us = _us(now_s)
        if self._t0_us is None:
            self._t0_us = self._last_us = self._next_status_us = now_us
        now_us = max(now_us, self._last_us)
        self._now_us = now_us
        t_s = now_us / 1_000_000
        frames = list(rx) if rx is not None else []
        depth = self.limits.rx_fifo_depth_frames
        if len(frames) > depth:
            self._counters["RX_OVERFLOW"] += len(frames) - depth
            frames = frames[-depth:]
        if self._state == "INIT" and now_us - self._t0_us >= self._init_us:
            self._state = "STANDBY"
        if self._state == "INIT":
            self._counters["IGNORED"] += len(frames)
        else:
            for frame in frames:
                self._on_frame(frame, t_s, now_us)
            self._req_rx.poll(t_s)
            self._dyn_rx.poll(t_s)
            self._evaluate(now_us, new_request=False)
        self._actuate(now_us)
        self._last_us = now_us
        return self._status_due(now_us)

    # -- receive path ----------------------------------------------------------------------------
    def _on_frame(self, frame, t_s: float, now_us: int) -> None:
        try:
            can_id = operator.index(frame.can_id)
            data = frame.data
            extended = bool(frame.is_extended)
            remote = bool(getattr(frame, "is_remote", False))
            ts = getattr(frame, "timestamp_s", None)
        except (AttributeError, TypeError, ValueError):
            self._counters["MALFORMED"] += 1
            return
        if not isinstance(data, (bytes, bytearray, memoryview)):
            self._counters["MALFORMED"] += 1
            return
        if extended or can_id not in (self._req_id, self._dyn_id):
            self._counters["IGNORED"] += 1
            return
        data = bytes(data)
        if can_id == self._dyn_id:
            self._on_dynamics(data, remote, t_s, now_us)
            return
        if not isinstance(ts, (int, float)) or isinstance(ts, bool) or not math.isfinite(ts) or ts <= 0:
            ts = t_s
        self._on_request(data, remote, float(ts), t_s, now_us)

    def _on_request(self, data: bytes, remote: bool, ts: float, t_s: float, now_us: int) -> None:
        if self._state == "FAULT":
            self._counters["FAULT_LATCHED"] += 1
            if (self._foreign is not None and not remote and len(data) == self._req_msg.length
                    and check_crc(self._req_msg, data)):
                seq = self._sequences.feed(counter_of(data), ts, self._mode_name(data))
                if seq.ident == self._foreign["sequence"]:  # keep counting the intruder's frames
                    self._report_foreign(self._dtc, seq, seq, now_us)
            return
        if remote or len(data) != self._req_msg.length:
            self._reject_frame("DLC")
            return
        if not check_crc(self._req_msg, data):
            self._req_rx.receive(data, t_s)  # the E2E receiver counts it as ERROR
            self._reject_frame("CRC")
            return
        values = self._req_msg.decode(data, decode_choices=False, scaling=True)
        mode = self._mode_name(data, values)
        seq = self._sequences.feed(counter_of(data), ts, mode)
        evidence = self._foreign_evidence(ts, seq)
        if evidence is not None:
            self._report_foreign(evidence[0], evidence[1], seq, now_us)
            if self.limits.foreign_sender_action == "latch":
                self._latch_fault(evidence[0])
                return
        if self._foreign_now(now_us) and seq.ident != self._qualified_seq:
            self._reject_frame("FOREIGN_SENDER")  # keep: only the qualified sequence counts
            return
        status = self._req_rx.receive(data, t_s)
        if not self._req_rx.usable:
            self._reject_frame("REQUALIFYING" if status in (E2EStatus.INITIAL, E2EStatus.SYNC)
                               else "COUNTER")
            return
        self._qualified_seq = seq.ident
        target = float(values["TARGET_DECEL"])
        if (mode not in _MODES or out_of_range(self._req_msg, data)
                or target > self._target_max + _EPS):
            self._reject_frame("RANGE")
            return
        prev = self._req
        if prev is None or now_us - prev.t_us > self._req_timeout_us:
            # the request in force had lapsed before this frame (a step after a gap sees both
            # at once): the brake it asks for rises from now, not from the lapsed request
            self._rise_from_us = now_us
        self._req = _Request(mode, target, now_us, counter_of(data))
        self._frame_reject = None
        self._evaluate(now_us, new_request=True)

    def _mode_name(self, data: bytes, values: dict | None = None) -> str:
        if values is None:
            values = self._req_msg.decode(data, decode_choices=False, scaling=True)
        raw = int(values["REQUEST_MODE"])
        return self._mode_by_value.get(raw, f"RAW_{raw}")

    def _reject_frame(self, reason: str) -> None:
        self._counters[reason] += 1
        self._frame_reject = reason

    def _on_dynamics(self, data: bytes, remote: bool, t_s: float, now_us: int) -> None:
        if remote or len(data) != self._dyn_msg.length:
            return
        self._dyn_rx.receive(data, t_s)
        if self._dyn_rx.state is E2EState.INVALID:
            self._dyn = None  # a corrupted stream disarms at once, not only after the timeout
            return
        if not self._dyn_rx.usable:
            return
        if out_of_range(self._dyn_msg, data):
            self._counters["DYNAMICS_RANGE"] += 1
            self._dyn = None  # implausible speed or pedal: not armed, no override guess
            return
        values = self._dyn_msg.decode(data, decode_choices=False, scaling=True)
        self._dyn = _Dynamics(float(values["EGO_SPEED"]), float(values["BRAKE_PEDAL"]),
                              float(values["ACCEL_PEDAL"]), now_us)

    def _dynamics_at(self, now_us: int) -> _Dynamics | None:
        dyn = self._dyn
        if dyn is None or now_us - dyn.t_us > self._dyn_timeout_us:
            return None
        return dyn

    def _foreign_evidence(self, ts: float, seq):
        """(DTC, the foreign sequence) a foreign sender on the request id earns with this frame
        (whose sequence is ``seq``), or None.

        FOREIGN_SEQUENCE: two confirmed counter sequences sending side by side; FOREIGN_FLOOD:
        more CRC-valid frames of one sequence within request_rate_window_s than one sender
        sends (a node in lock-step with our counter merges into our sequence). Loss can
        cause neither: it removes frames, and the counter of the one sequence then advances
        by no more than the time that passed allows.
        """
        L = self.limits
        live = {q.ident for q in self._sequences.sequences}
        for ident in [i for i in self._rate_ts if i not in live]:
            del self._rate_ts[ident]  # the sequence was forgotten
        rate = self._rate_ts.setdefault(seq.ident, deque())
        if rate and ts < rate[-1]:
            rate.clear()  # the timestamp clock jumped back: start a new window, never guess
        rate.append(ts)
        while rate and ts - rate[0] >= L.request_rate_window_s:
            rate.popleft()
        pair = self._sequences.interleaved(ts)
        if pair is not None:
            older, newer = pair
            # the intruder is the one that is not the qualified sequence (else the newer one)
            return "FOREIGN_SEQUENCE", older if newer.ident == self._qualified_seq else newer
        if len(rate) > L.request_rate_max_frames:
            return "FOREIGN_FLOOD", seq  # one stream too fast: it cannot be told apart
        return None

    def _foreign_now(self, now_us: int) -> bool:
        active = self._foreign_active_us
        return active is not None and now_us - active <= self._foreign_alive_us

    def _report_foreign(self, dtc: str, intruder, seq, now_us: int) -> None:
        """Record foreign evidence at once: which sequence, how many frames, since when.

        ``intruder``: the sequence judged foreign; ``seq``: the sequence of this frame."""
        t_s = now_us / 1_000_000
        self._dtc = dtc
        self._foreign_active_us = now_us
        rep = self._foreign
        if rep is None or rep["sequence"] != intruder.ident:
            frames = intruder.frames  # the foreign frames seen before it was confirmed
            if rep is not None:
                frames += rep["frames"]
            rep = self._foreign = {
                "dtc": dtc, "first_seen_s": t_s if rep is None else rep["first_seen_s"],
                "last_seen_s": t_s, "frames": frames, "sequence": intruder.ident,
                "counter": intruder.last_counter, "mode": intruder.last_mode,
                "action": self.limits.foreign_sender_action}
        elif seq.ident == intruder.ident:
            rep["frames"] += 1
            rep["counter"], rep["mode"] = seq.last_counter, seq.last_mode
        rep["dtc"] = dtc
        rep["last_seen_s"] = t_s

    def _latch_fault(self, dtc: str) -> None:
        self._state = "FAULT"
        self._dtc = dtc
        self._counters["SECOND_SENDER"] += 1
        self._hold_start_us = None
        self._interrupted_active_us = None
        self._command(0.0, _RELEASE_FALLBACK)

    # -- decision --------------------------------------------------------------------------------
    def _decide(self, accepted: bool, reason: str, new_request: bool) -> None:
        self._decision_accepted = accepted
        self._decision_reason = reason
        if new_request:
            self._counters["ACCEPTED" if accepted else reason] += 1

    def _command(self, target_mps2: float, release: str, prefill: bool = False) -> None:
        if target_mps2 > self._cmd_target_mps2:
            self._rise_from_us = self._now_us  # the rise limiter counts from here
        self._cmd_target_mps2 = target_mps2
        self._release = release
        self._prefill = prefill

    def _evaluate(self, now_us: int, new_request: bool) -> None:
        L = self.limits
        if self._state == "FAULT":
            self._command(0.0, _RELEASE_FALLBACK)
            return
        req = self._req
        if req is None or now_us - req.t_us > self._req_timeout_us:
            self._hold_start_us = None
            if self._state == "OVERRIDE":
                # braking is already released; OVERRIDE is left only via a NONE request
                self._decide(False, "DRIVER_OVERRIDE", False)
                self._command(0.0, _RELEASE_IMMEDIATE)
                return
            if req is not None and self._state != "TIMEOUT":
                if self._state == "ACTIVE":
                    self._interrupted_active_us = now_us
                self._state = "TIMEOUT"
                self._counters["TIMEOUT"] += 1
                self._frame_reject = None  # report the timeout until another frame says more
            self._decide(False, "TIMEOUT" if self._state == "TIMEOUT" else "NONE", False)
            self._command(0.0, _RELEASE_FALLBACK)
            return
        dyn = self._dynamics_at(now_us)
        mode, target = req.mode, req.target_decel_mps2
        if self._state == "OVERRIDE":
            if mode == "NONE" and dyn is not None and self._driver_released(dyn):
                self._state = "STANDBY"
                self._decide(True, "NONE", new_request)
            elif mode in _BRAKING_MODES:
                self._decide(False, "DRIVER_OVERRIDE", new_request)
            else:
                self._decide(True, "NONE", new_request)
            self._command(0.0, _RELEASE_IMMEDIATE)
            return
        if mode not in _BRAKING_MODES:  # NONE, WARN: no deceleration asked for
            self._to_standby()
            self._decide(True, "NONE", new_request)
            self._command(0.0, _RELEASE_NORMAL)
            return
        if dyn is None:
            self._to_standby()
            self._decide(False, "NOT_ARMED", new_request)
            self._command(0.0, _RELEASE_FALLBACK)
            return
        if self._driver_overrides(dyn, mode, target):
            self._state = "OVERRIDE"
            self._hold_start_us = None
            self._interrupted_active_us = None  # the driver took over: nothing to resume
            self._decide(False, "DRIVER_OVERRIDE", new_request)
            self._command(0.0, _RELEASE_IMMEDIATE)
            return
        decel = target if mode in _DECEL_MODES else 0.0
        if dyn.speed_kmh <= L.arm_speed_min_kmh + _EPS:
            cut = self._interrupted_active_us
            if (self._state == "TIMEOUT" and cut is not None
                    and now_us - cut <= self._hold_max_us):
                self._state = "ACTIVE"  # the same brake, resumed after a gap in the requests
            if self._state == "ACTIVE":
                if self._hold_start_us is None:
                    self._hold_start_us = now_us
                if now_us - self._hold_start_us <= self._hold_max_us:
                    self._decide(True, "NONE", new_request)
                    self._command(decel, _RELEASE_NORMAL, prefill=mode == "PREFILL")
                    return
            self._to_standby()
            self._decide(False, "STANDSTILL", new_request)
            self._command(0.0, _RELEASE_FALLBACK)
            return
        self._hold_start_us = None
        self._interrupted_active_us = None
        self._state = "ACTIVE"
        self._decide(True, "NONE", new_request)
        self._command(decel, _RELEASE_NORMAL, prefill=mode == "PREFILL")

    def _to_standby(self) -> None:
        if self._state in ("ACTIVE", "TIMEOUT"):
            self._state = "STANDBY"
        self._hold_start_us = None
        self._interrupted_active_us = None

    def _driver_overrides(self, dyn: _Dynamics, mode: str, target_mps2: float) -> bool:
        L = self.limits
        requested = target_mps2 if mode in _DECEL_MODES else 0.0
        driver_mps2 = dyn.brake_pedal_pct * L.brake_pedal_decel_per_pct_mps2
        brake = (dyn.brake_pedal_pct > L.brake_pedal_override_min_pct + _EPS
                 and driver_mps2 > requested + _EPS)
        kickdown = dyn.accel_pedal_pct > L.accel_pedal_kickdown_pct + _EPS
        return brake or kickdown

    def _driver_released(self, dyn: _Dynamics) -> bool:
        limit = self.limits.pedal_released_max_pct + _EPS
        return dyn.brake_pedal_pct <= limit and dyn.accel_pedal_pct <= limit

    # -- actuator --------------------------------------------------------------------------------
    def _actuate(self, now_us: int) -> None:
        L = self.limits
        dt_s = (now_us - self._last_us) / 1_000_000
        # A target that rose during this step was received at most one task period ago: the
        # rise over a late step after a gap is bounded by that, never by the whole gap.
        rise_dt_s = min(dt_s, (now_us - self._rise_from_us + self._status_period_us) / 1_000_000)
        fall = {_RELEASE_NORMAL: L.decel_fall_rate_max_mps3,
                _RELEASE_FALLBACK: L.fallback_ramp_down_mps3,
                _RELEASE_IMMEDIATE: math.inf}[self._release]
        target = min(self._cmd_target_mps2, self.hydraulics_params.max_decel_mps2)
        self._commanded_mps2 = rate_limit(
            self._commanded_mps2, target, rise_dt_s if target > self._commanded_mps2 else dt_s,
            L.decel_rise_rate_max_mps3, fall)
        prefill = self.hydraulics_params.prefill_pressure_bar if self._prefill else 0.0
        self._hyd.update(now_us / 1_000_000, self._commanded_mps2, prefill)

    # -- transmit path ---------------------------------------------------------------------------
    def _status_due(self, now_us: int) -> list[Frame]:
        if now_us < self._next_status_us:
            return []
        period = self._status_period_us
        self._next_status_us += period
        if self._next_status_us <= now_us:  # a late step: skip the slots it missed
            self._next_status_us += ((now_us - self._next_status_us) // period + 1) * period
        return [self._status_frame()]

    def _status_frame(self) -> Frame:
        values = {
            "CRC": 0,
            "COUNTER": 0,
            "ECU_STATE": self._state,
            "ACTUAL_DECEL": self._hyd.decel_mps2,
            "BRAKE_PRESSURE": self._hyd.pressure_bar,
            "REQUEST_ACCEPTED": 1 if self.request_accepted else 0,
            "REJECT_REASON": self.reject_reason,
            "COMMANDED_DECEL": self._commanded_mps2,
            "DTC": self._dtc,
            "FOREIGN_SENDER": 1 if self.foreign_sender else 0,
        }
        echo = self.request_counter_echo  # the gateway's round-trip monitor reads it
        values["REQUEST_COUNTER_ECHO"] = 0 if echo is None else echo
        values["REQUEST_ECHO_VALID"] = "NONE" if echo is None else "VALID"
        for name, value in values.items():
            sig = self._status_sigs[name]
            if isinstance(value, float):  # never let a physical value overflow its bits
                lo = sig.minimum if sig.minimum is not None else value
                hi = sig.maximum if sig.maximum is not None else value
                values[name] = min(max(value, lo), hi)
        payload = self._status_msg.encode(values, strict=False)
        data = protect(self._status_msg, payload, self._tx_counter)
        self._tx_counter = (self._tx_counter + 1) % 16
        return Frame(self._status_msg.frame_id, data, bool(self._status_msg.is_extended_frame))
