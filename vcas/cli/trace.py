"""``vcas trace``: inspect, decode, plot and convert CAN logs (see :mod:`vcas.tracetool`).

    vcas trace inspect FILE [--dbc DBC ...] [--json] [--strict] [--strict-unknown] [--gap-cycles N]
                            [--bitrate [CHANNEL=]BPS ...]
    vcas trace decode  FILE|- [--dbc DBC ...] [--id ID ...] [--no-decode-choices]
    vcas trace plot    FILE [--dbc DBC ...] -o OUT.png [--signal MSG.SIGNAL[,MSG.SIGNAL] ...]
                            [--bus-load] [--bitrate [CHANNEL=]BPS ...]
    vcas trace convert IN OUT
    vcas trace monitor [-i IFACE] [-c CHANNEL] [-b BPS] [--dbc DBC ...] [--log FILE]
                       [--interval S] [--duration S]

``--dbc`` defaults to ours (dbc/vcas.dbc); repeat it to merge several. Exit status: 0; 1 when
``inspect --strict`` found a violation; 2 for a user mistake (one line on stderr).
The heavy imports (python-can readers, matplotlib) happen only when a subcommand runs.
"""
from __future__ import annotations

import json
import os
import sys

__all__ = ["add_subparser"]

_SUFFIXES = ".log/.txt (candump -L or default), .asc, .blf, .trc, .csv, .mf4; text formats also gzipped (.log.gz)"
_WRITE = ".log (candump -L), .asc, .blf, .trc, .csv, .mf4 (needs asammdf); text formats also gzipped: add .gz (.log.gz, .asc.gz, .trc.gz, .csv.gz)"
_DBC_HELP = ("DBC file (default: dbc/vcas.dbc), or .arxml/.kcd/.sym through cantools; repeat to "
             "use several at once (the first that defines an id wins)")


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "trace", help="inspect, decode, plot and convert CAN logs",
        description=f"CAN log tools: inspect (bus health, timing of every id, bus load), decode, "
        f"plot, convert, and a live monitor. Log formats by suffix: {_SUFFIXES}; - reads a "
        f"candump log from standard input.")
    sub = p.add_subparsers(dest="trace_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    def dbc_arg(sp):
        sp.add_argument("--dbc", action="append", metavar="DBC", default=None, help=_DBC_HELP)

    def bitrate_arg(sp):
        sp.add_argument("--bitrate", action="append", default=[], metavar="[CHANNEL=]BPS",
                        type=_bitrate_spec,
                        help="bus bitrate for the bus load, for every channel or one "
                        "(can1=250000); repeatable; default: the DBC's Baudrate, else 500000")

    ins = sub.add_parser("inspect", help="bus health: cycle times, gaps, E2E, DLC, timing of every id, bus load, brake timeline",
                         description="Check a log against the DBCs: per message count, cycle "
                         "time mean/p99/max against GenMsgCycleTime, gaps longer than 3 cycles, "
                         "E2E CRC and counter errors, DLC mismatches; for every id, known or not, "
                         "the period (mean, median, p5/p95/p99), the largest gap and where, a "
                         "cycle guessed where no DBC gives one, DLCs, distinct payloads and the "
                         "bytes that change; the bus load per channel (mean and peak in 10 ms, "
                         "100 ms and 1 s windows, stuff bits counted per frame); for vcas traces "
                         "the brake timeline.")
    ins.add_argument("file", metavar="FILE", help=f"log file ({_SUFFIXES}), or - for a candump "
                     "log on standard input")
    dbc_arg(ins)
    ins.add_argument("--json", action="store_true", help="print one JSON document (schema vcas.trace.inspect/1)")
    ins.add_argument("--strict", action="store_true", help="exit 1 when any violation was found")
    ins.add_argument("--strict-unknown", action="store_true",
                     help="count frames with ids no DBC defines as violations (implies --strict)")
    ins.add_argument("--key", metavar="FILE", default=None,
                     help="SecOC key file (vcas keys new; mode 0600): verify every authenticator "
                          "(MAC) and freshness value; each failure is a violation")
    ins.add_argument("--gap-cycles", type=float, default=3.0, metavar="N",
                     help="an interval longer than N cycle times is a gap (default 3)")
    bitrate_arg(ins)
    ins.set_defaults(func=_inspect)

    dec = sub.add_parser("decode", help="decoded frames, one per line (like cantools decode)",
                         description="Print every frame of a log decoded by the DBCs, one line "
                         "per frame in the format of cantools decode --single-line. FILE - "
                         "reads a candump log from standard input as it arrives, so "
                         "'candump -L vcan0 | vcas trace decode -' decodes a live bus.")
    dec.add_argument("file", metavar="FILE", help=f"log file ({_SUFFIXES}), or - for a candump "
                     "log on standard input")
    dbc_arg(dec)
    dec.add_argument("--id", action="append", default=[], metavar="ID",
                     help="only this message: a name or a hex id (0x100 or 100); repeatable")
    dec.add_argument("--no-decode-choices", action="store_true",
                     help="print raw numbers instead of value-table names")
    dec.set_defaults(func=_decode)

    plo = sub.add_parser("plot", help="signals and bus load over time as an image",
                         description="Draw signals of any DBC message over time (MESSAGE.SIGNAL; "
                         "comma-join several to share a panel) and, with --bus-load, the bus load "
                         "per channel in 10 ms, 100 ms and 1 s windows. Value-table signals are "
                         "drawn as steps with their names; frames with a wrong DLC or CRC are "
                         "not plotted.")
    plo.add_argument("file", metavar="FILE", help=f"log file ({_SUFFIXES})")
    dbc_arg(plo)
    plo.add_argument("-o", "--out", required=True, metavar="OUT", help="image file (.png, .svg, .pdf)")
    plo.add_argument("--signal", action="append", default=None, metavar="MSG.SIGNAL",
                     help="signal to plot; comma-join several to share a panel; repeatable "
                     "(default for vcas traces: confidence, request mode, target and actual "
                     "deceleration, ego speed)")
    plo.add_argument("--title", default=None, help="figure title (default: the file name)")
    plo.add_argument("--bus-load", action="store_true",
                     help="add a bus load panel (percent of the bitrate, per channel)")
    bitrate_arg(plo)
    plo.set_defaults(func=_plot)

    con = sub.add_parser("convert", help="convert a log to the format of OUT's suffix",
                         description=f"Convert a log frame by frame into the format of OUT's "
                         f"suffix: {_WRITE}. What a format cannot store is counted and reported, "
                         f"never dropped silently.")
    con.add_argument("src", metavar="IN", help=f"log file ({_SUFFIXES})")
    con.add_argument("dst", metavar="OUT", help=f"output log: {_WRITE}")
    con.set_defaults(func=_convert)

    from vcas.cli.busargs import add_bus_arguments

    mon = sub.add_parser("monitor", help="live view of a bus: decoded signals, rates, E2E, brake timeline",
                         description="Watch a live CAN bus: per message the decoded signals, the "
                         "rate, the age of the last frame and its E2E status with error counts; "
                         "the bus load, the brake timeline so far and a violation counter. "
                         "Redrawn in place on a terminal; printed as periodic plain blocks when "
                         "the output is not a terminal. Ctrl-C ends it and leaves the last view "
                         "on the screen.")
    add_bus_arguments(mon)
    dbc_arg(mon)
    mon.add_argument("--log", metavar="FILE", default=None,
                     help="also write every refresh, in plain text, to FILE")
    mon.add_argument("--interval", type=_positive_s, default=None, metavar="S",
                     help="refresh every S seconds (default 0.5 on a terminal, 2 otherwise)")
    mon.add_argument("--duration", type=_positive_s, default=None, metavar="S",
                     help="stop after S seconds (default: run until Ctrl-C)")
    mon.set_defaults(func=_monitor)


def _bitrate_spec(text: str):
    import argparse

    ch, sep, num = text.rpartition("=")
    try:
        bps = int(num)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not [CHANNEL=]BPS: {text!r}") from None
    if not 10_000 <= bps <= 8_000_000:
        raise argparse.ArgumentTypeError(f"must lie in 10000..8000000 bit/s, got {bps}")
    return (ch if sep else None, bps)


def _positive_s(text: str) -> float:
    import argparse
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(v) and 0 < v <= 1e6):
        raise argparse.ArgumentTypeError(f"must lie in (0, 1e6] s, got {text}")
    return v


def _quiet_broken_pipe() -> int:
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 0


def _warn_corrupt(summary: str) -> None:
    if summary:
        print(f"warning: {summary}", file=sys.stderr)


def _inspect(args) -> int:
    from vcas.errors import UserError
    from vcas.tracetool import InspectConfig, format_report, inspect_trace, load_dbcs

    try:
        config = InspectConfig(gap_cycles=args.gap_cycles, strict_unknown=args.strict_unknown,
                               bitrates=tuple(args.bitrate))
    except ValueError as exc:
        raise UserError(f"--gap-cycles: {exc}") from None
    from vcas.tracetool.secoc import SecOCTraceError

    dbcs = load_dbcs(args.dbc)
    try:
        report = inspect_trace(args.file, dbcs, config, key_file=args.key)
    except SecOCTraceError as exc:
        raise UserError(str(exc)) from None
    try:
        if args.json:
            print(json.dumps(report.to_dict(), indent=2))
        else:
            print(format_report(report))
        sys.stdout.flush()
    except BrokenPipeError:  # `vcas trace inspect x.log | head`
        return _quiet_broken_pipe()
    if (args.strict or args.strict_unknown) and report.violation_count:
        return 1
    return 0


def _decode(args) -> int:
    from vcas.tracetool import decode_lines, load_dbcs, open_trace

    dbcs = load_dbcs(args.dbc)
    reader = open_trace(args.file)
    out = sys.stdout
    live = reader.stdin  # `candump -L vcan0 | vcas trace decode -`: each line as it comes
    try:
        for line in decode_lines(args.file, dbcs, args.id, not args.no_decode_choices, reader=reader):
            out.write(line + "\n")
            if live:
                out.flush()
        out.flush()
    except BrokenPipeError:  # `vcas trace decode x.log | head`
        return _quiet_broken_pipe()
    _warn_corrupt(reader.summary())
    return 0


def _plot(args) -> int:
    from vcas.tracetool import load_dbcs, plot_trace

    dbcs = load_dbcs(args.dbc)
    res = plot_trace(args.file, dbcs, args.out, args.signal, title=args.title,
                     bus_load=args.bus_load, bitrates=tuple(args.bitrate))
    empty = [name for name, n in res.samples.items() if n == 0]
    for name in empty:
        print(f"warning: {name}: no frames in {args.file}", file=sys.stderr)
    _warn_corrupt(res.corrupt_summary)
    counts = ", ".join(f"{k} {v}" for k, v in res.samples.items())
    print(f"wrote {res.out} ({len(res.panels)} panel(s): {counts} samples"
          + (f"; {res.frames_skipped} frame(s) with wrong DLC/CRC not plotted" if res.frames_skipped else "")
          + ")")
    for ch, d in res.bus_load.items():
        src = {"option": "--bitrate", "dbc": "the DBC", "assumed": "assumed"}[d["bitrate_from"]]
        print(f"bus load {ch}: mean {d['mean_pct']:.2f} % of {d['bitrate_bps']} bit/s ({src})")
    return 0


def _convert(args) -> int:
    from vcas.tracetool import convert_trace

    res = convert_trace(args.src, args.dst)
    _warn_corrupt(res.corrupt_summary)
    for reason, n in res.skipped.items():
        print(f"warning: {n} frame(s) not written: {reason}", file=sys.stderr)
    for reason, n in res.notes.items():
        print(f"warning: {n} frame(s): {reason}", file=sys.stderr)
    print(f"wrote {res.dst}: {res.frames_written} of {res.frames_read} frame(s) from {res.src} ({res.src_format})")
    return 0


def _monitor(args) -> int:
    from vcas.cli.busargs import open_bus_from_args
    from vcas.errors import UserError
    from vcas.tracetool import load_dbcs
    from vcas.tracetool.monitor import run_monitor

    dbcs = load_dbcs(args.dbc)
    log = None
    if args.log:
        try:
            log = open(args.log, "w", encoding="utf-8")
        except OSError as exc:
            raise UserError(f"--log {args.log}: cannot write: {exc.strerror or exc}") from None
    try:
        bus = open_bus_from_args(args)
    except Exception:
        if log is not None:
            log.close()
        raise
    title = f"{args.interface or 'can.conf'} {args.channel or ''}".strip()
    try:
        run_monitor(bus.recv, dbcs, title=title, channel=args.channel, log=log,
                    interval_s=args.interval, duration_s=args.duration,
                    bitrate_bps=args.bitrate)
    except BrokenPipeError:
        return _quiet_broken_pipe()
    finally:
        bus.shutdown()
        if log is not None:
            log.close()
    return 0
