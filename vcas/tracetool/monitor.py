"""``vcas trace monitor``: a live view of a CAN bus, decoded by the DBCs, refreshed in place.

Frames come from a ``recv(timeout_s)`` callable (python-can's ``Bus.recv``; the CLI opens the
bus, so this module needs no bus code) and go through the same :class:`Inspector` as
``vcas trace inspect``, so the counters are the inspector's: E2E CRC errors, repeated counters,
wrong sequences, DLC mismatches and gaps (intervals over (3 + 0.5) cycles). Per message the
view shows the rate over the last refresh interval, the age of the last frame, the E2E status
of the last frame with the error counts, and its decoded signals; below, the bus load over the
last interval, the brake timeline so far (vcas DBC) and the violation counter.

On a terminal the view is redrawn in place (ANSI: cursor home, clear to the end) every
``interval_s``; when the output is not a terminal (a pipe, a file, a CI log) each refresh is
printed as a plain block under a ``--- t = ... s ---`` line. ``log`` receives every block as
printed in plain form. Ctrl-C (or SIGTERM) ends the loop; the last view is printed in plain form with a
summary line, so what the user saw stays on the screen.
"""
from __future__ import annotations

import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass

from cantools.database.errors import DecodeError

from .dbcs import EXT_FLAG, DbcSet
from .inspector import InspectConfig, Inspector, _Stream, _hex
from .readers import TraceFrame

__all__ = ["Monitor", "MonitorResult", "run_monitor"]

CLEAR = "\x1b[H\x1b[J"  # cursor home, clear to the end of the screen
HIDE_CURSOR, SHOW_CURSOR = "\x1b[?25l", "\x1b[?25h"
TIMELINE_LINES = 8


@dataclass(frozen=True)
class MonitorResult:
    frames: int
    violations: int
    duration_s: float
    refreshes: int
    interrupted: bool


class _Row:
    __slots__ = ("prev_count", "rate_hz", "data", "ts", "status", "last_error")

    def __init__(self) -> None:
        self.prev_count = 0
        self.rate_hz = 0.0
        self.data = b""
        self.ts = None
        self.status = "-"
        self.last_error = None


class Monitor:
    """The state behind the view: feed frames, then :meth:`render` lines."""

    def __init__(self, dbcs: DbcSet, config: InspectConfig = InspectConfig(),
                 bitrate_bps: int | None = None) -> None:
        self.dbcs = dbcs
        self.ins = Inspector(dbcs, config)
        self.rows: dict = {}
        self.frames = 0
        self.bits = 0
        self.prev_bits = 0
        self.load_pct: float | None = None
        self.t_prev: float | None = None
        self.line = 0
        bps = bitrate_bps
        if bps is None:
            rates = [b for b in dbcs.baudrates().values() if b]
            bps = rates[0] if rates else None
        self.bitrate_bps = bps

    def feed(self, fr: TraceFrame) -> None:
        self.line += 1
        key = (fr.channel, fr.arbitration_id | EXT_FLAG if fr.is_extended_id else fr.arbitration_id)
        before = _counters(self.ins.streams.get(key))
        s, bits = self.ins.feed_one(fr._replace(line=self.line))
        self.frames += 1
        self.bits += bits
        if s is None:
            return
        row = self.rows.get(key)
        if row is None:
            row = self.rows[key] = _Row()
        if isinstance(s, _Stream):
            row.status = _status(before, _counters(s), s.e2e is not None)
            if row.status not in ("OK", "OKSOMELOST", "-"):
                row.last_error = fr.timestamp_s
        row.data, row.ts = fr.data, fr.timestamp_s

    def tick(self, now_s: float) -> None:
        """Update rates and the bus load over the interval since the previous tick (kept as
        they are when that was under 0.1 s ago: the final view right after a refresh)."""
        if self.t_prev is not None and now_s - self.t_prev < 0.1:
            return
        if self.t_prev is not None and now_s > self.t_prev:
            dt = now_s - self.t_prev
            for key, row in self.rows.items():
                s = self.ins.streams.get(key)
                count = s.count if s is not None else row.prev_count
                row.rate_hz = (count - row.prev_count) / dt
                row.prev_count = count
            if self.bitrate_bps:
                self.load_pct = 100.0 * (self.bits - self.prev_bits) / (dt * self.bitrate_bps)
            self.prev_bits = self.bits
        else:
            for key, row in self.rows.items():
                s = self.ins.streams.get(key)
                row.prev_count = s.count if s is not None else 0
        self.t_prev = now_s

    def silent(self, now_s: float) -> list[str]:
        """DBC messages with a cycle time whose last frame is older than their gap threshold."""
        out = []
        for key, row in self.rows.items():
            s = self.ins.streams.get(key)
            if (isinstance(s, _Stream) and s.gap_s is not None and row.ts is not None
                    and now_s - row.ts > s.gap_s):
                out.append(s.msg.name)
        return sorted(out)

    def violations(self) -> dict:
        out = {"crc": 0, "repeated": 0, "wrong_sequence": 0, "dlc": 0, "gaps": 0}
        for s in self.ins.streams.values():
            if isinstance(s, _Stream):
                out["crc"] += s.crc_errors
                out["repeated"] += s.repeated
                out["wrong_sequence"] += s.wrong_sequence
                out["dlc"] += s.dlc_count
                out["gaps"] += s.gaps
        return out

    def render(self, now_s: float, header: str, width: int | None = None) -> list[str]:
        v = self.violations()
        total = sum(v.values())
        silent = self.silent(now_s)
        lines = [f"{header}  {self.frames} frames  violations {total} ("
                 + ", ".join(f"{k} {n}" for k, n in v.items()) + ")"
                 + (f"  SILENT now: {', '.join(silent)}" if silent else "")]
        load = ("bus load -" if self.load_pct is None else
                f"bus load {self.load_pct:.1f} % of {self.bitrate_bps / 1000:g} kbit/s")
        lines.append(load + " (last interval, stuff bits counted)")
        lines.append("")
        lines.append(f"{'id':<10} {'message':<20} {'rate Hz':>8} {'age ms':>7}  {'e2e':<28} signals")
        for key in sorted(self.rows, key=lambda k: (str(k[0]), k[1])):
            row = self.rows[key]
            s = self.ins.streams.get(key)
            msg = getattr(s, "msg", None)
            aid = key[1] & ~EXT_FLAG
            ident = _hex(aid, bool(key[1] & EXT_FLAG))
            age = "-" if row.ts is None else f"{max(0.0, (now_s - row.ts) * 1000):.0f}"
            quiet = (msg is not None and s.gap_s is not None and row.ts is not None
                     and now_s - row.ts > s.gap_s)
            if quiet:
                e2e = f"SILENT crc {s.crc_errors} seq {s.wrong_sequence} rep {s.repeated}"
            elif msg is not None and s.e2e is not None:
                e2e = (f"{row.status} crc {s.crc_errors} seq {s.wrong_sequence} rep {s.repeated}")
            elif msg is not None:
                e2e = "no E2E" + (f" dlc {s.dlc_count}" if s.dlc_count else "")
            else:
                e2e = "-"
            lines.append(f"{ident:<10} {(msg.name if msg else '?'):<20.20} {row.rate_hz:8.1f} "
                         f"{age:>7}  {e2e:<28} {_signals(msg, row.data)}")
        tl = self.ins.timeline
        if tl is not None:
            changes = sorted([(c.t_s, "REQUEST_MODE", c) for c in tl.mode_changes]
                             + [(c.t_s, "ECU_STATE", c) for c in tl.state_changes],
                             key=lambda x: x[0])
            t0 = self.ins.start or 0.0
            lines.append("")
            lines.append(f"brake timeline (s from the first frame; {len(changes)} change(s), "
                         f"the last {min(len(changes), TIMELINE_LINES)} shown; "
                         f"{len(tl.events)} brake request(s) ended)")
            for t, what, c in changes[-TIMELINE_LINES:]:
                frm = f"{c.from_} -> " if c.from_ is not None else "initial "
                tgt = f"  target {c.target_decel_mps2:.2f} m/s^2" if c.target_decel_mps2 else ""
                lines.append(f"  {t - t0:10.3f}  {what:<12} {frm}{c.to}{tgt}")
            if tl._open is not None:
                ev = tl._open
                lines.append(f"  brake request {'>'.join(ev.modes)} since {ev.t - t0:.3f} s, "
                             f"target {ev.max_target:.2f} m/s^2, peak actual "
                             f"{(ev.rec_v[-1] if ev.rec_v else 0.0):.2f} m/s^2")
        if width:
            lines = [ln[:width] for ln in lines]
        return lines


def _counters(s) -> tuple:
    if not isinstance(s, _Stream):
        return (0, 0, 0, 0, 0)
    return (s.crc_errors, s.repeated, s.wrong_sequence, s.lost, s.dlc_count)


def _status(prev, now, has_e2e: bool) -> str:
    crc, rep, seq, lost, dlc = (b - a for a, b in zip(prev, now))
    if dlc:
        return "DLC"
    if not has_e2e:
        return "-"
    if crc:
        return "CRC"
    if rep:
        return "REPEATED"
    if seq:
        return "WRONGSEQUENCE"
    if lost:
        return "OKSOMELOST"
    return "OK"


def _signals(msg, data: bytes) -> str:
    if msg is None:
        return data.hex(" ").upper()
    try:
        decoded = msg.decode(data, decode_choices=True, allow_truncated=False, allow_excess=False)
    except (DecodeError, ValueError, KeyError) as exc:
        return f"({str(exc).splitlines()[0] if str(exc) else 'undecodable'})"
    parts = []
    for sig in msg.signals:
        if sig.name in decoded and sig.name not in ("CRC", "COUNTER"):
            v = decoded[sig.name]
            unit = f" {sig.unit}" if sig.unit and isinstance(v, (int, float)) else ""
            if isinstance(v, float):
                v = f"{v:.6g}"
            parts.append(f"{sig.name}={v}{unit}")
    return " ".join(parts)


def _frame(msg, channel: str | None) -> TraceFrame:
    ch = msg.channel if msg.channel is not None else channel
    return TraceFrame(msg.timestamp, msg.arbitration_id, msg.is_extended_id, bytes(msg.data),
                      None if ch is None else str(ch), 0, msg.dlc, msg.is_remote_frame,
                      msg.is_error_frame, msg.is_fd)


def _stop_on_sigterm():
    """SIGTERM ends the monitor as Ctrl-C does (a shell starts background jobs with SIGINT
    ignored, so `kill -INT` cannot stop them; `kill` can). Only in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):
        return None


def _restore_sigterm(previous) -> None:
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def run_monitor(recv, dbcs: DbcSet, *, title: str, channel: str | None = None,
                out=None, log=None, interval_s: float | None = None,
                duration_s: float | None = None, bitrate_bps: int | None = None,
                clock=time.monotonic, wall=time.time) -> MonitorResult:
    """Receive and show until ``duration_s`` (None: until Ctrl-C). ``recv(timeout_s)`` returns a
    python-can Message or None. ``log`` is a text file object or None."""
    out = out if out is not None else sys.stdout
    tty = out.isatty()
    if interval_s is None:
        interval_s = 0.5 if tty else 2.0
    mon = Monitor(dbcs, bitrate_bps=bitrate_bps)
    t0 = clock()
    next_draw = t0 + interval_s
    refreshes = 0
    interrupted = False
    mon.tick(wall())

    def draw(final: bool = False) -> None:
        nonlocal refreshes
        now = wall()
        mon.tick(now)
        elapsed = clock() - t0
        head = f"vcas trace monitor  {title}  {elapsed:.1f} s"
        width = shutil.get_terminal_size((120, 40)).columns if tty and not final else None
        lines = mon.render(now, head, width)
        refreshes += 1
        if tty and not final:
            out.write(CLEAR + "\n".join(lines) + "\n")
        else:
            out.write(f"--- t = {elapsed:.1f} s ---\n" + "\n".join(lines) + "\n")
        out.flush()
        if log is not None:
            log.write(f"--- t = {elapsed:.1f} s ---\n" + "\n".join(mon.render(now, head)) + "\n")
            log.flush()

    if tty:
        out.write(HIDE_CURSOR)
    previous_term = _stop_on_sigterm()
    try:
        while True:
            now = clock()
            if duration_s is not None and now - t0 >= duration_s:
                break
            wait = max(0.0, min(next_draw - now, 0.1))
            if duration_s is not None:
                wait = min(wait, max(0.0, t0 + duration_s - now))
            msg = recv(wait)
            n = 0
            while msg is not None:
                mon.feed(_frame(msg, channel))
                n += 1
                if n >= 10_000 or clock() >= next_draw:
                    break
                msg = recv(0.0)
            if clock() >= next_draw:
                draw()
                next_draw = max(next_draw + interval_s, clock())
    except KeyboardInterrupt:
        interrupted = True
    finally:
        _restore_sigterm(previous_term)
        if tty:
            out.write(SHOW_CURSOR + CLEAR)
    draw(final=True)
    elapsed = clock() - t0
    total = sum(mon.violations().values())
    summary = (f"monitor {'interrupted' if interrupted else 'stopped'} after {elapsed:.1f} s: "
               f"{mon.frames} frames, {total} violation(s)")
    out.write(summary + "\n")
    out.flush()
    if log is not None:
        log.write(summary + "\n")
        log.flush()
    return MonitorResult(mon.frames, total, elapsed, refreshes, interrupted)
