"""Bus load: bits per frame against hand calculations and a literal bit-stuffing transmitter,
the window arithmetic against hand-counted traces, the bitrate sources, and the plot panel."""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from dbc import DBC_PATH
from vcas.tracetool import InspectConfig, inspect_trace, load_dbcs
from vcas.tracetool.busload import LoadMeter, frame_bits, stuff_bits, worst_case_bits
from vcas.tracetool.report import format_report

from test_trace_timing import T0, write_log

DATA = __import__("pathlib").Path(__file__).parent / "data"


# -- an independent reference: the frame as a list of bits, stuffed one bit at a time ----------
def _bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def _crc15_bitwise(bits: list[int]) -> int:
    crc = 0
    for b in bits:  # ISO 11898-1 pseudo code
        nxt = b ^ (crc >> 14 & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _reference_frame(ident: int, ext: bool, data: bytes, remote: bool = False) -> list[int]:
    """SOF .. CRC of a classic frame, unstuffed."""
    rtr = 1 if remote else 0
    if ext:
        f = ([0] + _bits(ident >> 18, 11) + [1, 1] + _bits(ident & 0x3FFFF, 18) + [rtr, 0, 0]
             + _bits(len(data), 4))
    else:
        f = [0] + _bits(ident, 11) + [rtr, 0, 0] + _bits(len(data), 4)
    if not remote:
        for byte in data:
            f += _bits(byte, 8)
    return f + _bits(_crc15_bitwise(f), 15)


def _stuff(bits: list[int]) -> list[int]:
    """What a transmitter puts on the wire: a complement bit after every 5 equal bits."""
    out: list[int] = []
    run_level, run = None, 0
    for b in bits:
        out.append(b)
        if b == run_level:
            run += 1
        else:
            run_level, run = b, 1
        if run == 5:
            out.append(1 - b)
            run_level, run = 1 - b, 1
    return out


def test_hand_calculation_id_0_no_data():
    # SOF, 11 id bits, RTR, IDE, r0 and DLC are all dominant: 19 zeros; the CRC of all zeros
    # with initial value 0 is 0: 15 more zeros. 34 zeros stuff to 00000 1 00000 1 ... : 34 // 5
    # = 6 stuff bits (34 % 5 != 0: the last run does not end on a stuff bit). Then CRC delimiter,
    # ACK slot, ACK delimiter, 7 EOF, 3 intermission = 13 bits: 34 + 6 + 13 = 53.
    assert frame_bits(0x000, False, b"") == 53
    assert worst_case_bits(False, 0) == 34 + 33 // 4 + 13 == 55


def test_hand_calculation_id_7ff_remote():
    # SOF 0, id 0x7FF = 11 ones, RTR 1 (remote), IDE 0, r0 0, DLC 0000.
    # bits: 0 11111 [0] 111111 ... : the 11 id ones and the RTR one are a run of 12 ones:
    # 12 // 5 = 2 stuff bits; then IDE, r0, DLC = 6 zeros after a run that did not end on a
    # stuff bit (12 % 5 = 2): 6 // 5 = 1 stuff bit; then the CRC (bit-exact reference below).
    f = _reference_frame(0x7FF, False, b"", remote=True)
    assert f[:19] == [0] + [1] * 12 + [0] * 6
    crc_bits = f[19:]
    wire = _stuff(f)
    # the literal transmitter agrees with the hand count on the head of the frame
    assert len(_stuff(f[:19])) == 19 + 3
    assert frame_bits(0x7FF, False, b"", remote=True, dlc=0) == len(wire) + 13
    assert len(crc_bits) == 15


def test_stuffing_runs_carry_across_a_stuff_bit():
    # 00000 [1] 1111 -> the stuff bit starts the run of ones: 1 + 4 = 5 -> one more stuff bit
    assert stuff_bits(0b000001111, 9) == 2
    assert len(_stuff(_bits(0b000001111, 9))) == 11
    assert stuff_bits(0b00001111, 8) == 0
    assert stuff_bits(0b0000011110, 10) == 2


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_standard_frames_agree_with_a_literal_transmitter(ident, data):
    f = _reference_frame(ident, False, data)
    wire = _stuff(f)
    assert frame_bits(ident, False, data) == len(wire) + 13
    # the wire never holds six equal bits in a row, and the bound holds
    s = "".join(map(str, wire))
    assert "000000" not in s and "111111" not in s
    assert frame_bits(ident, False, data) <= worst_case_bits(False, len(data))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0x1FFFFFFF), st.binary(min_size=0, max_size=8))
def test_extended_frames_agree_with_a_literal_transmitter(ident, data):
    f = _reference_frame(ident, True, data)
    assert len(f) == 54 + 8 * len(data)
    assert frame_bits(ident, True, data) == len(_stuff(f)) + 13
    assert frame_bits(ident, True, data) <= worst_case_bits(True, len(data))


def test_load_meter_windows_by_hand():
    m = LoadMeter()
    # window 0 (0..10 ms): 2 frames of 100 bits; window 1: none; window 2: 1 frame of 300 bits;
    # window 12 (120 ms, in the second 100 ms window): 50 bits
    for t, b in ((0.001, 100), (0.005, 100), (0.021, 300), (0.125, 50)):
        m.add(t, b)
    m.finish()
    s = m.summary(100_000)  # 100 kbit/s: 1000 bits per 10 ms window
    assert s["bits"] == 550
    assert s["duration_s"] == pytest.approx(0.13)  # windows 0..12
    assert s["mean_pct"] == pytest.approx(100 * 550 / (0.13 * 100_000), abs=1e-3)
    w = s["windows"]
    assert w["10ms"]["peak_bits"] == 300 and w["10ms"]["peak_pct"] == pytest.approx(30.0)
    assert w["10ms"]["peak_start_s"] == pytest.approx(0.02)
    assert w["100ms"]["peak_bits"] == 500 and w["100ms"]["peak_pct"] == pytest.approx(5.0)
    assert w["100ms"]["peak_start_s"] == 0.0
    assert w["1s"]["peak_bits"] == 550 and w["1s"]["peak_pct"] == pytest.approx(0.55)


def test_inspect_bus_load_matches_a_hand_count(tmp_path):
    # 1 s of id 0x000 with no data every 1 ms, 53 bits each (see the hand calculation above),
    # plus in one 10 ms window (0.5 .. 0.51 s) 5 extra frames of id 0x000: at 125 kbit/s
    frames = [(T0 + 0.0005 + 0.001 * k, 0x000, b"") for k in range(1000)]
    frames += [(T0 + 0.5002 + 0.001 * k, 0x000, b"") for k in range(5)]
    frames.sort(key=lambda f: f[0])
    r = inspect_trace(write_log(tmp_path / "t.log", frames), load_dbcs(),
                      InspectConfig(bitrates=((None, 125_000),)))
    (b,) = r.bus_load
    assert b["bitrate_bps"] == 125_000 and b["bitrate_from"] == "option"
    assert b["frames"] == 1005 and b["bits"] == 1005 * 53
    assert b["duration_s"] == pytest.approx(1.0)
    assert b["mean_pct"] == pytest.approx(100 * 1005 * 53 / 125_000, abs=1e-3)  # 42.612 %
    # fullest 10 ms window: 15 frames = 795 bits of 1250
    assert b["windows"]["10ms"]["peak_bits"] == 15 * 53
    assert b["windows"]["10ms"]["peak_pct"] == pytest.approx(63.6)
    assert b["windows"]["10ms"]["peak_start_s"] == pytest.approx(T0 + 0.5, abs=1e-6)
    assert b["windows"]["100ms"]["peak_bits"] == 105 * 53
    assert b["windows"]["1s"]["peak_bits"] == 1005 * 53
    text = format_report(r)
    assert "bus load" in text and "125 kbit/s (--bitrate)" in text and "42.61 %" in text


def test_bitrate_per_channel_from_option_dbc_or_assumed(tmp_path, db):
    from vcas.tracetool.synth import FrameFactory

    fac = FrameFactory(db)
    steer = (T0, 0x0C8, bytes(8), "can1")
    status = fac.frame("BRAKE_ECU_STATUS", T0 + 0.001, channel="can0")
    frames = [(status.timestamp_s, status.arbitration_id, status.data, "can0"), steer,
              (T0 + 0.002, 0x555, b"\x00", "can2")]
    path = write_log(tmp_path / "t.log", sorted(frames, key=lambda f: f[0]))
    dbcs = load_dbcs([DBC_PATH, DATA / "chassis_e2e.dbc"])
    r = inspect_trace(path, dbcs)
    by = {b["channel"]: b for b in r.bus_load}
    assert (by["can0"]["bitrate_bps"], by["can0"]["bitrate_from"]) == (500_000, "dbc")
    assert (by["can1"]["bitrate_bps"], by["can1"]["bitrate_from"]) == (250_000, "dbc")
    # an unknown id only: the first DBC with a Baudrate
    assert (by["can2"]["bitrate_bps"], by["can2"]["bitrate_from"]) == (500_000, "dbc")
    r = inspect_trace(path, dbcs, InspectConfig(bitrates=(("can2", 1_000_000), (None, 125_000))))
    by = {b["channel"]: b for b in r.bus_load}
    assert by["can2"]["bitrate_bps"] == 1_000_000 and by["can0"]["bitrate_bps"] == 125_000
    r = inspect_trace(path, load_dbcs([DATA / "foreign_body.dbc"]))
    assert all(b["bitrate_from"] == "assumed" and b["bitrate_bps"] == 500_000 for b in r.bus_load)
    assert any("500000 bit/s assumed" in w for w in r.warnings)


def test_plot_bus_load_panel(tmp_path):
    from vcas.tracetool import plot_trace

    frames = [(T0 + 0.001 * k, 0x000, b"") for k in range(2000)]
    path = write_log(tmp_path / "t.log", frames)
    res = plot_trace(path, load_dbcs([DATA / "foreign_body.dbc"]), tmp_path / "p.png",
                     bus_load=True, bitrates=((None, 125_000),))
    assert (tmp_path / "p.png").stat().st_size > 5000
    assert res.panels == (("bus load",),)
    d = res.bus_load["can0"]
    assert d["bitrate_bps"] == 125_000 and d["windows"] == 200
    assert d["mean_pct"] == pytest.approx(100 * 2000 * 53 / (2.0 * 125_000), abs=1e-3)
