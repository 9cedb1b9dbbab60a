"""Does the brake ECU do what the gateway asked? Plausibility of BRAKE_ECU_STATUS vs the request.

The supervisor (:mod:`actuation.supervisor`) feeds :class:`PlausibilityMonitor` what it gave the
CAN requester (``record``) and every fresh ECU status (``check``). The ECU's report is plausible
when, within ``time_s`` of a request change, it follows the request or says why it does not:

* **unrequested braking**: COMMANDED_DECEL above the envelope of what was requested: every
  target requested within the last ``time_s`` is allowed in full, an older one only as it decays
  at ``fall_mps3`` (the slowest ramp-down the ECU may use), plus ``tolerance_mps2``;
* **ACTIVE without a request**: ECU_STATE ACTIVE although only NONE/WARN was requested for
  ``time_s``;
* **not following a braking request**: PREFILL/PARTIAL/FULL requested for ``time_s``, the ECU
  reports the request accepted (REQUEST_ACCEPTED, REJECT_REASON NONE) and yet is not ACTIVE or
  commands less than the smallest target of that time minus ``tolerance_mps2``.

A reported reason (TIMEOUT, OVERRIDE, FAULT, a REJECT_REASON) explains the ECU not braking and is
not implausible: the gateway cannot check arming or the pedals, the ECU's own safety logic does.
A mismatch that lasts ``confirm_s`` is a fault: the caller latches it (PWM path only).

Pure: times come from the caller.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from actuation.command import RequestMode

__all__ = ["PlausibilityConfig", "PlausibilityMonitor"]

_BRAKING = (RequestMode.PREFILL, RequestMode.PARTIAL, RequestMode.FULL)
_DECEL = (RequestMode.PARTIAL, RequestMode.FULL)
_EXPLAINED_STATES = ("INIT", "UNKNOWN", "TIMEOUT", "OVERRIDE", "FAULT")


@dataclass(frozen=True, slots=True)
class PlausibilityConfig:
    time_s: float = 0.15  # the ECU must follow a request change within this
    tolerance_mps2: float = 0.5  # COMMANDED_DECEL vs TARGET_DECEL (DBC resolution 0.02)
    fall_mps3: float = 20.0  # slowest ramp-down the ECU may use (its fallback ramp)
    confirm_s: float = 0.02  # a mismatch must last this long (two status frames)


class PlausibilityMonitor:
    def __init__(self, config: PlausibilityConfig = PlausibilityConfig()) -> None:
        self.config = config
        # (since_s, mode, target_mps2) of each request given to the requester, oldest first
        self._hist: deque[tuple[float, RequestMode, float]] = deque()
        self._since_s: float | None = None
        self._why: str | None = None

    def record(self, now_s: float, mode: RequestMode, target_mps2: float) -> None:
        """The request in force from ``now_s`` on (call on every change)."""
        target = float(target_mps2) if mode in _DECEL else 0.0
        if self._hist and self._hist[-1][1:] == (mode, target):
            return
        self._hist.append((now_s, mode, target))
        keep_s = self.config.time_s + 20.0 / self.config.fall_mps3  # 20 m/s^2 > any target
        while len(self._hist) > 1 and self._hist[1][0] < now_s - keep_s:
            self._hist.popleft()

    def _window(self, now_s: float, span_s: float) -> list[tuple[float, float, RequestMode, float]]:
        """(start, end, mode, target) of the requests in force during [now - span, now]."""
        lo = now_s - span_s
        out = []
        prev = None  # each request ends where the next one starts, the last one now
        for entry in self._hist:
            if prev is not None and entry[0] >= lo:
                out.append((prev[0], entry[0], prev[1], prev[2]))
            prev = entry
        if prev is not None and now_s >= lo:
            out.append((prev[0], now_s, prev[1], prev[2]))
        return out

    def mismatch(self, now_s: float, state: str, commanded_mps2: float, accepted: bool,
                 reject_reason: str) -> str | None:
        """Why the ECU's report does not follow the request at ``now_s`` (None: it does)."""
        cfg = self.config
        if not self._hist or now_s - self._hist[0][0] < cfg.time_s:
            return None  # too early to judge
        allowed = 0.0
        for _, t1, _, target in self._window(now_s, cfg.time_s + 20.0 / cfg.fall_mps3):
            allowed = max(allowed, target - cfg.fall_mps3 * max(0.0, now_s - t1 - cfg.time_s))
        if commanded_mps2 > allowed + cfg.tolerance_mps2:
            return (f"ECU commands {commanded_mps2:.2f} m/s^2, the request allows at most "
                    f"{allowed:.2f} m/s^2")
        if state in _EXPLAINED_STATES:
            return None
        recent = self._window(now_s, cfg.time_s)
        if state == "ACTIVE" and all(m not in _BRAKING for _, _, m, _ in recent):
            return f"ECU ACTIVE although no braking was requested for {cfg.time_s:.2f} s"
        if all(m in _BRAKING for _, _, m, _ in recent) and accepted and reject_reason == "NONE":
            need = min(t for _, _, _, t in recent)
            if state != "ACTIVE":
                return f"ECU {state} although it accepts a braking request"
            if commanded_mps2 < need - cfg.tolerance_mps2:
                return (f"ECU commands {commanded_mps2:.2f} m/s^2 although {need:.2f} m/s^2 "
                        f"was requested for {cfg.time_s:.2f} s")
        return None

    def check(self, now_s: float, state: str, commanded_mps2: float, accepted: bool,
              reject_reason: str) -> str | None:
        """As :meth:`mismatch`, but only once it has lasted ``confirm_s`` (else None)."""
        why = self.mismatch(now_s, state, commanded_mps2, accepted, reject_reason)
        if why is None:
            self._since_s = None
            return None
        if self._since_s is None:
            self._since_s = now_s
        if now_s - self._since_s >= self.config.confirm_s - 1e-9:
            return why
        return None
