"""``vcas hil sweep SUITE``: a whole suite of closed-loop runs, on a process pool or on Ray.

Where this sits: on top of :func:`hil.runner.run`; the engines are :mod:`hil.sweep_engines`, the
plots :mod:`hil.sweep_plots`.

Suites (:data:`SUITES`):

* ``euro-ncap``: every Euro NCAP CCR test point at every overlap and every false-activation case
  (:func:`hil.scenarios.euro_ncap_matrix`), 126 runs; run id = scenario name.
* ``night``: night variants (``Scenario.night``) of the Euro NCAP tests at 100 % overlap, CCRs
  10..50 and CCRm 30..60 km/h in 10 km/h steps, the four CCRb, and the six false-activation
  cases (:func:`hil.scenarios.night_matrix`), 19 runs; run id ``night-`` + the day id. Its
  default sensor is ``render`` (:data:`SUITE_SENSORS`): the lamps are read from the pixels.
* ``robustness``: the Euro NCAP tests at 100 % overlap (CCRs 10..50, CCRm 30..80, CCRb
  {12, 40 m} x {2, 6 m/s^2}) and the six false-activation cases, 30 scenarios, x sensor noise
  x seeds (:data:`ROBUSTNESS`): box jitter ``sensor.noise_rel_pct`` 0/5/10 % of the box size
  (1 sigma per edge), dropouts ``sensor.dropout_pct`` 0/10/20 %, extra latency 0/50/100/150 ms
  on top of the bench's ``sensor.latency_s`` (50 ms by default), sensor seeds 1 and 2: 36 noise
  cells, 2,160 runs. Run id ``SCENARIO.jJ-dD-lL-sS``, e.g. ``ccrs-40kmh-100pct.j5-d10-l100-s1``.
  The grid's values replace the user's ``--bench sensor.noise_rel_pct / dropout_pct / seed``.
* ``robustness-mini``: the same machinery on 3 scenarios x 2 x 2 x 2 noise levels x 1 seed
  (24 runs), for tests and a quick look.
* ``faults``: every fault kind of ``hil.faults.FAULTS`` at its levels on CCRs 20, CCRs 40 and
  CCRm 50 km/h x sensor seeds 1..3, and the attacks of ``hil.attackers`` with SecOC off and on,
  also on fa-following-2s (:mod:`hil.fault_suite`, 273 runs); run id ``SCENARIO.CASE.sSEED``
  (attacks ``SCENARIO.CASE.plain|secoc.sSEED``); writes ``faults.csv``, ``faults.md`` and ``faults_summary.md`` (no
  summary.png).
  ``faults-mini``: 3 of its runs (tests).

``only`` keeps the runs whose id, or whose noise tag (``j5-d10-``), starts with one of the
prefixes; a prefix that selects nothing, or an ``out_dir`` that cannot be a directory, is a
one-line :class:`vcas.errors.UserError` before anything runs or is written.

Output, under ``out_dir``:

* ``runs/<id>/``: each run's trace and report.json (report.png with ``plots=True``);
* ``results.jsonl``: one row per finished run, appended and flushed as it finishes (in the order
  runs finish), so an interrupted or killed sweep loses at most the runs in flight; resumed, it
  also keeps the rows of runs this sweep does not plan (another ``--only``);
* ``results.parquet``: the same table at the end, when pyarrow is installed (optional);
* ``summary.json``: the rows in suite order plus totals (robustness: also per noise cell), and
  ``interrupted``, ``planned_runs``, ``resumed_runs``;
* ``summary.png``: euro-ncap heat maps of the impact speed; robustness suites the heat map of
  avoided tests and false activations per noise cell.

Resume (``resume=True``, ``--resume``): rows already in ``results.jsonl`` whose ``key`` matches a
planned run are kept and that run is skipped. The key is a hash of everything that decides a
run's result: the scenario's parameters, scorer, sensor, the config and bench data, and the
source code of the bench and of the code under test (``hil``, ``vcas``, ``actuation``,
``firmware_sim``, ``dbc``), so a row made with other settings or other code is never reused.
``error`` rows are run again, and so is a run whose row has another key (its old row leaves the
table). Without ``resume`` the table starts empty.

Results do not depend on the engine or the number of workers: a run is a pure function of its
job (every random draw is seeded from the bench config); only ``wall_time_s`` and the paths
differ (:data:`VOLATILE_KEYS`).
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.detection_quality import beside_table, pool
from hil.scenarios import Scenario, euro_ncap_matrix, night_matrix
from hil.sweep_engines import ENGINES, execute
from hil.sweep_plots import write_robustness_plot, write_summary_plot
from vcas.cli.params import merge
from vcas.errors import UserError

__all__ = ["ENGINES", "ROBUSTNESS", "SUITES", "SUITE_SENSORS", "VOLATILE_KEYS", "RunSpec",
           "SweepInterrupted",
           "error_row", "plan", "read_results", "run_sweep", "summarize", "summarize_noise",
           "write_robustness_plot", "write_summary_plot"]

SUITES = ("euro-ncap", "night", "robustness", "robustness-mini", "faults", "faults-mini")
#: a suite's sensor when the user names none (``--sensor``); the others use objects
SUITE_SENSORS = {"night": "render"}

#: per robustness suite: scenario filter, jitter %, dropout %, extra latency ms, seeds
ROBUSTNESS = {
    "robustness": dict(jitter_pct=(0, 5, 10), dropout_pct=(0, 10, 20),
                       latency_ms=(0, 50, 100, 150), seeds=(1, 2)),
    "robustness-mini": dict(jitter_pct=(0, 10), dropout_pct=(0, 20), latency_ms=(0, 150),
                            seeds=(1,), scenarios=("ccrs-20kmh-100pct", "ccrm-50kmh-100pct",
                                                   "fa-following-2s")),
}

#: row fields that differ between two sweeps of the same runs (time, where the files are)
VOLATILE_KEYS = ("wall_time_s", "trace", "plot")

_ROW_KEYS = ("scenario", "family", "outcome", "decided", "collision", "impact_speed_kmh", "min_gap_m",
             "first_warning_ttc_s", "first_brake_ttc_s", "false_activation", "euro_ncap_points",
             "ecu_final_state", "e2e_errors", "sim_time_s", "wall_time_s", "trace", "plot",
             # forward collision warning and last-moment braking (hil.report)
             "first_warning_t_s", "first_brake_t_s", "warning_lead_s", "false_warning",
             "physical_limit_t_s", "physical_limit_ttc_s", "brake_before_limit_s")
_NOISE_KEYS = ("jitter_pct", "dropout_pct", "latency_ms", "seed")


class SweepInterrupted(Exception):
    """Ctrl-C: the summary of what finished is written; ``summary`` is it."""

    def __init__(self, summary: dict) -> None:
        self.summary = summary
        super().__init__(f"interrupted after {summary['finished_runs']} of "
                         f"{summary['planned_runs']} runs")


@dataclass(frozen=True)
class RunSpec:
    """One planned run: its id, scenario, bench overrides and the columns that describe them."""

    run_id: str
    scenario: Scenario
    bench: dict = field(default_factory=dict)  # merged over the user's --bench data
    tags: dict = field(default_factory=dict)  # extra row columns (the noise cell, the seed)
    faults: tuple = ()  # --fault specs of the run (fault suites)


# -- suites --------------------------------------------------------------------------------------
def plan(name: str, bench_data: dict | None = None) -> list[RunSpec]:
    """The runs of a suite, in suite order."""
    if name == "euro-ncap":
        return [RunSpec(s.name, s) for s in euro_ncap_matrix()]
    if name == "night":
        return [RunSpec(s.name, s) for s in night_matrix()]
    from hil.fault_suite import FAULT_SUITES

    if name in FAULT_SUITES:
        from hil.fault_suite import plan as fault_plan

        return fault_plan(name, bench_data)
    if name not in ROBUSTNESS:
        raise UserError(f"unknown suite '{name}'; known: {', '.join(SUITES)}")
    grid = ROBUSTNESS[name]
    base = [s for s in euro_ncap_matrix() if not s.scored or s.overlap_pct == 100.0]
    if "scenarios" in grid:
        base = [s for s in base if s.name in grid["scenarios"]]
    from hil.sensors import SensorConfig

    lat0_s = float(((bench_data or {}).get("sensor") or {}).get("latency_s",
                                                                 SensorConfig().latency_s))
    specs = []
    for j in grid["jitter_pct"]:
        for d in grid["dropout_pct"]:
            for lat in grid["latency_ms"]:
                for seed in grid["seeds"]:
                    tag = f"j{j}-d{d}-l{lat}-s{seed}"
                    sensor = {"noise_rel_pct": float(j), "dropout_pct": float(d),
                              "latency_s": round(lat0_s + lat / 1000.0, 6), "seed": seed}
                    tags = {"jitter_pct": j, "dropout_pct": d, "latency_ms": lat, "seed": seed}
                    specs.extend(RunSpec(f"{s.name}.{tag}", s, {"sensor": sensor}, tags)
                                 for s in base)
    return specs


def select_only(name: str, specs: list[RunSpec], only: list[str]) -> list[RunSpec]:
    """The runs whose id (or noise tag) starts with one of ``only``; a prefix that selects
    nothing is a one-line :class:`vcas.errors.UserError` naming the known prefixes."""
    def hit(spec: RunSpec, prefix: str) -> bool:
        tag = spec.run_id.partition(".")[2]
        return bool(prefix) and (spec.run_id.startswith(prefix) or tag.startswith(prefix))

    for prefix in only:
        if not any(hit(s, prefix) for s in specs):
            names = list(dict.fromkeys(s.scenario.name for s in specs))
            known = list(dict.fromkeys(n.split("-")[0] + "-" for n in names
                                       if not n.startswith("fa-")))
            fa = [n for n in names if n.startswith("fa-")]
            noise = (" and fault cases such as ecu-silent" if specs[0].faults else
                     " and noise tags such as j5-d10-l100-s1") if specs[0].tags else ""
            raise UserError(
                f"--only {prefix!r}: no run of {name} starts with it; known prefixes: "
                f"{', '.join(known)} (e.g. ccrs-40kmh-, ccrm-55kmh-m50pct, ccrb-12m-6mps2-), "
                f"the false-activation cases {', '.join(fa)}{noise}")
    return [s for s in specs if any(hit(s, p) for p in only)]


# -- one run -------------------------------------------------------------------------------------
def _row(rep: dict) -> dict:
    row = {k: rep.get(k) for k in _ROW_KEYS}
    p = rep["params"]
    row.update(ego_speed_kmh=p["ego_speed_kmh"], target_speed_kmh=p["target_speed_kmh"],
               overlap_pct=p["overlap_pct"], gap_m=p["gap_m"],
               target_accel_mps2=p["target_accel_mps2"])
    dq = rep.get("detection_quality")  # only where a detector read pixels (render, camera)
    if dq is not None:
        row.update(first_detected_range_m=dq["first_detected_range_m"], detection_quality=dq)
    return row


def error_row(job: tuple, error: str) -> dict:
    """The row of a run that raised or whose worker died."""
    scn, key, run_id, tags = job[0], job[7], job[8], job[9]
    return {"run": run_id, "key": key, "scenario": scn.name, "family": scn.family,
            "outcome": "error", "error": error, "collision": None,
            "euro_ncap_points": 0.0 if scn.scored else None, "false_activation": None,
            "ego_speed_kmh": scn.ego_speed_kmh, "target_speed_kmh": scn.target_speed_kmh,
            "overlap_pct": scn.overlap_pct, "gap_m": scn.gap_m,
            "target_accel_mps2": scn.target_accel_mps2, **tags}


# the worker: everything it needs travels as plain data
def _work(job: tuple) -> dict:
    scn, out_dir, scorer, sensor, config_data, bench_data, plots, key, run_id, tags = job[:10]
    faults = job[10] if len(job) > 10 else ()
    from hil.faults import parse_faults
    from hil.runner import BenchConfig, RunOptions, run
    from vcas.config import AppConfig, build

    try:
        app = AppConfig(config_data, source="sweep config")
        bench = build(BenchConfig, bench_data, where="", source="--bench")
        rep = run(RunOptions(scn, Path(out_dir), scorer=scorer, sensor=sensor, plot=plots,
                             app_config=app, bench=bench, faults=parse_faults(faults)))
        row = {"run": run_id, "key": key, **_row(rep), **tags}
        if faults:
            from hil.fault_suite import fault_row

            row.update(fault_row(rep, faults[0], tags.get("fault_kind", "can")))
    except Exception as exc:  # noqa: BLE001 - one broken run must not lose the others
        return error_row(job, f"{type(exc).__name__}: {exc}")
    return row


_CODE_DIRS = ("hil", "vcas", "actuation", "firmware_sim", "dbc")


def code_fingerprint() -> str:
    """A hash of the source that decides a run's result (see the module docstring)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for d in _CODE_DIRS:
        for p in sorted((root / d).rglob("*")):
            # (and the camera sensor's annotation, hil/data/*.json)
            if (p.suffix in (".py", ".dbc") or (p.suffix == ".json" and p.parent.name == "data"
                                                and d == "hil")) and p.is_file():
                h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _run_key(spec_data: dict) -> str:
    return hashlib.sha256(json.dumps(spec_data, sort_keys=True, default=str).encode()
                          ).hexdigest()[:20]


# -- the results table ---------------------------------------------------------------------------
def read_results(path: Path) -> list[dict]:
    """The rows of a results.jsonl; a line cut by a kill (the last one) is skipped."""
    rows = []
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return rows
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and "key" in row and "run" in row:
            rows.append(row)
    return rows


def _open_table(path: Path, keep: list[dict]):
    """results.jsonl with the kept rows (and nothing else), open for appending."""
    try:
        with open(path, "w") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in keep)
        return open(path, "a", buffering=1)
    except OSError as exc:
        raise UserError(f"--out {path.parent}: cannot write {path.name}: "
                        f"{exc.strerror or exc}") from None


def _write_parquet(path: Path, rows: list[dict]) -> str | None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    cols = list(dict.fromkeys(k for r in rows for k in r))
    try:
        pq.write_table(pa.table({k: [r.get(k) for r in rows] for k in cols}), path)
    except (pa.ArrowException, OSError) as exc:
        print(f"vcas hil sweep: warning: {path.name} not written: {exc}", file=sys.stderr)
        return None
    return str(path)


# -- totals --------------------------------------------------------------------------------------
def summarize(rows: list[dict]) -> dict:
    scored = [r for r in rows if r["family"] in ("CCRs", "CCRm", "CCRb")]
    fa = [r for r in rows if r["family"] == "false-activation"]
    totals = {
        "runs": len(rows),
        "scored_tests": len(scored),
        "avoided": sum(1 for r in scored if r.get("outcome") == "avoided"),
        "collisions": sum(1 for r in scored if r.get("collision")),
        "undecided": sum(1 for r in scored if r.get("outcome") == "undecided"),
        "errors": sum(1 for r in rows if r.get("outcome") == "error"),
        "false_activation_cases": len(fa),
        "false_activations": sum(1 for r in fa if r.get("false_activation")),
        "false_warnings": sum(1 for r in fa if r.get("false_warning")),
        "points": round(sum(r.get("euro_ncap_points") or 0.0 for r in scored), 3),
        "max_points": float(len(scored)),
    }
    totals["points_pct"] = round(100.0 * totals["points"] / totals["max_points"], 1) \
        if scored else None
    fam = {}
    for name in ("CCRs", "CCRm", "CCRb"):
        rs = [r for r in scored if r["family"] == name]
        fam[name] = {"tests": len(rs), "avoided": sum(1 for r in rs if r.get("outcome") == "avoided"),
                     "collisions": sum(1 for r in rs if r.get("collision")),
                     "points": round(sum(r.get("euro_ncap_points") or 0.0 for r in rs), 3)}
    totals["by_family"] = fam
    return totals


def summarize_noise(rows: list[dict]) -> list[dict]:
    """Per noise cell (jitter, dropout, latency; seeds pooled): the totals of its runs."""
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        if "jitter_pct" in r:
            cells.setdefault((r["jitter_pct"], r["dropout_pct"], r["latency_ms"]), []).append(r)
    out = []
    for (j, d, lat), rs in sorted(cells.items()):
        t = summarize(rs)
        out.append({"jitter_pct": j, "dropout_pct": d, "latency_ms": lat,
                    **{k: t[k] for k in ("runs", "scored_tests", "avoided", "collisions",
                                         "undecided", "errors", "false_activation_cases",
                                         "false_activations", "points_pct")}})
    return out


def _distinct_runs(specs: list[RunSpec]) -> int | None:
    """How many of the planned runs are distinct tests (euro-ncap; None for a robustness run,
    which differs from every other one by its noise cell or seed)."""
    from hil.scenarios import count_distinct

    if not specs or specs[0].tags:
        return None
    return count_distinct([s.scenario for s in specs])


# -- the sweep -----------------------------------------------------------------------------------
@dataclass
class _State:
    specs: list[RunSpec]
    rows: dict = field(default_factory=dict)  # index -> row
    resumed: int = 0


def _jobs(specs, out_dir: Path, scorer, sensor, config_data, bench_data, plots) -> list[tuple]:
    """One worker job per run, with the key its settings and the code give (``--resume``)."""
    code = code_fingerprint()
    jobs_list = []
    for s in specs:
        bench = merge(bench_data or {}, s.bench)
        spec_data = {"scenario": {"name": s.scenario.name, **s.scenario.parameters()},
                     "scorer": scorer, "sensor": sensor, "config": config_data or {},
                     "bench": bench, "plots": plots, "code": code}
        if s.faults:
            spec_data["faults"] = list(s.faults)
        key = _run_key(spec_data)
        jobs_list.append((s.scenario, str(out_dir / "runs" / s.run_id), scorer, sensor,
                          config_data or {}, bench, plots, key, s.run_id, dict(s.tags),
                          tuple(s.faults)))
    return jobs_list


def run_sweep(name: str, out_dir: Path, *, jobs: int = 2, scorer: str = "ttc",
              sensor: str = "objects", config_data: dict | None = None,
              bench_data: dict | None = None, plots: bool = False, progress: bool = True,
              only: list[str] | None = None, engine: str = "pool", address: str | None = None,
              resume: bool = False, beside_objects: bool = True) -> dict:
    """Run the suite; write results.jsonl, summary.json, summary.png under ``out_dir``; return the
    summary. Ctrl-C: :class:`SweepInterrupted` carrying the summary of what finished. Camera
    sweeps also run the objects sensor on the same runs (:func:`_beside_objects`)."""
    from hil.runner import make_out_dir

    if engine not in ENGINES:
        raise UserError(f"--engine must be one of {', '.join(ENGINES)}, got '{engine}'")
    _check_camera(sensor, bench_data)  # the dashcam pictures, before anything runs
    specs = plan(name, bench_data)
    if only:
        specs = select_only(name, specs, only)  # every prefix must name a run, before anything runs
    out_dir = Path(out_dir)
    make_out_dir(out_dir)
    make_out_dir(out_dir / "runs", option="--out (its runs/ folder)")
    jobs_list = _jobs(specs, out_dir, scorer, sensor, config_data, bench_data, plots)
    st = _State(specs)
    old = read_results(out_dir / "results.jsonl") if resume else []
    by_key = {r["key"]: r for r in old if r.get("outcome") != "error"}
    for i, job in enumerate(jobs_list):
        if job[7] in by_key:
            st.rows[i] = by_key[job[7]]
    st.resumed = len(st.rows)
    todo = [i for i in range(len(jobs_list)) if i not in st.rows]
    # longest runs first keeps every worker busy to the end
    todo.sort(key=lambda i: -jobs_list[i][0].duration_s)
    # with resume the table keeps the rows reused and those of runs this sweep does not plan
    # (another --only); a planned run's other rows (other settings or code, errors) leave it
    planned = {job[8] for job in jobs_list}
    keep = [st.rows[i] for i in sorted(st.rows)] + [r for r in old if r["run"] not in planned]
    table = _open_table(out_dir / "results.jsonl", keep)
    bar = _Progress(len(jobs_list), done=st.resumed) if progress else None

    def on_row(i: int, row: dict) -> None:
        st.rows[i] = row
        table.write(json.dumps(row) + "\n")
        if bar:
            bar.update(row)

    t0 = time.perf_counter()
    main_thread = threading.current_thread() is threading.main_thread()
    sigint = signal.getsignal(signal.SIGINT) if main_thread else None
    interrupted = False
    try:
        execute(_work, jobs_list, todo, on_row, engine=engine, jobs=jobs, address=address)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        table.close()
    try:
        if bar and interrupted:  # at once: the summary plot takes a few seconds more
            bar.stream.write(f"\ninterrupted after {len(st.rows) - st.resumed} new runs (queued "
                             f"runs cancelled, runs in flight stopped); writing the summary of the "
                             f"{len(st.rows)} finished ...\n")
            bar.stream.flush()
        summary = _finish(name, out_dir, st, jobs_list, time.perf_counter() - t0, interrupted,
                          scorer=scorer, sensor=sensor, jobs=jobs, engine=engine)
    finally:
        if main_thread and sigint is not None:
            signal.signal(signal.SIGINT, sigint)  # a second Ctrl-C meant "now" until here
    if interrupted:
        raise SweepInterrupted(summary)
    if sensor == "camera" and beside_objects:
        obj = run_sweep(name, out_dir / "objects", jobs=jobs, scorer=scorer, sensor="objects",
                        config_data=config_data, bench_data=bench_data, plots=False,
                        progress=False, only=only, engine=engine, address=address, resume=resume)
        _beside_objects(out_dir, summary, obj)
    return summary


def _check_camera(sensor: str, bench_data: dict | None) -> None:
    """--sensor camera without its pictures: one line before anything runs."""
    if sensor != "camera":
        return
    from hil.camera import CameraConfig, shared_problem

    shared = ((bench_data or {}).get("camera") or {}).get("shared_dir", CameraConfig().shared_dir)
    problem = shared_problem(shared)
    if problem:
        raise UserError(problem)


def _beside_objects(out_dir: Path, summary: dict, obj: dict) -> None:
    """A camera sweep (``beside_objects``): the same runs with the objects sensor and the same
    bench settings ran under ``out_dir/objects/``; ``summary["beside_objects"]`` and
    ``out_dir/beside_objects.md`` put the two sensors' outcomes side by side."""
    rows, md = beside_table(obj["runs"], summary["runs"])
    summary["beside_objects"] = {"summary": str(out_dir / "objects" / "summary.json"),
                                 "wall_time_s": obj["wall_time_s"], "totals": obj["totals"],
                                 "rows": rows}
    (out_dir / "beside_objects.md").write_text(md + "\n")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def _finish(name, out_dir: Path, st: _State, jobs_list, wall_s: float, interrupted: bool, *,
            scorer, sensor, jobs, engine) -> dict:
    rows = [st.rows[i] for i in sorted(st.rows)]  # suite order
    summary = {"suite": name, "scorer": scorer, "sensor": sensor, "jobs": jobs, "engine": engine,
               "wall_time_s": round(wall_s, 2), "planned_runs": len(jobs_list),
               "finished_runs": len(rows), "resumed_runs": st.resumed,
               "interrupted": interrupted, "distinct_runs": _distinct_runs(st.specs),
               "totals": summarize(rows), "cpu_count": os.cpu_count()}
    if name in ROBUSTNESS:
        summary["noise_cells"] = summarize_noise(rows)
    from hil.fault_suite import FAULT_SUITES

    faults = name in FAULT_SUITES
    if faults:
        from hil.fault_suite import write_tables

        summary["fault_table"] = write_tables(out_dir, rows)
    dq = pool([r.get("detection_quality") for r in rows])
    if dq is not None:  # pooled over the runs (hil.detection_quality)
        summary["detection_quality"] = dq
    summary["runs"] = rows
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if rows and not faults:  # the fault suite's summary is its table (faults.md)
        (write_robustness_plot if name in ROBUSTNESS else write_summary_plot)(
            out_dir / "summary.png", summary)
        summary["summary_png"] = str(out_dir / "summary.png")
    summary["results_jsonl"] = str(out_dir / "results.jsonl")
    table = read_results(out_dir / "results.jsonl")
    summary["results_parquet"] = _write_parquet(out_dir / "results.parquet", table) \
        if table else None
    return summary


class _Progress:
    """A one-line progress bar on stderr (a line per run when stderr is not a terminal)."""

    def __init__(self, total: int, stream=None, width: int = 30, done: int = 0) -> None:
        stream = stream if stream is not None else sys.stderr
        self.total, self.done, self.stream, self.width = total, done, stream, width
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.perf_counter()
        self.collisions = self.false_activations = 0
        if done:
            self.stream.write(f"resumed: {done}/{total} runs already in results.jsonl\n")

    def update(self, row: dict) -> None:
        self.done += 1
        if row.get("collision") and row.get("family") != "false-activation":
            self.collisions += 1
        if row.get("false_activation"):
            self.false_activations += 1
        frac = self.done / self.total
        bar = "#" * int(frac * self.width) + "-" * (self.width - int(frac * self.width))
        el = time.perf_counter() - self.t0
        text = (f"[{bar}] {self.done}/{self.total} {el:5.1f}s  collisions {self.collisions} "
                f"false activations {self.false_activations}  {row.get('run')}: "
                f"{row.get('outcome')}")
        if self.tty:
            self.stream.write("\r" + text[:150].ljust(150))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
