"""Are two HIL sweeps the same? Compares every run's report.json and trace between two output
directories of ``vcas hil sweep`` (``OUT/runs/<id>/``), byte for byte, except the keys that
measure the machine or name the run's own paths.

    .venv/bin/python bench/hil_same.py BEFORE_DIR AFTER_DIR

Ignored report keys: wall_time_s, realtime_factor, realtime_factor_cpu (time on this machine),
bus (the virtual channel's per-run random name), trace and plot (paths under the output
directory). Everything else, and every byte of trace.log, must be equal. Exit 0 when every run
of BEFORE is in AFTER and equal; 1 otherwise, listing the differences (first 20).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

VOLATILE = ("wall_time_s", "realtime_factor", "realtime_factor_cpu", "bus", "trace", "plot")


def _report(path: Path) -> dict:
    rep = json.loads(path.read_text())
    return {k: v for k, v in rep.items() if k not in VOLATILE}


def compare(before: Path, after: Path) -> list[str]:
    """One line per difference; empty when the sweeps are the same."""
    diffs: list[str] = []
    runs = sorted(p.name for p in (before / "runs").iterdir() if p.is_dir())
    if not runs:
        return [f"{before}/runs holds no run"]
    for name in runs:
        a, b = before / "runs" / name, after / "runs" / name
        if not (b / "report.json").is_file():
            diffs.append(f"{name}: missing in {after}")
            continue
        ra, rb = _report(a / "report.json"), _report(b / "report.json")
        for k in sorted(set(ra) | set(rb)):
            if ra.get(k, "<absent>") != rb.get(k, "<absent>"):
                diffs.append(f"{name}: {k}: {ra.get(k, '<absent>')!r} != {rb.get(k, '<absent>')!r}"[:300])
        ta, tb = a / "trace.log", b / "trace.log"
        if ta.is_file() and ta.read_bytes() != (tb.read_bytes() if tb.is_file() else b""):
            diffs.append(f"{name}: trace.log differs")
    return diffs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="output directory of the reference sweep")
    ap.add_argument("after", type=Path, help="output directory of the sweep to check")
    args = ap.parse_args()
    diffs = compare(args.before, args.after)
    n = sum(1 for p in (args.before / "runs").iterdir() if p.is_dir()) \
        if (args.before / "runs").is_dir() else 0
    if diffs:
        print(f"{len(diffs)} differences over {n} runs:")
        print("\n".join(diffs[:20]))
        return 1
    print(f"same: {n} runs, every report.json (less {', '.join(VOLATILE)}) and every trace.log "
          f"byte-identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
