"""Run a fixed list of HIL cases (faults, render, realtime-free) into OUT/runs/<id>/, the way a
sweep lays them out, so :mod:`bench.hil_same` can compare two code versions on paths the Euro
NCAP suite does not take (every fault kind, the render sensor).

    .venv/bin/python bench/hil_cases.py OUT
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hil.faults import parse_faults  # noqa: E402
from hil.runner import RunOptions, run  # noqa: E402
from hil.scenarios import apply_overrides, get_scenario  # noqa: E402

#: (id, scenario, --set, --fault, sensor)
CASES = (
    ("ccrs-drop30", "ccrs", [], ["drop:30%"], "objects"),
    ("ccrs-burst", "ccrs", [], ["drop-burst:200ms"], "objects"),
    ("ccrs-delay", "ccrs", [], ["delay:50ms"], "objects"),
    ("ccrs-crc", "ccrs", [], ["corrupt-crc:20%"], "objects"),
    ("ccrs-stuck", "ccrs", [], ["stuck-counter"], "objects"),
    ("ccrs-skip", "ccrs", [], ["skip-counter"], "objects"),
    ("ccrs-second", "ccrs", [], ["second-sender"], "objects"),
    ("ccrs-silent", "ccrs", [], ["ecu-silent:2.5"], "objects"),
    ("ccrs-freeze", "ccrs", [], ["camera-freeze:2.0"], "objects"),
    ("ccrs-dropout", "ccrs", [], ["detector-dropout:2.0:0.3"], "objects"),
    ("ccrm-delay200", "ccrm", [], ["delay:200ms@1.0"], "objects"),
    ("ccrs-render", "ccrs", ["ego_speed_kmh=30"], [], "render"),
    ("ccrb-render", "ccrb", [], [], "render"),
    ("ccrs-short", "ccrs", ["duration_s=1.5"], [], "objects"),
)


def main() -> int:
    out = Path(sys.argv[1])
    only = sys.argv[2:]
    for cid, name, sets, faults, sensor in CASES:
        if only and cid not in only:
            continue
        scn = apply_overrides(get_scenario(name), sets)
        run(RunOptions(scn, out / "runs" / cid, sensor=sensor, faults=parse_faults(faults),
                       plot=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
