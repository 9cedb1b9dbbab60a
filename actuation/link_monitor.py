"""Transport round-trip monitor: how long a brake request takes to come back in the ECU's echo.

Why: E2E Profile 2 carries no time. A request path that delivers every frame in order but 50 ms
late passes every E2E check on the ECU, and 50 ms is inside the supervisor's plausibility time,
so nothing else notices it. Production gateways close that gap with an alive-counter echo: the
brake ECU reports in every ``BRAKE_ECU_STATUS`` the E2E COUNTER of the request in force
(``REQUEST_COUNTER_ECHO``, ``REQUEST_ECHO_VALID``), and the requester, which knows when it sent
each counter, times the round trip.

Measurement, per usable (E2E, and with SecOC verified) status frame whose echo changed::

    round trip = arrival of the status frame - send time of the echoed counter

The echoed counter is matched to the *latest* send of that counter at or before the arrival.
Nominal round trip: the wait for the ECU's next 10 ms task (0..1 ECU cycle) plus twice the bus
time, 0..~11 ms; the threshold ``round_trip_max_s`` (``[can]``, default 0.03 s = three ECU
cycles: one nominal cycle plus two of scheduling jitter) must be exceeded by
:data:`CONFIRM_SAMPLES` consecutive measurements before the monitor reports the link late.

Ambiguity (the 4-bit counter wraps): the match is unambiguous while the requester sent fewer than
16 requests after the echoed one before the status arrived, i.e. for round trips below
16 x 10 ms = 160 ms (one cycle less per extra frame of a REQUEST_MODE change in that time). A
longer round trip reads short by a multiple of 16 request periods, never long, so the wrap cannot
raise a false alarm; a steady delay of 160..190 ms reads below the default threshold (when it
starts on a running request stream its onset is still seen: frames stop arriving and the ECU
reports TIMEOUT after 30 ms).

Other samples:

* echo NONE (``REQUEST_ECHO_VALID`` 0: the ECU has no request in force, e.g. just after power-up
  or after its request timeout): no measurement (ECU TIMEOUT and ECU lost cover a link that
  delivers nothing);
* the same echo again (no new request accepted since the last status): no measurement;
* an echo of a counter not sent since the previously echoed request (it goes back, or names a
  counter never sent: a frame this node did not send was accepted, or the link reordered frames):
  a late sample ("stale echo").

Reaction (the supervisor): while :attr:`RoundTripMonitor.late`, the CAN path is degraded
(heartbeat CAN_DEGRADED, FAULT_CODE LINK_LATENCY, system DEGRADED), so the PWM backup arms;
logged at onset (with the measured round trip) and at recovery. Recovery: :data:`RECOVER_SAMPLES`
consecutive measurements at or below the threshold (10 status frames, 100 ms). Nothing latches.

Pure except for the lock (the cyclic send thread records sends while the receive thread feeds
echoes) and the log lines; times come from the caller's clock.
"""
from __future__ import annotations

import logging
import threading
from collections import deque

__all__ = ["CONFIRM_SAMPLES", "RECOVER_SAMPLES", "RoundTripMonitor"]

log = logging.getLogger(__name__)

#: consecutive late samples before the link is reported late (3 status frames, 30 ms)
CONFIRM_SAMPLES = 3
#: consecutive good samples before a late link counts as recovered (10 status frames, 100 ms)
RECOVER_SAMPLES = 10
#: sends remembered: more than one counter period, so the previous echo's request is still there
_LOG_LENGTH = 64
_COUNTER_MODULO = 16
_EPS_S = 1e-9


class RoundTripMonitor:
    """``sent(counter, t_s)`` for every request frame, ``echo(counter_or_None, t_s)`` for every
    usable status frame; :attr:`late` is the debounced verdict. ``max_s``: the threshold."""

    def __init__(self, max_s: float = 0.03, *, confirm: int = CONFIRM_SAMPLES,
                 recover: int = RECOVER_SAMPLES) -> None:
        if not max_s > 0:
            raise ValueError(f"round-trip threshold must be > 0 s, got {max_s!r}")
        if confirm < 1 or recover < 1:
            raise ValueError("confirm and recover must be at least 1")
        self.max_s = float(max_s)
        self.confirm = int(confirm)
        self.recover = int(recover)
        self._lock = threading.Lock()
        self._sends: deque[tuple[int, int, float]] = deque(maxlen=_LOG_LENGTH)  # (seq, counter, t)
        self._seq = 0
        self._echo: int | None = None  # the last echoed counter
        self._echo_seq: int | None = None  # the send it was matched to
        self._bad = 0  # consecutive late samples
        self._good = 0  # consecutive good samples
        self.late = False
        self.last_s: float | None = None  # the latest measurement (None: stale echo)
        self.why: str | None = None  # while late: what was measured
        self.stats = {"samples": 0, "late_samples": 0, "stale_echoes": 0, "max_round_trip_s": 0.0,
                      "late_events": 0, "first_late_t_s": None}

    def sent(self, counter: int, t_s: float) -> None:
        """A request frame with E2E COUNTER ``counter`` left at ``t_s`` (requester clock)."""
        with self._lock:
            self._sends.append((self._seq, int(counter) % _COUNTER_MODULO, float(t_s)))
            self._seq += 1

    def echo(self, counter: int | None, t_s: float) -> float | None:
        """A usable status frame arrived at ``t_s`` echoing ``counter`` (None: REQUEST_ECHO_VALID
        0). Returns the round trip measured (None: no measurement, or a stale echo)."""
        with self._lock:
            if counter is None:
                self._echo = self._echo_seq = None
                return None
            counter = int(counter) % _COUNTER_MODULO
            if counter == self._echo:
                return None  # no new request accepted since the last status
            match = None
            for seq, c, t in reversed(self._sends):
                if c == counter and t <= t_s + _EPS_S:
                    match = (seq, t)
                    break
            prev = self._echo_seq
            self._echo = counter
            if match is None or (prev is not None and match[0] <= prev):
                self._echo_seq = None if match is None else prev
                self.stats["stale_echoes"] += 1
                self.last_s = None
                self._sample(None, t_s, counter)
                return None
            self._echo_seq = match[0]
            rtt = max(0.0, t_s - match[1])
            self.last_s = rtt
            self.stats["max_round_trip_s"] = max(self.stats["max_round_trip_s"], rtt)
            self._sample(rtt, t_s, counter)
            return rtt

    def _sample(self, rtt: float | None, t_s: float, counter: int) -> None:
        """Debounce one measurement (None: stale echo of ``counter``, counts as late). Caller
        holds the lock."""
        self.stats["samples"] += 1
        bad = rtt is None or rtt > self.max_s + _EPS_S
        if bad:
            # the reason is worded only for a late sample (not 100 times a second on time)
            why = (f"stale echo: counter {counter} was not sent since the previously echoed "
                   f"request" if rtt is None else
                   f"round trip {rtt * 1000:.1f} ms > {self.max_s * 1000:.1f} ms")
            self.stats["late_samples"] += 1
            self._bad += 1
            self._good = 0
            if not self.late and self._bad >= self.confirm:
                self.late = True
                self.why = why
                self.stats["late_events"] += 1
                if self.stats["first_late_t_s"] is None:
                    self.stats["first_late_t_s"] = t_s
                log.error("CAN request path late: %s (%d status frames in a row, t=%.3f s) -> "
                          "CAN path degraded, PWM backup armed", why, self._bad, t_s)
            elif self.late:
                self.why = why
        else:
            self._good += 1
            self._bad = 0
            if self.late and self._good >= self.recover:
                self.late = False
                log.warning("CAN request path on time again: round trip %.1f ms for %d status "
                            "frames in a row (t=%.3f s)", rtt * 1000, self._good, t_s)
                self.why = None
