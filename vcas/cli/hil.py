"""``vcas hil``: the closed-loop HIL bench.

    vcas hil list [--all]
    vcas hil run SCENARIO [--set key=value ...] [--scorer ttc|paper]
                 [--sensor objects|render|camera] [--bus virtual|socketcan:CH | -i IFACE -c CH]
                 [--fault NAME[:ARG][@WHEN] ...] [--out DIR] [--realtime] [--config FILE]
                 [--param section.key=value ...] [--bench key=value ...] [--trace NAME]
                 [--no-plot] [--json]
    vcas hil sweep euro-ncap|night|robustness|robustness-mini|faults|faults-mini [--jobs N]
                 [--engine pool|ray] [--address ADDR] [--resume] [--out DIR] [--scorer ...]
                 [--sensor ...] [--config FILE] [--param ...] [--bench ...] [--plots]
                 [--only PREFIX ...] [--json]

See README "Closed-loop HIL bench". Every user mistake (unknown scenario, bad --set / --fault / --param,
a fault timed at or after the scenario's duration_s, --out naming a file, --only naming no run) is
one line and a non-zero exit, before anything runs or is written.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vcas.cli.busargs import BUS_METAVAR, add_bus_arguments, split_bus_spec
from vcas.cli.params import dotted, merge
from vcas.errors import ConfigError, UserError

__all__ = ["add_subparser", "handler"]


def add_subparser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "hil", help="closed-loop HIL bench: Euro NCAP scenarios, faults, sweep",
        description="Closed-loop bench: a simulated world feeds the real perception pipeline, the "
                    "real actuation layer sends real CAN frames, the simulated brake ECU brakes "
                    "and the ego decelerates by what the ECU reports on the bus.")
    sub = p.add_subparsers(dest="hil_command", metavar="ACTION")

    ls = sub.add_parser("list", help="scenarios and their parameters",
                        description="List the scenarios (Euro NCAP CCRs, CCRm, CCRb and the "
                                    "false-activation set) with the parameters each sets; --all "
                                    "shows every settable parameter, --json one JSON document.")
    ls.add_argument("--all", action="store_true", help="every settable parameter of each scenario")
    ls.add_argument("--json", action="store_true", help="one JSON document")
    ls.set_defaults(func=_list)

    run = sub.add_parser("run", help="run one scenario closed-loop",
                         description="Run one scenario closed-loop and write report.json, the "
                                     "CAN trace and report.png to --out (default "
                                     "out/hil/SCENARIO). Scenario names: 'vcas hil list'. On "
                                     "SocketCAN the brake ECU runs as its own 'vcas ecu' process "
                                     "in real time.")
    run.add_argument("scenario", help="scenario name (see 'vcas hil list')")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a scenario parameter by name (repeatable)")
    _common(run)
    run.add_argument("--bus", nargs="?", const=None, default=None, metavar=BUS_METAVAR,
                     help="virtual (default: a fresh in-process channel) or socketcan:CHANNEL "
                          "(the ECU then runs as a separate 'vcas ecu' process, real time); the "
                          "short form of -i/-c. -c CHANNEL without -i means socketcan")
    add_bus_arguments(run)
    run.add_argument("--fault", action="append", default=[], metavar="NAME[:ARG][@WHEN]",
                     help="inject a fault (repeatable): drop:PCT%%, drop-burst:DUR, delay:DUR, "
                          "corrupt-crc:PCT%%, stuck-counter, skip-counter, second-sender, "
                          "ecu-silent:AT_S, camera-freeze:AT_S, detector-dropout:AT_S:DURATION_S; "
                          "attacks: forge-brake[:EVERY], forge-release, forge-kickdown[:EVERY], "
                          "replay, flood[:RATE_HZ]")
    run.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="output directory (default: out/hil/SCENARIO)")
    run.add_argument("--realtime", action="store_true",
                     help="pace the simulated clock to the wall clock")
    run.add_argument("--trace", default="trace.log", metavar="NAME",
                     help="trace file name; the suffix picks the format: .log (candump -L), "
                          ".asc, .blf, .csv, .trc, .mf4; add .gz to compress a text format "
                          "(trace.log.gz) (default: trace.log)")
    run.add_argument("--no-plot", action="store_true", help="do not write report.png")
    run.add_argument("--json", action="store_true", help="print report.json instead of the paragraph")
    run.set_defaults(func=_run)

    sw = sub.add_parser(
        "sweep", help="run a whole test suite (euro-ncap, night, robustness, faults) on a process "
                      "pool or Ray",
        description="Run every run of a suite: euro-ncap (every CCRs, CCRm, CCRb test at every "
                    "overlap and every false-activation case, 126 runs), night (their night twins "
                    "at 100 % overlap, CCRs 10..50, CCRm 30..60 km/h, the CCRb and the "
                    "false-activation cases, 19 runs, on the render sensor by default), "
                    "robustness (the Euro "
                    "NCAP tests at 100 % overlap and the false-activation cases x box jitter "
                    "0/5/10 % x dropouts 0/10/20 % x extra latency 0/50/100/150 ms x 2 seeds, "
                    "2160 runs), robustness-mini (24 runs), faults (every fault kind at its "
                    "levels on CCRs 20/40 and CCRm 50 x 3 seeds, and the five SecOC attacks "
                    "with SecOC off and on, also on fa-following-2s, 273 runs, with the table "
                    "OUT/faults.md, .csv and faults_summary.md) or faults-mini (3 runs). Rows "
                    "stream into OUT/results.jsonl as runs finish; OUT/summary.json and "
                    "OUT/summary.png at the end, also after Ctrl-C (for the runs that finished).")
    sw.add_argument("suite", help="euro-ncap, night, robustness, robustness-mini, faults or "
                                  "faults-mini")
    sw.add_argument("--jobs", type=int, default=2, metavar="N",
                    help="worker processes, or Ray CPUs of a local Ray (default 2)")
    sw.add_argument("--engine", default="pool", choices=("pool", "ray"),
                    help="pool: worker processes on this machine (default); ray: Ray tasks, on a "
                         "local Ray bound to 127.0.0.1 or on the cluster at --address "
                         "(needs the scale extra: pip install -e '.[scale]')")
    sw.add_argument("--address", default=None, metavar="ADDR",
                    help="with --engine ray: the Ray cluster to run on (HOST:PORT or ray://...); "
                         "default: start a local Ray with --jobs CPUs")
    sw.add_argument("--resume", action="store_true",
                    help="keep the runs already in OUT/results.jsonl that were made with the same "
                         "settings and code, and run only the rest (default: start afresh)")
    sw.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="output directory (default: out/sweep-SCORER, the other suites "
                         "out/SUITE-SCORER)")
    _common(sw)
    sw.add_argument("--plots", action="store_true", help="also write report.png for every run")
    sw.add_argument("--only", action="append", default=[], metavar="PREFIX",
                    help="only runs whose id starts with PREFIX (repeatable), e.g. ccrb-; in a "
                         "robustness suite also a noise tag, e.g. j10-d20-, in a faults suite "
                         "a fault case, e.g. ecu-silent")
    sw.add_argument("--json", action="store_true",
                    help="print summary.json (totals and every row) instead of the summary line")
    sw.set_defaults(func=_sweep)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    return p


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scorer", default="ttc", choices=("ttc", "paper"),
                   help="risk scorer of the perception back end (default: ttc)")
    p.add_argument("--sensor", default=None, choices=("objects", "render", "camera"),
                   help="objects: projected 3D boxes -> Detections; render: synthetic frames -> "
                        "stitch -> oracle detector -> brake-light analysis on pixels; camera: "
                        "real car photos composited on a real road -> the real detector "
                        "(yolox, ../shared; --bench camera.KEY=VALUE). Default: objects; render "
                        "at night (--set night=true, the night suite): lamps are read from pixels")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="vcas TOML config ([risk], [policy], [supervisor], [tracker], ...)")
    p.add_argument("--param", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config value, e.g. risk.fcw_lead_s=2.4 (repeatable)")
    p.add_argument("--bench", action="append", default=[], metavar="KEY=VALUE",
                   help="bench parameter, e.g. sensor.latency_s=0.08, ecu_tick_s=0.001 or "
                        "secoc=true (SecOC on the bench's bus, TEST-ONLY key in OUT/secoc)")


# -- parsing helpers ---------------------------------------------------------------------------
def _config_data(args) -> dict:
    from vcas.config import load_toml

    data = load_toml(args.config) if args.config else {}
    params = dotted(args.param, "--param")
    for section, table in params.items():
        if not isinstance(table, dict):
            raise UserError(f"--param {section}=...: expected SECTION.KEY=VALUE")
    return merge(data, params)


def _app_config(data: dict, args):
    from vcas.config import AppConfig

    src = str(args.config) if args.config else ("--param" if args.param else "defaults")
    return AppConfig(data, source=src).validate()


def _bench(args):
    from hil.runner import BenchConfig
    from vcas.config import build

    data = dotted(args.bench, "--bench")
    return build(BenchConfig, data, where="", source="--bench"), data


# -- actions -----------------------------------------------------------------------------------
def _list(args) -> int:
    from hil.faults import FAULTS
    from hil.scenarios import SCENARIOS

    if args.json:
        print(json.dumps({name: {"family": s.family, "description": s.description,
                                 "parameters": s.parameters(),
                                 "start_gap_m": round(s.start_gap_m, 3)}
                          for name, s in SCENARIOS.items()}, indent=2))
        return 0
    import dataclasses

    from hil.scenarios import Scenario

    defaults = {f.name: f.default for f in dataclasses.fields(Scenario)}
    core = ("ego_speed_kmh", "target_speed_kmh", "overlap_pct", "duration_s", "expect_brake")
    for name, s in SCENARIOS.items():
        print(f"{name}  [{s.family}]  {s.description}")
        params = s.parameters()
        # the core parameters and whatever this scenario sets differently from the generic
        # defaults (--all: every settable parameter)
        shown = params if args.all else {k: v for k, v in params.items()
                                         if k in core or v != defaults.get(k)}
        print("    " + "  ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in shown.items())
              + f"  (start gap {s.start_gap_m:.1f} m)")
    print("\nfaults (--fault NAME[:ARG][@WHEN]):")
    for name, (syntax, when, what) in FAULTS.items():
        spec = name + (":" + syntax if syntax else "")
        print(f"    {spec:34s} {what}" + (f" (default @{when})" if when else ""))
    print("\nsweeps: `vcas hil sweep euro-ncap` (CCRs 10..50, CCRm 30..80, CCRb 12/40 m x "
          "2/6 m/s^2, overlaps -75/-50/50/75/100 %, plus every false-activation case); "
          "`vcas hil sweep robustness` (those at 100 % x box jitter x dropouts x latency x seeds)")
    return 0


def _bench_bus(args) -> tuple[str | None, str | None]:
    """(interface, channel) of ``--bus`` / ``-i`` / ``-c``. A channel names a SocketCAN
    interface: the bench's only bus with channels (its virtual bus is a fresh in-process one), so
    ``-c vcan0`` alone means socketcan and a channel on the virtual bus is a mistake, not a
    silently private virtual bus called vcan0."""
    spec_interface, spec_channel = split_bus_spec(args.bus)
    interface = args.interface or spec_interface
    channel = args.channel or spec_channel
    if interface is None and channel is not None:
        interface = "socketcan"
    if interface == "virtual" and channel is not None:
        raise UserError(f"-c {channel}: the bench's virtual bus is in-process and takes no "
                        f"channel; for SocketCAN give -i socketcan -c {channel} "
                        f"(or --bus socketcan:{channel})")
    return interface, channel


def _run(args) -> int:
    from hil.faults import parse_faults
    from hil.report import outcome_line
    from hil.runner import RunInterrupted, RunOptions, parse_bus, run
    from hil.scenarios import apply_overrides, get_scenario, parse_assignments

    scn = apply_overrides(get_scenario(args.scenario), parse_assignments(args.set))
    if args.sensor is None:
        args.sensor = "render" if scn.night else "objects"
    faults = parse_faults(args.fault)
    bus = parse_bus(None, *_bench_bus(args))
    bench, _ = _bench(args)
    app = _app_config(_config_data(args), args)
    if Path(args.trace).name != args.trace:
        raise UserError(f"--trace {args.trace}: give a file name, not a path (it goes to --out)")
    out = args.out if args.out is not None else Path("out") / "hil" / scn.name
    try:
        rep = run(RunOptions(scn, out, scorer=args.scorer, sensor=args.sensor, bus=bus,
                             faults=faults, realtime=args.realtime, plot=not args.no_plot,
                             trace_name=args.trace, app_config=app, bench=bench))
    except ValueError as exc:  # a config value the stages refuse
        raise ConfigError(str(exc)) from None
    except RunInterrupted as exc:  # Ctrl-C: the trace is closed and readable up to here
        where = f"trace up to the interrupt: {exc.trace}" if exc.trace else "no trace yet"
        print(f"vcas hil run: interrupted at t={exc.t_s:.3f} s (simulated); no report; {where}",
              file=sys.stderr, flush=True)
        return 130
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(outcome_line(rep))
        if rep.get("detection_quality") is not None:
            dq = rep["detection_quality"]
            print(quality_line({**dq, "runs": 1,
                                "first_detected_range_m_median": dq["first_detected_range_m"]}))
    return 0


def _sweep(args) -> int:
    import sys

    from hil.sweep import SweepInterrupted, run_sweep

    from hil.sweep import SUITE_SENSORS

    if args.sensor is None:
        args.sensor = SUITE_SENSORS.get(args.suite, "objects")
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.address is not None and args.engine != "ray":
        raise UserError("--address needs --engine ray")
    _, bench_data = _bench(args)
    data = _config_data(args)
    app = _app_config(data, args)  # typos fail here, once, not in every worker
    from dbc import load_database

    load_database(app.can.dbc_path)  # so does a DBC that breaks the contract (one line)
    out = args.out if args.out is not None else Path("out") / (
        f"sweep-{args.scorer}" if args.suite == "euro-ncap" else f"{args.suite}-{args.scorer}")
    try:
        summary = run_sweep(args.suite, out, jobs=args.jobs, scorer=args.scorer,
                            sensor=args.sensor, config_data=data, bench_data=bench_data,
                            plots=args.plots, only=args.only or None, engine=args.engine,
                            address=args.address, resume=args.resume)
    except SweepInterrupted as exc:
        s = exc.summary
        if args.json:
            print(json.dumps(s, indent=2))
        print(f"interrupted after {s['finished_runs']} of {s['planned_runs']} runs; "
              f"{sweep_line(s, args, out)}; rerun with --resume to finish", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(sweep_line(summary, args, out) + ".")
        dq = summary.get("detection_quality")
        if dq is not None:
            print(quality_line(dq))
        if "beside_objects" in summary:
            print(f"\nthe same runs with the objects sensor ({out / 'objects'}, "
                  f"{summary['beside_objects']['wall_time_s']:.1f} s) beside the camera's "
                  f"({out / 'beside_objects.md'}):\n")
            print((out / "beside_objects.md").read_text().rstrip())
    return 1 if summary["totals"]["errors"] else 0


def quality_line(dq: dict) -> str:
    """Detection quality (pooled) in one line: recall / precision / mean IoU per range bin."""
    parts = []
    for name, b in dq["bins"].items():
        if not b["truths"] and not b["detections"]:
            continue
        f = (lambda v: "-" if v is None else f"{v:.2f}")
        parts.append(f"{name} recall {f(b['recall'])} precision {f(b['precision'])} "
                     f"IoU {f(b['mean_iou'])} ({b['truths']} boxes)")
    first = dq.get("first_detected_range_m_median")
    return (f"detection quality at IoU {dq['iou_match']}: " + "; ".join(parts)
            + (f"; target first detected at {first:.1f} m (median of {dq['runs']} runs)"
               if first is not None else "; target never detected"))


def sweep_line(summary: dict, args, out: Path) -> str:
    """The one line `vcas hil sweep` prints (without the final full stop)."""
    t = summary["totals"]
    if summary.get("fault_table") is not None:
        return fault_sweep_line(summary, args, out)
    how = f"{args.jobs} jobs" if args.engine == "pool" else \
        (f"ray at {args.address}" if args.address else f"local ray, {args.jobs} CPUs")
    distinct = summary.get("distinct_runs")
    resumed = summary.get("resumed_runs") or 0
    return (f"{summary['suite']} sweep (scorer {args.scorer}, sensor {args.sensor}, {how}): "
            f"{t['runs']} runs"
            + (f" ({distinct} distinct)" if distinct is not None else "")
            + (f", {resumed} of them resumed from results.jsonl" if resumed else "")
            + f" in {summary['wall_time_s']:.1f} s; {t['avoided']}/{t['scored_tests']} "
            f"tests avoided, {t['collisions']} collisions, {t['false_activations']}/"
            f"{t['false_activation_cases']} false activations, Euro NCAP points "
            f"{t['points']:.2f}/{t['max_points']:.0f} ({t['points_pct']} %)"
            + (f", {t['errors']} runs FAILED" if t["errors"] else "")
            + f". Results: {out / 'results.jsonl'}"
            + (f" (+ {Path(summary['results_parquet']).name})"
               if summary.get("results_parquet") else "")
            + f"  Summary: {out / 'summary.json'}  Plot: {out / 'summary.png'}")


def fault_sweep_line(summary: dict, args, out: Path) -> str:
    """`vcas hil sweep faults`: the line (without the final full stop)."""
    cases = summary["fault_table"]["cases"]
    t = summary["totals"]

    def total(kinds, key):
        return sum(c[key] for c in cases if c["kind"] in kinds)
    runs_ce = total(("can", "ecu"), "runs")
    runs_cam = total(("camera",), "runs")

    def attacks(secoc: bool) -> str:
        sel = [c for c in cases if c["kind"] == "attack" and c.get("secoc") is secoc]
        return (f"SecOC {'on' if secoc else 'off'} {sum(c['false_brakes'] for c in sel)} false "
                f"brakes, {sum(c['aeb_lost'] for c in sel)} lost AEB in "
                f"{sum(c['runs'] for c in sel)} runs")
    attack_part = (f"; attacks: {attacks(False)}, {attacks(True)}"
                   if any(c["kind"] == "attack" for c in cases) else "")
    return (f"{summary['suite']} sweep (scorer {args.scorer}, sensor {args.sensor}, {args.jobs} "
            f"jobs): {t['runs']} runs in {summary['wall_time_s']:.1f} s; CAN/ECU faults: "
            f"{total(('can', 'ecu'), 'detected')}/{runs_ce} detected, "
            f"{total(('can', 'ecu'), 'collisions')} collisions, "
            f"{total(('can', 'ecu'), 'unrequested_brakes')} unrequested brakes; camera "
            f"faults: {total(('camera',), 'meets_target')}/{runs_cam} warned without a false "
            f"brake{attack_part}; target met in {total(('can', 'ecu', 'attack', 'camera'), 'meets_target')}/"
            f"{t['runs']} runs" + (f", {t['errors']} runs FAILED" if t["errors"] else "")
            + f". Table: {out / 'faults.md'} (per case: {out / 'faults_summary.md'})  "
            f"Results: {out / 'results.jsonl'}")


def handler(args) -> int:
    return args.func(args)
