"""Byte-identity of a few closed-loop runs against digests recorded before the bench became
nodes on one clock (the 1 ms loop of commit 73dade9): the event-driven scheduler, the in-process
bus and the node order must give the very same reports and traces.

The full proof is the whole Euro NCAP suite (README, "Nodes on one clock"): ``bench/hil_same.py
BEFORE AFTER``. These digests change whenever a change is meant to change the numbers
(perception, policy, ECU, physics): then regenerate them, and say so in the commit, with
``VCAS_WRITE_GOLDEN=1 .venv/bin/python -m pytest -q tests/test_hil_golden.py``.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

from hil.faults import parse_faults
from hil.runner import RunOptions, run
from hil.scenarios import apply_overrides, get_scenario

GOLDEN = Path(__file__).parent / "data" / "hil_golden.json"
VOLATILE = ("wall_time_s", "realtime_factor", "realtime_factor_cpu", "bus", "trace", "plot")

#: id -> (scenario, --set, --fault): short runs through every kind of node
CASES = {
    "ccrs-20": ("ccrs", ["ego_speed_kmh=20", "ttc_start_s=2.5"], []),
    "fa-following-2s": ("fa-following-2s", ["duration_s=2"], []),
    "ccrm-delay": ("ccrm", ["ego_speed_kmh=40", "ttc_start_s=2.5"], ["delay:50ms"]),
    "ccrs-second-sender": ("ccrs", ["ego_speed_kmh=20", "ttc_start_s=2.5"], ["second-sender@0.3"]),
    "ccrs-ecu-silent": ("ccrs", ["ego_speed_kmh=20", "ttc_start_s=2.5"], ["ecu-silent:1.2"]),
}


def digest(out: Path) -> dict:
    rep = json.loads((out / "report.json").read_text())
    kept = json.dumps({k: v for k, v in rep.items() if k not in VOLATILE}, sort_keys=True)
    return {"report_sha256": hashlib.sha256(kept.encode()).hexdigest(),
            "trace_sha256": hashlib.sha256((out / "trace.log").read_bytes()).hexdigest(),
            "sim_time_s": rep["sim_time_s"], "outcome": rep["outcome"]}


def _run(cid: str, tmp: Path) -> dict:
    name, sets, faults = CASES[cid]
    run(RunOptions(apply_overrides(get_scenario(name), sets), tmp / cid, plot=False,
                   faults=parse_faults(faults)))
    return digest(tmp / cid)


@pytest.mark.skipif(not os.environ.get("VCAS_WRITE_GOLDEN"), reason="VCAS_WRITE_GOLDEN unset")
def test_write_golden(tmp_path):
    GOLDEN.write_text(json.dumps({cid: _run(cid, tmp_path) for cid in CASES}, indent=2) + "\n")


@pytest.mark.skipif(bool(os.environ.get("VCAS_WRITE_GOLDEN")), reason="writing the digests")
@pytest.mark.parametrize("cid", list(CASES))
def test_runs_are_byte_identical_to_the_recorded_digests(cid, tmp_path):
    want = json.loads(GOLDEN.read_text())[cid]
    assert _run(cid, tmp_path) == want
