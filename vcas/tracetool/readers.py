"""Streaming readers for CAN logs: the first stage of every ``vcas trace`` command.

``open_trace(path)`` picks a reader by suffix and yields :class:`TraceFrame` records one at a
time, so memory does not grow with the length of the log:

=========  ==================================================================================
suffix     reader
=========  ==================================================================================
.log .txt  candump, sniffed from the first frame line: ``-L``/``-l`` log format
           ``(1436509052.249713) can0 123#DEADBEEF`` or the default text format
           ``  can0  123   [4]  DE AD BE EF`` (optionally ``-t a|z|A`` timestamps, ``-x``
           columns, ``-a`` ASCII column, ``-e`` error frames). Both parsed here: python-can's
           ``CanutilsLogReader`` reads only ``-L``, stops at the first bad line and builds a
           ``can.Message`` per frame (too slow for hour-long logs).
.asc       python-can ``ASCReader`` (absolute times from the trigger block, ms resolution)
.blf       python-can ``BLFReader``
.mf4       python-can ``MF4Reader`` (ASAM MDF 4 bus logging, e.g. CANedge and Vector loggers;
           needs ``asammdf``: the ``mf4`` extra)
.trc       python-can ``TRCReader``
.csv       python-can ``CSVReader`` (the format python-can's ``CSVWriter`` writes)
=========  ==================================================================================

A text log compressed with gzip reads as it is (``trace.log.gz``, ``x.asc.gz``, ``.trc.gz``,
``.csv.gz``, python-can's convention): the format is the suffix before ``.gz``. A truncated or
damaged gzip stream ends the log there and is reported as a corrupt line, like any other.
BLF and MF4 compress their own data: ``.blf.gz`` and ``.mf4.gz`` are refused.

Corrupt lines are never fatal and never silent: each is counted with its line number and the
first few are kept as examples (:attr:`TraceReader.corrupt_examples`). python-can's text
readers are generators that die on the first exception, so after a bad line the reader is
restarted on the same file object past its header (its parsed header state is kept). A log in
which nothing at all is readable, a missing file and an unknown suffix raise
:class:`~vcas.tracetool.errors.TraceError` (one line).

The path ``-`` reads standard input as a candump log (``-L`` or the default format, sniffed
from the first frame line), line by line as it arrives: ``candump -L vcan0 | vcas trace decode -``
decodes a live bus, as ``cantools decode`` does.
"""
from __future__ import annotations

import gc
import gzip
import logging
import os
import sys
import zlib
from datetime import datetime
from pathlib import Path
from typing import Iterator, NamedTuple

from .errors import TraceError

__all__ = [
    "READ_SUFFIXES",
    "CorruptLine",
    "TraceFrame",
    "TraceReader",
    "asammdf_problem",
    "log_suffix",
    "open_trace",
]

#: suffix -> format family; candump logs are sniffed further into "candump-L" / "candump".
READ_SUFFIXES: dict[str, str] = {
    ".log": "candump",
    ".txt": "candump",
    ".asc": "asc",
    ".blf": "blf",
    ".mf4": "mf4",
    ".trc": "trc",
    ".csv": "csv",
}

#: formats that may be gzip-compressed as a whole (``NAME.log.gz``)
GZIP_SUFFIXES = (".log", ".txt", ".asc", ".trc", ".csv")
_GZIP_MAGIC = b"\x1f\x8b"


def log_suffix(path: str | os.PathLike) -> tuple[str, bool]:
    """(format suffix, gzip-compressed) of a log path: ``x.log`` -> (".log", False),
    ``x.asc.gz`` -> (".asc", True), ``x.gz`` -> ("", True). Lower case."""
    p = Path(path)
    if p.suffix.lower() != ".gz":
        return p.suffix.lower(), False
    return Path(p.stem).suffix.lower(), True


def suffix_error(path: str | os.PathLike, known, what: str = "unknown log suffix") -> str | None:
    """The one-line complaint about a log path's suffix, or None when ``known`` has it."""
    suffix, gz = log_suffix(path)
    shown = (suffix + ".gz") if gz else suffix
    if gz and suffix in (".blf", ".mf4"):
        return (f"{path}: {suffix[1:].upper()} compresses its own data: use {suffix}, not "
                f"{suffix}.gz (gzip works for {', '.join(x for x in GZIP_SUFFIXES if x in known)})")
    if suffix in known and (not gz or suffix in GZIP_SUFFIXES):
        return None
    example = suffix if suffix in GZIP_SUFFIXES and suffix in known else ".log"
    return (f"{path}: {what} {shown or '(none)'!r} (known: {', '.join(known)}; "
            f"text formats also as NAME{example}.gz)")


def asammdf_problem(path: str | os.PathLike, verb: str) -> str | None:
    """The one-line complaint when MF4 cannot be read or written here (``verb``: "reading",
    "writing"): python-can's MF4Reader/MF4Writer need asammdf, the ``mf4`` extra."""
    try:
        import asammdf  # noqa: F401  (python-can imports it at `import can` when installed)
    except ImportError:
        return (f"{path}: {verb} MF4 needs the asammdf package: pip install -e '.[mf4]' in the "
                f"repository (or make mf4-venv)")
    return None


STDIN_PATH = "-"  # read a candump log from standard input
CAN_ERR_FLAG = 0x20000000  # SocketCAN: error frames carry this bit in the (29-bit) id
MAX_CORRUPT_EXAMPLES = 10
_SNIFF_LINES = 200


class TraceFrame(NamedTuple):
    """One frame as the log gives it. ``line`` is the 1-based line number in a text log and the
    frame number in a BLF file; ``text`` is the source line of candump logs, line end included
    (decode prints it, as ``cantools decode`` does). ``timestamp_s`` is None only for candump logs recorded
    without ``-t``."""

    timestamp_s: float | None
    arbitration_id: int
    is_extended_id: bool
    data: bytes
    channel: str | None
    line: int
    dlc: int
    is_remote_frame: bool = False
    is_error_frame: bool = False
    is_fd: bool = False
    text: str | None = None


class CorruptLine(NamedTuple):
    line: int
    reason: str
    text: str


def open_trace(path: str | os.PathLike, *, max_examples: int = MAX_CORRUPT_EXAMPLES) -> "TraceReader":
    """Open a log for streaming. Raises TraceError for a missing/unreadable file or an unknown suffix."""
    return TraceReader(path, max_examples=max_examples)


class TraceReader:
    """Iterate once over the frames of a log. After (or during) iteration, ``frames`` counts the
    frames yielded, ``corrupt`` the lines that could not be read, ``format`` names the format."""

    def __init__(self, path: str | os.PathLike, *, max_examples: int = MAX_CORRUPT_EXAMPLES) -> None:
        self.path = Path(path)
        self.max_examples = max_examples
        self.frames = 0
        self.corrupt = 0
        self.corrupt_examples: list[CorruptLine] = []
        self.has_timestamps = True
        self.stdin = str(path) == STDIN_PATH
        self._peeked: list[str] = []
        if self.stdin:
            self.compressed = False
            self.format = self._sniff_stdin()
            self._used = False
            return
        suffix, self.compressed = log_suffix(self.path)
        problem = suffix_error(self.path, sorted(READ_SUFFIXES))
        if problem:
            raise TraceError(problem)
        family = READ_SUFFIXES[suffix]
        if not self.path.exists():
            raise TraceError(f"{self.path}: no such file")
        if self.path.is_dir():
            raise TraceError(f"{self.path}: is a directory, not a log file")
        try:
            with open(self.path, "rb") as f:
                head = f.read(2)
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        if self.compressed and head != _GZIP_MAGIC:
            raise TraceError(f"{self.path}: not a gzip file (the name ends in .gz)")
        self.format = self._sniff_candump() if family == "candump" else family
        self._used = False

    # -- public ------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[TraceFrame]:
        if self._used:
            raise RuntimeError("a TraceReader can be iterated only once; open the trace again")
        self._used = True
        gen = {
            "candump-L": self._iter_candump_l,
            "candump": self._iter_candump_default,
            "asc": self._iter_asc,
            "trc": self._iter_trc,
            "csv": self._iter_csv,
            "blf": self._iter_blf,
            "mf4": self._iter_mf4,
        }[self.format]
        yield from gen()
        self._finish()

    def summary(self) -> str:
        """One line on corrupt lines, e.g. for stderr after decode/convert."""
        if not self.corrupt:
            return ""
        first = self.corrupt_examples[0]
        return (f"{self.path}: {self.corrupt} corrupt line(s) skipped, first at line {first.line}: "
                f"{first.reason}")

    # -- bookkeeping -------------------------------------------------------------------------
    def _bad(self, line: int, reason: str, text: str = "") -> None:
        self.corrupt += 1
        if len(self.corrupt_examples) < self.max_examples:
            self.corrupt_examples.append(CorruptLine(line, reason, text.strip()[:120]))

    def _finish(self) -> None:
        if self.frames:
            return
        if self.corrupt:
            first = self.corrupt_examples[0]
            raise TraceError(f"{self.path}: nothing readable as {self.format}: {self.corrupt} corrupt "
                             f"line(s), first at line {first.line}: {first.reason}")
        where = "on standard input" if self.stdin else "in the file"
        raise TraceError(f"{self.path}: no CAN frames {where} ({self.format})")

    def _open_text(self, report: bool = True):
        if self.stdin:
            return _Replay(self._peeked, sys.stdin)
        # errors="replace": binary garbage becomes corrupt lines instead of a UnicodeDecodeError
        if not self.compressed:
            return open(self.path, encoding="utf-8", errors="replace", newline=None)
        f = gzip.open(self.path, "rt", encoding="utf-8", errors="replace", newline=None)
        return _GzipLines(f, self._bad if report else None)

    # -- candump -----------------------------------------------------------------------------
    def _sniff_stdin(self) -> str:
        """The candump flavour of standard input, from its first frame line (the lines read to
        decide are replayed to the reader)."""
        stream = sys.stdin
        if stream is None:
            raise TraceError("-: no standard input to read")
        for _ in range(_SNIFF_LINES):
            try:
                raw = stream.readline()
            except (OSError, ValueError) as exc:
                raise TraceError(f"-: cannot read standard input: {exc}") from None
            if not raw:
                break
            self._peeked.append(raw)
            kind = _candump_flavour(raw)
            if kind is not None:
                return kind
        return "candump-L"

    def _sniff_candump(self) -> str:
        with self._open_text(report=False) as f:
            for i, raw in enumerate(f):
                if i >= _SNIFF_LINES:
                    break
                kind = _candump_flavour(raw)
                if kind is not None:
                    return kind
        return "candump-L"  # nothing recognisable: every line will be reported as corrupt

    def _iter_candump_l(self) -> Iterator[TraceFrame]:
        # The hot loop of `vcas trace inspect` on candump logs: kept flat on purpose.
        make = TraceFrame
        fromhex = bytes.fromhex
        with self._open_text() as f:
            for lineno, raw in enumerate(f, 1):
                parts = raw.split()
                if not parts:
                    continue
                try:
                    ts_tok = parts[0]
                    if (ts_tok[0] != "(" or ts_tok[-1] != ")" or not 3 <= len(parts) <= 4
                            or len(parts) == 4 and parts[3] not in ("R", "T", "r", "t")):
                        raise ValueError("not a candump -L line '(time) iface id#data [R|T]'")
                    id_s, sep, data_s = parts[2].partition("#")
                    if not sep or not 3 <= len(id_s) <= 8:
                        raise ValueError("frame field is not 'id#data'")
                    ts = float(ts_tok[1:-1])
                    can_id = int(id_s, 16)
                    ext = len(id_s) > 3
                    fd = False
                    if data_s[:1] == "#":  # CAN FD: id##<flags><data>
                        fd = True
                        int(data_s[1], 16)
                        data_s = data_s[2:]
                    if data_s[:1] in ("R", "r"):
                        dlc = int(data_s[1:]) if len(data_s) > 1 else 0
                        frame = make(ts, can_id & 0x1FFFFFFF, ext, b"", parts[1], lineno, dlc,
                                     True, False, fd, raw)
                    else:
                        data = fromhex(data_s)
                        err = ext and bool(can_id & CAN_ERR_FLAG)
                        frame = make(ts, can_id & 0x1FFFFFFF, ext, data, parts[1], lineno, len(data),
                                     False, err, fd, raw)
                except (ValueError, IndexError) as exc:
                    self._bad(lineno, str(exc) or "unreadable", raw)
                    continue
                self.frames += 1
                yield frame

    def _iter_candump_default(self) -> Iterator[TraceFrame]:
        with_ts: bool | None = None
        with self._open_text() as f:
            for lineno, raw in enumerate(f, 1):
                s = raw.strip()
                if not s:
                    continue
                try:
                    parsed = _parse_default(s, strict=True)
                except ValueError as exc:
                    self._bad(lineno, str(exc), raw)
                    continue
                ts, channel, can_id, ext, data, dlc, remote, fd, err = parsed
                if with_ts is None:
                    with_ts = ts is not None
                    self.has_timestamps = with_ts
                elif with_ts != (ts is not None):
                    self._bad(lineno, "timestamp present on some lines and missing on others", raw)
                    continue
                self.frames += 1
                yield TraceFrame(ts, can_id, ext, data, channel, lineno, dlc, remote, err, fd, raw)

    # -- python-can readers ------------------------------------------------------------------
    def _iter_python_can(self, reader_cls, restart, **kwargs) -> Iterator[TraceFrame]:
        """Drive a python-can text reader; on an exception count the line and restart the reader
        past its header (``restart(reader, counter)`` prepares that)."""
        counter = _LineCounter(self._open_text())
        reader = reader_cls(counter, **kwargs)
        capture = _WarningCapture(self, counter)
        logger = logging.getLogger(reader_cls.__module__)
        logger.addHandler(capture)
        failed_at = -1
        try:
            it = iter(reader)
            while True:
                try:
                    msg = next(it)
                except StopIteration:
                    break
                except (ValueError, IndexError, KeyError, TypeError, OverflowError,
                        NotImplementedError) as exc:
                    if counter.lineno == failed_at:
                        break  # the restarted reader failed again without reading a line
                    failed_at = counter.lineno
                    self._bad(counter.lineno, f"{type(exc).__name__}: {exc}" if str(exc) else
                              type(exc).__name__, counter.last)
                    restart(reader, counter)
                    it = iter(reader)
                    continue
                frame = self._from_message(msg, counter.lineno)
                if frame is not None:
                    self.frames += 1
                    yield frame
        finally:
            logger.removeHandler(capture)
            counter.close()

    def _from_message(self, msg, lineno: int) -> TraceFrame | None:
        data = bytes(msg.data or b"")
        if not msg.is_remote_frame and not msg.is_error_frame and not msg.is_fd and len(data) != msg.dlc:
            self._bad(lineno, f"DLC {msg.dlc} but {len(data)} data byte(s)", "")
            return None
        channel = None if msg.channel is None else str(msg.channel)
        return TraceFrame(msg.timestamp, msg.arbitration_id, msg.is_extended_id, data, channel,
                          lineno, msg.dlc, msg.is_remote_frame, msg.is_error_frame, msg.is_fd)

    def _iter_asc(self) -> Iterator[TraceFrame]:
        import can

        def restart(reader, counter):
            reader._extract_header = lambda: None  # header (base, start time) already parsed
        # relative_timestamp=False: absolute times from the trigger block (python-can's
        # ASCWriter stores the first frame's time there, with millisecond resolution)
        return self._iter_python_can(can.ASCReader, restart, relative_timestamp=False)

    def _iter_trc(self) -> Iterator[TraceFrame]:
        import can

        def restart(reader, counter):
            reader._extract_header = lambda: None  # columns/version/start time already parsed
        return self._iter_python_can(can.TRCReader, restart)

    def _iter_csv(self) -> Iterator[TraceFrame]:
        import can

        def restart(reader, counter):
            counter.push("header\n")  # CSVReader skips one header line whenever it starts
        return self._iter_python_can(can.CSVReader, restart)

    def _iter_blf(self) -> Iterator[TraceFrame]:
        import struct

        import can
        from can.io.blf import FILE_HEADER_STRUCT, BLFParseError

        # BLFReader unpacks its 72-byte file header without checking the length first: a shorter
        # file (an empty one from a recorder that never started, a cut download) would end in a
        # struct.error traceback. Say so up front, and catch struct.error too for what is left.
        size = self.path.stat().st_size
        if size < FILE_HEADER_STRUCT.size:
            raise TraceError(f"{self.path}: not a readable BLF file: {size} byte(s), shorter than "
                             f"the {FILE_HEADER_STRUCT.size}-byte BLF file header")
        try:
            reader = can.BLFReader(str(self.path))
        except (BLFParseError, OSError, ValueError, struct.error) as exc:
            raise TraceError(f"{self.path}: not a readable BLF file: {exc or type(exc).__name__}") from None
        declared = getattr(reader, "file_size", 0) or 0
        try:
            n = yield from self._binary_frames(reader, "BLF")
            # python-can stops silently at a truncated container: compare with the header
            actual = self.path.stat().st_size
            if declared and actual < declared:
                self._bad(n + 1, f"BLF file truncated after frame {n}: the header says "
                                 f"{declared} bytes, the file has {actual}")
        finally:
            reader.stop()

    def _binary_frames(self, reader, fmt: str):
        """The frames of a binary python-can reader (BLF, MF4), numbered from 1; returns how
        many it read. A damaged block (zlib.error, struct.error, a parse error) ends the log
        there as one corrupt entry: these formats have no point to resynchronise at."""
        n = 0
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - the reader's own errors, any kind
                self._bad(n + 1, f"corrupt {fmt} data after frame {n}: {type(exc).__name__} "
                                 f"{exc}".strip())
                break
            n += 1
            frame = self._from_message(msg, n)
            if frame is not None:
                self.frames += 1
                yield frame
        return n

    def _iter_mf4(self) -> Iterator[TraceFrame]:
        import can

        problem = asammdf_problem(self.path, "reading")
        if problem:
            raise TraceError(problem)
        with open(self.path, "rb") as f:
            magic = f.read(8)
        if not magic.startswith(b"MDF"):
            raise TraceError(f"{self.path}: not an MF4 file (no MDF header)")
        problem = None
        hook = sys.unraisablehook
        # asammdf's MDF4.__del__ fails on a half-opened file and would print a traceback when
        # the object is collected: collect it here, quietly
        sys.unraisablehook = lambda _unraisable: None
        try:
            try:
                reader = can.MF4Reader(str(self.path))
            except Exception as exc:  # asammdf raises many kinds on a damaged file
                problem = f"{type(exc).__name__} {exc}".strip()
            gc.collect()
        finally:
            sys.unraisablehook = hook
        if problem is not None:
            raise TraceError(f"{self.path}: not a readable MF4 file (truncated or damaged?): "
                             f"{problem}")
        try:
            yield from self._binary_frames(reader, "MF4")
        finally:
            reader.stop()


# -- candump default text format ---------------------------------------------------------------
_HEX2 = frozenset("0123456789abcdefABCDEF")


def _is_byte(tok: str) -> bool:
    return len(tok) == 2 and tok[0] in _HEX2 and tok[1] in _HEX2


def _candump_flavour(raw: str) -> str | None:
    """"candump-L" or "candump" when ``raw`` is a frame line of that flavour, None for a line
    that decides nothing (blank, or neither)."""
    s = raw.strip()
    if not s:
        return None
    toks = s.split()
    if s.startswith("(") and len(toks) >= 3 and "#" in toks[2] and toks[0].endswith(")"):
        return "candump-L"
    return "candump" if _parse_default(s) is not None else None


def _parse_default(s: str, strict: bool = False):
    """Parse one default-format candump line (already stripped).

    Returns (ts, channel, id, extended, data, dlc, remote, fd, error) or, when ``strict`` is
    False, None for a line that is not one; with ``strict`` raises ValueError naming the fault.
    """
    try:
        ts = None
        rest = s
        if s.startswith("("):
            close = s.find(")")
            if close < 0:
                raise ValueError("unterminated '(timestamp)'")
            inner = s[1:close]
            rest = s[close + 1:]
            try:
                ts = float(inner)
            except ValueError:
                try:  # candump -t A: (2024-05-16 18:16:50.884123), local time
                    ts = datetime.strptime(inner.strip(), "%Y-%m-%d %H:%M:%S.%f").timestamp()
                except ValueError:
                    raise ValueError(f"bad timestamp ({inner})") from None
        toks = rest.split()
        for i, tok in enumerate(toks):
            if tok.startswith("[") and tok.endswith("]"):
                break
        else:
            raise ValueError("no '[len]' field")
        if i < 2:
            raise ValueError("interface or id missing before '[len]'")
        channel = toks[0]
        id_s = toks[i - 1]
        if not 3 <= len(id_s) <= 8:
            raise ValueError(f"bad CAN id {id_s!r}")
        can_id = int(id_s, 16)
        ext = len(id_s) > 3
        len_s = tok[1:-1]
        length = int(len_s)
        fd = len(len_s) == 2  # candump prints CAN FD lengths with two digits: [08], [64]
        tail = toks[i + 1:]
        if tail[:2] == ["remote", "request"]:
            return ts, channel, can_id & 0x1FFFFFFF, ext, b"", length, True, fd, False
        data_toks = tail[:length]
        if len(data_toks) < length or not all(_is_byte(t) for t in data_toks):
            raise ValueError(f"[{length}] but {sum(1 for t in data_toks if _is_byte(t))} data byte(s)")
        after = tail[length:]
        if after and _is_byte(after[0]):
            raise ValueError(f"more data bytes than [{length}]")
        err = "ERRORFRAME" in after or (ext and bool(can_id & CAN_ERR_FLAG))
        data = bytes.fromhex("".join(data_toks))
        return ts, channel, can_id & 0x1FFFFFFF, ext, data, length, False, fd, err
    except ValueError:
        if strict:
            raise
        return None


# -- helpers around python-can's text readers ----------------------------------------------------
class _Replay:
    """Standard input with the lines read while sniffing put back in front; never closes it.
    Reads with readline so that a live pipe (candump) yields each line as it arrives."""

    name = "<stdin>"

    def __init__(self, first: list[str], stream) -> None:
        self._first = list(first)
        self._stream = stream

    def __iter__(self):
        return self

    def __next__(self) -> str:
        if self._first:
            return self._first.pop(0)
        line = self._stream.readline()
        if not line:
            raise StopIteration
        return line

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


class _GzipLines:
    """Lines of a gzip text stream that end, instead of raising, where the stream is truncated
    or damaged; ``report(line, reason)`` is told once (the line is the first one not read)."""

    def __init__(self, f, report) -> None:
        self._f = f
        self._report = report
        self._lines = 0
        self._dead = False
        self.name = getattr(f, "name", "")

    def __iter__(self):
        return self

    def __next__(self) -> str:
        if self._dead:
            raise StopIteration
        try:
            line = next(self._f)
        except StopIteration:
            raise
        except (EOFError, OSError, zlib.error) as exc:  # truncated, BadGzipFile, bad data
            self._dead = True
            if self._report is not None:
                self._report(self._lines + 1, f"gzip stream ends or is damaged after line "
                                              f"{self._lines}: {exc}")
            raise StopIteration from None
        self._lines += 1
        return line

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _LineCounter:
    """The file object handed to python-can's text readers: counts lines so that a line the
    reader rejects can be named, and can replay a line (see the CSV restart)."""

    def __init__(self, f) -> None:
        self._f = f
        self.lineno = 0
        self.last = ""
        self._pushed: list[str] = []

    def __iter__(self):
        return self

    def __next__(self) -> str:
        if self._pushed:
            return self._pushed.pop()
        line = next(self._f)
        self.lineno += 1
        self.last = line
        return line

    def push(self, line: str) -> None:
        self._pushed.append(line)

    def close(self) -> None:
        self._f.close()

    @property
    def name(self) -> str:
        return getattr(self._f, "name", "")


class _WarningCapture(logging.Handler):
    """python-can's TRCReader logs and drops a line it cannot split; count it as corrupt."""

    def __init__(self, reader: TraceReader, counter: _LineCounter) -> None:
        super().__init__(logging.WARNING)
        self._reader = reader
        self._counter = counter

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        # TRCReader also parses what is left of its header loop when no frame line follows:
        # "" for an empty file, the last ";" comment for a header-only one. That is no corrupt
        # line (a "line 0" for an empty file); the log is then "no CAN frames" like any other.
        text = str(record.args[0]) if isinstance(record.args, tuple) and record.args else "?"
        if not text.strip() or text.lstrip().startswith(";"):
            return
        if "Failed to parse" in msg:
            self._reader._bad(self._counter.lineno, "line has too few columns", self._counter.last)
