"""Attach the brake ECU core to a python-can bus: the ECU as a real node on a real bus.

Where it sits: between :class:`firmware_sim.core.BrakeEcu` (pure, clock injected) and any
python-can bus (``socketcan`` vcan0/can0, ``virtual``, ``slcan``, ``remote``). Each tick drains
everything received since the last one (``bus.recv(timeout=0)`` until None), runs one core step
and sends the frames it returns. :meth:`EcuNode.tick` takes a simulated time for tests and the
HIL bench; :meth:`EcuNode.run` is the 10 ms real-time loop (``vcas ecu`` runs it in the main
thread, :meth:`EcuNode.start` in a background thread).

The loop ticks on a fixed grid of its own clock and hands the grid time to the core, so status
frames leave exactly once per tick; a late wake-up skips the missed slots instead of bursting.
In the real-time loop the interface's receive timestamps go to the core as well, so its
"faster than the cycle allows" check judges when frames really arrived, not when a late tick
drained them; simulated ticks leave them out (they belong to another clock).
Bus errors are logged as one line and the loop goes on; a bus that is gone (shut down, interface
removed) stops it, with :attr:`EcuNode.bus_lost` saying why. State changes are logged at INFO on
the ``firmware_sim.node`` logger.
"""
from __future__ import annotations

import errno
import logging
import threading
import time
from typing import Callable

import can

from .core import BrakeEcu, Frame

__all__ = ["EcuNode"]

log = logging.getLogger(__name__)

#: errno values after which the interface is not coming back on its own.
_GONE_ERRNOS = {errno.ENODEV, errno.ENXIO, errno.EBADF, errno.ENETDOWN}


class EcuNode:
    """One brake ECU on ``bus``. The bus belongs to the caller: the node never shuts it down."""

    def __init__(self, bus: can.BusABC, ecu: BrakeEcu | None = None,
                 clock: Callable[[], float] = time.monotonic, *,
                 max_rx_per_tick: int = 4096,
                 rx_filter: Callable[[float, list[Frame]], list[Frame]] | None = None,
                 tx_filter: Callable[[float, list[Frame]], list[Frame]] | None = None) -> None:
        self.bus = bus
        self.rx_filter = rx_filter  # e.g. firmware_sim.secoc_rx.EcuSecOC: frames the core may see
        self.tx_filter = tx_filter  # e.g. firmware_sim.secoc_tx.EcuStatusAuth: frames to send
        self.ecu = ecu if ecu is not None else BrakeEcu()
        self.clock = clock
        self.period_s = self.ecu.status_period_s
        self.max_rx_per_tick = int(max_rx_per_tick)
        self.bus_lost: str | None = None
        self.stats = {"ticks": 0, "rx_frames": 0, "tx_frames": 0, "rx_errors": 0,
                      "tx_errors": 0, "overruns": 0}
        self._muted = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_state = self.ecu.state
        self._last_reason = self.ecu.reject_reason
        self._logged_errors: dict[tuple[str, str], float] = {}

    # -- controls ----------------------------------------------------------------------------
    def mute(self, flag: bool = True) -> None:
        """Stop (True) or resume (False) transmitting; the ECU keeps running meanwhile, so its
        status counter jumps on resume like a real ECU that lost its transmitter."""
        flag = bool(flag)
        if flag != self._muted:
            log.info("ECU transmitter %s", "muted" if flag else "unmuted")
        self._muted = flag

    @property
    def muted(self) -> bool:
        return self._muted

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- one firmware cycle --------------------------------------------------------------------
    def tick(self, now_s: float | None = None, *, bus_timestamps: bool = False) -> list[can.Message]:
        """Drain the bus, step the core at ``now_s`` (default: the node's clock), send its frames.

        ``bus_timestamps=True`` hands the interface's receive timestamps to the core (its request
        rate check then sees when frames really arrived, not when this tick drained them); only
        meaningful on a real clock, so :meth:`run` sets it and simulated ticks leave it off.
        Returns the messages actually sent (none while muted or once the bus is gone).
        """
        now = self.clock() if now_s is None else float(now_s)
        frames = self._drain(bus_timestamps)
        if self.rx_filter is not None:
            frames = self.rx_filter(now, frames)
        tx = self.ecu.step(now, frames)
        if self.tx_filter is not None:
            tx = self.tx_filter(now, tx)
        self.stats["ticks"] += 1
        self._log_changes(now)
        sent: list[can.Message] = []
        if self._muted or self.bus_lost is not None:
            return sent
        for f in tx:
            msg = can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=f.is_extended,
                              timestamp=now)
            try:
                self.bus.send(msg)
            except (can.CanError, OSError, ValueError) as exc:
                self.stats["tx_errors"] += 1
                self._bus_error("send", exc)
                if self.bus_lost is not None:
                    break
                continue
            self.stats["tx_frames"] += 1
            sent.append(msg)
        return sent

    def _drain(self, bus_timestamps: bool) -> list[Frame]:
        frames: list[Frame] = []
        if self.bus_lost is not None:
            return frames
        for _ in range(self.max_rx_per_tick):
            try:
                msg = self.bus.recv(timeout=0)
            except (can.CanError, OSError, ValueError) as exc:
                self.stats["rx_errors"] += 1
                self._bus_error("receive", exc)
                break
            if msg is None:
                break
            if msg.is_error_frame:
                continue  # bus error frames carry no request; the controller counts them
            frames.append(Frame(msg.arbitration_id, bytes(msg.data), bool(msg.is_extended_id),
                                bool(msg.is_remote_frame),
                                (msg.timestamp or None) if bus_timestamps else None))
        self.stats["rx_frames"] += len(frames)
        return frames

    def _bus_error(self, what: str, exc: BaseException) -> None:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
        if getattr(self.bus, "_is_shutdown", False) or code in _GONE_ERRNOS:
            if self.bus_lost is None:
                self.bus_lost = f"{what}: {text}"
                log.error("CAN bus gone (%s: %s); ECU node stops", what, text)
            return
        # one line per distinct error, repeated at most once every 10 s while it persists
        now = time.monotonic()
        key = (what, text)
        last = self._logged_errors.get(key)
        if last is None or now - last >= 10.0:
            log.warning("CAN %s error (going on): %s", what, text)
            self._logged_errors[key] = now

    def _log_changes(self, now: float) -> None:
        state, reason = self.ecu.state, self.ecu.reject_reason
        if state != self._last_state:
            log.info("ECU state %s -> %s (reject %s, commanded %.2f m/s^2, t=%.3f s)",
                     self._last_state, state, reason, self.ecu.commanded_decel_mps2, now)
        elif reason != self._last_reason:
            log.debug("ECU reject reason %s -> %s (state %s, t=%.3f s)",
                      self._last_reason, reason, state, now)
        self._last_state, self._last_reason = state, reason

    # -- real time -----------------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None,
            duration_s: float | None = None) -> None:
        """Tick every ``period_s`` of the node's clock until ``stop_event`` is set, ``duration_s``
        has passed, or the bus is gone."""
        stop = stop_event if stop_event is not None else self._stop
        period = self.period_s
        next_t = self.clock()
        end = None if duration_s is None else next_t + float(duration_s)
        while not stop.is_set() and self.bus_lost is None:
            now = self.clock()
            if end is not None and now >= end:
                break
            if now < next_t:
                stop.wait(next_t - now)
                continue
            self.tick(now_s=next_t, bus_timestamps=True)
            next_t += period
            late = self.clock() - next_t
            if late >= period:  # overran: skip the missed slots instead of bursting
                # (1e-9: the float difference 0.11 - 0.01 is 9.99.. periods, not 10; short by
                # one, the loop would tick a stale slot and then the due one back to back)
                missed = int((late + 1e-9) // period)
                self.stats["overruns"] += missed
                next_t += missed * period

    def start(self) -> None:
        """Run :meth:`run` in a daemon thread (no-op when already running)."""
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, args=(self._stop,),
                                        name="vcas-brake-ecu", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the background thread (the bus stays open: its owner shuts it down)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def __enter__(self) -> "EcuNode":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
