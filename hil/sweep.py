"""``vcas hil sweep euro-ncap``: every Euro NCAP CCR test point and every false-activation case.

Where this sits: on top of :func:`hil.runner.run`. The suite (:func:`hil.scenarios.euro_ncap_matrix`)
is CCRs 10..50 km/h x 5 overlaps, CCRm 30..80 km/h x 5 overlaps, CCRb {12, 40 m} x {2, 6 m/s^2}
x 5 overlaps and the six false-activation cases: 126 closed-loop runs. They run in ``jobs``
worker processes (fork), each run in its own directory ``OUT/runs/<id>/`` (trace + report.json,
report.png with ``plots=True``); a progress bar goes to stderr. The result is
``OUT/summary.json`` (one row per run plus totals) and ``OUT/summary.png`` (heat maps of the
relative impact speed per test, and the false-activation table). ``only`` selects the runs whose
id starts with one of the prefixes; a prefix that selects nothing, or an ``out_dir`` that cannot
be a directory, is a one-line :class:`vcas.errors.UserError` before anything runs or is written.
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from hil.scenarios import OVERLAPS_PCT, Scenario, euro_ncap_matrix

__all__ = ["SUITES", "run_sweep", "summarize", "write_summary_plot"]

SUITES = ("euro-ncap",)

_ROW_KEYS = ("scenario", "family", "outcome", "decided", "collision", "impact_speed_kmh", "min_gap_m",
             "first_warning_ttc_s", "first_brake_ttc_s", "false_activation", "euro_ncap_points",
             "ecu_final_state", "e2e_errors", "sim_time_s", "wall_time_s", "trace", "plot",
             # forward collision warning and last-moment braking (hil.report)
             "first_warning_t_s", "first_brake_t_s", "warning_lead_s", "false_warning",
             "physical_limit_t_s", "physical_limit_ttc_s", "brake_before_limit_s")


def suite(name: str) -> list[Scenario]:
    if name != "euro-ncap":
        from vcas.errors import UserError

        raise UserError(f"unknown suite '{name}'; known: {', '.join(SUITES)}")
    return euro_ncap_matrix()


def select_only(name: str, scenarios: list[Scenario], only: list[str]) -> None:
    """Refuse (one line, :class:`vcas.errors.UserError`) a ``--only`` prefix no run id starts
    with, naming the known prefixes."""
    from vcas.errors import UserError

    ids = [s.name for s in scenarios]
    for prefix in only:
        if not prefix or not any(i.startswith(prefix) for i in ids):
            known = list(dict.fromkeys(i.split("-")[0] + "-" for i in ids
                                       if not i.startswith("fa-")))
            fa = [i for i in ids if i.startswith("fa-")]
            raise UserError(
                f"--only {prefix!r}: no run of {name} starts with it; known prefixes: "
                f"{', '.join(known)} (e.g. ccrs-40kmh-, ccrm-55kmh-m50pct, ccrb-12m-6mps2-), "
                f"and the false-activation cases {', '.join(fa)}")


def _row(rep: dict) -> dict:
    row = {k: rep.get(k) for k in _ROW_KEYS}
    p = rep["params"]
    row.update(ego_speed_kmh=p["ego_speed_kmh"], target_speed_kmh=p["target_speed_kmh"],
               overlap_pct=p["overlap_pct"], gap_m=p["gap_m"],
               target_accel_mps2=p["target_accel_mps2"])
    return row


# the worker: everything it needs travels as plain data
def _work(job: tuple) -> dict:
    scn, out_dir, scorer, sensor, config_data, bench_data, plots = job
    from hil.runner import BenchConfig, RunOptions, run
    from vcas.config import AppConfig, build

    app = AppConfig(config_data, source="sweep config")
    bench = build(BenchConfig, bench_data, where="", source="--bench")
    try:
        rep = run(RunOptions(scn, Path(out_dir), scorer=scorer, sensor=sensor, plot=plots,
                             app_config=app, bench=bench))
    except Exception as exc:  # noqa: BLE001 - one broken run must not lose the others
        return {"scenario": scn.name, "family": scn.family, "outcome": "error",
                "error": f"{type(exc).__name__}: {exc}", "collision": None,
                "euro_ncap_points": 0.0 if scn.scored else None,
                "false_activation": None, "ego_speed_kmh": scn.ego_speed_kmh,
                "target_speed_kmh": scn.target_speed_kmh, "overlap_pct": scn.overlap_pct,
                "gap_m": scn.gap_m, "target_accel_mps2": scn.target_accel_mps2}
    return _row(rep)


class _Progress:
    """A one-line progress bar on stderr (a line per run when stderr is not a terminal)."""

    def __init__(self, total: int, stream=None, width: int = 30) -> None:
        stream = stream if stream is not None else sys.stderr
        self.total, self.done, self.stream, self.width = total, 0, stream, width
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.t0 = time.perf_counter()
        self.collisions = self.false_activations = 0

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
                f"false activations {self.false_activations}  {row.get('scenario')}: "
                f"{row.get('outcome')}")
        if self.tty:
            self.stream.write("\r" + text[:150].ljust(150))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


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


def run_sweep(name: str, out_dir: Path, *, jobs: int = 2, scorer: str = "ttc",
              sensor: str = "objects", config_data: dict | None = None,
              bench_data: dict | None = None, plots: bool = False, progress: bool = True,
              only: list[str] | None = None) -> dict:
    """Run the suite; write summary.json and summary.png under ``out_dir``; return the summary."""
    from hil.runner import make_out_dir

    scenarios = suite(name)
    if only:
        select_only(name, scenarios, only)  # every prefix must name a run, before anything runs
        scenarios = [s for s in scenarios if any(s.name.startswith(p) for p in only)]
    out_dir = Path(out_dir)
    make_out_dir(out_dir)
    make_out_dir(out_dir / "runs", option="--out (its runs/ folder)")
    jobs_list = [(s, str(out_dir / "runs" / s.name), scorer, sensor, config_data or {},
                  bench_data or {}, plots) for s in scenarios]
    bar = _Progress(len(jobs_list)) if progress else None
    t0 = time.perf_counter()
    rows: list[dict] = []
    if jobs <= 1:
        for job in jobs_list:
            rows.append(_work(job))
            if bar:
                bar.update(rows[-1])
    else:
        # import the heavy modules once, before forking, so workers start warm
        import hil.runner  # noqa: F401
        import vcas.backend  # noqa: F401

        ctx = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        # longest runs first keeps both workers busy to the end
        order = sorted(range(len(jobs_list)), key=lambda i: -jobs_list[i][0].duration_s)
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futs = {pool.submit(_work, jobs_list[i]): i for i in order}
            done: dict[int, dict] = {}
            for f in as_completed(futs):
                done[futs[f]] = f.result()
                if bar:
                    bar.update(done[futs[f]])
        rows = [done[i] for i in range(len(jobs_list))]
    wall = time.perf_counter() - t0
    summary = {"suite": name, "scorer": scorer, "sensor": sensor, "jobs": jobs,
               "wall_time_s": round(wall, 2), "totals": summarize(rows), "runs": rows,
               "cpu_count": os.cpu_count()}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_summary_plot(out_dir / "summary.png", summary)
    summary["summary_png"] = str(out_dir / "summary.png")
    return summary


def write_summary_plot(path: Path, summary: dict) -> None:
    """Heat maps of relative impact speed (0 = avoided) per test; false-activation table."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    import numpy as np

    rows = summary["runs"]
    ov = list(OVERLAPS_PCT)

    def grid(family, cols, colkey):
        g = np.full((len(ov), len(cols)), np.nan)
        for r in rows:
            if r["family"] != family or r.get("collision") is None:
                continue
            try:
                i = ov.index(r["overlap_pct"])
                j = cols.index(colkey(r))
            except ValueError:
                continue
            g[i, j] = r["impact_speed_kmh"] or 0.0
        return g

    ccrs_cols = list(range(10, 55, 5))
    ccrm_cols = list(range(30, 85, 5))
    ccrb_cols = [(12.0, 2.0), (12.0, 6.0), (40.0, 2.0), (40.0, 6.0)]
    panels = [
        ("CCRs: ego km/h", ccrs_cols, grid("CCRs", ccrs_cols, lambda r: int(r["ego_speed_kmh"])),
         [str(c) for c in ccrs_cols]),
        ("CCRm: ego km/h (target 20)", ccrm_cols,
         grid("CCRm", ccrm_cols, lambda r: int(r["ego_speed_kmh"])), [str(c) for c in ccrm_cols]),
        ("CCRb: gap / target decel", ccrb_cols,
         grid("CCRb", ccrb_cols, lambda r: (r["gap_m"], -r["target_accel_mps2"])),
         [f"{g:.0f} m\n{d:.0f} m/s²" for g, d in ccrb_cols]),
    ]
    fa = [r for r in rows if r["family"] == "false-activation"]
    fig = plt.figure(figsize=(15, 9))
    gs = fig.add_gridspec(2, 3, width_ratios=[1.0, 1.2, 0.04], hspace=0.35, wspace=0.25)
    vmax = max(10.0, max(((r.get("impact_speed_kmh") or 0.0) for r in rows), default=0.0))
    slots = [gs[0, 0], gs[0, 1], gs[1, 0]]
    im = None
    for slot, (title, cols, g, labels) in zip(slots, panels):
        ax = fig.add_subplot(slot)
        im = ax.imshow(g, cmap="RdYlGn_r", vmin=0, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(cols)), labels, fontsize=7)
        ax.set_yticks(range(len(ov)), [f"{o:g} %" for o in ov], fontsize=8)
        ax.set_ylabel("overlap", fontsize=8)
        ax.set_title(title + "\nrelative impact speed km/h (ok = avoided)", fontsize=9)
        for i in range(g.shape[0]):
            for j in range(g.shape[1]):
                v = g[i, j]
                ax.text(j, i, "-" if math.isnan(v) else ("ok" if v == 0 else f"{v:.0f}"),
                        ha="center", va="center", fontsize=7)
    fig.colorbar(im, cax=fig.add_subplot(gs[:, 2]), label="relative impact speed (km/h)")
    ax = fig.add_subplot(gs[1, 1])
    ax.axis("off")
    ax.set_title("false-activation cases (no PARTIAL/FULL request allowed)", fontsize=9)
    cells = [[r["scenario"], r.get("outcome") or "", "YES" if r.get("false_activation") else "no",
              "-" if r.get("first_warning_ttc_s") is None else f"{r['first_warning_ttc_s']:.2f}"]
             for r in fa]
    if cells:
        tab = ax.table(cellText=cells, colLabels=["case", "outcome", "brake request",
                                                  "first warning TTC (s)"],
                       loc="center", cellLoc="left", colWidths=[0.36, 0.28, 0.16, 0.2])
        tab.auto_set_font_size(False)
        tab.set_fontsize(8)
        tab.scale(1, 1.5)
        for i, r in enumerate(fa, start=1):
            tab[i, 2].set_facecolor("#f4a6a6" if r.get("false_activation") else "#b8e0b8")
    t = summary["totals"]
    fig.suptitle(f"Euro NCAP sweep, scorer {summary['scorer']}, sensor {summary['sensor']}: "
                 f"{t['avoided']}/{t['scored_tests']} avoided, {t['collisions']} collisions, "
                 f"{t['false_activations']}/{t['false_activation_cases']} false activations, "
                 f"points {t['points']:.1f}/{t['max_points']:.0f} ({t['points_pct']} %)")
    fig.savefig(path, dpi=80)
    plt.close(fig)
