"""The bench's one clock: periods, phase, order within an instant, jump to the next event, and
the node table that declares the rates."""
from __future__ import annotations

import pytest

from hil import nodes as N
from hil.clock import EPS_S, Scheduler, SimClock


class Rec:
    def __init__(self, name, order, log, busy=False, sched=None, then=None):
        self.name, self.order, self.log, self.busy = name, order, log, busy
        self.sched, self.then = sched, then

    def fire(self, tick, t):
        self.log.append((tick, self.name, round(t, 9)))
        if self.then is not None:
            self.then(tick)
        return self.busy


def drive(sched, until):
    fired = []
    while (k := sched.next_due()) is not None and k <= until:
        fired.append(k)
        sched.run_instant(k)
    return fired


def test_periods_and_phase_fire_on_their_ticks_only():
    log = []
    s = Scheduler(0.001)
    s.every(Rec("a", 0, log), 10)
    s.every(Rec("b", 1, log), 10, 5)
    s.every(Rec("c", 2, log), 3, 1, start=4)
    instants = drive(s, 30)
    assert [k for k, n, _ in log if n == "a"] == [0, 10, 20, 30]
    assert [k for k, n, _ in log if n == "b"] == [5, 15, 25]
    assert [k for k, n, _ in log if n == "c"] == [4, 7, 10, 13, 16, 19, 22, 25, 28]
    # it jumps from due instant to due instant: no tick without a node is visited
    assert instants == sorted({k for k, _, _ in log})
    assert 1 not in instants and 2 not in instants


def test_order_within_an_instant_is_by_declared_order_then_by_queueing():
    log = []
    s = Scheduler(0.001)
    # queued in reverse: the order field decides, not who registered first
    for name, order in (("z", 9), ("m", 5), ("a", 0)):
        s.every(Rec(name, order, log), 2)
    s.at(Rec("x", 5, log), 2)  # same order as m: the entry queued first fires first; m's
    s.at(Rec("y", 5, log), 2)  # entry for tick 2 is queued when it fires at tick 0, later
    drive(s, 2)
    assert [n for k, n, _ in log if k == 0] == ["a", "m", "z"]
    assert [n for k, n, _ in log if k == 2] == ["a", "x", "y", "m", "z"]


def test_activity_wakes_the_listeners_in_the_same_instant_once():
    log = []
    s = Scheduler(0.001)
    s.every(Rec("talker", 1, log, busy=True), 4)
    s.every(Rec("quiet", 2, log, busy=False), 3)
    s.every(Rec("talker2", 3, log, busy=True), 4, 0)
    listener = Rec("listener", 8, log)
    s.on_activity(listener)
    drive(s, 12)
    got = [k for k, n, _ in log if n == "listener"]
    assert got == [0, 4, 8, 12]  # only where a node touched the bus, once per instant
    assert [n for k, n, _ in log if k == 0][-1] == "listener"


def test_a_node_fires_at_most_once_per_tick_and_stop_removes_it():
    log = []
    s = Scheduler(0.001)
    a = Rec("a", 0, log)
    s.every(a, 1)
    s.at(a, 3)
    drive(s, 5)
    assert [k for k, n, _ in log if n == "a"] == [0, 1, 2, 3, 4, 5]
    s.stop(a)
    assert s.next_due() is None


def test_due_tick_is_the_first_tick_whose_time_reaches_the_event():
    s = Scheduler(0.001)
    for t in (0.0, 0.0333333333, 1 / 30, 0.0005, 0.001, 0.00100001, 2.5, 0.05 + 1 / 30):
        k = s.due_tick(t)
        assert s.time_of(k) + EPS_S >= t and (k == 0 or s.time_of(k - 1) + EPS_S < t)
    assert s.due_tick(0.0005, not_before=7) == 7


def test_rebase_keeps_the_tail_arithmetic_and_wakeups_are_not_in_the_past():
    log = []
    clock = SimClock()
    s = Scheduler(0.001, clock)
    s.rebase(100, 0.1003)
    assert s.time_of(103) == 0.1003 + 3 * 0.001
    node = Rec("n", 0, log)
    s.tick = 105
    s.at(node, 90)  # a wake-up for an instant already past fires now, not back in time
    drive(s, 200)
    assert log == [(105, "n", round(0.1003 + 5 * 0.001, 9))] and clock.now == 0.1003 + 5 * 0.001


def test_a_period_off_the_grid_is_one_line():
    from vcas.errors import UserError

    with pytest.raises(UserError, match="not a multiple of the step"):
        Scheduler(0.001).ticks(0.0105)


def test_the_rates_table_is_the_bench_order_and_its_periods():
    from dbc import load_database
    from hil.runner import BenchConfig

    assert [r.order for r in N.RATES] == sorted(r.order for r in N.RATES)
    assert len({r.order for r in N.RATES}) == len(N.RATES)
    per = N.periods(BenchConfig(ecu_phase_s=0.003), load_database())
    assert per["camera"] == (pytest.approx(1 / 30), 0.0)
    assert per["gateway"] == (0.01, 0.0) and per["ecu"] == (0.01, 0.003)
    assert per["vehicle"] == (0.01, 0.0)  # the DBC's VEHICLE_DYNAMICS cycle time
    assert per["perception"][0] is None and per["bus-read"][0] is None  # woken by events
    # every node class of hil.nodes is a row of the table, in its declared order
    classes = [c for c in vars(N).values() if isinstance(c, type) and issubclass(c, N._Node)
               and c is not N._Node]
    assert {c.name for c in classes} == {r.node for r in N.RATES} - {"world"}
    table = N.node_table()
    assert table.count("\n") == len(N.RATES) + 1 and "| 7 | ecu | 10 ms" in table
