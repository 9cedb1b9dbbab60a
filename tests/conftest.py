"""Shared fixtures: SocketCAN gating, the DBC, and a guard that fails any test leaving a bus open."""
from __future__ import annotations

import os
import select
import socket
import time
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, settings

# Hypothesis profiles for the property tests that leave max_examples to the profile
# (tests/test_properties.py): "default" a few hundred cases per test, "slow" (.ci/run:
# pytest --hypothesis-profile=slow) 10,000 per test.
settings.register_profile("default", max_examples=300, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("slow", max_examples=10_000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DASHCAM = SHARED / "data" / "dashcam"


def socketcan_available(channel: str = "vcan0") -> bool:
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        s.close()


def pytest_collection_modifyitems(config, items):
    if socketcan_available():
        return
    if os.environ.get("VCAS_REQUIRE_SOCKETCAN") == "1":
        for item in items:
            if "socketcan" in item.keywords:
                item.add_marker(pytest.mark.xfail(reason="VCAS_REQUIRE_SOCKETCAN=1 but no vcan0",
                                                  strict=True, run=False))
        raise pytest.UsageError("VCAS_REQUIRE_SOCKETCAN=1 but this kernel has no vcan0")
    skip = pytest.mark.skip(reason="no SocketCAN vcan0 here (run in ../shared/tools/run-in-vcan-vm.sh)")
    for item in items:
        if "socketcan" in item.keywords:
            item.add_marker(skip)


_OPEN_BUSES: list = []
_orig_init = can.BusABC.__init__


def _tracking_init(self, *args, **kwargs):
    _orig_init(self, *args, **kwargs)
    _OPEN_BUSES.append(self)


can.BusABC.__init__ = _tracking_init


@pytest.fixture(autouse=True)
def no_bus_left_open():
    """python-can's own test suite does this: a test that leaves a bus open fails."""
    start = len(_OPEN_BUSES)
    yield
    leaked = [b for b in _OPEN_BUSES[start:] if not getattr(b, "_is_shutdown", True)]
    del _OPEN_BUSES[start:]
    for b in leaked:
        b.shutdown()
    if leaked:
        pytest.fail(f"test left {len(leaked)} CAN bus(es) open: {[str(b) for b in leaked]}")


def drain(bus, quiet_s: float = 0.0, within_s: float = 10.0, keep=None, first: bool = False) -> list:
    """Frames from ``bus`` until ``quiet_s`` pass without one, or ``within_s`` after the call at
    the latest. The absolute deadline is what bounds it: a node that keeps sending (an ECU's 10 ms
    status) never leaves the bus quiet, and a reader that waited for silence alone would never
    return. ``keep(msg)`` filters; ``first`` returns at the first frame kept."""
    deadline = time.monotonic() + within_s
    out = []
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return out
        msg = bus.recv(timeout=min(quiet_s, left))
        if msg is None:
            return out
        if keep is None or keep(msg):
            out.append(msg)
            if first:
                return out


def read_lines(proc, needle, timeout_s):
    """Lines of proc's output until one contains needle (or the timeout); returns all read.

    Reads the pipe's file descriptor directly: select() on a buffered reader misses lines that
    already sit in its buffer (two lines arriving in one chunk) and would wait for the timeout."""
    lines: list[str] = []
    fd = proc.stdout.fileno()
    pending = b""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        *complete, pending = (pending + chunk).split(b"\n")
        lines += [c.decode(errors="replace") + "\n" for c in complete]
        if any(needle in line for line in lines):
            break
    if pending:
        lines.append(pending.decode(errors="replace"))
    return lines


@pytest.fixture(autouse=True)
def empty_cwd(tmp_path_factory, monkeypatch):
    """Every test runs in an empty directory of its own: a file a user left in the checkout
    (the README's `--out x.mp4`, a vcas.toml) cannot change a result, and nothing a test writes
    to a relative path lands in the checkout. Subprocesses that need the repo pass cwd=REPO."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))


@pytest.fixture(scope="session")
def db():
    from dbc import load_database

    return load_database()


@pytest.fixture
def dashcam_dir():
    if not (DASHCAM / "test_video.mp4").is_file():
        pytest.skip("../shared/data/dashcam not present")
    return DASHCAM


# -- wall-clock tests ----------------------------------------------------------------------
# A few tests exercise the real-time paths (python-can's cyclic thread, the ECU's 10 ms loop) on
# the wall clock. This 2-core VM now and then stalls a thread for 100 ms or more; such a test is
# marked `realtime` and gets up to three attempts. A real defect fails all three. pytest-timeout
# arms one timer around all attempts: an attempt it stopped is final, never retried unbounded.
REALTIME_ATTEMPTS = 3


def pytest_configure(config):
    config.addinivalue_line("markers", "realtime: wall-clock test, retried on a scheduler stall")


def _timed_out(report) -> bool:
    return report.failed and "from pytest-timeout" in str(report.longrepr)


def pytest_runtest_protocol(item, nextitem):
    if item.get_closest_marker("realtime") is None:
        return None
    from _pytest.runner import runtestprotocol

    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    for attempt in range(1, REALTIME_ATTEMPTS + 1):
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
        if not any(r.failed for r in reports) or any(_timed_out(r) for r in reports):
            break  # a hang is a defect, not a stall: pytest-timeout's one timer is spent
    for r in reports:
        if attempt > 1:
            r.sections.append(("realtime", f"result of attempt {attempt} of {REALTIME_ATTEMPTS}"))
        item.ihook.pytest_runtest_logreport(report=r)
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True


def fresh_dbc():
    """A private copy of the contract, to edit in a test (load_database() is shared: never edit
    it; cantools loads strictly by default)."""
    import cantools

    from dbc import DBC_PATH

    return cantools.database.load_file(str(DBC_PATH))


def dbc_variant(tmp_path, old: str, new: str, *more: tuple[str, str]):
    """A copy of dbc/vcas.dbc with pieces of text replaced: ``old`` by ``new``, then each
    further (old, new) pair of ``more`` in turn (each old text must be there exactly once)."""
    from dbc import DBC_PATH

    text = DBC_PATH.read_text()
    for o, n in ((old, new), *more):
        assert text.count(o) == 1, o
        text = text.replace(o, n)
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    return bad


@pytest.fixture
def virtual_bus_pair():
    """(tx, rx): two buses on a fresh python-can virtual channel; tx stamps its own times
    (``preserve_timestamps``), as the gateway in manual scheduling does."""
    import uuid

    import can

    ch = f"pair-{uuid.uuid4().hex[:12]}"
    tx = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()
