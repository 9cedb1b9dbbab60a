"""HIL bench speed: simulated seconds per wall second (objects and render sensors) beside a
fixed reference workload timed in the same run, and the wall time of the full Euro NCAP sweep
with 2 jobs. Prints one JSON document.

    .venv/bin/python bench/hil_speed.py [--repeat N] [--jobs 2] [--no-sweep] [--out DIR]

Targets: objects >= 50x real time, render >= 10x; the sweep < 30 s on 2 workers.
``realtime_factor`` is wall-clock based (what the targets mean); ``realtime_factor_cpu``
(simulated seconds per CPU second of the loop) is reported beside it because wall time on a
shared machine also measures the other tenants. The reference workload (``reference``: a fixed
mix of Python bytecode, dict/object work and small numpy calls, the bench's kind of work) is
timed before and after each sensor's runs; ``realtime_factor_per_ref`` = realtime_factor x
reference wall seconds, which stays put when the machine is slowed down by load (both halve
or double together), so two measurements on a loaded machine compare by it.
``share_cpu`` is where the loop's CPU time went (the real perception, gateway and ECU code
versus the bench's own nodes), from one extra run per sensor with timers around each part.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hil.runner import RunOptions, run  # noqa: E402
from hil.scenarios import apply_overrides, get_scenario  # noqa: E402
from hil.sweep import run_sweep  # noqa: E402
from _machine import cpu_model  # noqa: E402  (bench/ is on sys.path as the script's folder)

CASES = (("ccrs", ["ego_speed_kmh=50"]), ("fa-following-2s", []), ("ccrb", ["gap_m=40"]))
TARGETS = {"objects_realtime_factor_min": 50.0, "render_realtime_factor_min": 10.0,
           "sweep_wall_s_max": 30.0}


def reference() -> float:
    """Wall seconds of a fixed workload (never changes: it is the yardstick)."""
    t0 = time.perf_counter()
    d: dict = {}
    acc = 0.0
    a = np.arange(64, dtype=float)
    for i in range(60_000):
        d[i & 1023] = (i, acc)
        acc += math.sqrt(i) * 1e-6
        if i % 20 == 0:
            acc += float(np.dot(a, a)) * 1e-9
    return time.perf_counter() - t0


def _ref3() -> float:
    return statistics.median(reference() for _ in range(3))


def speed(sensor: str, repeat: int, out: Path) -> dict:
    ref_before = _ref3()
    rows = []
    for name, sets in CASES:
        scn = apply_overrides(get_scenario(name), sets)
        for i in range(repeat):
            rep = run(RunOptions(scn, out / f"{sensor}-{name}-{i}", sensor=sensor, plot=False))
            rows.append((name, rep["sim_time_s"], rep["realtime_factor"], rep["realtime_factor_cpu"]))
    ref = statistics.median([ref_before, _ref3()])
    rf = statistics.median(r[2] for r in rows)
    return {
        "realtime_factor": round(rf, 2),
        "realtime_factor_cpu": round(statistics.median(r[3] for r in rows), 2),
        "reference_wall_s": round(ref, 4),
        "realtime_factor_per_ref": round(rf * ref, 3),
        "share_cpu": shares(sensor, out),
        "runs": [{"scenario": n, "sim_s": s, "realtime_factor": f, "realtime_factor_cpu": c}
                 for n, s, f, c in rows],
    }


_PARTS = (("perception (vcas.backend)", "vcas.backend", "PerceptionBackend", "update"),
          ("gateway (actuation.supervisor)", "actuation.supervisor", "Supervisor", "tick"),
          ("gateway (actuation.supervisor)", "actuation.supervisor", "Supervisor", "update"),
          ("ecu (firmware_sim)", "firmware_sim.node", "EcuNode", "tick"),
          ("camera/sensor (hil)", "hil.nodes", "Camera", "capture"),
          ("vehicle node (hil)", "hil.world", "VehicleNode", "publish"),
          ("vehicle node (hil)", "hil.world", "VehicleNode", "poll"),
          ("recorder (hil)", "hil.trace", "Recorder", "drain"),
          ("world (hil)", "hil.world", "World", "step"))


def shares(sensor: str, out: Path) -> dict:
    """Share of the loop's CPU time per part, one ccrs run with CPU timers around each part."""
    import importlib

    acc: dict = defaultdict(float)
    saved = []
    for label, mod, cls, meth in _PARTS:
        c = getattr(importlib.import_module(mod), cls)
        f = getattr(c, meth)
        saved.append((c, meth, f))

        def timed(*a, _f=f, _label=label, **k):
            t = time.process_time()
            try:
                return _f(*a, **k)
            finally:
                acc[_label] += time.process_time() - t
        setattr(c, meth, functools.wraps(f)(timed))
    try:
        scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=50"])
        rep = run(RunOptions(scn, out / f"{sensor}-shares", sensor=sensor, plot=False))
    finally:
        for c, meth, f in saved:
            setattr(c, meth, f)
    total = rep["sim_time_s"] / rep["realtime_factor_cpu"]
    res = {k: round(v / total, 3) for k, v in sorted(acc.items(), key=lambda kv: -kv[1])}
    res["scheduler and the rest"] = round(1 - sum(acc.values()) / total, 3)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2, help="runs per case (default 2)")
    ap.add_argument("--jobs", type=int, default=2, help="sweep workers (default 2)")
    ap.add_argument("--no-sweep", action="store_true", help="skip the Euro NCAP sweep")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temp dir)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="vcas-hil-bench-"))
    result = {
        "machine": {"cpu": cpu_model(platform.machine()), "cores": os.cpu_count(),
                    "python": platform.python_version(),
                    "load_avg_1min": round(os.getloadavg()[0], 2)},
        "objects": speed("objects", args.repeat, out),
        "render": speed("render", max(1, args.repeat // 2), out),
        "targets": TARGETS,
    }
    if not args.no_sweep:
        t0 = time.perf_counter()
        s = run_sweep("euro-ncap", out / "sweep", jobs=args.jobs, progress=False)
        result["sweep"] = {"runs": s["totals"]["runs"], "jobs": args.jobs,
                           "wall_s": round(time.perf_counter() - t0, 1),
                           "totals": {k: v for k, v in s["totals"].items() if k != "by_family"}}
    result["machine"]["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
