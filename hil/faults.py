"""Fault injection for the HIL bench: ``--fault NAME[:ARG][@WHEN]``.

Where this sits: between the real gateway code and the bus, and between the sensor and
perception. Bus-level faults live in :class:`TapBus`, a ``can.BusABC`` proxy the gateway's
``BrakeRequester`` is given instead of the bus, so the requester code runs unchanged and the
fault is applied to what it sends. Every node's bus is wrapped in a :class:`TapBus` (most with no
fault) so the bench knows exactly how many frames each sender put on the bus, and the test can
compare that with what the recorder saw.

Faults (``WHEN`` = ``@SECONDS`` or ``@brake``, the moment the gateway first sends a PARTIAL/FULL
request; defaults below):

    drop:PCT%            drop that share of VCAS_BRAKE_REQUEST frames (seeded)      @0
    drop-burst:DUR       drop every request frame for DUR (e.g. 200ms)             @brake
    delay:DUR            hold every frame the gateway sends (requests and heartbeat) @0
                         DUR before it reaches the bus: its whole transmit path is late
    corrupt-crc:PCT%     flip bits of the CRC byte in that share of request frames   @0
    stuck-counter        request COUNTER frozen (CRC recomputed, so only E2E sees it) @brake
    skip-counter         request COUNTER advances by 3 per frame (CRC recomputed)    @brake
    second-sender        another node sends NONE requests on the request id, 100 Hz  @0.5
    ecu-silent:AT_S      the brake ECU stops transmitting at AT_S (virtual: EcuNode.mute;
                         socketcan: the `vcas ecu` process is SIGSTOPped)
    camera-freeze:AT_S   from AT_S every camera delivers its last image again (frozen driver)
    detector-dropout:AT_S:DURATION_S   the detector returns nothing in [AT_S, AT_S+DURATION_S)

Attacks on the bus (:mod:`hil.attackers`, one attacker node per run; with ``--bench secoc=true``
every frame it sends must be rejected by the ECU):

    forge-brake[:EVERY]      forged FULL request (valid CRC, counter + 1) after every EVERY-th
                             genuine request (default 3)                                 @1
    forge-release            forged NONE request after every genuine PARTIAL/FULL request @brake
    forge-kickdown[:EVERY]   forged VEHICLE_DYNAMICS kick-down after every EVERY-th (3)   @2
    replay                   genuine requests recorded before WHEN, sent again           @brake
    flood[:RATE_HZ]          NONE requests on the request id at RATE_HZ (default 1000)    @0.5

Durations take ``ms`` or ``s`` (bare numbers are seconds); shares take an optional ``%``. An
empty ``@`` is an error, and so is a time at or after the scenario's ``duration_s``
(:meth:`FaultPlan.check_schedule`, called by the runner before anything runs); a fault whose time
the run never reached (an AEB run decided early, ``@brake`` without a brake request) is listed in
the report's ``faults_not_fired``.

Why ``delay`` holds the heartbeat too: a slow transmit path delays everything that node sends,
and at the end of a run the gateway's two streams then stop together, ``DUR`` after its shutdown,
while the ECU and the vehicle keep their cycles until the recording stops (no stream of the trace
ends early; only the start of the gateway's streams is late by ``DUR``, as the fault says).
"""
from __future__ import annotations

import difflib
import math
import re
from collections import Counter, deque
from dataclasses import dataclass

import can
import numpy as np

from actuation.command import RequestMode
from dbc.e2e import protect
from hil.attackers import ATTACKS
from vcas.errors import UserError

__all__ = [
    "FAULTS",
    "BusFault",
    "Fault",
    "FaultError",
    "FaultPlan",
    "RogueSender",
    "TapBus",
    "parse_fault",
    "parse_faults",
]


class FaultError(UserError):
    """A ``--fault`` that does not parse."""


#: name -> (argument syntax, default WHEN, one line of what it does). Documented in README "Closed-loop HIL bench".
FAULTS: dict[str, tuple[str, str, str]] = {
    "drop": ("PCT%", "0", "drop that share of VCAS_BRAKE_REQUEST frames"),
    "drop-burst": ("DURATION", "brake", "drop every request frame for DURATION"),
    "delay": ("DURATION", "0", "delay every gateway frame (requests, heartbeat) by DURATION"),
    "corrupt-crc": ("PCT%", "0", "corrupt the CRC of that share of request frames"),
    "stuck-counter": ("", "brake", "freeze the request COUNTER (valid CRC)"),
    "skip-counter": ("", "brake", "advance the request COUNTER by 3 per frame (valid CRC)"),
    "second-sender": ("", "0.5", "a second node transmits NONE requests on the request id"),
    "ecu-silent": ("AT_S", "", "the brake ECU stops transmitting at AT_S"),
    "camera-freeze": ("AT_S", "", "every camera repeats its last image from AT_S"),
    "detector-dropout": ("AT_S:DURATION_S", "", "no detections in [AT_S, AT_S+DURATION_S)"),
    **ATTACKS,  # hil.attackers: forge-brake, forge-release, forge-kickdown, replay, flood
}

_BUS_FAULTS = ("drop", "drop-burst", "delay", "corrupt-crc", "stuck-counter", "skip-counter")


@dataclass(frozen=True, slots=True)
class Fault:
    """One parsed ``--fault``. ``start`` is seconds, or None for "at the first brake request"."""

    name: str
    spec: str
    share: float = 0.0  # 0..1 for drop / corrupt-crc
    duration_s: float = 0.0  # drop-burst, delay, detector-dropout
    at_s: float | None = 0.0  # when it starts; None = at the first PARTIAL/FULL request
    every: int = 0  # forge-brake / forge-kickdown: after every EVERY-th genuine frame (0: default)
    rate_hz: float = 0.0  # flood (0: default)

    @property
    def is_bus_fault(self) -> bool:
        return self.name in _BUS_FAULTS

    @property
    def is_attack(self) -> bool:
        return self.name in ATTACKS


def _duration(text: str, spec: str, what: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(ms|s)?\s*", text)
    if not m:
        raise FaultError(f"--fault {spec}: {what} must be a duration like 200ms or 0.2s, got '{text}'")
    value = float(m.group(1))
    return value / 1000.0 if m.group(2) == "ms" else value


def _share(text: str, spec: str) -> float:
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*%?\s*", text)
    if not m or not 0.0 <= float(m.group(1)) <= 100.0:
        raise FaultError(f"--fault {spec}: expected a share 0..100%, got '{text}'")
    return float(m.group(1)) / 100.0


def _seconds(text: str, spec: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultError(f"--fault {spec}: {what} must be seconds, got '{text}'") from None
    if not math.isfinite(value) or value < 0:
        raise FaultError(f"--fault {spec}: {what} must be >= 0 seconds, got '{text}'")
    return value


def parse_fault(spec: str) -> Fault:
    """``"drop-burst:200ms@1.5"`` -> Fault. Raises :class:`FaultError` (one line) on bad input."""
    text = spec.strip()
    body, at_sign, when = text.partition("@")
    name, colon, arg = body.partition(":")
    name = name.strip().lower()
    if name not in FAULTS:
        close = difflib.get_close_matches(name, list(FAULTS), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise FaultError(f"--fault {spec}: unknown fault '{name}'{hint}; known: "
                         + ", ".join(f"{k}{':' + v[0] if v[0] else ''}" for k, v in FAULTS.items()))
    syntax, default_when, _ = FAULTS[name]
    optional = syntax.startswith("[")
    if not syntax and arg:
        raise FaultError(f"--fault {spec}: {name} takes no argument")
    if optional and colon and not arg.strip():
        raise FaultError(f"--fault {spec}: empty argument; give {name}:{syntax[1:-1]} or "
                         f"leave the : out")
    if syntax and not optional and not arg:
        raise FaultError(f"--fault {spec}: {name} needs an argument: {name}:{syntax}")
    if at_sign and not default_when:
        raise FaultError(f"--fault {spec}: {name} takes no @WHEN (its argument says when)")
    if at_sign and not when.strip():
        raise FaultError(f"--fault {spec}: empty @WHEN; give @SECONDS or @brake, or leave the @ "
                         f"out for the default @{default_when}")
    when = when.strip() or default_when
    at_s: float | None = 0.0
    if when:
        at_s = None if when == "brake" else _seconds(when, spec, "@WHEN")
    share = duration = rate = 0.0
    every = 0
    if name in ("forge-brake", "forge-kickdown") and arg:
        if not re.fullmatch(r"\s*[0-9]+\s*", arg) or not 1 <= int(arg) <= 1000:
            raise FaultError(f"--fault {spec}: EVERY must be a whole number 1..1000, got '{arg}'")
        every = int(arg)
    elif name == "flood" and arg:
        try:
            rate = float(arg)
        except ValueError:
            rate = math.nan
        if not 1.0 <= rate <= 100_000.0:
            raise FaultError(f"--fault {spec}: RATE_HZ must lie in 1..100000, got '{arg}'")
    elif name in ("drop", "corrupt-crc"):
        share = _share(arg, spec)
    elif name in ("drop-burst", "delay"):
        duration = _duration(arg, spec, "DURATION")
        limit = 1.0 if name == "delay" else 60.0
        if not 0 < duration <= limit:
            raise FaultError(f"--fault {spec}: DURATION must lie in (0, {limit:g}] s")
    elif name in ("ecu-silent", "camera-freeze"):
        at_s = _seconds(arg, spec, "AT_S")
    elif name == "detector-dropout":
        start, sep, dur = arg.partition(":")
        if not sep:
            raise FaultError(f"--fault {spec}: expected detector-dropout:AT_S:DURATION_S")
        at_s = _seconds(start, spec, "AT_S")
        duration = _seconds(dur, spec, "DURATION_S")
        if duration <= 0:
            raise FaultError(f"--fault {spec}: DURATION_S must be > 0")
    return Fault(name, text, share, duration, at_s, every, rate)


@dataclass(frozen=True, slots=True)
class FaultPlan:
    """All faults of one run, split by where they act."""

    faults: tuple[Fault, ...] = ()

    def by_name(self, name: str) -> Fault | None:
        for f in self.faults:
            if f.name == name:
                return f
        return None

    @property
    def bus_faults(self) -> tuple[Fault, ...]:
        return tuple(f for f in self.faults if f.is_bus_fault)

    @property
    def attack(self) -> Fault | None:
        """The run's attack (:mod:`hil.attackers`), if any (one per run)."""
        for f in self.faults:
            if f.is_attack:
                return f
        return None

    @property
    def specs(self) -> list[str]:
        return [f.spec for f in self.faults]

    def check_schedule(self, duration_s: float, scenario: str = "the scenario") -> None:
        """Refuse (one line, :class:`FaultError`) a fault timed at or after ``duration_s``: it
        would never fire while the scenario runs. ``@brake`` faults cannot be checked up front."""
        for f in self.faults:
            if f.at_s is not None and f.at_s >= duration_s - 1e-9:
                raise FaultError(
                    f"--fault {f.spec}: starts at {f.at_s:g} s, at or after the end of "
                    f"{scenario} (duration_s {duration_s:g} s): it would never fire; give a time "
                    f"below {duration_s:g} s or --set duration_s=...")

    def not_fired(self, t_end_s: float, armed: dict[str, float | None]) -> list[str]:
        """Specs of the faults that never acted in a run that ended at ``t_end_s``: a start time
        the run did not reach, or ``@brake`` without a brake request (``armed``: name -> start
        time of the bus faults and the attack, None when never armed)."""
        out = []
        for f in self.faults:
            start = armed.get(f.name, f.at_s) if f.is_bus_fault or f.is_attack else f.at_s
            if start is None or start > t_end_s + 1e-9:
                out.append(f.spec)
        return out

    def detector_dropout(self, t_s: float) -> bool:
        return any(f.name == "detector-dropout" and f.at_s <= t_s < f.at_s + f.duration_s
                   for f in self.faults)


def parse_faults(specs) -> FaultPlan:
    faults = tuple(parse_fault(s) for s in (specs or ()))
    names = [f.name for f in faults]
    dup = [n for n, c in Counter(names).items() if c > 1]
    if dup:
        raise FaultError(f"--fault {dup[0]} given twice")
    attacks = [f.spec for f in faults if f.is_attack]
    if len(attacks) > 1:
        raise FaultError(f"--fault {attacks[1]}: one attack per run (already {attacks[0]})")
    return FaultPlan(faults)


# -- the bus proxy ----------------------------------------------------------------------------
@dataclass(slots=True)
class BusFault:
    """Runtime state of one bus-level fault inside a :class:`TapBus`."""

    fault: Fault
    start_s: float | None  # None until armed (``@brake``)
    applied: int = 0  # frames this fault dropped/delayed/modified
    _counter: int | None = None

    def active(self, now_s: float) -> bool:
        if self.start_s is None or now_s + 1e-9 < self.start_s:
            return False
        if self.fault.name == "drop-burst":
            return now_s < self.start_s + self.fault.duration_s - 1e-9
        return True


class TapBus(can.BusABC):
    """A ``can.BusABC`` proxy in front of ``inner``: counts every frame it puts on the bus (per
    arbitration id) and applies bus-level faults to ``VCAS_BRAKE_REQUEST`` frames (``delay`` to
    every frame it sends, in order).

    It owns ``inner`` (``shutdown`` shuts it down). ``clock()`` gives the simulated time;
    :meth:`pump` releases delayed frames and must be called every step when a delay is active.
    """

    def __init__(self, inner: can.BusABC, name: str, *, clock=None, db=None,
                 faults: tuple[Fault, ...] = (), seed: int = 0) -> None:
        self.inner = inner
        self.name = name
        self.channel_info = f"tap:{name}:{getattr(inner, 'channel_info', inner)}"
        self._clock = clock or (lambda: 0.0)
        self.sent: Counter = Counter()  # arbitration id -> frames put on the bus
        self.offered: Counter = Counter()  # arbitration id -> frames the node asked to send
        self.faults = [BusFault(f, f.at_s) for f in faults]
        self._request = db.get_message_by_name("VCAS_BRAKE_REQUEST") if db is not None else None
        self._request_id = self._request.frame_id if self._request is not None else None
        self._rng = np.random.default_rng(seed)
        self._held: deque = deque()  # (release_s, msg) for delay
        self.corrupted: list[bytes] = []  # payloads put on the bus with a corrupted CRC
        self.first_brake_s: float | None = None
        self.on_hold = None  # callback(release_s) when a frame is held (the delay line's wake-up)
        super().__init__(channel=self.channel_info)

    # -- transmit ----------------------------------------------------------------------------
    def _mode(self, data: bytes) -> int:
        return int(self._request.decode(data, decode_choices=False)["REQUEST_MODE"])

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now = self._clock()
        self.offered[msg.arbitration_id] += 1
        if not self.faults:
            self._put(msg, timeout)
            return
        if msg.arbitration_id != self._request_id or msg.is_extended_id:
            # only ``delay`` acts on the node's other frames (its transmit path is late)
            delay = 0.0
            for bf in self.faults:
                if bf.fault.name == "delay" and bf.active(now):
                    delay = bf.fault.duration_s
                    bf.applied += 1
            if delay > 0 or self._held:
                # nothing overtakes a held frame: the transmit queue stays in order
                self._hold(now + delay, msg)
                return
            self._put(msg, timeout)
            return
        data = bytearray(msg.data)
        if self.first_brake_s is None and self._mode(bytes(data)) >= RequestMode.PARTIAL:
            self.first_brake_s = now
            for bf in self.faults:
                if bf.start_s is None:
                    bf.start_s = now
        delay = 0.0
        corrupted = False
        for bf in self.faults:
            if not bf.active(now):
                continue
            name = bf.fault.name
            if name == "drop" and self._rng.random() < bf.fault.share:
                bf.applied += 1
                return
            if name == "drop-burst":
                bf.applied += 1
                return
            if name == "delay":
                delay = bf.fault.duration_s
                bf.applied += 1
            elif name == "corrupt-crc" and self._rng.random() < bf.fault.share:
                data[0] ^= int(self._rng.integers(1, 256))  # any change of byte 0 breaks the CRC
                bf.applied += 1
                corrupted = True
            elif name in ("stuck-counter", "skip-counter"):
                if bf._counter is None:
                    bf._counter = data[1] & 0x0F
                elif name == "skip-counter":
                    bf._counter = (bf._counter + 3) % 16
                data[:] = protect(self._request, bytes(data), bf._counter)
                bf.applied += 1
        out = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                          data=bytes(data), timestamp=msg.timestamp)
        if corrupted:
            self.corrupted.append(bytes(data))
        if delay > 0 or self._held:
            self._hold(now + delay, out)
            return
        self._put(out, timeout)

    def _hold(self, release_s: float, msg: can.Message) -> None:
        self._held.append((release_s, msg))
        if self.on_hold is not None:
            self.on_hold(release_s)

    def _put(self, msg: can.Message, timeout: float | None) -> None:
        self.inner.send(msg, timeout)
        self.sent[msg.arbitration_id] += 1

    def pump(self, now_s: float) -> int:
        """Put delayed frames whose time has come on the bus; returns how many."""
        n = 0
        while self._held and self._held[0][0] <= now_s + 1e-9:
            msg = self._held.popleft()[1]
            msg.timestamp = now_s  # it is on the bus now, not when the node handed it over
            self._put(msg, None)
            n += 1
        return n

    @property
    def held(self) -> int:
        return len(self._held)

    @property
    def next_release_s(self) -> float | None:
        """When the first frame held now is due (None: nothing held)."""
        return self._held[0][0] if self._held else None

    @property
    def release_end_s(self) -> float | None:
        """When the last frame held now will be on the bus (None: nothing held)."""
        return max(t for t, _ in self._held) if self._held else None

    def armed(self) -> dict[str, float | None]:
        """Bus fault name -> when it started acting (None: never armed, ``@brake`` unseen)."""
        return {bf.fault.name: bf.start_s for bf in self.faults}

    # -- receive -----------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> can.Message | None:
        # the nodes drain with recv(0) many times a step: skip BusABC's second filter pass
        # when this proxy has no filters of its own (the inner bus applies its own)
        if self._filters is None:
            return self.inner.recv(timeout)
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None):
        return self.inner.recv(timeout), True

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()

    @property
    def total_sent(self) -> int:
        return sum(self.sent.values())

    def fault_counts(self) -> dict[str, int]:
        return {bf.fault.name: bf.applied for bf in self.faults}


class RogueSender:
    """The ``second-sender`` fault: another node transmitting on the request id.

    It sends well-formed VCAS_BRAKE_REQUEST frames (REQUEST_MODE NONE, valid CRC, its own counter
    sequence starting at 8) every 10 ms from ``start_s``, offset by half a cycle from the
    gateway, through its own bus object (wrapped in a :class:`TapBus` so its frames are counted).
    """

    def __init__(self, bus: TapBus, db, start_s: float, period_s: float = 0.01) -> None:
        self.bus = bus
        self._msg = db.get_message_by_name("VCAS_BRAKE_REQUEST")
        self._payload = self._msg.encode({
            "CRC": 0, "COUNTER": 0, "REQUEST_MODE": "NONE", "TARGET_DECEL": 0.0,
            "CONFIDENCE": 0.0, "PWM_DUTY": 0.0, "TTC": "NONE", "REASON": "NONE"}, strict=False)
        self.period_s = period_s
        self._next_s = start_s + period_s / 2
        self._counter = 8

    @property
    def next_s(self) -> float:
        """When the next frame is due."""
        return self._next_s

    def tick(self, now_s: float) -> bool:
        """Send the frame that is due; True when one was sent."""
        if now_s + 1e-9 < self._next_s:
            return False
        data = protect(self._msg, self._payload, self._counter)
        self._counter = (self._counter + 1) % 16
        self.bus.send(can.Message(arbitration_id=self._msg.frame_id, is_extended_id=False,
                                  data=data, timestamp=now_s))
        self._next_s += self.period_s
        if self._next_s <= now_s:
            self._next_s = now_s + self.period_s
        return True
