"""The bench's one clock: nodes with declared periods, stepped from event to event.

Where this sits: under :mod:`hil.runner`, which builds the nodes (:mod:`hil.nodes`) and hands
them to one :class:`Scheduler`. As in SimPy's ``Environment``, the scheduler keeps one heap of
``(tick, order, seq, node)`` and pops the next due entry, so an instant in which no node is due
costs nothing; as in CARLA's synchronous mode every node declares its own period.

Time is counted in ticks of the world's integration step (``BenchConfig.step_s``, 1 ms): every
node fires on a tick, so every instant is a multiple of the step and a run is reproducible bit
for bit. The time of tick ``k`` is ``base_s + (k - base_tick) * step_s``; the base is ``(0, 0.0)``
for the run and moves to the end of the run for the shutdown tail (:meth:`Scheduler.rebase`),
which keeps the float arithmetic of the stamps the bench has always written.

Within one instant nodes fire by ``order`` (small first), then by the order they were queued
(``seq``); a node fires at most once per tick. The order is part of the contract: it decides
which frame is on the bus first and so the bytes of a trace (``hil.nodes.RATES`` lists it).
A node that touched the bus (``fire`` returned True) wakes the nodes registered with
:meth:`Scheduler.on_activity` in the same instant (the vehicle's and the recorder's read), as a
node that only listens has nothing to do while nobody sent.
"""
from __future__ import annotations

import heapq
import itertools
import math
import time
from typing import Protocol

__all__ = ["EPS_S", "Node", "Pacer", "Scheduler", "SimClock"]

#: an event due at t fires on the first tick whose time is >= t - EPS_S (float round-off)
EPS_S = 1e-9


class SimClock:
    """The bench's clock: every component is given this instead of ``time.monotonic``."""

    __slots__ = ("now",)

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Node(Protocol):
    """One part of the bench. ``fire(tick, t_s)`` does what is due now; True: it touched the bus."""

    name: str
    order: int

    def fire(self, tick: int, t_s: float) -> bool: ...


class Pacer:
    """Wall-clock pacing for ``--realtime`` and SocketCAN runs: an instant at simulated time t
    waits until ``start + t`` on the wall clock. When the bench falls more than ``max_lag_s``
    behind it slips (the wall-clock origin moves) instead of catching up in a burst, which would
    put frames on the bus faster than their cycle (an ECU on the wall clock takes that for a
    second sender)."""

    def __init__(self, max_lag_s: float, sleep_min_s: float) -> None:
        self.max_lag_s = max_lag_s
        self.sleep_min_s = sleep_min_s
        self.start = time.perf_counter()
        self.slipped_s = 0.0
        self.may_slip = True

    def restart(self) -> None:
        self.start = time.perf_counter()

    def wait(self, t_s: float) -> None:
        ahead = self.start + t_s - time.perf_counter()
        if ahead > self.sleep_min_s:
            time.sleep(ahead)
        elif self.may_slip and ahead < -self.max_lag_s:
            self.start -= ahead
            self.slipped_s -= ahead


class Scheduler:
    """Steps nodes on a tick grid of ``step_s``, from due event to due event."""

    def __init__(self, step_s: float, clock: SimClock | None = None,
                 pacer: Pacer | None = None) -> None:
        self.step_s = step_s
        self.clock = clock
        self.pacer = pacer
        self.base_tick = 0
        self.base_s = 0.0
        self.tick = 0  # the instant being processed (or last processed)
        self._heap: list = []
        self._seq = itertools.count()
        self._periods: dict[str, int] = {}  # node name -> period in ticks (periodic nodes)
        self._stopped: set[str] = set()
        self._fired: dict[str, int] = {}  # node name -> last tick it fired
        self._activity: list = []

    # -- time ------------------------------------------------------------------------------
    def time_of(self, tick: int) -> float:
        return self.base_s + (tick - self.base_tick) * self.step_s

    def due_tick(self, t_s: float, not_before: int = 0) -> int:
        """The first tick (>= ``not_before``) at which an event due at ``t_s`` fires: the
        smallest k with ``time_of(k) + EPS_S >= t_s`` (the comparison every node makes)."""
        dt = self.step_s
        k = max(not_before, math.ceil((t_s - EPS_S - self.base_s) / dt) + self.base_tick)
        while k > not_before and self.time_of(k - 1) + EPS_S >= t_s:
            k -= 1
        while self.time_of(k) + EPS_S < t_s:
            k += 1
        return k

    def ticks(self, period_s: float) -> int:
        """A period in ticks; it must be a whole number of steps (the grid is the clock)."""
        n = int(round(period_s / self.step_s))
        if n < 1 or abs(n * self.step_s - period_s) > 1e-9:
            from vcas.errors import UserError

            raise UserError(f"period {period_s} s is not a multiple of the step {self.step_s} s")
        return n

    def rebase(self, tick: int, t_s: float) -> None:
        """From now on tick ``tick`` is at ``t_s`` (the shutdown tail counts from the end)."""
        self.base_tick, self.base_s = tick, t_s

    # -- registration ----------------------------------------------------------------------
    def every(self, node, period_ticks: int, phase_ticks: int = 0, start: int = 0) -> None:
        """Fire ``node`` on every tick k >= ``start`` with k % period == phase."""
        self._periods[node.name] = period_ticks
        first = start + (phase_ticks - start) % period_ticks
        self._push(first, node, True)

    def at(self, node, tick: int) -> None:
        """Fire ``node`` once at ``tick`` (a wake-up; earlier entries stay)."""
        self._push(max(tick, self.tick), node, False)

    def on_activity(self, node) -> None:
        """Fire ``node`` (later in the same instant, by its order) whenever a node touched the bus."""
        self._activity.append(node)

    def stop(self, node) -> None:
        self._stopped.add(node.name)

    def _push(self, tick: int, node, periodic: bool) -> None:
        heapq.heappush(self._heap, (tick, node.order, next(self._seq), node, periodic))

    # -- stepping --------------------------------------------------------------------------
    def next_due(self) -> int | None:
        """The tick of the next event (None: nothing is scheduled)."""
        heap = self._heap
        while heap and heap[0][3].name in self._stopped:
            heapq.heappop(heap)
        return heap[0][0] if heap else None

    def run_instant(self, tick: int) -> bool:
        """Fire every node due at ``tick`` in order; True when one of them touched the bus."""
        self.tick = tick
        t = self.time_of(tick)
        if self.clock is not None:
            self.clock.now = t
        if self.pacer is not None:
            self.pacer.wait(t)
        heap, stopped, fired = self._heap, self._stopped, self._fired
        busy = False
        while heap and heap[0][0] <= tick:  # (nothing is ever queued in the past)
            _, _, _, node, periodic = heapq.heappop(heap)
            name = node.name
            if name in stopped:
                continue
            if periodic:
                self._push(tick + self._periods[name], node, True)
            if fired.get(name) == tick:
                continue
            fired[name] = tick
            if node.fire(tick, t):
                busy = True
                for n in self._activity:
                    if fired.get(n.name) != tick and n.name not in stopped:
                        self._push(tick, n, False)
        return busy

