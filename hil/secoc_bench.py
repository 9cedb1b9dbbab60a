"""SecOC on the HIL bench (``--bench secoc=true``): one key for the bench's car, one freshness
store per node, all in the run's output directory.

Where it sits: :mod:`hil.runner` calls :func:`provision` before it builds the nodes and hands the
files to the real code of each end, exactly as a vehicle would be set up:

    gateway   [can] secoc = true, secoc_key_file, secoc_freshness_file   (actuation.secoc_tx)
    ECU       firmware_sim.secoc_tx.ecu_secoc(db, key, fv)               (rx and tx filters)
    vehicle   dbc.secoc_link.SecOCTransmitter on VEHICLE_DYNAMICS        (hil.world.VehicleNode)

The key is :data:`BENCH_TEST_ONLY_KEY`, derived from a public label (the same one the SecOC tests
use): TEST ONLY, never a vehicle's key. A fixed key keeps a bench run reproducible (the same
trace bytes every time) and lets ``vcas trace inspect --key OUT/secoc/TEST_ONLY_bench.key``
verify the trace afterwards. Each run provisions its car afresh: the freshness stores of an
earlier run in the same directory are removed first, so every run starts at freshness 0 and
reruns stay byte-identical (within one run the stores are written ahead as on a vehicle).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from dbc.secoc import KeyRing, SecOCKey, write_key_file

__all__ = ["BENCH_KEY_NAME", "BENCH_TEST_ONLY_KEY", "BenchSecOC", "provision"]

#: TEST ONLY: the bench's SecOC key, derived from a public label; never provision a vehicle with it
BENCH_TEST_ONLY_KEY = hashlib.sha256(b"TEST-ONLY vcas secoc bench key").digest()[:16]
BENCH_KEY_ID = 1
BENCH_KEY_NAME = "TEST_ONLY_bench.key"
NODES = ("gateway", "ecu", "vehicle")


@dataclass(frozen=True, slots=True)
class BenchSecOC:
    """The files of one run's SecOC set-up."""

    dir: Path
    key_file: Path
    freshness: dict  # node -> freshness store path


def provision(out_dir: Path) -> BenchSecOC:
    """``OUT/secoc/``: the bench key (mode 0600, directory 0700) and empty freshness stores."""
    d = Path(out_dir) / "secoc"
    d.mkdir(mode=0o700, exist_ok=True)
    os.chmod(d, 0o700)
    key = d / BENCH_KEY_NAME
    fv = {n: d / f"{n}-fv.json" for n in NODES}
    for p in (key, *fv.values(), *(p.with_name(p.name + ".tmp") for p in fv.values())):
        p.unlink(missing_ok=True)
    ring = KeyRing(SecOCKey(BENCH_KEY_ID, BENCH_TEST_ONLY_KEY), role="bench")
    write_key_file(key, ring)
    return BenchSecOC(d, key, fv)
