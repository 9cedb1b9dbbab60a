"""EcuNode, the python-can shell around the ECU core, against a scripted bus and clock: what it
drains (error frames, remote frames, interface timestamps, the per-tick limit), what it sends
and when it stops (send/receive errors, a bus that is gone), the log lines a bench engineer
reads, the 10 ms loop's grid and overruns, and the background thread. (Written against the
survivors of the mutation run of ``firmware_sim/node.py``, docs/mutation-report.md.)"""
from __future__ import annotations

import errno
import logging
import threading

import can
import pytest

from dbc import load_database
from dbc.e2e import protect
from firmware_sim import BrakeEcu
from firmware_sim.node import EcuNode

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")


class ScriptedBus:
    """recv() returns the queued items in order (an exception item is raised), then None;
    send() appends to ``sent`` or raises the next queued send error."""

    def __init__(self, rx=(), send_errors=()):
        self.rx = list(rx)
        self.send_errors = list(send_errors)
        self.sent: list[can.Message] = []
        self.recv_calls = 0
        self._is_shutdown = False

    def recv(self, timeout=None):
        self.recv_calls += 1
        if not self.rx:
            return None
        item = self.rx.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item

    def send(self, msg, timeout=None):
        if self.send_errors:
            raise self.send_errors.pop(0)
        self.sent.append(msg)


def request_msg(counter=0, **kw):
    values = {s.name: 0 for s in REQ.signals}
    values.update(REQUEST_MODE="NONE")
    data = protect(REQ, REQ.encode(values, strict=False), counter)
    return can.Message(arbitration_id=REQ.frame_id, data=data, is_extended_id=False, **kw)


def capture(node):
    """Make the node's rx_filter record what the core is handed."""
    seen = []

    def rx_filter(now, frames):
        seen.extend(frames)
        return frames
    node.rx_filter = rx_filter
    return seen


# -- construction and controls -------------------------------------------------------------------
def test_a_new_node_starts_unmuted_with_zero_stats_and_logs_nothing_on_a_quiet_tick(caplog):
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    assert node.muted is False and node.running is False and node.bus_lost is None
    assert set(node.stats.values()) == {0}
    caplog.set_level(logging.DEBUG, logger="firmware_sim.node")
    node.tick(now_s=1.0)
    assert caplog.records == []  # INIT, reason NONE: nothing changed


def test_mute_logs_each_change_once_and_defaults_to_muting(caplog):
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    caplog.set_level(logging.INFO, logger="firmware_sim.node")
    node.mute()
    assert node.muted is True
    node.mute(False)
    node.mute(False)
    assert node.muted is False
    node.mute(True)
    node.mute(True)
    assert [r.getMessage() for r in caplog.records] == ["ECU transmitter muted",
                                                        "ECU transmitter unmuted",
                                                        "ECU transmitter muted"]


def test_at_most_max_rx_per_tick_frames_are_drained_per_tick():
    bus = ScriptedBus(rx=[can.Message(arbitration_id=0x555, data=b"") for _ in range(4100)])
    node = EcuNode(bus, BrakeEcu(DB))
    seen = capture(node)
    node.tick(now_s=1.0)
    assert len(seen) == 4096 and node.stats["rx_frames"] == 4096 and len(bus.rx) == 4


# -- what the core is handed -----------------------------------------------------------------------
@pytest.mark.parametrize("bus_timestamps, ts, expect", [(True, 12.5, 12.5), (True, 0.0, None),
                                                        (False, 12.5, None)])
def test_interface_timestamps_reach_the_core_only_on_the_real_time_path(bus_timestamps, ts, expect):
    bus = ScriptedBus(rx=[request_msg(timestamp=ts, is_remote_frame=False)])
    node = EcuNode(bus, BrakeEcu(DB))
    seen = capture(node)
    node.tick(now_s=1.0, bus_timestamps=bus_timestamps)
    assert [f.timestamp_s for f in seen] == [expect]


def test_remote_frames_are_marked_and_error_frames_skipped_without_stopping_the_drain():
    err = can.Message(arbitration_id=0, is_error_frame=True)
    remote = can.Message(arbitration_id=REQ.frame_id, is_remote_frame=True, dlc=8)
    bus = ScriptedBus(rx=[err, remote, request_msg(counter=3)])
    node = EcuNode(bus, BrakeEcu(DB))
    seen = capture(node)
    node.tick(now_s=1.0)
    assert [(f.can_id, f.is_remote) for f in seen] == [(REQ.frame_id, True), (REQ.frame_id, False)]
    assert seen[1].is_remote is False and node.stats["rx_frames"] == 2


# -- what it sends ---------------------------------------------------------------------------------
def test_sent_messages_carry_the_tick_time_and_are_returned():
    bus = ScriptedBus()
    node = EcuNode(bus, BrakeEcu(DB), clock=lambda: 7.25)
    sent = node.tick()  # the node's own clock
    assert sent == bus.sent and len(sent) == 1
    assert sent[0].timestamp == 7.25 and sent[0].arbitration_id == 0x101
    assert node.stats["tx_frames"] == 1


def test_a_send_error_is_counted_logged_and_the_next_frame_still_goes(caplog):
    bus = ScriptedBus(send_errors=[can.CanOperationError("tx buffer full\nsecond line")])
    node = EcuNode(bus, BrakeEcu(DB))
    two = [node.ecu._status_frame(), node.ecu._status_frame()]
    node.tx_filter = lambda now, frames: two
    caplog.set_level(logging.WARNING, logger="firmware_sim.node")
    sent = node.tick(now_s=1.0)
    assert len(sent) == 1 and node.stats["tx_errors"] == 1 and node.stats["tx_frames"] == 1
    assert [r.getMessage() for r in caplog.records] == \
        ["CAN send error (going on): tx buffer full"]


def test_a_send_that_finds_the_bus_gone_stops_sending_at_once(caplog):
    bus = ScriptedBus(send_errors=[OSError(errno.ENODEV, "No such device")])
    node = EcuNode(bus, BrakeEcu(DB))
    node.tx_filter = lambda now, frames: [node.ecu._status_frame(), node.ecu._status_frame()]
    caplog.set_level(logging.ERROR, logger="firmware_sim.node")
    assert node.tick(now_s=1.0) == [] and bus.sent == []
    assert node.bus_lost == "send: [Errno 19] No such device"
    assert [r.getMessage() for r in caplog.records] == \
        ["CAN bus gone (send: [Errno 19] No such device); ECU node stops"]
    calls = bus.recv_calls
    assert node.tick(now_s=1.01) == [] and bus.recv_calls == calls  # nothing read or sent now


def test_a_receive_error_is_logged_with_its_first_line_or_its_type(caplog, monkeypatch):
    import firmware_sim.node as node_mod

    clock = [100.0]
    monkeypatch.setattr(node_mod.time, "monotonic", lambda: clock[0])
    bus = ScriptedBus(rx=[can.CanOperationError("  overrun\nmore  "), can.CanOperationError("")])
    node = EcuNode(bus, BrakeEcu(DB))
    caplog.set_level(logging.WARNING, logger="firmware_sim.node")
    node.tick(now_s=1.0)
    node.tick(now_s=1.01)
    assert [r.getMessage() for r in caplog.records] == [
        "CAN receive error (going on): overrun",
        "CAN receive error (going on): CanOperationError"]
    assert node.stats["rx_errors"] == 2 and node.bus_lost is None


def test_frames_drained_before_a_receive_error_still_reach_the_core():
    bus = ScriptedBus(rx=[request_msg(counter=1), can.CanOperationError("overrun"),
                          request_msg(counter=2)])
    node = EcuNode(bus, BrakeEcu(DB))
    seen = capture(node)
    node.tick(now_s=1.0)
    assert len(seen) == 1 and node.stats["rx_frames"] == 1
    node.tick(now_s=1.01)  # the drain stopped at the error; the rest comes next tick
    assert len(seen) == 2 and node.stats["rx_frames"] == 2


def test_a_lasting_error_is_logged_again_every_10_s(caplog, monkeypatch):
    import firmware_sim.node as node_mod

    clock = [100.0]
    monkeypatch.setattr(node_mod.time, "monotonic", lambda: clock[0])
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    caplog.set_level(logging.WARNING, logger="firmware_sim.node")
    for t in (100.0, 109.999, 110.0, 119.9, 120.0):
        clock[0] = t
        node._bus_error("receive", can.CanOperationError("bus off"))
    assert len(caplog.records) == 3  # at 100, 110 and 120 s


@pytest.mark.parametrize("exc", [can.CanOperationError("gone", error_code=errno.ENETDOWN),
                                 OSError(errno.EBADF, "Bad file descriptor")])
def test_gone_errors_by_error_code_or_errno(exc):
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    node._bus_error("receive", exc)
    assert node.bus_lost is not None and node.bus_lost.startswith("receive: ")


def test_a_shut_down_bus_is_gone_whatever_the_error():
    bus = ScriptedBus(rx=[can.CanOperationError("closed")])
    bus._is_shutdown = True
    node = EcuNode(bus, BrakeEcu(DB))
    node.tick(now_s=1.0)
    assert node.bus_lost == "receive: closed"


# -- log lines -------------------------------------------------------------------------------------
def test_state_and_reason_changes_are_logged_with_their_details(caplog):
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    caplog.set_level(logging.DEBUG, logger="firmware_sim.node")
    node.tick(now_s=1.0)
    node.tick(now_s=1.06)  # INIT is over
    assert caplog.records[-1].getMessage() == \
        "ECU state INIT -> STANDBY (reject NONE, commanded 0.00 m/s^2, t=1.060 s)"
    node.ecu._decision_reason = "NOT_ARMED"  # a reason change without a state change
    node._log_changes(1.07)
    rec = caplog.records[-1]
    assert rec.levelno == logging.DEBUG
    assert rec.getMessage() == "ECU reject reason NONE -> NOT_ARMED (state STANDBY, t=1.070 s)"


# -- the real-time loop ----------------------------------------------------------------------------
class StepClock:
    """Every call advances by ``step`` (and by ``extra`` once, at call ``at``)."""

    def __init__(self, t0=50.0, step=0.001, at=None, extra=0.0):
        self.t, self.step, self.at, self.extra, self.calls = t0, step, at, extra, 0

    def __call__(self):
        self.calls += 1
        self.t += self.step + (self.extra if self.calls == self.at else 0.0)
        return self.t


def test_run_ticks_on_its_own_grid_with_bus_timestamps_until_its_duration():
    clock = StepClock(step=0.004)
    node = EcuNode(ScriptedBus(), BrakeEcu(DB), clock=clock)
    ticks = []
    real_tick = node.tick
    node.tick = lambda now_s=None, bus_timestamps=False: (ticks.append((now_s, bus_timestamps)),
                                                          real_tick(now_s, bus_timestamps=bus_timestamps))[1]
    node.run(stop_event=threading.Event(), duration_s=0.1)
    t0 = ticks[0][0]
    assert all(b is True for _, b in ticks)
    assert [round(t - t0, 6) for t, _ in ticks] == [round(0.01 * k, 6) for k in range(len(ticks))]
    assert 8 <= len(ticks) <= 10 and node.stats["overruns"] == 0


class ListClock:
    """Returns the given times in order, then a time far beyond any run's end."""

    def __init__(self, times):
        self.times = list(times)

    def __call__(self):
        return self.times.pop(0) if self.times else 1e9


def _run_ticks(clock_times, duration_s):
    node = EcuNode(ScriptedBus(), BrakeEcu(DB), clock=ListClock(clock_times))
    ticks = []
    real_tick = node.tick
    node.tick = lambda now_s=None, bus_timestamps=False: (ticks.append(now_s), real_tick(now_s))[1]
    node.run(stop_event=threading.Event(), duration_s=duration_s)
    return node, ticks


@pytest.mark.parametrize("late_s, missed, next_tick_s", [(0.0099, 0, 0.01), (0.01, 1, 0.02),
                                                          (0.035, 3, 0.04), (0.1, 10, 0.11)])
def test_run_skips_the_slots_an_overrun_missed_and_counts_them(late_s, missed, next_tick_s):
    """The clock is read at the start (the grid's origin 0), before each tick and after it. The
    first tick ends late_s after the next slot (0.01): every slot it covered, at least one period
    late (exactly one included), is skipped and counted, never made up in a burst."""
    end = 0.01 + late_s
    # origin, before tick 1, after it, before tick 2, after it; then the end
    node, ticks = _run_ticks([0.0, 0.0, end, end, end], duration_s=1.0)
    assert ticks == pytest.approx([0.0, next_tick_s], abs=1e-12)
    assert node.stats["overruns"] == missed


def test_overruns_add_up():
    node, ticks = _run_ticks([0.0, 0.0, 0.035, 0.035, 0.095], duration_s=1.0)
    # tick at 0 ends 25 ms after the next slot (2 skipped, next 0.03); tick at 0.03 ends 55 ms
    # after its next slot (5 more)
    assert ticks == pytest.approx([0.0, 0.03], abs=1e-12) and node.stats["overruns"] == 7


def test_run_stops_at_its_end_exactly():
    node, ticks = _run_ticks([0.0, 0.0, 0.001, 0.01, 0.011, 0.02, 0.02], duration_s=0.02)
    assert ticks == [0.0, 0.01]  # at 0.02 = the end it stops, no third tick


def test_run_returns_at_once_when_its_stop_event_is_set():
    node = EcuNode(ScriptedBus(), BrakeEcu(DB), clock=StepClock(step=0.004))
    stop = threading.Event()
    stop.set()
    node.run(stop_event=stop, duration_s=10.0)
    assert node.stats["ticks"] == 0


def test_run_without_a_stop_event_uses_the_nodes_own():
    node = EcuNode(ScriptedBus(), BrakeEcu(DB), clock=StepClock(step=0.004))
    node._stop.set()
    node.run(duration_s=10.0)  # returns at once: the node's own event is set
    assert node.stats["ticks"] == 0


def test_the_background_thread_is_a_named_daemon_and_stop_joins_it():
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    node.start()
    thread = node._thread
    assert thread.name == "vcas-brake-ecu" and thread.daemon is True and node.running
    node.start()  # already running: the same thread
    assert node._thread is thread
    node.stop()
    assert not thread.is_alive() and not node.running


def test_stop_from_inside_the_nodes_own_thread_does_not_join_itself():
    node = EcuNode(ScriptedBus(), BrakeEcu(DB))
    errors, threads, done = [], [], threading.Event()

    def tx_filter(now, frames):
        if not threads:
            threads.append(threading.current_thread())
            try:
                node.stop()
            except RuntimeError as exc:  # joining the current thread
                errors.append(exc)
            done.set()
        return frames
    node.tx_filter = tx_filter
    node.start()
    assert done.wait(2.0)
    threads[0].join(2.0)
    assert not threads[0].is_alive() and errors == []
