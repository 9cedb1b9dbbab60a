"""A trace recorded for real (candump -L of `vcas hil run ccrs --bus socketcan:vcan0` in the vcan
guest, tests/data/vcan0_ccrs_candump.log.gz): the timing and bus load of inspect against an
independent computation from the file itself, and the README's example against today's output."""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from vcas.tracetool import inspect_trace, load_dbcs
from vcas.tracetool.report import format_report
from vcas.tracetool.stats import RELATIVE_RESOLUTION

from test_trace_busload import _reference_frame, _stuff

DATA = Path(__file__).parent / "data"
REAL = DATA / "vcan0_ccrs_candump.log.gz"
README = Path(__file__).resolve().parents[1] / "README.md"


def _frames():
    out = []
    with gzip.open(REAL, "rt") as f:
        for line in f:
            ts, ch, frame = line.split()[:3]
            ident, _, data = frame.partition("#")
            out.append((float(ts[1:-1]), ch, int(ident, 16), bytes.fromhex(data)))
    return out


@pytest.fixture(scope="module")
def report():
    return inspect_trace(REAL, load_dbcs())


def test_real_trace_timing_against_numpy(report):
    frames = _frames()
    assert report.frames == len(frames)
    by = {m.id: m for m in report.messages}
    assert set(by) == {0x100, 0x101, 0x120, 0x310} and not report.unknown_ids
    for ident, m in by.items():
        ts = np.array([f[0] for f in frames if f[2] == ident])
        dts = np.diff(ts) * 1000
        t = m.timing
        assert t["intervals"] == len(dts)
        for key, q in (("p5_ms", 5), ("median_ms", 50), ("p95_ms", 95), ("p99_ms", 99)):
            exact = float(np.percentile(dts, q, method="inverted_cdf"))
            assert exact - 1e-6 <= t[key] <= exact * (1 + RELATIVE_RESOLUTION) + 1e-6
        i = int(np.argmax(dts))
        assert t["largest_gap"]["duration_ms"] == pytest.approx(dts[i], abs=1e-6)
        assert t["largest_gap"]["end_s"] == pytest.approx(ts[i + 1], abs=1e-6)
        assert t["gaps"] == int(np.sum(dts > 3.5 * m.expected_cycle_ms))
        assert m.payload["distinct"] == len({f[3] for f in frames if f[2] == ident})
    # recorded on an overloaded machine: the ECU process holds its cycle, the starved gateway not
    assert by[0x101].timing["median_ms"] < 11 < 20 < by[0x100].timing["median_ms"]
    assert report.violations["e2e_crc"] == report.violations["e2e_wrong_sequence"] == 0


def test_real_trace_bus_load_against_a_literal_transmitter(report):
    frames = _frames()
    bits = [len(_stuff(_reference_frame(f[2], False, f[3]))) + 13 for f in frames]
    (b,) = report.bus_load
    assert b["channel"] == "vcan0" and b["bitrate_bps"] == 500_000
    assert b["bits"] == sum(bits)
    w = np.array([int(f[0] * 100) for f in frames])
    dur = (w.max() - w.min() + 1) * 0.01
    assert b["mean_pct"] == pytest.approx(100 * sum(bits) / dur / 500_000, abs=1e-3)
    per = {}
    for k, n in zip(w, bits):
        per[k] = per.get(k, 0) + n
    assert b["windows"]["10ms"]["peak_bits"] == max(per.values())


def test_readme_shows_todays_output_of_the_real_trace(report, monkeypatch):
    monkeypatch.chdir(README.parent)  # paths are shown relative to the working directory
    text = format_report(inspect_trace("tests/data/" + REAL.name, load_dbcs())).splitlines()
    readme = README.read_text().splitlines()
    start = readme.index("$ vcas trace inspect tests/data/vcan0_ccrs_candump.log.gz") + 1
    block = readme[start:readme.index("```", start)]
    # the README shows the tables in full and elides part of the timeline and the details
    head = block[:block.index("brake timeline (s from trace start)")]
    assert head == text[:len(head)]
    for line in block:
        if line.strip() and not line.strip().startswith("..."):
            assert line in text, line
