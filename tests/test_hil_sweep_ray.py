"""`vcas hil sweep --engine ray`: one local Ray session for the module (start-up costs seconds),
bound to loopback only, gives the same rows as the process pool."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

if importlib.util.find_spec("ray") is None:  # found without importing it (seconds)
    pytest.skip("the scale extra (Ray) is not installed", allow_module_level=True)

from hil.sweep import VOLATILE_KEYS, run_sweep  # noqa: E402
from hil.sweep_engines import _init_ray  # noqa: E402

# 4 AEB runs with and without dropouts and latency, one false activation (10 % box jitter)
ONLY = ["ccrs-20kmh-100pct.j0-", "fa-following-2s.j10-d0-l0"]


def _listening(proto: str) -> set[tuple[str, int]]:
    """(local address hex, port) of every listening TCP socket (/proc/net/tcp, tcp6)."""
    out = set()
    try:
        lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
    except OSError:
        return out
    for line in lines:
        f = line.split()
        if f[3] == "0A":  # LISTEN
            addr, port = f[1].split(":")
            out.add((addr, int(port, 16)))
    return out


def _loopback(addr_hex: str) -> bool:
    if len(addr_hex) == 8:  # IPv4, little-endian: 127.x.x.x -> last byte 7F
        return addr_hex[6:8] == "7F"
    # IPv6: ::1, or ::ffff:127.x.x.x
    return addr_hex == "00000000000000000000000001000000" or (
        addr_hex[:24] == "0000000000000000FFFF0000" and addr_hex[30:32] == "7F")


@pytest.fixture(scope="module")
def pool_and_ray(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweeps")
    # the pool first: forking a process that runs Ray's threads is not safe
    pool = run_sweep("robustness-mini", base / "pool", jobs=2, only=ONLY, progress=False)
    before = _listening("tcp") | _listening("tcp6")
    rt, started = _init_ray(2, None)
    assert started
    try:
        during = (_listening("tcp") | _listening("tcp6")) - before
        res = run_sweep("robustness-mini", base / "ray", jobs=2, only=ONLY, progress=False,
                        engine="ray")
        yield pool, res, during
    finally:
        rt.shutdown()


def _stable(rows):
    return [{k: v for k, v in r.items() if k not in VOLATILE_KEYS} for r in rows]


@pytest.mark.timeout(300)
def test_ray_gives_the_same_rows_as_the_pool(pool_and_ray):
    pool, res, _ = pool_and_ray
    assert [r["run"] for r in res["runs"]] == [r["run"] for r in pool["runs"]]
    assert len(res["runs"]) == 5 and res["totals"]["errors"] == 0
    assert _stable(res["runs"]) == _stable(pool["runs"])
    assert res["totals"] == pool["totals"] and res["noise_cells"] == pool["noise_cells"]
    assert res["engine"] == "ray" and pool["engine"] == "pool"


@pytest.mark.timeout(300)
def test_local_ray_listens_on_loopback_only(pool_and_ray):
    _, _, during = pool_and_ray
    assert during, "no Ray server socket seen"
    assert all(_loopback(a) for a, _ in during), sorted(during)
