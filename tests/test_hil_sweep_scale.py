"""Sweeps that scale: the robustness suite's plan, the engines' contract, resume, Ctrl-C, plots."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.sweep import VOLATILE_KEYS, plan, read_results, run_sweep, select_only
from hil.sweep_engines import execute
from vcas.cli import main
from vcas.errors import UserError

ROOT = Path(__file__).resolve().parent.parent


# -- the robustness suite ------------------------------------------------------------------------
def test_robustness_plan_is_euro_ncap_x_noise_x_seeds_with_at_least_2000_distinct_runs():
    specs = plan("robustness")
    assert len(specs) == 30 * 3 * 3 * 4 * 2 == 2160
    assert len({s.run_id for s in specs}) == len(specs)
    base = {s.scenario.name for s in specs}
    assert len(base) == 30 and {"ccrs-10kmh-100pct", "ccrm-80kmh-100pct", "ccrb-40m-6mps2-100pct",
                                "fa-lead-cut-out"} <= base
    assert all(s.scenario.overlap_pct == 100.0 for s in specs)
    cells = {(s.tags["jitter_pct"], s.tags["dropout_pct"], s.tags["latency_ms"]) for s in specs}
    assert len(cells) == 36
    assert {c[0] for c in cells} == {0, 5, 10} and {c[1] for c in cells} == {0, 10, 20}
    assert {c[2] for c in cells} == {0, 50, 100, 150}
    s = next(s for s in specs if s.run_id == "ccrs-40kmh-100pct.j5-d10-l100-s2")
    # the knobs are SensorConfig's: jitter = noise_rel_pct, latency on top of the bench's 50 ms
    assert s.bench == {"sensor": {"noise_rel_pct": 5.0, "dropout_pct": 10.0, "latency_s": 0.15,
                                  "seed": 2}}


def test_robustness_latency_adds_to_the_benchs_own_and_the_config_is_accepted():
    from hil.runner import BenchConfig
    from vcas.config import build

    specs = plan("robustness", {"sensor": {"latency_s": 0.08}})
    s = next(s for s in specs if s.tags["latency_ms"] == 150)
    assert s.bench["sensor"]["latency_s"] == pytest.approx(0.23)
    cfg = build(BenchConfig, s.bench, where="", source="--bench")
    assert (cfg.sensor.latency_s, cfg.sensor.noise_rel_pct) == (pytest.approx(0.23),
                                                                s.tags["jitter_pct"])


def test_only_selects_by_run_id_or_by_noise_tag_and_refuses_a_prefix_that_selects_nothing():
    specs = plan("robustness")
    assert len(select_only("robustness", specs, ["ccrs-40kmh-100pct."])) == 72
    tagged = select_only("robustness", specs, ["j10-d20-l150-"])
    assert len(tagged) == 60 and all(s.run_id.endswith(("-s1", "-s2")) for s in tagged)
    with pytest.raises(UserError, match="noise tags"):
        select_only("robustness", specs, ["j11-"])


# -- the engines' contract (no HIL: cheap work functions) ----------------------------------------
def _square(job):
    return {"x": job[0] ** 2, "pid": os.getpid()}


def _die_on_three(job):
    if job[0] == 3:
        os._exit(7)
    return {"x": job[0]}


def test_pool_runs_every_job_once_in_worker_processes():
    got = {}
    execute(_square, [(i,) for i in range(12)], list(range(12)),
            lambda i, row: got.setdefault(i, row), engine="pool", jobs=2)
    assert sorted(got) == list(range(12)) and all(got[i]["x"] == i * i for i in got)
    assert os.getpid() not in {r["pid"] for r in got.values()}


def test_a_worker_that_dies_costs_its_run_an_error_row_and_the_others_still_run(monkeypatch):
    import hil.sweep as sweep

    monkeypatch.setattr(sweep, "error_row", lambda job, err: {"error": err})
    got = {}
    execute(_die_on_three, [(i,) for i in range(6)], list(range(6)),
            lambda i, row: got.setdefault(i, row), engine="pool", jobs=2)
    assert sorted(got) == list(range(6))
    assert "exit status 7" in got[3]["error"] and all(got[i] == {"x": i} for i in (0, 1, 2, 4, 5))


def test_engine_ray_without_ray_is_one_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    rc = main(["hil", "sweep", "robustness-mini", "--engine", "ray", "--out", str(tmp_path / "o"),
               "--only", "fa-following-2s.j0-d0-l0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "--engine ray needs Ray" in err and ".[scale]" in err and "--engine pool" in err


def test_address_without_engine_ray_is_one_line(tmp_path, capsys):
    rc = main(["hil", "sweep", "euro-ncap", "--address", "127.0.0.1:6379", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err == "vcas hil: error: --address needs --engine ray"


# -- resume --------------------------------------------------------------------------------------
def _stable(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in VOLATILE_KEYS}


def test_resume_skips_finished_runs_and_reruns_what_changed(tmp_path, capsys):
    out = tmp_path / "s"
    first = run_sweep("euro-ncap", out, jobs=1, only=["ccrs-20kmh-100pct", "fa-following-2s"],
                      progress=False)
    table = out / "results.jsonl"
    assert [r["run"] for r in read_results(table)] == ["ccrs-20kmh-100pct", "fa-following-2s"]
    report = out / "runs" / "ccrs-20kmh-100pct" / "report.json"
    mtime = report.stat().st_mtime_ns
    with open(table, "a") as fh:  # a line cut by a kill must not stop a resume
        fh.write('{"run": "ccrs-25kmh-100pct", "key": "trunc')
    rc = main(["hil", "sweep", "euro-ncap", "--jobs", "1", "--resume", "--out", str(out),
               "--only", "ccrs-20kmh-100pct", "--only", "fa-following-2s",
               "--only", "ccrs-25kmh-100pct"])
    cap = capsys.readouterr()
    assert rc == 0 and "resumed: 2/3 runs already in results.jsonl" in cap.err
    assert "3 runs" in cap.out and "2 of them resumed from results.jsonl" in cap.out
    assert report.stat().st_mtime_ns == mtime  # not run again
    rows = read_results(table)
    assert sorted(r["run"] for r in rows) == ["ccrs-20kmh-100pct", "ccrs-25kmh-100pct",
                                              "fa-following-2s"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed_runs"] == 2 and summary["finished_runs"] == 3
    assert [_stable(r) for r in summary["runs"] if r["run"] != "ccrs-25kmh-100pct"] == \
        [_stable(r) for r in first["runs"]]
    # another setting is another run: nothing of the old table is reused
    again = run_sweep("euro-ncap", out, jobs=1, only=["ccrs-20kmh-100pct"], progress=False,
                      resume=True, config_data={"policy": {"min_hold_s": 0.5}})
    assert again["resumed_runs"] == 0 and report.stat().st_mtime_ns != mtime
    # ... and a resumed sweep of a subset keeps the rows of the runs it did not plan
    rows = {r["run"]: r for r in read_results(table)}
    assert sorted(rows) == ["ccrs-20kmh-100pct", "ccrs-25kmh-100pct", "fa-following-2s"]
    assert rows["ccrs-20kmh-100pct"]["key"] == again["runs"][0]["key"] != first["runs"][0]["key"]
    # without --resume the table starts afresh
    fresh = run_sweep("euro-ncap", out, jobs=1, only=["fa-following-2s"], progress=False)
    assert fresh["resumed_runs"] == 0 and [r["run"] for r in read_results(table)] == \
        ["fa-following-2s"]


# -- Ctrl-C (real SIGINT to the process group, as a terminal sends it) ---------------------------
def _children(pid: int) -> set[int]:
    kids = set()
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.add(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_sweep(out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-m", "vcas", "hil", "sweep", "euro-ncap", "--jobs", "2", "--out",
         str(out), "--only", "ccrs-", "--only", "ccrm-"], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_rows(proc, table: Path, n: int, deadline_s: float) -> int:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and proc.poll() is None:
        if table.exists() and len(read_results(table)) >= n:
            return len(read_results(table))
        time.sleep(0.1)
    raise AssertionError(f"fewer than {n} runs finished in {deadline_s} s")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
@pytest.mark.timeout(240)
def test_ctrl_c_stops_at_once_keeps_what_finished_and_writes_its_summary(tmp_path):
    out = tmp_path / "s"
    proc = _start_sweep(out)
    try:
        _wait_rows(proc, out / "results.jsonl", 2, 150)
        workers = _children(proc.pid)
        assert len(workers) == 2
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        # the workers are gone within a second: nothing runs on, queued runs are cancelled
        while any(_alive(w) for w in workers) and time.monotonic() - t0 < 1.0:
            time.sleep(0.02)
        assert not any(_alive(w) for w in workers)
        n_at_stop = len(read_results(out / "results.jsonl"))
        _, err = proc.communicate(timeout=60)  # the summary (matplotlib) on a loaded machine
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 130
    rows = read_results(out / "results.jsonl")
    assert len(rows) == n_at_stop and 2 <= len(rows) < 100
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["planned_runs"] == 100
    assert summary["finished_runs"] == len(rows) == summary["totals"]["runs"]
    assert {r["run"] for r in summary["runs"]} == {r["run"] for r in rows}
    assert (out / "summary.png").stat().st_size > 10_000
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"interrupted after {len(rows)} of 100 runs; euro-ncap sweep")
    assert "rerun with --resume to finish" in last and "Traceback" not in err


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
@pytest.mark.timeout(240)
def test_a_second_ctrl_c_ends_it_at_once_without_a_deadlock(tmp_path):
    out = tmp_path / "s"
    proc = _start_sweep(out)
    try:
        _wait_rows(proc, out / "results.jsonl", 1, 150)
        workers = _children(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)
        time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 130 and "Traceback" not in err
    assert not any(_alive(w) for w in workers)
    assert read_results(out / "results.jsonl")  # what finished is kept either way


# -- plots ---------------------------------------------------------------------------------------
def test_summary_colours_keep_ok_apart_from_every_impact_speed_and_text_readable():
    from matplotlib.colors import to_rgba

    from hil.sweep_plots import OK_COLOUR, _bad_cmap, _text_colour

    ok = np.array(to_rgba(OK_COLOUR)[:3])
    cmap = _bad_cmap()
    for x in np.linspace(0, 1, 41):
        c = np.array(cmap(x)[:3])
        assert np.linalg.norm(c - ok) > 0.35, x  # never a green near "ok"
        assert c[0] > c[1]  # red over green: yellow..dark red, never green
        # the text colour chosen has a contrast ratio of at least 3.5 (WCAG, large-ish text)
        assert _contrast(c, _text_colour(cmap(x))) >= 3.5, x
    assert _text_colour(to_rgba(OK_COLOUR)) == "black" and _contrast(ok, "black") >= 4.5


def _contrast(rgb, text: str) -> float:
    def lum(c):
        c = np.where(np.asarray(c) <= 0.03928, np.asarray(c) / 12.92,
                     ((np.asarray(c) + 0.055) / 1.055) ** 2.4)
        return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]

    a, b = lum(rgb), (0.0 if text == "black" else 1.0)
    return (max(a, b) + 0.05) / (min(a, b) + 0.05)


def test_robustness_mini_writes_the_noise_heat_map(tmp_path):
    s = run_sweep("robustness-mini", tmp_path, jobs=2, progress=False,
                  only=["fa-following-2s.j0-d0-l0", "ccrs-20kmh-100pct.j10-d20-l150"])
    # suite order: noise cell by noise cell, the scenarios within each
    assert [r["run"] for r in s["runs"]] == ["fa-following-2s.j0-d0-l0-s1",
                                             "ccrs-20kmh-100pct.j10-d20-l150-s1"]
    cells = {(c["jitter_pct"], c["dropout_pct"], c["latency_ms"]): c for c in s["noise_cells"]}
    assert set(cells) == {(0, 0, 0), (10, 20, 150)}
    assert cells[(0, 0, 0)]["false_activation_cases"] == 1
    assert cells[(10, 20, 150)]["scored_tests"] == 1
    row = s["runs"][1]
    assert (row["jitter_pct"], row["dropout_pct"], row["latency_ms"], row["seed"]) == \
        (10, 20, 150, 1)
    rep = json.loads((tmp_path / "runs" / row["run"] / "report.json").read_text())
    assert rep["sensor_dropouts"] > 0  # the noise reached the sensor
    assert (tmp_path / "summary.png").stat().st_size > 10_000


def test_sweep_json_prints_the_summary(tmp_path, capsys):
    rc = main(["hil", "sweep", "euro-ncap", "--jobs", "1", "--json", "--out", str(tmp_path),
               "--only", "fa-following-2s"])
    out = capsys.readouterr().out
    assert rc == 0
    doc = json.loads(out)
    assert doc["suite"] == "euro-ncap" and doc["totals"]["runs"] == 1
    assert doc["runs"][0]["run"] == "fa-following-2s" and doc["interrupted"] is False
    assert doc == {**json.loads((tmp_path / "summary.json").read_text()),
                   **{k: doc[k] for k in ("summary_png", "results_jsonl", "results_parquet")}}


def test_the_summary_line_says_how_many_runs_are_distinct():
    import argparse

    from hil.scenarios import count_distinct
    from hil.sweep import _distinct_runs, summarize
    from vcas.cli.hil import sweep_line

    specs = plan("euro-ncap")
    assert _distinct_runs(specs) == count_distinct([s.scenario for s in specs])
    # two copies of one run are one distinct test
    assert _distinct_runs([specs[0], specs[0]]) == 1
    assert _distinct_runs(plan("robustness-mini")) is None  # noise cells: every run differs
    rows = [{"family": "CCRs", "outcome": "avoided", "collision": False,
             "euro_ncap_points": 1.0}] * 3
    summary = {"suite": "euro-ncap", "totals": summarize(rows), "distinct_runs": 1,
               "wall_time_s": 1.0, "resumed_runs": 0}
    args = argparse.Namespace(jobs=2, engine="pool", address=None, scorer="ttc", sensor="objects")
    assert sweep_line(summary, args, Path("o")).startswith(
        "euro-ncap sweep (scorer ttc, sensor objects, 2 jobs): 3 runs (1 distinct) in 1.0 s")
