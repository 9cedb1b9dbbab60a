"""The bench's bus recorder: every frame that was on the bus -> a trace file, counts, E2E check.

Where this sits: a passive node on the HIL bus (its own bus object, it never transmits). Each
simulation step the runner drains it: every frame goes to a python-can writer chosen by suffix
(candump ``.log`` by default, ``.asc``, ``.blf``, ...) with the simulated time as its timestamp,
is counted per arbitration id, and is checked the way any tool can check it from the DBC alone:
the E2E Profile 2 CRC with the message's ``E2E_DataIDList`` and the counter sequence
(+1 per frame, mod 16, judged as an AUTOSAR receiver would: :class:`E2ETraceCheck`). Request and
status frames are decoded for the run's timeline.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import can

from dbc.e2e import check_crc, counter_of, data_id_list
from vcas.tracetool.convert import NUMBERED_CHANNEL_SUFFIXES, ChannelNumbers
from vcas.tracetool.readers import asammdf_problem, log_suffix, suffix_error

__all__ = ["E2ETraceCheck", "Recorder", "TRACE_SUFFIXES", "read_trace", "trace_name_problem"]

#: suffixes python-can writes (``can.Logger``); .log = candump -L format; text formats may add
#: .gz (``trace.log.gz``: python-can's gzip convention, read back by ``vcas trace``)
TRACE_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mf4")  # .mf4: the mf4 extra


def trace_name_problem(name: str | Path) -> str | None:
    """Why the recorder cannot write a trace of this name (a suffix it has no writer for, MF4
    without asammdf), as one line; None when it can."""
    problem = suffix_error(name, TRACE_SUFFIXES, what="cannot write suffix")
    if problem is None and log_suffix(name)[0] == ".mf4":
        problem = asammdf_problem(name, "writing")
    return problem


class E2ETraceCheck:
    """Streaming E2E verification of recorded frames, per E2E-protected message of the DBC.

    Per frame, as the AUTOSAR E2E Profile 2 receiver (``E2E_P02Check``) would judge it if it ran
    once per cycle of the message (DBC ``GenMsgCycleTime`` T) with ``MaxDeltaCounterInit`` =
    ``max_delta_counter - 1``:

    * CRC wrong (or wrong length): an error (``crc_errors``); the frame is not used further.
    * the counter reference follows every CRC-valid frame except a repeat, as in AUTOSAR;
      ``delta = (counter - reference) mod 16``.
    * AUTOSAR raises the receiver's tolerance by one with every check that brought no valid
      frame (a CRC-invalid frame, or a cycle without any frame): here ``allowed = min(15,
      max_delta_counter - 1 + max(b + 1, n))`` with ``b`` the CRC-invalid frames and
      ``n = round(dt / T)`` the cycles since the reference frame.
    * delta 0: REPEATED (error); 1: OK; 2..allowed: OKSOMELOST (tolerated; ``lost`` += the frames
      missing from the bus, the count congruent to delta - 1 nearest the elapsed time, less the
      CRC-invalid ones, which were on the bus); > allowed: WRONGSEQUENCE (error).

    So a CRC error costs exactly one error (the valid frame after it is in sequence: its jump is
    the discarded frame), and frames that never reached the bus (drop, drop-burst) cost none: the
    elapsed time explains the jump. ``vcas trace inspect`` counts the same CRC, REPEATED and
    lost frames for every bench fault (tested): both tolerate a jump of 2 even with no time for a
    missing frame (a dropped event frame, sent between two cyclic ones), as the AUTOSAR receiver
    and the brake ECU do (``max_delta_counter`` 2).
    """

    def __init__(self, db, max_delta_counter: int = 2) -> None:
        self._msgs = {m.frame_id: m for m in db.messages if data_id_list(m) is not None}
        self._cycle_s = {aid: (m.cycle_time / 1000.0 if m.cycle_time else None)
                         for aid, m in self._msgs.items()}
        # per id: (reference counter, its timestamp, CRC-invalid frames since)
        self._last: dict[int, int] = {}
        self._ref_ts: dict[int, float | None] = {}
        self._bad: Counter = Counter()
        self.max_delta = max_delta_counter
        self.frames: Counter = Counter()
        self.crc_errors: Counter = Counter()  # message name -> frames with a wrong CRC
        self.repeated: Counter = Counter()  # counter did not advance
        self.wrong_sequence: Counter = Counter()  # counter jumped beyond the tolerance
        self.lost: Counter = Counter()  # frames missing from the bus in tolerated jumps
        # the CRC is a pure function of the payload, and with steady signals a payload repeats
        # every 16 frames: remember the verdicts (bounded)
        self._crc_ok: dict[tuple[int, bytes], bool] = {}

    def feed(self, msg: can.Message) -> bool:
        """Check one frame; True when it is an E2E message whose CRC is right."""
        aid = msg.arbitration_id
        m = self._msgs.get(aid)
        if m is None or msg.is_extended_id:
            return False
        data = bytes(msg.data)
        name = m.name
        self.frames[name] += 1
        key = (aid, data)
        ok = self._crc_ok.get(key)
        if ok is None:
            ok = len(data) == m.length and check_crc(m, data)
            if len(self._crc_ok) > 8192:
                self._crc_ok.clear()
            self._crc_ok[key] = ok
        if not ok:
            self.crc_errors[name] += 1
            self._bad[aid] += 1
            return False
        c = counter_of(data)
        ts = msg.timestamp
        last = self._last.get(aid)
        if last is not None:
            delta = (c - last) % 16
            if delta == 0:
                self.repeated[name] += 1
                return True  # the reference (and its time) stays: AUTOSAR ignores a repeat
            bad = self._bad[aid]
            n = 1
            cycle, ref_ts = self._cycle_s[aid], self._ref_ts.get(aid)
            if cycle and ts is not None and ref_ts is not None:
                n = max(1, round((ts - ref_ts) / cycle))
            allowed = min(15, self.max_delta - 1 + max(bad + 1, n))
            if delta > allowed:
                self.wrong_sequence[name] += 1
            elif delta > 1:
                est = delta - 1
                if n > 1:  # the count congruent to delta - 1 (mod 16) nearest the elapsed time
                    est = n - 1 + (delta - 1 - (n - 1) + 8) % 16 - 8
                self.lost[name] += max(0, est - bad)
        self._last[aid] = c
        self._ref_ts[aid] = ts
        self._bad[aid] = 0
        return True

    @property
    def total_errors(self) -> int:
        return sum(self.crc_errors.values()) + sum(self.repeated.values()) \
            + sum(self.wrong_sequence.values())

    def summary(self) -> dict:
        return {n: {"frames": self.frames[n], "crc_errors": self.crc_errors[n],
                    "repeated": self.repeated[n], "wrong_sequence": self.wrong_sequence[n],
                    "lost_tolerated": self.lost[n]} for n in sorted(self.frames)}


class Recorder:
    """Drains a listen-only bus into a trace file; ``timestamp(msg)`` maps a frame to sim time."""

    def __init__(self, bus: can.BusABC, path: str | Path, db, *, timestamp=None,
                 channel_name: str | None = None) -> None:
        self.bus = bus
        self.path = Path(path)
        problem = trace_name_problem(self.path.name)
        if problem:
            raise ValueError(problem)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = can.Logger(str(self.path))  # .gz: python-can opens a gzip stream
        self._timestamp = timestamp
        self._channel = channel_name
        # ASC/BLF/TRC store channel numbers: a virtual channel "vcas-hil-<hex>" ending in
        # digits would otherwise become a number too big for BLF's 16-bit field
        self._numbers = (ChannelNumbers() if log_suffix(self.path)[0] in NUMBERED_CHANNEL_SUFFIXES
                         else None)
        self.db = db
        self.e2e = E2ETraceCheck(db)
        self.counts: Counter = Counter()  # arbitration id -> frames recorded
        self._req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
        self._st = db.get_message_by_name("BRAKE_ECU_STATUS")
        self._hb = db.get_message_by_name("VCAS_HEARTBEAT")
        # callbacks get the run's time: trace time minus this (socketcan traces start earlier)
        self.time_offset_s = 0.0
        self.on_request = None  # callback(t_s, decoded signals) for CRC-valid requests
        self.on_status = None
        self.on_heartbeat = None
        # frames received with this channel (hil.bus.VirtualBench.open_sender: the attacker's)
        # are recorded and E2E-checked like every frame, but not given to the callbacks: the
        # report's requests are the gateway's
        self.exclude_channel: str | None = None
        self.excluded = 0
        self.closed = False
        self._decoded: dict = {}

    def drain(self, now_s: float) -> int:
        n = 0
        while True:
            msg = self.bus.recv(0)
            if msg is None:
                return n
            n += 1
            foreign = self.exclude_channel is not None and msg.channel == self.exclude_channel
            if self._timestamp is not None:
                msg.timestamp = self._timestamp(msg, now_s)
            if self._channel is not None:
                msg.channel = self._channel
            if self._numbers is not None:
                msg.channel = self._numbers(msg.channel)
            self.writer.on_message_received(msg)
            self.counts[msg.arbitration_id] += 1
            if not self.e2e.feed(msg):
                continue  # only frames whose CRC checks are decoded for the timeline
            if foreign:
                self.excluded += 1
                continue
            aid = msg.arbitration_id
            for m, cb in ((self._req, self.on_request), (self._st, self.on_status),
                          (self._hb, self.on_heartbeat)):
                if aid == m.frame_id:
                    if cb is not None:
                        cb(msg.timestamp - self.time_offset_s, self._decode(m, bytes(msg.data)))
                    break

    def _decode(self, m, data: bytes) -> dict:
        """Signals of a CRC-checked frame. Frames that differ only in CRC and COUNTER (byte 0 and
        the low nibble of byte 1, E2E Profile 2) carry the same signals: decode those once."""
        key = (m.frame_id, data[1] & 0xF0, data[2:])
        sig = self._decoded.get(key)
        if sig is None:
            sig = m.decode(data, decode_choices=False)
            if len(self._decoded) > 4096:
                self._decoded.clear()
            self._decoded[key] = sig
        return sig

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.writer.stop()


def read_trace(path: str | Path) -> list[can.Message]:
    """Every frame of a trace file (python-can reader by suffix)."""
    return list(can.LogReader(str(path)))
