"""Where the bench's frames travel: the one place the bus is chosen (``--bus``).

Where this sits: under :mod:`hil.runner`. :func:`open_bench_bus` returns a :class:`BenchBus`
that every node gets its own bus object from, and that knows what differs between the two kinds:

============  =================================  ========================================
              ``virtual`` (default)               ``socketcan:CHANNEL`` (vcan0, can0)
============  =================================  ========================================
bus objects   :class:`SimBus` (in process, as      python-can ``socketcan``, kernel filters
              python-can ``virtual``), channel    (each node receives only what it reads)
              ``vcas-hil-<uuid>``, timestamps
              preserved (simulated time)
brake ECU     in process: ``EcuNode(BrakeEcu)``   a ``vcas ecu`` process on the wall clock
              ticked by the scheduler
clock         simulated, as fast as it goes       paced to the wall clock (the ECU is on it)
trace stamps  simulated time of the drain         kernel receive time - start of the run
listeners     read after a node sent something    also read every ``socketcan_poll_s``
``ecu-silent``  ``EcuNode.mute``                  SIGSTOP of the ECU process
============  =================================  ========================================

The virtual channel's name is a per-run rendezvous key; the trace names the bus ``vcas-hil`` so
traces of two runs compare line by line.
"""
from __future__ import annotations

import logging
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections import deque
from dataclasses import dataclass

import can

from vcas.errors import UserError

__all__ = ["BenchBus", "BenchError", "BusSpec", "SimBus", "open_bench_bus", "parse_bus"]

log = logging.getLogger(__name__)


class BenchError(UserError):
    exit_code = 1


@dataclass(frozen=True, slots=True)
class BusSpec:
    interface: str = "virtual"  # "virtual" | "socketcan"
    channel: str | None = None  # None: a fresh "vcas-hil-<uuid>" virtual channel

    @property
    def label(self) -> str:
        return f"{self.interface}:{self.channel}" if self.channel else self.interface


def parse_bus(text: str | None = None, interface: str | None = None,
              channel: str | None = None) -> BusSpec:
    """``--bus virtual|socketcan:vcan0`` or ``-i IFACE -c CHANNEL`` (the latter wins)."""
    if interface is None and text:
        interface, _, ch = text.partition(":")
        channel = channel or (ch or None)
    interface = (interface or "virtual").strip()
    if interface not in ("virtual", "socketcan"):
        raise UserError(f"--bus: the HIL bench runs on 'virtual' or 'socketcan:CHANNEL', got "
                         f"'{interface}'")
    if interface == "socketcan" and not channel:
        raise UserError("--bus socketcan needs a channel, e.g. socketcan:vcan0")
    return BusSpec(interface, channel)


class BenchBus:
    """The bus of one run: opens the nodes' bus objects, owns them (``close``) and the ECU."""

    interface = "virtual"
    realtime = False  # the run must follow the wall clock
    in_process_ecu = True

    def __init__(self, spec: BusSpec, db) -> None:
        self.spec = spec
        self.db = db
        self.buses: list[can.BusABC] = []
        self.channel = spec.channel

    # -- what every kind provides ---------------------------------------------------------
    def open(self, reads: list[str] | None = None) -> can.BusABC:
        """A bus object for one node; ``reads``: the message names it receives (None: all)."""
        raise NotImplementedError

    def adopt(self, bus: can.BusABC) -> can.BusABC:
        """Shut ``bus`` down with the others at the end (the nodes' TapBus proxies)."""
        self.buses.append(bus)
        return bus

    def stamp(self, msg: can.Message, now_s: float) -> float:
        """The trace time of a frame drained at simulated time ``now_s``."""
        return now_s

    @property
    def trace_channel(self) -> str | None:
        return "vcas-hil"

    @property
    def label(self) -> str:
        return self.spec.label if self.spec.channel else f"virtual:{self.channel}"

    def start(self, recorder) -> None:
        """Everything is built: start what runs on its own (the ECU process)."""

    def mute_ecu(self, ecu_node) -> None:
        if ecu_node is not None:
            ecu_node.mute(True)

    def stop(self, recorder, now_s: float) -> int | None:
        """The run is over: stop the ECU process and record its last frames; returns its own
        count of status frames sent (None: no process, or it did not say)."""
        return None

    def close(self) -> None:
        for b in reversed(self.buses):
            try:
                b.shutdown()
            except Exception:  # noqa: BLE001 - closing the rest matters more
                log.debug("bus shutdown failed", exc_info=True)
        self.buses.clear()


_MSG_SLOTS = tuple(s for s in can.Message.__slots__ if s != "__weakref__")


def _clone(msg: can.Message, channel: str) -> can.Message:
    """A receiver's copy of a frame, as python-can's virtual bus makes it (timestamp kept,
    ``channel`` the bus's, ``is_rx``), without ``deepcopy`` and its validation."""
    m = can.Message.__new__(can.Message)
    for name in _MSG_SLOTS:
        setattr(m, name, getattr(msg, name))
    m.data = bytearray(msg.data)
    m.channel = channel
    m.is_rx = True
    return m


class SimBus(can.BusABC):
    """One node's end of an in-process CAN channel: a ``can.BusABC`` whose ``send`` puts a copy
    of the frame into every other end's queue, in send order (python-can's ``virtual``
    interface with ``preserve_timestamps=True``, minus its locks, thread-safe queues and
    ``deepcopy``: the bench is one thread). No filters: every end receives every frame."""

    def __init__(self, members: list, channel: str) -> None:
        self._members = members
        self._queue: deque = deque()
        self._name = channel
        self.channel_info = f"sim:{channel}"
        members.append(self)
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("Cannot operate on a closed bus")
        for end in self._members:
            if end is not self:
                end._queue.append(_clone(msg, self._name))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        q = self._queue
        return q.popleft() if q else None  # simulated time: nothing arrives while waiting

    def _recv_internal(self, timeout):
        return self.recv(), False

    def shutdown(self) -> None:
        if self in self._members:
            self._members.remove(self)
        super().shutdown()


class VirtualBench(BenchBus):
    """An in-process channel (:class:`SimBus`), one per run, every node in this process."""

    def __init__(self, spec: BusSpec, db) -> None:
        super().__init__(spec, db)
        self.channel = spec.channel or f"vcas-hil-{uuid.uuid4().hex[:12]}"
        self._members: list = []

    def open(self, reads=None) -> can.BusABC:
        # every end receives every frame, stamped by its sender (simulated time)
        return self.adopt(SimBus(self._members, self.channel))

    def open_sender(self, sender: str) -> can.BusABC:
        """An end whose frames the others receive with ``channel`` ``CHANNEL/sender`` (the
        recorder writes the trace's own channel name over it), so the bench can tell that
        sender's frames from the gateway's (the attack faults)."""
        return self.adopt(SimBus(self._members, f"{self.channel}/{sender}"))


class SocketcanBench(BenchBus):
    """A SocketCAN interface; the brake ECU is a ``vcas ecu`` process on the wall clock."""

    interface = "socketcan"
    realtime = True
    in_process_ecu = False

    def __init__(self, spec: BusSpec, db, ecu_start_timeout_s: float = 5.0) -> None:
        super().__init__(spec, db)
        check_link(spec.channel)
        self.epoch = time.time()
        self.ecu_start_timeout_s = ecu_start_timeout_s
        self.proc: subprocess.Popen | None = None
        self._recorder = None

    def open(self, reads=None) -> can.BusABC:
        from actuation.bus import open_bus

        return self.adopt(open_bus("socketcan", self.channel, can_filters=self._filters(reads)))

    def _filters(self, names):
        if names is None:
            return None
        if not names:  # transmit only: accept an id nobody sends (29-bit, never used here)
            return [{"can_id": 0x1FFFFFFF, "can_mask": 0x1FFFFFFF, "extended": True}]
        return [{"can_id": self.db.get_message_by_name(n).frame_id, "can_mask": 0x7FF,
                 "extended": False} for n in names]

    def stamp(self, msg, now_s):
        # kernel receive time -> seconds since the recorder started (before the ECU process,
        # so the trace holds every frame that process ever sent)
        if msg.timestamp:
            return max(0.0, msg.timestamp - self.epoch)
        return now_s + (self._recorder.time_offset_s if self._recorder is not None else 0.0)

    @property
    def trace_channel(self):
        return None

    def start(self, recorder) -> None:
        # started last: while the bench is being built nobody would read the recorder's
        # socket, and a full socket buffer drops frames
        self._recorder = recorder
        self.proc = start_ecu_process(self.channel, recorder, self.db, self.ecu_start_timeout_s)
        recorder.time_offset_s = time.time() - self.epoch  # the run's t = 0 in trace time

    def mute_ecu(self, ecu_node) -> None:
        if self.proc is not None:
            os.kill(self.proc.pid, signal.SIGSTOP)

    def stop(self, recorder, now_s):
        if self.proc is None:
            return None
        proc, self.proc = self.proc, None
        return stop_ecu_process(proc, recorder, now_s)

    def close(self) -> None:
        if self.proc is not None:
            stop_ecu_process(self.proc)
            self.proc = None
        super().close()


def check_link(channel: str, sysfs_net: str = "/sys/class/net") -> None:
    """A SocketCAN channel that does not exist or is down: one line, as ``vcas doctor`` says
    (before any socket is opened: a bus on a down link fails only at its first frame)."""
    from actuation.supervisor import can_link

    link = can_link(channel, sysfs_net, ip_cmd=None)
    setup = f"sudo deploy/setup-can.sh {'--vcan ' + channel if channel.startswith('vcan') else channel}"
    if not link.exists:
        raise BenchError(f"--bus socketcan:{channel}: {channel} does not exist ({setup})")
    if not link.up:
        raise BenchError(f"--bus socketcan:{channel}: {channel} is down (operstate "
                         f"{link.operstate or '?'}; {setup})")


def open_bench_bus(spec: BusSpec, db, ecu_start_timeout_s: float = 5.0) -> BenchBus:
    if spec.interface == "socketcan":
        return SocketcanBench(spec, db, ecu_start_timeout_s)
    return VirtualBench(spec, db)


# -- socketcan: the ECU as its own process ---------------------------------------------------
def start_ecu_process(channel: str, recorder, db, timeout_s: float) -> subprocess.Popen:
    """``vcas ecu -i socketcan -c CHANNEL`` as a child process; returns once its first status
    frame is on the bus (frames before the run are recorded too: they were on the bus)."""
    cmd = [sys.executable, "-m", "vcas", "ecu", "-i", "socketcan", "-c", channel]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    status_id = db.get_message_by_name("BRAKE_ECU_STATUS").frame_id
    before = recorder.counts.get(status_id, 0)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = (proc.stderr.read() or "").strip().splitlines()
            raise BenchError(f"`{' '.join(cmd[2:])}` exited with {proc.returncode}: "
                             f"{err[-1] if err else 'no output'}")
        recorder.drain(0.0)
        if recorder.counts.get(status_id, 0) > before:
            return proc
        time.sleep(0.005)
    stop_ecu_process(proc)
    raise BenchError(f"`{' '.join(cmd[2:])}` sent no BRAKE_ECU_STATUS within {timeout_s:g} s")


def stop_ecu_process(proc: subprocess.Popen, recorder=None, now_s: float = 0.0) -> int | None:
    """SIGTERM (after SIGCONT, for a SIGSTOPped ECU) and wait, recording meanwhile; returns the
    number of status frames the process says it sent (its summary line), None if it did not."""
    out = ""
    try:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)  # a stopped process cannot handle SIGTERM
            proc.terminate()
        deadline = time.monotonic() + 5.0
        while proc.poll() is None and time.monotonic() < deadline:
            if recorder is not None and not recorder.closed:
                recorder.drain(now_s)
            time.sleep(0.005)
        if proc.poll() is None:
            proc.kill()
        out, _ = proc.communicate(timeout=5)
        if recorder is not None and not recorder.closed:
            time.sleep(0.01)  # its last frames are in the kernel by now
            recorder.drain(now_s)
    except (OSError, ValueError, subprocess.TimeoutExpired):
        pass
    m = re.search(r"(\d+) status frames sent", out or "")
    return int(m.group(1)) if m else None
