#!/usr/bin/env python3
"""Fail unless every measured file has 100 % line AND branch coverage; one line per file.

Usage: coverage_gate.py COVERAGE.json  (pytest --cov-report=json:COVERAGE.json). Per file, so a
change to one module (actuation/policy.py, say) cannot hide behind the others' surplus.
"""
import json
import sys


def main(path: str) -> int:
    files = json.load(open(path))["files"]
    bad = 0
    for name, f in sorted(files.items()):
        s = f["summary"]
        lines = (s["num_statements"] - s["missing_lines"], s["num_statements"])
        branches = (s["covered_branches"], s["num_branches"])
        ok = lines[0] == lines[1] and branches[0] == branches[1]
        bad += not ok
        missing = f.get("missing_lines", [])
        print(f"coverage {'ok  ' if ok else 'FAIL'} {name}: lines {lines[0]}/{lines[1]}, "
              f"branches {branches[0]}/{branches[1]}"
              + ("" if ok else f", missing lines {missing[:20]}"
                 f", missing branches {f.get('missing_branches', [])[:20]}"))
    if not files:
        print("coverage FAIL: nothing measured")
        return 1
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
