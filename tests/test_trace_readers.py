"""Trace readers: every log format, the literal candump files in tests/data, corrupt lines
(counted with their line number, never fatal, never silent) and unusable files (one clear error)."""
from __future__ import annotations

import gzip
import importlib.util
import random
import sys
from pathlib import Path

import can
import cantools
import pytest

from vcas.tracetool import TraceError, open_trace
from vcas.tracetool.convert import write_frames
from vcas.tracetool.synth import FrameFactory, SynthFrame

DATA = Path(__file__).parent / "data"
T0 = 1_700_000_000.0
HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None
needs_asammdf = pytest.mark.skipif(not HAVE_ASAMMDF, reason="asammdf not installed (the mf4 extra)")


@pytest.fixture(scope="module")
def frames(db):
    """40 frames of our four messages (E2E from dbc.e2e), timestamps with microsecond jitter,
    plus an extended-id frame no DBC knows and a 3-byte frame."""
    fac = FrameFactory(db)
    rng = random.Random(7)
    out = []
    names = ("VCAS_BRAKE_REQUEST", "BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS", "VCAS_HEARTBEAT")
    for k in range(10):
        for j, name in enumerate(names):
            t = T0 + 0.01 * k + 0.002 * j + rng.randint(0, 900) * 1e-6
            if name == "VEHICLE_DYNAMICS":
                out.append(fac.frame(name, t, EGO_SPEED=50.0 - k, EGO_ACCEL=-1.25))
            else:
                out.append(fac.frame(name, t))
    out.append(SynthFrame(T0 + 0.2, "vcan0", 0x18DAF110, True, bytes.fromhex("0322F19000000000"), "x"))
    out.append(SynthFrame(T0 + 0.21, "vcan0", 0x123, False, b"\x01\x02\x03", "y"))
    return out


def key(fr):
    return fr.arbitration_id, fr.is_extended_id, bytes(fr.data)


# -- the literal candump files -------------------------------------------------------------
def test_literal_candump_L_log(db):
    r = open_trace(DATA / "candump_L.log")
    got = list(r)
    assert r.format == "candump-L" and r.corrupt == 0 and r.frames == 12 == len(got)
    first = got[0]
    assert (first.timestamp_s, first.arbitration_id, first.channel, first.line) == (T0, 0x100, "vcan0", 1)
    assert first.data == bytes.fromhex("6E00005000FC0300") and not first.is_extended_id
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    assert req.decode(got[4].data)["REQUEST_MODE"] == "PARTIAL"  # line 5, with the ' R' suffix
    assert req.decode(got[4].data)["TARGET_DECEL"] == pytest.approx(4.0)
    ext = got[6]
    assert ext.is_extended_id and ext.arbitration_id == 0x18DAF110 and ext.line == 7
    remote = got[7]
    assert remote.is_remote_frame and remote.arbitration_id == 0x7DF and remote.data == b""
    assert got[9].is_error_frame and got[9].line == 10
    fd = got[10]
    assert fd.is_fd and fd.data == bytes.fromhex("0211223344556677")
    assert got[11].line == 13  # the empty line 12 is skipped, numbering follows the file


def test_candump_L_parser_agrees_with_python_can(tmp_path):
    ours = list(open_trace(DATA / "candump_L.log"))
    theirs = list(can.CanutilsLogReader(str(DATA / "candump_L.log")))
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert a.timestamp_s == b.timestamp
        assert (a.is_error_frame, a.is_remote_frame, a.is_fd) == (b.is_error_frame, b.is_remote_frame, b.is_fd)
        if not a.is_error_frame:
            assert (a.arbitration_id, a.is_extended_id, a.data) == (b.arbitration_id, b.is_extended_id, bytes(b.data))


def test_literal_candump_default_format():
    r = open_trace(DATA / "candump_default.log")
    got = list(r)
    assert r.format == "candump" and r.corrupt == 0 and len(got) == 8 and r.has_timestamps
    assert got[0].data == bytes.fromhex("6E00005000FC0300") and got[0].timestamp_s == T0
    assert got[4].is_extended_id and got[4].arbitration_id == 0x18DAF110 and got[4].dlc == 4
    assert got[5].is_remote_frame and got[5].dlc == 8 and got[5].data == b""
    assert got[6].is_error_frame
    assert got[7].data == b"\xab\xcd" and got[7].line == 8  # the '-a' ASCII column is not data


def test_candump_default_parser_agrees_with_cantools():
    ours = [f for f in open_trace(DATA / "candump_default.log") if not f.is_error_frame]
    with open(DATA / "candump_default.log") as f:
        theirs = list(cantools.logreader.Parser(f))
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):
        assert (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.data) == (
            b.frame_id, b.is_extended_frame, b.is_remote_frame, b.data)
        assert a.timestamp_s == pytest.approx(b.timestamp.timestamp(), abs=1e-6)


def test_candump_default_variants(tmp_path):
    path = tmp_path / "v.log"
    path.write_text("(2023-11-14 22:13:20.250000)  can1  RX - -  123   [2]  AB CD\n"  # -t A -x
                    "(0000000001.500000)  can1  TX - -  12345678   [0]\n"
                    "(0000000001.600000)  can1  1AB  [12]  00 01 02 03 04 05 06 07 08 09 0A 0B\n")
    a, b, c = list(open_trace(path))
    assert a.channel == "can1" and a.arbitration_id == 0x123 and a.data == b"\xab\xcd"
    from datetime import datetime
    assert a.timestamp_s == pytest.approx(datetime(2023, 11, 14, 22, 13, 20, 250000).timestamp())
    assert b.is_extended_id and b.data == b"" and b.timestamp_s == 1.5
    assert c.is_fd and len(c.data) == 12


def test_candump_L_rejects_trailing_garbage(tmp_path):
    path = tmp_path / "g.log"
    path.write_text("(1.0) can0 123#00 R\n(1.1) can0 123#00 junk\n")
    r = open_trace(path)
    assert len(list(r)) == 1 and r.corrupt == 1 and r.corrupt_examples[0].line == 2


def test_candump_default_without_timestamps():
    r = open_trace(DATA / "candump_default_no_time.log")
    got = list(r)
    assert len(got) == 3 and not r.has_timestamps
    assert all(f.timestamp_s is None for f in got)
    assert got[2].data == b"\x01\x02\x03"


# -- every format through python-can's writers -----------------------------------------------
#: absolute time error each format allows (ASC keeps the start time to 1 ms) and interval error
PRECISION = {".log": (1e-6, 1e-6), ".asc": (1e-3, 1.1e-6), ".blf": (1e-6, 1e-6),
             ".trc": (2e-6, 2e-6), ".csv": (0.0, 1e-9), ".mf4": (1e-6, 1e-6)}


@pytest.mark.parametrize("suffix", [*sorted(set(PRECISION) - {".mf4"}),
                                    pytest.param(".mf4", marks=needs_asammdf)])
def test_each_format_reads_back_what_python_can_wrote(tmp_path, frames, suffix):
    path = tmp_path / f"t{suffix}"
    write_frames(path, frames)
    r = open_trace(path)
    got = list(r)
    assert r.corrupt == 0 and r.frames == len(frames) == len(got)
    assert [key(f) for f in got] == [key(f) for f in frames]
    abs_tol, rel_tol = PRECISION[suffix]
    for a, b in zip(got, frames):
        assert a.timestamp_s == pytest.approx(b.timestamp_s, abs=abs_tol + 1e-9)
        assert (a.timestamp_s - got[0].timestamp_s) == pytest.approx(
            b.timestamp_s - frames[0].timestamp_s, abs=rel_tol)


GZIP_TEXT = (".log", ".asc", ".trc", ".csv")


@pytest.mark.parametrize("suffix", GZIP_TEXT)
def test_gzip_compressed_text_logs_read_like_the_plain_ones(tmp_path, frames, suffix):
    plain, packed = tmp_path / f"t{suffix}", tmp_path / f"t{suffix}.gz"
    write_frames(plain, frames)
    write_frames(packed, frames)  # python-can's text writer on a gzip stream
    assert packed.read_bytes()[:2] == b"\x1f\x8b"
    a, b = open_trace(plain), open_trace(packed)
    want, got = list(a), list(b)
    assert b.format == a.format and b.corrupt == 0 and len(got) == len(frames)
    assert [key(f) + (f.timestamp_s, f.channel, f.line) for f in got] == [
        key(f) + (f.timestamp_s, f.channel, f.line) for f in want]


@pytest.mark.parametrize("suffix", GZIP_TEXT)
def test_truncated_gzip_log_keeps_what_came_before_and_reports_the_cut(tmp_path, frames, suffix):
    path = tmp_path / f"t{suffix}.gz"
    write_frames(path, frames * 50)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a recording cut off mid-write
    r = open_trace(path)
    got = list(r)
    assert 0 < len(got) < len(frames) * 50
    assert [key(f) for f in got] == [key(f) for f in (frames * 50)[:len(got)]]  # nothing garbled
    assert r.corrupt == 1 and "gzip stream ends or is damaged" in r.corrupt_examples[0].reason
    assert "corrupt line" in r.summary()


@pytest.mark.parametrize("name, content, message", [
    ("plain.log.gz", b"(1.0) can0 100#00\n", "not a gzip file"),
    ("x.blf.gz", gzip.compress(b"x"), "BLF compresses its own data"),
    ("x.gz", gzip.compress(b"x"), "unknown log suffix '.gz'"),
    ("x.mf4.gz", gzip.compress(b"x"), "MF4 compresses its own data"),
    ("x.xyz.gz", gzip.compress(b"x"), "unknown log suffix '.xyz.gz'"),
])
def test_gzip_names_that_cannot_be_read(tmp_path, name, content, message):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(TraceError, match=message):
        open_trace(tmp_path / name)


def test_damaged_gzip_from_the_start_is_an_error(tmp_path):
    (tmp_path / "junk.log.gz").write_bytes(b"\x1f\x8b" + bytes(range(200)))
    with pytest.raises(TraceError, match="nothing readable .*gzip stream ends or is damaged"):
        list(open_trace(tmp_path / "junk.log.gz"))


#: per text format: lines that must be reported as corrupt (inserted mid-file)
BAD_LINES = {
    ".log": ["(1700000000.500000) vcan0 1G0#0011", "this is not a frame"],
    ".asc": ["   0.500000 1  1G0             Rx   d 8 00 00 00 00 00 00 00 00"],
    ".trc": ["     99        0.500 DT  1     0100 Rx -  8    ZZ 00 00 00 00 00 00 00",
             "    100        0.600 DT"],
    ".csv": ["0.5,0x100,0,0,0,8,@@not-base64@@", "1,2,3"],
}


@pytest.mark.parametrize("suffix", sorted(BAD_LINES))
def test_corrupt_lines_are_counted_with_line_numbers_and_reading_goes_on(tmp_path, frames, suffix):
    path = tmp_path / f"t{suffix}"
    write_frames(path, frames)
    lines = path.read_text().splitlines()
    at = len(lines) // 2
    bad = BAD_LINES[suffix]
    lines[at:at] = bad
    path.write_text("\n".join(lines) + "\n")
    r = open_trace(path)
    got = list(r)
    assert [key(f) for f in got] == [key(f) for f in frames]  # nothing else lost
    assert r.corrupt == len(bad)
    assert [c.line for c in r.corrupt_examples] == [at + 1 + i for i in range(len(bad))]
    assert "corrupt line" in r.summary() and f"line {at + 1}" in r.summary()


def test_candump_default_corrupt_line_names_the_fault(tmp_path):
    path = tmp_path / "d.log"
    text = (DATA / "candump_default.log").read_text().splitlines()
    text.insert(2, "(1700000000.003000)  vcan0  120   [8]  1F 00 9A")  # truncated data
    path.write_text("\n".join(text) + "\n")
    r = open_trace(path)
    assert len(list(r)) == 8 and r.corrupt == 1
    assert r.corrupt_examples[0].line == 3 and "[8] but 3 data byte" in r.corrupt_examples[0].reason


# -- unusable input: one clear line -----------------------------------------------------------
def test_nothing_readable_is_an_error_naming_the_first_bad_line(tmp_path):
    path = tmp_path / "junk.log"
    path.write_text("(1.0) can0 XYZ#00\nhello\n")
    with pytest.raises(TraceError, match=r"nothing readable .*2 corrupt line.*first at line 1"):
        list(open_trace(path))


def test_binary_garbage_with_a_text_suffix_is_an_error(tmp_path):
    path = tmp_path / "junk.asc"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(TraceError, match="no CAN frames"):
        list(open_trace(path))


def test_empty_log_is_an_error(tmp_path):
    (tmp_path / "e.log").write_text("")
    with pytest.raises(TraceError, match="no CAN frames"):
        list(open_trace(tmp_path / "e.log"))


@pytest.mark.parametrize("name, message", [
    ("missing.log", "no such file"),
    ("trace.mf5", "unknown log suffix '.mf5'"),
    ("noext", "unknown log suffix"),
])
def test_unusable_paths(tmp_path, name, message):
    if name == "noext":
        (tmp_path / name).write_text("x")
    with pytest.raises(TraceError, match=message):
        open_trace(tmp_path / name)


def test_directory_is_refused(tmp_path):
    (tmp_path / "dir.log").mkdir()
    with pytest.raises(TraceError, match="is a directory"):
        open_trace(tmp_path / "dir.log")


def test_not_a_blf_file(tmp_path):
    (tmp_path / "x.blf").write_bytes(b"definitely not a BLF file, but long enough to read its header" * 4)
    with pytest.raises(TraceError, match="not a readable BLF"):
        list(open_trace(tmp_path / "x.blf"))


@pytest.mark.parametrize("size", [0, 10, 71])
def test_blf_shorter_than_its_header_is_one_line(tmp_path, frames, size):
    # python-can's BLFReader unpacks a 72-byte header unchecked: struct.error before the fix.
    # The bytes are the start of a real BLF file (its "LOGG" signature included).
    write_frames(tmp_path / "whole.blf", frames)
    path = tmp_path / "short.blf"
    path.write_bytes((tmp_path / "whole.blf").read_bytes()[:size])
    with pytest.raises(TraceError, match=rf"not a readable BLF file: {size} byte\(s\), shorter than "
                                         r"the 72-byte BLF file header") as exc:
        list(open_trace(path))
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("text", ["", ";$FILEVERSION=1.1\n;$STARTTIME=45000.5\n"])
def test_trc_without_a_frame_line_has_no_frames_not_a_corrupt_line_0(tmp_path, text):
    # TRCReader parses the leftover of its header loop ("" or the last comment) as a frame line
    path = tmp_path / "e.trc"
    path.write_text(text)
    with pytest.raises(TraceError, match=r"no CAN frames in the file \(trc\)"):
        list(open_trace(path))


def test_truncated_blf_reports_the_truncation(tmp_path, frames):
    path = tmp_path / "t.blf"
    write_frames(path, frames * 20)  # several containers
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    r = open_trace(path)
    got = list(r)
    assert 0 < len(got) < len(frames) * 20
    assert r.corrupt == 1 and "truncated" in r.corrupt_examples[0].reason


@needs_asammdf
def test_not_an_mf4_file_and_a_truncated_one_are_one_line(tmp_path, frames, capfd):
    (tmp_path / "x.mf4").write_bytes(b"definitely not an MDF file" * 20)
    with pytest.raises(TraceError, match="not an MF4 file"):
        list(open_trace(tmp_path / "x.mf4"))
    write_frames(tmp_path / "t.mf4", frames * 20)
    data = (tmp_path / "t.mf4").read_bytes()
    for cut in (len(data) // 2, 80):
        (tmp_path / "t.mf4").write_bytes(data[:cut])
        with pytest.raises(TraceError, match="not a readable MF4 file"):
            list(open_trace(tmp_path / "t.mf4"))
    import gc
    gc.collect()
    assert "Traceback" not in capfd.readouterr().err  # asammdf's __del__ noise is swallowed


def test_mf4_without_asammdf_is_one_line(tmp_path, frames, monkeypatch):
    if HAVE_ASAMMDF:
        write_frames(tmp_path / "t.mf4", frames)
    else:
        (tmp_path / "t.mf4").write_bytes(b"MDF     4.10    " + bytes(64))
    monkeypatch.setitem(sys.modules, "asammdf", None)  # import asammdf -> ImportError
    with pytest.raises(TraceError, match=r"reading MF4 needs the asammdf package: pip install -e '\.\[mf4\]'.*make mf4-venv"):
        list(open_trace(tmp_path / "t.mf4"))
    with pytest.raises(TraceError, match=r"writing MF4 needs the asammdf package"):
        write_frames(tmp_path / "u.mf4", frames)


def test_a_reader_streams_once(frames, tmp_path):
    path = tmp_path / "t.log"
    write_frames(path, frames)
    r = open_trace(path)
    it = iter(r)
    assert next(it).arbitration_id == frames[0].arbitration_id  # lazily, frame by frame
    with pytest.raises(RuntimeError):
        list(iter(r))
