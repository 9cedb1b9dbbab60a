"""``vcas trace``: inspect, decode, plot and convert CAN logs (see :mod:`vcas.tracetool`).

    vcas trace inspect FILE [--dbc DBC ...] [--json] [--strict] [--strict-unknown] [--gap-cycles N]
    vcas trace decode  FILE [--dbc DBC ...] [--id ID ...] [--no-decode-choices]
    vcas trace plot    FILE [--dbc DBC ...] -o OUT.png [--signal MSG.SIGNAL[,MSG.SIGNAL] ...]
    vcas trace convert IN OUT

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


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "trace", help="inspect, decode, plot and convert CAN logs",
        description=f"CAN log tools. Log formats by suffix: {_SUFFIXES}.")
    sub = p.add_subparsers(dest="trace_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    def dbc_arg(sp):
        sp.add_argument("--dbc", action="append", metavar="DBC", default=None,
                        help="DBC file (default: dbc/vcas.dbc); repeat to merge several")

    ins = sub.add_parser("inspect", help="bus health: cycle times, gaps, E2E, DLC, brake timeline",
                         description="Check a log against the DBC: per message count, cycle "
                         "time mean/p99/max against GenMsgCycleTime, gaps longer than 3 cycles, "
                         "E2E CRC and counter errors, DLC mismatches, unknown ids, and for vcas "
                         "traces the brake timeline.")
    ins.add_argument("file", metavar="FILE", help=f"log file ({_SUFFIXES})")
    dbc_arg(ins)
    ins.add_argument("--json", action="store_true", help="print one JSON document (schema vcas.trace.inspect/1)")
    ins.add_argument("--strict", action="store_true", help="exit 1 when any violation was found")
    ins.add_argument("--strict-unknown", action="store_true",
                     help="count frames with ids no DBC defines as violations (implies --strict)")
    ins.add_argument("--gap-cycles", type=float, default=3.0, metavar="N",
                     help="an interval longer than N cycle times is a gap (default 3)")
    ins.set_defaults(func=_inspect)

    dec = sub.add_parser("decode", help="decoded frames, one per line (like cantools decode)",
                         description="Print every frame of a log with its signals decoded by "
                                     "the DBC, one line per frame, as cantools decode does. "
                                     "Corrupt lines are skipped with one warning; '| head' ends "
                                     "quietly.")
    dec.add_argument("file", metavar="FILE", help=f"log file ({_SUFFIXES})")
    dbc_arg(dec)
    dec.add_argument("--id", action="append", default=[], metavar="ID",
                     help="only this message: a name or a hex id (0x100 or 100); repeatable")
    dec.add_argument("--no-decode-choices", action="store_true",
                     help="print raw numbers instead of value-table names")
    dec.set_defaults(func=_decode)

    plo = sub.add_parser("plot", help="signals over time as an image",
                         description="Draw DBC signals of a log over time, one panel per "
                                     "--signal (comma-joined signals share a panel; value-table "
                                     "signals as steps with their names), x in seconds from the "
                                     "first frame. Default for vcas traces: confidence, request "
                                     "mode, target and actual deceleration, ego speed.")
    plo.add_argument("file", metavar="FILE", help=f"log file ({_SUFFIXES})")
    dbc_arg(plo)
    plo.add_argument("-o", "--out", required=True, metavar="OUT", help="image file (.png, .svg, .pdf)")
    plo.add_argument("--signal", action="append", default=None, metavar="MSG.SIGNAL",
                     help="signal to plot; comma-join several to share a panel; repeatable "
                     "(default for vcas traces: confidence, request mode, target and actual "
                     "deceleration, ego speed)")
    plo.add_argument("--title", default=None, help="figure title (default: the file name)")
    plo.set_defaults(func=_plot)

    con = sub.add_parser("convert", help="convert a log to the format of OUT's suffix",
                         description="Convert a CAN log from one format to another; IN's and "
                                     "OUT's suffixes name the formats. Frames OUT's format "
                                     "cannot store are counted in a warning, never dropped "
                                     "silently.")
    con.add_argument("src", metavar="IN", help=f"log file ({_SUFFIXES})")
    con.add_argument("dst", metavar="OUT", help="output log (.log, .asc, .blf, .trc, .csv)")
    con.set_defaults(func=_convert)


def _warn_corrupt(summary: str) -> None:
    if summary:
        print(f"warning: {summary}", file=sys.stderr)


def _inspect(args) -> int:
    from vcas.errors import UserError
    from vcas.tracetool import InspectConfig, format_report, inspect_trace, load_dbcs

    try:
        config = InspectConfig(gap_cycles=args.gap_cycles, strict_unknown=args.strict_unknown)
    except ValueError as exc:
        raise UserError(f"--gap-cycles: {exc}") from None
    dbcs = load_dbcs(args.dbc)
    report = inspect_trace(args.file, dbcs, config)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(format_report(report))
    if (args.strict or args.strict_unknown) and report.violation_count:
        return 1
    return 0


def _decode(args) -> int:
    from vcas.tracetool import decode_lines, load_dbcs, open_trace

    dbcs = load_dbcs(args.dbc)
    reader = open_trace(args.file)
    out = sys.stdout
    try:
        for line in decode_lines(args.file, dbcs, args.id, not args.no_decode_choices, reader=reader):
            out.write(line + "\n")
        out.flush()
    except BrokenPipeError:  # `vcas trace decode x.log | head`
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    _warn_corrupt(reader.summary())
    return 0


def _plot(args) -> int:
    from vcas.tracetool import load_dbcs, plot_trace

    dbcs = load_dbcs(args.dbc)
    res = plot_trace(args.file, dbcs, args.out, args.signal, title=args.title)
    empty = [name for name, n in res.samples.items() if n == 0]
    for name in empty:
        print(f"warning: {name}: no frames in {args.file}", file=sys.stderr)
    _warn_corrupt(res.corrupt_summary)
    counts = ", ".join(f"{k} {v}" for k, v in res.samples.items())
    print(f"wrote {res.out} ({len(res.panels)} panel(s): {counts} samples"
          + (f"; {res.frames_skipped} frame(s) with wrong DLC/CRC not plotted" if res.frames_skipped else "")
          + ")")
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
