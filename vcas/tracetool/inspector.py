"""``vcas trace inspect``: one streaming pass over a log -> a :class:`TraceReport`.

Data flow: :func:`~vcas.tracetool.readers.open_trace` yields frames -> per (channel, frame id)
a stream object keeps counters and bounded example lists -> :class:`TraceReport` (rendered as a
table by :mod:`vcas.tracetool.report` or as one JSON document). Memory depends on the number of
distinct ids and on the configured example/event caps, never on the length of the trace.

Per message the DBC knows (``GenMsgCycleTime`` = T, when it has one):

* intervals between consecutive frames: count, mean, p99, max (p99 from the log histogram of
  :mod:`vcas.tracetool.stats`, +0.068 % resolution). An interval longer than 3 cycles
  (``gap_cycles``) is a *gap*, judged at (3 + 0.5) T so that timestamp jitter cannot flip it:
  3 or more consecutive frames missing. Gaps are listed and left out of mean and p99 (``max``
  includes them). With ``tail_gaps``, a message that falls silent longer than that before the
  last frame of the trace gets a gap ending at the trace end; with ``head_gaps``, symmetrically,
  a message whose first frame comes longer than that after the first frame of the trace (any
  id) gets a gap from the trace start (``from_trace_start``): frames lost at the start of a
  recording (a fault at t = 0, a node that boots late) are as real as those lost at its end.
  For these edge gaps ``missing_frames_est`` is round(dt / T): only one end is a frame.
* cycle violations: ``mean`` when the gap-free mean is outside T * (1 +- mean_tolerance)
  (10 %), ``p99`` when p99 > p99_limit_cycles * T (1.5 T).
* DLC mismatch: payload length != the DBC length. Such a frame is not E2E-checked or decoded.
* E2E (only messages with ``E2E_DataIDList``): a CRC error is counted and the frame is not
  used further; for a CRC-valid frame the counter is compared with the reference counter (the
  last CRC-valid, non-repeated frame, as AUTOSAR does) and with the time dt since the previous
  CRC-valid frame:

      delta = (counter - reference) mod 16,  n = round(dt / T),
      b = frames of this id discarded (CRC error, wrong DLC) since the previous valid frame
      delta == 1 or delta - 1 == b (mod 16)       -> OK (the jump is the discarded frames)
      n >= 2 and (n > 16 or |delta - n mod 16|_16 <= 1)
                                                  -> frames missing from the log: the elapsed
                                                     time explains the jump; lost_frames += the
                                                     count = delta - 1 (mod 16) nearest n - 1,
                                                     less b
      2 <= delta <= max_delta_counter             -> OKSOMELOST: lost_frames += delta - 1 - b,
                                                     tolerated as the AUTOSAR receiver does
      delta == 0                                  -> REPEATED (stuck counter)
      otherwise                                   -> WRONGSEQUENCE (counter jumped on time)

  The max_delta_counter row (default 2, as ``dbc.e2e.E2EConfig`` and the brake ECU) matters
  where time cannot explain the jump: a frame lost next to an extra frame (VCAS_BRAKE_REQUEST
  sends one at once on every REQUEST_MODE change, between two cyclic ones) leaves an interval
  of one cycle or less around a counter jump of 2. A jump the receiver would not tolerate, on
  time, stays a WRONGSEQUENCE.

  A second transmitter on the same id shows as interleaved counter sequences: a frame whose
  counter does not follow the previous frame but follows the one before it, while the previous
  frame did not follow that one either (..., c, x, c+1, ...); counted as ``interleaved``.
* missing messages: in a V-CAS trace (one holding frames of at least one message of our
  contract, ``dbc.REQUIRED_SIGNALS``) each contract message the DBCs define that never appears
  is a violation (``missing_messages``): the four make one system, and a silent ECU from the
  first frame on is otherwise only "not in the trace". Other DBC messages that never appear
  stay informational (``absent_messages``, which lists both): a foreign DBC describes far more
  messages than one bus carries.
* unknown ids (not in any DBC) are counted per id and are not a violation unless
  ``strict_unknown``.
* for vcas traces the brake timeline (:mod:`vcas.tracetool.timeline`).

For every (channel, id), known or unknown (``timing``, ``payload`` in the report; README
"Timing and payloads of every id"): all intervals in an :class:`IntervalStats` (mean, median,
p5/p95/p99 as tight upper bounds, see :mod:`vcas.tracetool.stats`), the largest interval and
where it ended, the DBC cycle or one guessed from the median (:func:`guess_cycle_ms`) with the
intervals over (gap_cycles + 0.5) of it, the DLCs, distinct payloads (at most MAX_PAYLOADS
remembered) and a mask of the bytes that change. Per channel the bus load
(:mod:`vcas.tracetool.busload`), the bitrate from :func:`resolve_bitrate`.

The hot loop (:meth:`Inspector.run`) looks each payload up once per frame in its id's payload
dictionary: the bits on the wire, the CRC verdict and the timeline signals are computed once per
distinct payload.
"""
from __future__ import annotations

import dataclasses

import math
import os
from dataclasses import dataclass, field

from dbc import REQUIRED_SIGNALS
from dbc import e2e as e2e_mod

from .busload import LoadMeter, frame_bits
from .codec import E2EChecker, SignalExtractor
from .dbcs import EXT_FLAG, VCAS_TIMELINE, DbcSet, load_dbcs
from .readers import TraceReader, open_trace
from .stats import _LOG2_FLOOR, _SCALE, FLOOR_S, RELATIVE_RESOLUTION, IntervalStats

_log2 = math.log2
from .timeline import BrakeTimeline

__all__ = ["SCHEMA_ID", "InspectConfig", "TraceReport", "inspect_trace"]

SCHEMA_ID = "vcas.trace.inspect/2"

#: the cycle times a cycle is guessed from for ids without one in a DBC (ms)
NOMINAL_CYCLES_MS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
#: distinct payloads remembered per id (with their bit count); more and ``distinct_capped``
MAX_PAYLOADS = 4096
#: the bitrate assumed for a channel when neither --bitrate nor a DBC gives one
DEFAULT_BITRATE_BPS = 500_000


@dataclass(frozen=True, slots=True)
class InspectConfig:
    gap_cycles: float = 3.0  # an interval longer than this many cycle times (judged at +0.5) is a gap
    mean_tolerance: float = 0.10  # allowed relative deviation of the gap-free mean interval
    p99_limit_cycles: float = 1.5  # p99 interval above this many cycle times is a violation
    decel_fraction: float = 0.9  # "reached the requested deceleration" threshold
    tail_gaps: bool = True  # silence from a message's last frame to the trace end is a gap
    head_gaps: bool = True  # silence from the trace's first frame to a message's first is a gap
    max_delta_counter: int = 2  # E2E counter jump tolerated as lost frames (dbc.e2e.E2EConfig)
    strict_unknown: bool = False  # count unknown ids as violations
    max_examples: int = 5  # examples kept per message and kind
    max_timeline_events: int = 1000
    max_unknown_ids: int = 4096  # distinct unknown ids tracked one by one; more are pooled
    # bit/s per channel name (None: every channel without its own entry); unset: the DBC's
    # Baudrate, else DEFAULT_BITRATE_BPS (then a warning)
    bitrates: tuple = ()

    def __post_init__(self) -> None:
        if not self.gap_cycles > 1:
            raise ValueError("gap_cycles must be > 1")
        if not 0 < self.mean_tolerance < 1:
            raise ValueError("mean_tolerance must lie in (0, 1)")
        if not self.p99_limit_cycles > 1:
            raise ValueError("p99_limit_cycles must be > 1")
        if not 0 < self.decel_fraction <= 1:
            raise ValueError("decel_fraction must lie in (0, 1]")
        if not 1 <= self.max_delta_counter <= 14:
            raise ValueError("max_delta_counter must lie in 1..14")
        if self.max_examples < 0 or self.max_timeline_events < 0 or self.max_unknown_ids < 1:
            raise ValueError("caps must be >= 0 (max_unknown_ids >= 1)")
        for _ch, bps in self.bitrates:
            if not 10_000 <= bps <= 8_000_000:
                raise ValueError(f"bitrate must lie in 10000..8000000 bit/s, got {bps}")


def _ms(x: float | None) -> float | None:
    return None if x is None else round(x * 1000.0, 6)


def _hex(aid: int, ext: bool) -> str:
    return f"0x{aid:08X}" if ext else f"0x{aid:03X}"


def guess_cycle_ms(median_ms: float | None) -> float | None:
    """The nominal cycle nearest the median period, by ratio (log scale): 14 ms -> 10 ms,
    16 ms -> 20 ms, 7 ms -> 5 ms; None without intervals."""
    if median_ms is None or median_ms <= 0:
        return None
    return min(NOMINAL_CYCLES_MS, key=lambda c: abs(math.log(median_ms / c)))


def resolve_bitrate(dbcs: DbcSet, bitrates, channel, keys) -> tuple[int, str]:
    """(bit/s, where from) for one channel: ``--bitrate CHANNEL=BPS``, else ``--bitrate BPS``,
    else the Baudrate of the first DBC (in --dbc order) that defines an id seen on the channel
    (frame keys ``keys``), else of any DBC, else DEFAULT_BITRATE_BPS ("assumed")."""
    for ch, bps in bitrates:
        if ch is not None and ch == channel:
            return bps, "option"
    for ch, bps in bitrates:
        if ch is None:
            return bps, "option"
    by_path = dbcs.baudrates()
    for path, bps in by_path.items():
        if bps and any(dbcs.source_of_key(k) == path for k in keys):
            return bps, "dbc"
    for bps in by_path.values():
        if bps:
            return bps, "dbc"
    return DEFAULT_BITRATE_BPS, "assumed"


class _Base:
    """Timing and payload state every (channel, id) keeps, known to a DBC or not."""

    __slots__ = ("channel", "count", "first_ts", "first_line", "last_ts", "max_dt", "max_dt_end",
                 "max_dt_line", "stats", "backwards", "payloads", "dlcs", "first_payload",
                 "first_len", "changed", "capped", "meter", "aid", "ext")

    def _init_base(self, channel, aid, ext, meter) -> None:
        self.channel, self.aid, self.ext, self.meter = channel, aid, ext, meter
        self.count = 0
        self.first_ts = self.last_ts = None
        self.first_line = None
        self.max_dt = None
        self.max_dt_end = self.max_dt_line = None
        self.stats = IntervalStats()
        self.backwards = 0
        self.payloads: dict = {}  # payload -> bits on the wire
        self.dlcs: set = set()
        self.first_payload = None
        self.first_len = 0
        self.changed = 0
        self.capped = False

    def new_payload(self, data: bytes, fd: bool) -> int:
        """A payload not seen before (the slow path): its bits on the wire, DLC, changed bytes."""
        bits = frame_bits(self.aid, self.ext, data, fd=fd)
        n = len(data)
        self.dlcs.add(n)
        v = int.from_bytes(data, "little")
        if self.first_payload is None:
            self.first_payload, self.first_len = v, n
        else:
            self.changed |= v ^ self.first_payload
            if n != self.first_len:  # bytes present in one payload and not in another
                lo, hi = min(n, self.first_len), max(n, self.first_len)
                self.changed |= ((1 << 8 * (hi - lo)) - 1) << 8 * lo
        pl = self.payloads
        if len(pl) >= MAX_PAYLOADS:
            # remembered payloads only speed up the bit count: start again, count stays capped
            pl.clear()
            self.capped = True
        pl[data] = bits
        return bits

    def timing(self, stats: IntervalStats, cycle_ms: float | None, gap_cycles: float,
               dbc_gaps: int | None) -> dict:
        mean = stats.mean
        p5, p50, p95, p99 = stats.quantiles((0.05, 0.5, 0.95, 0.99))
        source = "dbc" if cycle_ms else None
        nominal = cycle_ms
        if not nominal:
            nominal = guess_cycle_ms(None if p50 is None else p50 * 1000.0)
            source = "guessed" if nominal else None
        if dbc_gaps is not None:
            gaps = dbc_gaps
        elif nominal:
            gaps = stats.count_above((gap_cycles + 0.5) * nominal / 1000.0)
        else:
            gaps = None
        largest = None
        if self.max_dt is not None:
            largest = {"duration_ms": _ms(self.max_dt), "start_s": round(self.max_dt_end - self.max_dt, 6),
                       "end_s": self.max_dt_end, "line": self.max_dt_line}
        return {"intervals": stats.count, "mean_ms": _ms(mean), "median_ms": _ms(p50),
                "p5_ms": _ms(p5), "p95_ms": _ms(p95), "p99_ms": _ms(p99),
                "min_ms": _ms(stats.min) if stats.count else None, "max_ms": _ms(self.max_dt),
                "largest_gap": largest, "nominal_cycle_ms": nominal, "nominal_from": source,
                "gap_threshold_ms": _ms((gap_cycles + 0.5) * nominal / 1000.0) if nominal else None,
                "gaps": gaps, "timestamps_backwards": self.backwards}

    def payload_report(self) -> dict:
        n = max(self.dlcs) if self.dlcs else 0
        changing = [i for i in range(n) if (self.changed >> 8 * i) & 0xFF]
        return {"dlc_values": sorted(self.dlcs),
                "distinct": MAX_PAYLOADS if self.capped else len(self.payloads),
                "distinct_capped": self.capped,
                "changing_bytes": changing,
                "changing_bytes_mask": sum(1 << i for i in changing)}


class _Stream(_Base):
    """State of one (channel, id) the DBC knows."""

    __slots__ = ("msg", "source", "cfg", "cycle_s", "gap_s", "length", "gaps", "gap_stats",
                 "gap_examples", "dlc_count", "dlc_examples", "e2e", "e2e_checked", "crc_errors",
                 "repeated", "wrong_sequence", "lost", "interleaved", "e2e_examples", "ref_counter",
                 "prev_ts", "c1", "c2", "bad", "sink", "extract", "checked")

    def __init__(self, channel, msg, source, cfg: InspectConfig, e2e_checker, sink=None,
                 extract=None, meter=None) -> None:
        self._init_base(channel, msg.frame_id, msg.is_extended_frame, meter)
        self.msg, self.source, self.cfg = msg, source, cfg
        self.gap_stats = IntervalStats()
        self.checked: dict = {}  # payload -> (CRC ok, timeline signal values or None)
        self.cycle_s = msg.cycle_time / 1000.0 if msg.cycle_time else None
        # judged half a cycle above N*T so that timestamp jitter cannot decide: with N = 3 a gap
        # means at least 3 consecutive frames missing (an interval of about 4 T or more)
        self.gap_s = self.cycle_s * (cfg.gap_cycles + 0.5) if self.cycle_s else None
        self.length = msg.length
        self.gaps = 0
        self.gap_examples: list[dict] = []
        self.dlc_count = 0
        self.dlc_examples: list[dict] = []
        self.e2e = e2e_checker
        self.e2e_checked = self.crc_errors = self.repeated = self.wrong_sequence = 0
        self.lost = self.interleaved = 0
        self.e2e_examples: list[dict] = []
        self.ref_counter = self.prev_ts = None
        self.c1 = self.c2 = None
        self.bad = 0  # frames discarded (CRC, DLC) since the previous CRC-valid frame
        self.sink, self.extract = sink, extract

    def feed(self, ts, data, line) -> None:
        self.count += 1
        if ts is not None:
            last = self.last_ts
            if last is None:
                self.first_ts, self.first_line = ts, line
            else:
                dt = ts - last
                if dt < 0:
                    self.backwards += 1
                else:
                    if self.max_dt is None or dt > self.max_dt:
                        self.max_dt, self.max_dt_end, self.max_dt_line = dt, ts, line
                    gap = self.gap_s
                    if gap is not None and dt > gap:
                        self.gap_stats.add(dt)
                        self._gap(last, ts, line)
                    else:  # IntervalStats.add, inlined (the hot loop)
                        st = self.stats
                        st.count += 1
                        st.total += dt
                        if dt > st.max:
                            st.max = dt
                        if dt < st.min:
                            st.min = dt
                        b = int((_log2(dt) - _LOG2_FLOOR) * _SCALE) if dt >= FLOOR_S else -1
                        h = st.hist
                        h[b] = h.get(b, 0) + 1
            self.last_ts = ts
        if len(data) != self.length:
            self.dlc_count += 1
            if len(self.dlc_examples) < self.cfg.max_examples:
                self.dlc_examples.append({"t_s": ts, "line": line, "dlc": len(data)})
            self.bad += 1
            return
        # the CRC verdict and the timeline's signals depend on the payload alone: once per
        # distinct payload (bounded like the payload memory)
        known = self.checked.get(data)
        if known is None:
            known = self._check(data)
        ok, values = known
        if self.e2e is not None:
            self.e2e_checked += 1
            if not ok:
                self.crc_errors += 1
                self.bad += 1
                self._e2e_example("crc", ts, line, data[1] & 0x0F)
                return
            self._counter(ts, data[1] & 0x0F, line)
        if values is not None and ts is not None:
            self.sink(ts, values, line)

    def _check(self, data: bytes) -> tuple:
        ok = self.e2e.check(data) if self.e2e is not None else True
        values = self.extract(data) if (ok and self.sink is not None) else None
        if len(self.checked) >= MAX_PAYLOADS:
            self.checked.clear()
        known = self.checked[data] = (ok, values)
        return known

    def _gap(self, start, end, line, to_end=False, from_start=False) -> None:
        self.gaps += 1
        dt = end - start
        # between two frames of this id: n intervals, n - 1 frames missing; at a trace edge only
        # one end is a frame of this id and the other could have been one too: n missing
        edge = to_end or from_start
        ex = {"start_s": start, "end_s": end, "duration_ms": _ms(dt),
              "missing_frames_est": max(0, round(dt / self.cycle_s) - (0 if edge else 1)),
              "line": line, "from_trace_start": from_start, "to_trace_end": to_end}
        examples = self.gap_examples
        if from_start:
            # found only at close(), yet it is the earliest gap: keep the list in time order
            examples.insert(0, ex)
            del examples[self.cfg.max_examples:]
        elif len(examples) < self.cfg.max_examples:
            examples.append(ex)

    def _e2e_example(self, kind, ts, line, counter, detail=None) -> None:
        if len(self.e2e_examples) < self.cfg.max_examples:
            ex = {"kind": kind, "t_s": ts, "line": line, "counter": counter}
            if detail is not None:
                ex["previous_counter"] = detail
            self.e2e_examples.append(ex)

    def _counter(self, ts, c, line) -> None:
        ref = self.ref_counter
        repeated = False
        if ref is not None:
            delta = (c - ref) & 0x0F
            bad = self.bad
            if delta != 1 and (delta - 1 - bad) % 16:
                n = None
                if self.cycle_s and ts is not None and self.prev_ts is not None:
                    n = round((ts - self.prev_ts) / self.cycle_s)
                if n is not None and n >= 2 and (n > 16 or _circ16(delta, n) <= 1):
                    # frames missing from the log: the count congruent to the counter jump
                    # (mod 16) nearest to what the elapsed time says, less those seen as bad
                    est = n - 1
                    est += (delta - 1 - est + 8) % 16 - 8
                    self.lost += max(0, est - bad)
                elif 2 <= delta <= self.cfg.max_delta_counter:
                    # OKSOMELOST: a jump the AUTOSAR receiver tolerates, whatever the time says
                    # (a lost frame next to an immediate one leaves no longer interval)
                    self.lost += max(0, delta - 1 - bad)
                elif delta == 0:
                    self.repeated += 1
                    repeated = True
                    self._e2e_example("repeated", ts, line, c, ref)
                else:
                    self.wrong_sequence += 1
                    self._e2e_example("wrong_sequence", ts, line, c, ref)
        c1, c2 = self.c1, self.c2
        if (c1 is not None and c2 is not None and c != (c1 + 1) & 0x0F
                and c == (c2 + 1) & 0x0F and c1 != (c2 + 1) & 0x0F):
            self.interleaved += 1
        self.c2, self.c1 = c1, c
        self.prev_ts = ts
        self.bad = 0
        if not repeated:  # AUTOSAR: the reference follows every valid frame except repeats
            self.ref_counter = c

    def close(self, trace_start, trace_end) -> None:
        gap_s = self.gap_s
        if gap_s is None or self.first_ts is None:
            return
        if (self.cfg.head_gaps and trace_start is not None
                and self.first_ts - trace_start > gap_s):
            self._gap(trace_start, self.first_ts, self.first_line, from_start=True)
        if (self.cfg.tail_gaps and trace_end is not None
                and trace_end - self.last_ts > gap_s):
            self._gap(self.last_ts, trace_end, None, to_end=True)

    def report(self) -> "MessageReport":
        cfg = self.cfg
        st = self.stats
        violations = []
        T = self.cycle_s
        mean, p99 = st.mean, st.quantile(0.99)
        if T and st.count:
            if abs(mean - T) > cfg.mean_tolerance * T:
                violations.append("mean")
            if p99 > cfg.p99_limit_cycles * T:
                violations.append("p99")
        cycle = {
            "intervals": st.count, "mean_ms": _ms(mean), "p99_ms": _ms(p99),
            "min_ms": _ms(st.min) if st.count else None, "max_ms": _ms(self.max_dt),
            "timestamps_backwards": self.backwards, "violations": violations,
        }
        gaps = None
        if self.gap_s is not None:
            gaps = {"threshold_ms": _ms(self.gap_s), "count": self.gaps, "examples": self.gap_examples}
        e2e = None
        if self.e2e is not None:
            e2e = {"checked": self.e2e_checked, "crc_errors": self.crc_errors,
                   "repeated": self.repeated, "wrong_sequence": self.wrong_sequence,
                   "lost_frames": self.lost, "interleaved": self.interleaved,
                   "second_sender_suspected": self.interleaved > 0,
                   "examples": self.e2e_examples}
        dlc = {"expected": self.length, "mismatches": self.dlc_count, "examples": self.dlc_examples}
        dbc_cycle = self.msg.cycle_time or None
        timing = self.timing(st.merged(self.gap_stats), dbc_cycle, cfg.gap_cycles,
                             self.gap_stats.count if dbc_cycle else None)
        n_viol = (len(violations) + self.gaps + self.dlc_count
                  + (self.crc_errors + self.repeated + self.wrong_sequence if e2e else 0))
        m = self.msg
        return MessageReport(
            channel=self.channel, id=m.frame_id, id_hex=_hex(m.frame_id, m.is_extended_frame),
            extended=m.is_extended_frame, name=m.name, dbc=self.source, count=self.count,
            expected_cycle_ms=m.cycle_time or None, first_s=self.first_ts, last_s=self.last_ts,
            cycle=cycle, gaps=gaps, e2e=e2e, dlc=dlc, timing=timing,
            payload=self.payload_report(), violation_count=n_viol)


def _circ16(a: int, b: int) -> int:
    d = (a - b) % 16
    return min(d, 16 - d)


class _Unknown(_Base):
    """An id no DBC defines: timing and payloads only."""

    __slots__ = ("line",)

    def __init__(self, channel, aid, ext, meter=None) -> None:
        self._init_base(channel, aid, ext, meter)
        self.line = None

    def feed(self, ts, data, line) -> None:
        self.count += 1
        if self.line is None:
            self.line = line
        if ts is not None:
            last = self.last_ts
            if last is None:
                self.first_ts = ts
            else:
                dt = ts - last
                if dt < 0:
                    self.backwards += 1
                else:
                    if self.max_dt is None or dt > self.max_dt:
                        self.max_dt, self.max_dt_end, self.max_dt_line = dt, ts, line
                    self.stats.add(dt)
            self.last_ts = ts

    def close(self, trace_start, trace_end) -> None:
        pass


class _Pooled:
    """An unknown id beyond ``max_unknown_ids``: counted in the pool, its bits on its own
    channel."""

    __slots__ = ("own", "pool", "payloads", "meter")

    def __init__(self, own: _Unknown, pool: _Unknown) -> None:
        self.own, self.pool = own, pool
        self.payloads = own.payloads
        self.meter = own.meter

    def new_payload(self, data, fd):
        bits = self.own.new_payload(data, fd)
        if len(self.payloads) > 64:
            self.payloads.clear()
        return bits

    def feed(self, ts, data, line) -> None:
        self.pool.feed(ts, data, line)

    @property
    def count(self) -> int:
        return 0


@dataclass(frozen=True, slots=True)
class MessageReport:
    channel: str | None
    id: int
    id_hex: str
    extended: bool
    name: str
    dbc: str
    count: int
    expected_cycle_ms: float | None
    first_s: float | None
    last_s: float | None
    cycle: dict
    gaps: dict | None
    e2e: dict | None
    dlc: dict
    timing: dict
    payload: dict
    violation_count: int

    def to_dict(self) -> dict:
        return {f: getattr(self, f) for f in self.__dataclass_fields__}


@dataclass(frozen=True)
class TraceReport:
    """Everything ``inspect`` found. ``to_dict()`` is the ``--json`` document (schema
    ``vcas.trace.inspect/1``, JSON Schema in :mod:`vcas.tracetool.schema`)."""

    file: str
    format: str
    dbc: tuple[str, ...]
    frames: int
    timestamps: bool
    start_s: float | None
    end_s: float | None
    corrupt_lines: int
    corrupt_examples: tuple[dict, ...]
    error_frames: int
    remote_frames: int
    messages: tuple[MessageReport, ...]
    absent_messages: tuple[str, ...]
    missing_messages: tuple[dict, ...]
    unknown_frames: int
    unknown_ids: tuple[dict, ...]
    unknown_pooled_frames: int
    timeline: dict | None
    violations: dict
    warnings: tuple[str, ...] = ()
    config: dict = field(default_factory=dict)
    bus_load: tuple[dict, ...] = ()
    secoc: dict | None = None  # --key: vcas.tracetool.secoc.SecOCVerifier.result()

    @property
    def violation_count(self) -> int:
        return sum(self.violations.values())

    @property
    def duration_s(self) -> float | None:
        if self.start_s is None or self.end_s is None:
            return None
        return self.end_s - self.start_s

    def to_dict(self) -> dict:
        return {
            "schema": SCHEMA_ID,
            "file": self.file,
            "format": self.format,
            "dbc": list(self.dbc),
            "frames": self.frames,
            "timestamps": self.timestamps,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "duration_s": None if self.duration_s is None else round(self.duration_s, 6),
            "p99_resolution_pct": round(RELATIVE_RESOLUTION * 100, 4),
            "config": dict(self.config),
            "corrupt_lines": {"count": self.corrupt_lines, "examples": list(self.corrupt_examples)},
            "error_frames": self.error_frames,
            "remote_frames": self.remote_frames,
            "messages": [m.to_dict() for m in self.messages],
            "absent_messages": list(self.absent_messages),
            "missing_messages": [dict(m) for m in self.missing_messages],
            "unknown": {"frames": self.unknown_frames, "ids": list(self.unknown_ids),
                        "pooled_frames": self.unknown_pooled_frames},
            "timeline": self.timeline,
            "bus_load": [dict(b) for b in self.bus_load],
            "violations": dict(self.violations),
            "violation_count": self.violation_count,
            "warnings": list(self.warnings),
            **({"secoc": self.secoc} if self.secoc is not None else {}),
        }


class Inspector:
    """One pass over one trace. ``run(reader)`` then ``report(reader)``."""

    def __init__(self, dbcs: DbcSet, config: InspectConfig = InspectConfig()) -> None:
        self.dbcs = dbcs
        self.cfg = config
        self.streams: dict = {}
        self.unknown: dict = {}
        self.meters: dict = {}  # channel -> LoadMeter
        self.remote_bits: dict = {}
        self.pool = _Unknown(None, -1, False, self._meter(None))
        self.error_frames = 0
        self.remote_frames = 0
        self.start = self.end = None
        self.warnings: list[str] = list(dbcs.conflicts)
        self._e2e_cache: dict = {}
        self.timeline: BrakeTimeline | None = None
        self._sinks: dict = {}
        if dbcs.is_vcas:
            req = dbcs.message_by_name("VCAS_BRAKE_REQUEST")
            status = dbcs.message_by_name("BRAKE_ECU_STATUS")
            self.timeline = BrakeTimeline(req, status, decel_fraction=config.decel_fraction,
                                          max_events=config.max_timeline_events)
            tl = self.timeline
            self._sinks[req.name] = (lambda t, v, line: tl.on_request(t, v[0], v[1], line),
                                     SignalExtractor(req, VCAS_TIMELINE[req.name]))
            self._sinks[status.name] = (lambda t, v, line: tl.on_status(t, v[0], v[1], line),
                                        SignalExtractor(status, VCAS_TIMELINE[status.name]))

    def _checker(self, msg):
        if msg.name not in self._e2e_cache:
            try:
                ids = e2e_mod.data_id_list(msg)
                self._e2e_cache[msg.name] = E2EChecker(msg) if ids is not None else None
            except ValueError as exc:
                self.warnings.append(f"E2E not checked: {exc}")
                self._e2e_cache[msg.name] = None
        return self._e2e_cache[msg.name]

    def _meter(self, channel) -> LoadMeter:
        m = self.meters.get(channel)
        if m is None:
            m = self.meters[channel] = LoadMeter()
        return m

    def _new_stream(self, key, channel, aid, ext):
        msg = self.dbcs.lookup(aid, ext)
        meter = self._meter(channel)
        if msg is not None:
            sink, extract = self._sinks.get(msg.name, (None, None))
            s = _Stream(channel, msg, self.dbcs.source.get(msg.name, ""), self.cfg,
                        self._checker(msg), sink, extract, meter)
        elif len(self.unknown) < self.cfg.max_unknown_ids:
            s = _Unknown(channel, aid, ext, meter)
            self.unknown[key] = s
        else:
            s = _Pooled(_Unknown(channel, aid, ext, meter), self.pool)  # its bits, the pool's counts
        self.streams[key] = s
        return s

    def run(self, reader: TraceReader) -> None:
        streams = self.streams
        get = streams.get
        start = end = None
        err_frames = rtr_frames = 0
        for fr in reader:
            ts, aid, ext, data, ch, line, dlc, rtr, err, fd, _text = fr
            if err:
                err_frames += 1
                continue
            if rtr:
                rtr_frames += 1
                self._remote(ts, aid, ext, ch, dlc)
                continue
            key = (ch, aid | EXT_FLAG if ext else aid)
            s = get(key)
            if s is None:
                s = self._new_stream(key, ch, aid, ext)
            bits = s.payloads.get(data)
            if bits is None:
                bits = s.new_payload(data, fd)
            m = s.meter
            if ts is not None:
                w = int(ts * 100.0)  # the 10 ms bus-load window (busload.LoadMeter)
                if w == m.cur:
                    m.cur_bits += bits
                else:
                    m.roll(w, bits)
                if start is None or ts < start:
                    start = ts
                if end is None or ts > end:
                    end = ts
            else:
                m.untimed_bits += bits
            s.feed(ts, data, line)
        self.start, self.end = start, end
        self.error_frames, self.remote_frames = err_frames, rtr_frames

    def feed_one(self, fr) -> tuple[object, int]:
        """One frame, outside :meth:`run`'s inlined loop (the live monitor): -> (its stream or
        None for error/remote frames, its bits on the wire)."""
        ts, aid, ext, data, ch, line, dlc, rtr, err, fd, _text = fr
        if ts is not None:
            if self.start is None or ts < self.start:
                self.start = ts
            if self.end is None or ts > self.end:
                self.end = ts
        if err:
            self.error_frames += 1
            return None, 0
        if rtr:
            self.remote_frames += 1
            self._remote(ts, aid, ext, ch, dlc)
            return None, frame_bits(aid, ext, b"", remote=True, dlc=dlc)
        key = (ch, aid | EXT_FLAG if ext else aid)
        s = self.streams.get(key)
        if s is None:
            s = self._new_stream(key, ch, aid, ext)
        bits = s.payloads.get(data)
        if bits is None:
            bits = s.new_payload(data, fd)
        m = s.meter
        if ts is not None:
            w = int(ts * 100.0)
            if w == m.cur:
                m.cur_bits += bits
            else:
                m.roll(w, bits)
        else:
            m.untimed_bits += bits
        s.feed(ts, data, line)
        return s, bits

    def _remote(self, ts, aid, ext, ch, dlc) -> None:
        m = self._meter(ch)
        bits = frame_bits(aid, ext, b"", remote=True, dlc=dlc)
        if ts is None:
            m.untimed_bits += bits
            m.frames += 1
        else:
            m.add(ts, bits)  # counts the frame in m.frames: remote frames have no stream

    def _bitrate(self, channel, ids) -> tuple[int, str]:
        return resolve_bitrate(self.dbcs, self.cfg.bitrates, channel, ids)

    def _bus_load(self, streams) -> tuple[tuple[dict, ...], list[str]]:
        out, warnings = [], []
        ids_by_ch: dict = {}
        frames_by_ch: dict = {}
        for (ch, key), st in streams.items():
            ids_by_ch.setdefault(ch, set()).add(key)
            frames_by_ch[ch] = frames_by_ch.get(ch, 0) + st.count
        for ch in sorted(self.meters, key=str):
            m = self.meters[ch]
            if ch is None and not m.bits and not m.untimed_bits and not m.frames:
                continue
            m.finish()
            bps, source = self._bitrate(ch, ids_by_ch.get(ch, ()))
            if source == "assumed":
                warnings.append(f"bus load of channel {ch}: no --bitrate and no Baudrate in the "
                                f"DBC: {bps} bit/s assumed")
            d = {"channel": ch, "bitrate_bps": bps, "bitrate_from": source,
                 "frames": frames_by_ch.get(ch, 0) + m.frames, **m.summary(bps)}
            out.append(d)
        return tuple(out), warnings

    def report(self, reader: TraceReader) -> TraceReport:
        cfg = self.cfg
        known = [s for s in self.streams.values() if isinstance(s, _Stream)]
        for s in known:
            s.close(self.start, self.end)
        known.sort(key=lambda s: (str(s.channel), s.msg.is_extended_frame, s.msg.frame_id))
        messages = tuple(s.report() for s in known)
        seen = {s.msg.name for s in known}
        absent = tuple(sorted(m.name for db in self.dbcs.databases for m in db.messages
                              if m.cycle_time and m.name not in seen))
        missing = self._missing(seen)
        unknown = sorted(self.unknown.values(), key=lambda u: (str(u.channel), u.ext, u.aid))
        unknown_ids = tuple({"channel": u.channel, "id": u.aid, "id_hex": _hex(u.aid, u.ext),
                             "extended": u.ext, "count": u.count, "first_s": u.first_ts,
                             "last_s": u.last_ts, "first_line": u.line,
                             "timing": u.timing(u.stats, None, cfg.gap_cycles, None),
                             "payload": u.payload_report()} for u in unknown)
        unknown_frames = sum(u.count for u in unknown) + self.pool.count
        timeline = None
        if self.timeline is not None and reader.has_timestamps:
            self.timeline.finish()
            timeline = self.timeline.to_dict()
        e2e = [m.e2e for m in messages if m.e2e]
        violations = {
            "cycle": sum(len(m.cycle["violations"]) for m in messages),
            "gaps": sum(m.gaps["count"] for m in messages if m.gaps),
            "e2e_crc": sum(x["crc_errors"] for x in e2e),
            "e2e_repeated": sum(x["repeated"] for x in e2e),
            "e2e_wrong_sequence": sum(x["wrong_sequence"] for x in e2e),
            "dlc": sum(m.dlc["mismatches"] for m in messages),
            "missing_messages": len(missing),
            "corrupt_lines": reader.corrupt,
            "unknown_ids": (len(unknown) + (1 if self.pool.count else 0)) if cfg.strict_unknown else 0,
        }
        bus_load, load_warnings = self._bus_load(self.streams)
        warnings = list(self.warnings) + load_warnings
        if not reader.has_timestamps:
            warnings.append("the log has no timestamps (candump without -t): cycle times, gaps "
                            "and the brake timeline cannot be checked")
        if self.pool.count:
            warnings.append(f"more than {cfg.max_unknown_ids} distinct unknown ids: "
                            f"{self.pool.count} frames pooled")
        return TraceReport(
            file=str(reader.path), format=reader.format,
            dbc=tuple(str(p) for p in self.dbcs.paths), frames=reader.frames,
            timestamps=reader.has_timestamps, start_s=self.start, end_s=self.end,
            corrupt_lines=reader.corrupt,
            corrupt_examples=tuple(c._asdict() for c in reader.corrupt_examples),
            error_frames=self.error_frames, remote_frames=self.remote_frames,
            messages=messages, absent_messages=absent, missing_messages=missing,
            unknown_frames=unknown_frames,
            unknown_ids=unknown_ids, unknown_pooled_frames=self.pool.count, timeline=timeline,
            violations=violations, warnings=tuple(warnings),
            config={"gap_cycles": cfg.gap_cycles, "mean_tolerance": cfg.mean_tolerance,
                    "p99_limit_cycles": cfg.p99_limit_cycles, "decel_fraction": cfg.decel_fraction,
                    "tail_gaps": cfg.tail_gaps, "head_gaps": cfg.head_gaps,
                    "max_delta_counter": cfg.max_delta_counter,
                    "strict_unknown": cfg.strict_unknown},
            bus_load=bus_load)

    def _missing(self, seen: set) -> tuple[dict, ...]:
        """The contract messages (``dbc.REQUIRED_SIGNALS``) the DBCs define and the trace lacks,
        when it is a V-CAS trace: one with a frame of at least one of them. A trace of another
        bus (merged DBCs, none of our frames) owes us nothing."""
        if not seen & set(REQUIRED_SIGNALS):
            return ()
        out = []
        for name in REQUIRED_SIGNALS:
            m = self.dbcs.message_by_name(name)
            # a message whose id another DBC claimed first (a listed conflict) gets no frames
            if (m is None or name in seen
                    or self.dbcs.lookup(m.frame_id, m.is_extended_frame) is not m):
                continue
            out.append({"name": name, "id": m.frame_id,
                        "id_hex": _hex(m.frame_id, m.is_extended_frame),
                        "extended": m.is_extended_frame, "dbc": self.dbcs.source.get(name, ""),
                        "expected_cycle_ms": m.cycle_time or None})
        return tuple(sorted(out, key=lambda d: (d["extended"], d["id"])))


class _Tee:
    """A reader whose frames also go to ``sink`` (one pass: stdin cannot be read twice)."""

    def __init__(self, reader, sink) -> None:
        self._reader, self._sink = reader, sink

    def __iter__(self):
        feed = self._sink
        for fr in self._reader:
            feed(fr)
            yield fr

    def __getattr__(self, name):
        return getattr(self._reader, name)


def inspect_trace(path: str | os.PathLike, dbcs: DbcSet | None = None,
                  config: InspectConfig = InspectConfig(), key_file=None) -> TraceReport:
    """Inspect one log (any supported format) against the DBCs (default: ours). ``key_file``
    (``--key``): also verify every SecOC authenticator and freshness value
    (:mod:`vcas.tracetool.secoc`); each failure is a ``secoc`` violation."""
    dbcs = dbcs if dbcs is not None else load_dbcs()
    verifier = None
    if key_file is not None:
        from vcas.tracetool.secoc import SecOCVerifier

        verifier = SecOCVerifier(dbcs, key_file)  # a bad key is refused before the trace is read
    reader = open_trace(path)
    ins = Inspector(dbcs, config)
    ins.run(_Tee(reader, verifier.feed) if verifier is not None else reader)
    report = ins.report(reader)
    if verifier is None:
        return report
    sec = verifier.result()
    return dataclasses.replace(report, secoc=sec,
                               violations={**report.violations, "secoc": sec["failures"]})
