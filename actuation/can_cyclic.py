"""The transmit timing of :class:`actuation.can_requester.BrakeRequester`: cyclic frames, the
send path, and the two schedulers that drive them.

* :class:`_CyclicFrame`: one transmitted message (current payload, E2E counter, the lock that
  orders its frames) and its no-catch-up pacing (:meth:`_CyclicFrame.pace`).
* :class:`_SendGate`: wraps a python-can cyclic task's send lock so "counter assigned" and
  "frame on the bus" are one critical section.
* :class:`_CyclicSender`, a mixin of ``BrakeRequester``: the periodic tasks (``_start_task``,
  ``_stop_task``, SCHED_FIFO), manual scheduling (``tick``), ``_send`` (with the SecOC
  authenticator frames) and the send-error bookkeeping (``send_failing``). It works on the
  requester's state (``bus``, ``config``, ``_frames``, ``_request``, ``_counts``, ``_now``, ...)
  set up in ``BrakeRequester.__init__``.

Split out of :mod:`actuation.can_requester` (see its docstring for the whole transmit side).
"""
from __future__ import annotations

import logging
import os
import threading
import time
import warnings
from typing import Callable

import can

from dbc.e2e import COUNTER_MODULO, protect

# one logger for the whole CAN path, named as before the split (log filters rely on it)
log = logging.getLogger("actuation.can_requester")

_MAX_DRAIN_PER_TICK = 1000  # manual mode: a flood cannot keep tick() from returning
_PACE_TOLERANCE_S = 0.0005  # cyclic frame earlier than its grid slot by more: wait for the slot
_EPS_S = 1e-9  # simulated clocks summed from 1 ms steps are off by ~1e-16 s per step


class _CyclicFrame:
    """One transmitted message: current payload, its E2E counter, and the lock that orders it."""

    def __init__(self, message, period_s: float, payload: bytes) -> None:
        self.message = message
        self.name = message.name
        self.period_s = period_s
        self.lock = threading.Lock()
        self._payload = b""
        self._protected: dict[int, bytes] = {}  # counter -> protect(payload, counter), see next_data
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

    @property
    def payload(self) -> bytes:
        """The signals encoded, CRC/COUNTER not yet applied. Set it holding ``self.lock``."""
        return self._payload

    @payload.setter
    def payload(self, value: bytes) -> None:
        if value != self._payload:
            self._payload = value
            self._protected = {}

    def next_data(self) -> bytes:
        """Protect the current payload with the next counter. Caller holds ``self.lock``.

        The protected frame depends only on (payload, counter), and the counter runs through 16
        values: while the payload stays the same (the command or heartbeat did not change), each
        of the 16 is computed once and reused, so a steady request costs no CRC per frame."""
        counter = self.counter
        data = self._protected.get(counter)
        if data is None:
            data = self._protected[counter] = protect(self.message, self._payload, counter)
        if self.on_counter is not None:
            self.on_counter(counter)
        self.counter = (counter + 1) % COUNTER_MODULO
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



class _CyclicSender:
    """Mixin of :class:`actuation.can_requester.BrakeRequester`: cyclic tasks, manual ``tick``,
    ``_send`` and send-error bookkeeping. See the module docstring."""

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
