"""Timing and payloads of every id, known to a DBC or not: hand-made traces with known periods,
jitter and gaps; the nominal cycle guess; the streaming percentiles against numpy's exact
ones; the payload byte mask; bounded memory."""
from __future__ import annotations

import json
import math
import random

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vcas.tracetool import InspectConfig, inspect_trace, load_dbcs
from vcas.tracetool.inspector import MAX_PAYLOADS, guess_cycle_ms
from vcas.tracetool.report import format_report
from vcas.tracetool.schema import INSPECT_SCHEMA
from vcas.tracetool.stats import RELATIVE_RESOLUTION, IntervalStats

T0 = 1_700_000_000.0


def write_log(path, frames):
    """frames: (t_s, id, data bytes[, channel]) -> a candump -L log."""
    with open(path, "w") as f:
        for fr in frames:
            t, ident, data = fr[:3]
            ch = fr[3] if len(fr) > 3 else "can0"
            ids = f"{ident:08X}" if ident > 0x7FF else f"{ident:03X}"
            f.write(f"({t:.6f}) {ch} {ids}#{data.hex().upper()}\n")
    return path


def unknown(report, ident, channel="can0"):
    for u in report.unknown_ids:
        if u["id"] == ident and u["channel"] == channel:
            return u
    raise AssertionError(f"id 0x{ident:X} not among the unknown ids")


def test_unknown_id_with_a_known_period_and_two_gaps(tmp_path):
    # 0x0A0 every 20 ms for 10 s, frames 100..104 missing (a 120 ms interval) and 300..309
    # missing (a 220 ms interval): two gaps against the guessed 20 ms cycle
    missing = set(range(100, 105)) | set(range(300, 310))
    frames = [(T0 + 0.020 * k, 0x0A0, bytes([k & 0xFF, 0x55])) for k in range(500) if k not in missing]
    path = write_log(tmp_path / "t.log", frames)
    r = inspect_trace(path, load_dbcs())
    u = unknown(r, 0x0A0)
    t = u["timing"]
    assert u["count"] == 500 - len(missing)
    assert t["intervals"] == u["count"] - 1
    assert t["nominal_cycle_ms"] == 20 and t["nominal_from"] == "guessed"
    assert t["gap_threshold_ms"] == pytest.approx(70.0)
    assert t["gaps"] == 2
    assert t["median_ms"] == pytest.approx(20.0, rel=RELATIVE_RESOLUTION)
    assert t["median_ms"] >= 20.0 - 1e-6
    lg = t["largest_gap"]
    assert lg["duration_ms"] == pytest.approx(220.0, abs=1e-3)
    assert lg["start_s"] == pytest.approx(T0 + 0.020 * 299, abs=1e-6)
    assert lg["end_s"] == pytest.approx(T0 + 0.020 * 310, abs=1e-6)
    assert lg["line"] == 310 - 5 - 10 + 1 + 0  # the frame ending it: index 310 less the 5 missing before
    # the mean includes the gaps: (last - first) / intervals
    assert t["mean_ms"] == pytest.approx(0.020 * 499 / t["intervals"] * 1000, abs=1e-6)
    p = u["payload"]
    assert p["dlc_values"] == [2] and p["changing_bytes"] == [0] and p["changing_bytes_mask"] == 1
    assert p["distinct"] == 256 and not p["distinct_capped"]
    jsonschema.validate(r.to_dict(), INSPECT_SCHEMA)


def test_jitter_percentiles_of_an_unknown_id_against_numpy(tmp_path):
    rng = random.Random(7)
    t, frames = T0, []
    for _ in range(3000):
        t += 0.010 + rng.gauss(0, 0.0004)
        frames.append((t, 0x123, b"\x01\x02\x03"))
    path = write_log(tmp_path / "t.log", frames)
    r = inspect_trace(path, load_dbcs())
    tm = unknown(r, 0x123)["timing"]
    # the intervals as the log holds them (6 decimals), exact nearest-rank percentiles
    ts = np.array([round(f[0], 6) for f in frames])
    dts = np.diff(ts) * 1000
    for key, q in (("p5_ms", 5), ("median_ms", 50), ("p95_ms", 95), ("p99_ms", 99)):
        exact = float(np.percentile(dts, q, method="inverted_cdf"))
        # never below the exact value, at most the stated resolution above (+ rounding to 1 ns)
        assert exact - 1e-6 <= tm[key] <= exact * (1 + RELATIVE_RESOLUTION) + 1e-6, key
    assert tm["nominal_cycle_ms"] == 10 and tm["gaps"] == 0
    assert tm["p5_ms"] < tm["median_ms"] < tm["p95_ms"] < tm["p99_ms"]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(min_value=1e-5, max_value=50.0, allow_nan=False), min_size=1,
                max_size=400),
       st.sampled_from([0.05, 0.5, 0.95, 0.99]))
def test_streaming_quantiles_are_tight_upper_bounds(values, q):
    s = IntervalStats()
    for v in values:
        s.add(v)
    got = s.quantiles([q])[0]
    exact = float(np.percentile(np.array(values), q * 100, method="inverted_cdf"))
    assert exact <= got <= exact * (1 + RELATIVE_RESOLUTION) * (1 + 1e-12)
    assert got == s.quantile(q)


def test_count_above_matches_exact_counts_away_from_the_threshold():
    s = IntervalStats()
    vals = [0.010] * 100 + [0.050, 0.090, 0.200] + [0.0349, 0.0351]
    for v in vals:
        s.add(v)
    assert s.count_above(0.035) == 4  # 0.0351, 0.05, 0.09, 0.2
    assert s.count_above(0.5) == 0 and s.count_above(0.001) == len(vals)


@pytest.mark.parametrize("median_ms, expected", [
    (0.9, 1), (1.4, 1), (1.5, 2), (3.0, 2), (3.3, 5), (9.7, 10), (10.3, 10), (14.0, 10),
    (15.0, 20), (35.0, 50), (80.0, 100), (140.0, 100), (150.0, 200), (300.0, 200),
    (330.0, 500), (800.0, 1000), (5000.0, 1000), (None, None)])
def test_nominal_cycle_is_the_nearest_by_ratio(median_ms, expected):
    assert guess_cycle_ms(median_ms) == expected


def test_known_id_timing_uses_the_dbc_cycle_and_counts_its_gaps(tmp_path, db):
    from vcas.tracetool.synth import FrameFactory

    fac = FrameFactory(db)
    frames = []
    for k in range(300):
        if 100 <= k < 110:  # 10 frames lost: one gap of 110 ms
            continue
        f = fac.frame("BRAKE_ECU_STATUS", T0 + 0.010 * k, channel="can0")
        frames.append((f.timestamp_s, f.arbitration_id, f.data))
    path = write_log(tmp_path / "t.log", frames)
    r = inspect_trace(path, load_dbcs())
    m = next(m for m in r.messages if m.name == "BRAKE_ECU_STATUS")
    t = m.timing
    assert t["nominal_cycle_ms"] == 10 and t["nominal_from"] == "dbc"
    assert t["gaps"] == 1 == m.gaps["count"]
    # the timing view includes the gap interval, the cycle view leaves it out
    assert t["intervals"] == m.cycle["intervals"] + 1
    assert t["largest_gap"]["duration_ms"] == pytest.approx(110.0, abs=1e-3)
    assert t["largest_gap"]["start_s"] == pytest.approx(T0 + 0.99, abs=1e-6)
    assert m.payload["dlc_values"] == [8]
    text = format_report(r)
    assert "timing per id" in text and "110.0 @ 0.990" in text


def test_payload_mask_and_dlc_values_with_a_varying_length(tmp_path):
    frames = [(T0 + 0.1 * k, 0x321, bytes([0x11, k % 3, 0x22, 0x33])) for k in range(30)]
    frames += [(T0 + 3.0 + 0.1 * k, 0x321, bytes([0x11, 0, 0x22, 0x33, 0x44, 0x55])) for k in range(5)]
    r = inspect_trace(write_log(tmp_path / "t.log", frames), load_dbcs())
    p = unknown(r, 0x321)["payload"]
    assert p["dlc_values"] == [4, 6]
    assert p["changing_bytes"] == [1, 4, 5]  # byte 1 counts up; bytes 4 and 5 come and go
    assert p["changing_bytes_mask"] == 0b110010
    assert p["distinct"] == 4
    assert "x" in format_report(r)


def test_payload_memory_is_capped(tmp_path):
    n = MAX_PAYLOADS + 500
    frames = [(T0 + 0.001 * k, 0x7A0, k.to_bytes(4, "big")) for k in range(n)]
    from vcas.tracetool.inspector import Inspector
    from vcas.tracetool.readers import open_trace

    ins = Inspector(load_dbcs())
    reader = open_trace(write_log(tmp_path / "t.log", frames))
    ins.run(reader)
    stream = next(iter(ins.unknown.values()))
    assert len(stream.payloads) <= MAX_PAYLOADS
    r = ins.report(reader)
    p = unknown(r, 0x7A0)["payload"]
    assert p["distinct_capped"] and p["distinct"] == MAX_PAYLOADS
    assert p["changing_bytes"] == [2, 3]
    # the bus load still counts every frame's bits
    assert r.bus_load[0]["frames"] == n


def test_histogram_memory_is_bounded_by_the_spread_not_the_length():
    s = IntervalStats()
    rng = random.Random(1)
    for _ in range(200_000):
        s.add(0.010 + rng.uniform(-0.0005, 0.0005))
    # +-5 % around 10 ms: about 2 * log2(1.05) * 1024 = 144 bins, whatever the count
    assert s.bins_used <= 160
    assert s.count == 200_000


def test_timing_for_ids_on_two_channels_is_separate(tmp_path):
    frames = [(T0 + 0.010 * k, 0x050, b"\x00", "can0") for k in range(100)]
    frames += [(T0 + 0.100 * k + 0.0003, 0x050, b"\x00", "can1") for k in range(10)]
    frames.sort(key=lambda f: f[0])
    r = inspect_trace(write_log(tmp_path / "t.log", frames), load_dbcs())
    assert unknown(r, 0x050, "can0")["timing"]["nominal_cycle_ms"] == 10
    assert unknown(r, 0x050, "can1")["timing"]["nominal_cycle_ms"] == 100
    assert {b["channel"] for b in r.bus_load} == {"can0", "can1"}
    doc = json.loads(json.dumps(r.to_dict()))
    jsonschema.validate(doc, INSPECT_SCHEMA)
    assert math.isclose(sum(b["frames"] for b in doc["bus_load"]), 110)
