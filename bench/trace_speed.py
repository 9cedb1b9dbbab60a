"""Benchmark of ``vcas trace inspect``: frames per second and peak memory on generated traces.

Generates vcas traffic in candump ``-L`` format with correct E2E (``vcas.tracetool.synth``:
the four DBC messages at 100 Hz each, a braking episode every minute; 1.44 M frames per hour)
for each length in ``--minutes`` (default 10 and 60), then inspects each in a fresh child
process, twice: once for the time (no tracing) and ``ru_maxrss``, once under ``tracemalloc``
for the peak of Python allocations. In the timed child python-can's ``can.LogReader`` iterates
the same file (building a ``can.Message`` per frame and nothing else) alternately with the
inspection, ``--repeats`` times each; the fastest of each gives ``ratio_inspect_to_logreader``
(target <= 1.2), so a loaded machine slows both alike. The streaming state is flat in the trace length; what grows
is the report's brake timeline (one entry per REQUEST_MODE/ECU_STATE change, capped at 1000 per
list): run with ``--brake-every-s 0`` to see the flat part alone. Prints one JSON document.

    .venv/bin/python bench/trace_speed.py [--minutes 10 60] [--rate-hz 100] [--brake-every-s 60]
                                          [--format log|log.gz|blf|mf4] [--keep DIR] [--profile]
                                          [--repeats 3]

``--format`` inspects the same traffic in another format (converted from the candump log with
``vcas trace convert``'s writer; the conversion counts as generation time).

Note: at 100 Hz VCAS_HEARTBEAT runs 10x faster than its DBC cycle time (100 ms), so the
inspector reports exactly one violation (its cycle mean); everything else is clean.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _machine import cpu_model  # noqa: E402  (bench/ is on sys.path as the script's folder)

TARGET_HOUR_S = 60.0
#: inspecting (timing of every id, bus load, E2E, timeline) against python-can's LogReader
#: merely iterating the same file, both timed in the same process, alternately
TARGET_RATIO = 1.2

_CHILD = r"""
import json, resource, sys, time, tracemalloc
import can
from vcas.tracetool import inspect_trace, load_dbcs
path, mode, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
dbcs = load_dbcs()
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
if mode == "tracemalloc":
    tracemalloc.start()
    repeats = 1
inspect_s, reader_s = [], []
for _ in range(repeats):
    if mode == "plain":  # python-can's own reader, merely iterating the same file
        t0 = time.perf_counter()
        n = 0
        for _msg in can.LogReader(path):
            n += 1
        reader_s.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    report = inspect_trace(path, dbcs)
    inspect_s.append(time.perf_counter() - t0)
rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
out = {"inspect_s": min(inspect_s), "inspect_all_s": inspect_s, "frames": report.frames,
       "violations": report.violations, "rss_delta_kib": rss1 - rss0, "rss_peak_kib": rss1}
if reader_s:
    out["logreader_s"] = min(reader_s)
    out["logreader_all_s"] = reader_s
if mode == "tracemalloc":
    out["tracemalloc_peak_kib"] = tracemalloc.get_traced_memory()[1] / 1024
print(json.dumps(out))
"""


def _child(path: Path, mode: str, repeats: int = 1) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", _CHILD, str(path), mode, str(repeats)], capture_output=True,
                         text=True, env=env, check=False)
    if res.returncode != 0:
        raise SystemExit(f"bench child failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads(res.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[10.0, 60.0])
    ap.add_argument("--rate-hz", type=float, default=100.0, help="rate of each of the 4 messages")
    ap.add_argument("--brake-every-s", type=float, default=60.0,
                    help="one braking episode per this many seconds (0: none)")
    ap.add_argument("--format", default="log", choices=("log", "log.gz", "blf", "mf4"),
                    help="format of the inspected trace (default: log = candump -L)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the generated traces in DIR")
    ap.add_argument("--profile", action="store_true", help="cProfile the shortest run (stderr)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="alternate LogReader and inspect this many times per trace, keep the "
                    "fastest of each (default 3)")
    args = ap.parse_args()

    from vcas.tracetool.synth import synthesize_vcas_trace, write_candump_l

    workdir = args.keep or Path(tempfile.mkdtemp(prefix="vcas-trace-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    runs = []
    try:
        for minutes in sorted(args.minutes):
            path = workdir / f"trace_{minutes:g}min.log"
            t0 = time.perf_counter()
            frames = write_candump_l(path, synthesize_vcas_trace(
                minutes * 60.0, rate_hz=args.rate_hz, brake_every_s=args.brake_every_s or None,
                first_brake_s=30.0))
            if args.format != "log":
                from vcas.tracetool.convert import convert_trace

                other = path.with_name(f"{path.stem}.{args.format}")
                convert_trace(path, other)
                path.unlink()
                path = other
            gen_s = time.perf_counter() - t0
            timed = _child(path, "plain", max(1, args.repeats))
            traced = _child(path, "tracemalloc")
            runs.append({
                "minutes": minutes, "frames": frames, "file_mb": round(path.stat().st_size / 1e6, 1),
                "generate_s": round(gen_s, 2), "inspect_s": round(timed["inspect_s"], 2),
                "frames_per_s": round(frames / timed["inspect_s"]),
                "logreader_s": round(timed["logreader_s"], 3),
                "logreader_frames_per_s": round(frames / timed["logreader_s"]),
                "ratio_inspect_to_logreader": round(timed["inspect_s"] / timed["logreader_s"], 3),
                "rss_peak_mb": round(timed["rss_peak_kib"] / 1024, 1),
                "rss_delta_mb": round(timed["rss_delta_kib"] / 1024, 2),
                "tracemalloc_peak_mb": round(traced["tracemalloc_peak_kib"] / 1024, 3),
                "violations": {k: v for k, v in timed["violations"].items() if v},
            })
            if args.profile and minutes == min(args.minutes):
                import cProfile
                import pstats

                from vcas.tracetool import inspect_trace
                prof = cProfile.Profile()
                prof.runcall(inspect_trace, path)
                pstats.Stats(prof, stream=sys.stderr).sort_stats("tottime").print_stats(12)
            if args.keep is None:
                path.unlink()
    finally:
        if args.keep is None:
            try:
                workdir.rmdir()
            except OSError:
                pass
    longest = runs[-1]
    hour_s = longest["frames"] / longest["frames_per_s"] * (60.0 / longest["minutes"])
    result = {
        "benchmark": "trace_speed",
        "what": "vcas trace inspect, %s, 4 messages x %g Hz, E2E on every frame"
                % ({"log": "candump -L", "log.gz": "candump -L gzip-compressed"}.get(
                    args.format, args.format.upper()), args.rate_hz),
        "brake_every_s": args.brake_every_s or None,
        "machine": {"cpu": cpu_model("unknown"), "cores": os.cpu_count(), "python": platform.python_version(),
                    "system": f"{platform.system()} {platform.machine()}"},
        "runs": runs,
        "hour_inspect_s_est": round(hour_s, 2),
        "target_hour_s": TARGET_HOUR_S,
        "meets_target": hour_s < TARGET_HOUR_S,
        "ratio_inspect_to_logreader": max(r["ratio_inspect_to_logreader"] for r in runs),
        "target_ratio": TARGET_RATIO,
        "meets_ratio": max(r["ratio_inspect_to_logreader"] for r in runs) <= TARGET_RATIO,
        "memory_ratio_longest_to_shortest": round(
            longest["tracemalloc_peak_mb"] / max(runs[0]["tracemalloc_peak_mb"], 1e-9), 3),
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
