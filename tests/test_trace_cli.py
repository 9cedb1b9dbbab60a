"""``vcas trace inspect|decode|plot|convert`` as a user runs them: output, exit codes, one-line
errors; decode compared with ``cantools decode``; convert round trips; HIL bench traces."""
from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dbc import DBC_PATH
from vcas.cli import main
from vcas.tracetool import open_trace
from vcas.tracetool.convert import ChannelNumbers, write_frames
from vcas.tracetool.errors import TraceError
from vcas.tracetool.schema import INSPECT_SCHEMA
from vcas.tracetool.synth import FrameFactory, SynthFrame, synthesize_vcas_trace, write_candump_l

DATA = Path(__file__).parent / "data"
T0 = 1_700_000_000.0
#: MF4 goes through python-can's MF4Reader/Writer, which need asammdf (the mf4 extra)
MF4 = pytest.param(".mf4", marks=pytest.mark.skipif(
    importlib.util.find_spec("asammdf") is None, reason="asammdf not installed (the mf4 extra)"))


@pytest.fixture(scope="module")
def clean_log(tmp_path_factory, db):
    path = tmp_path_factory.mktemp("trace") / "clean.log"
    write_candump_l(path, synthesize_vcas_trace(3.0, start_s=T0, brake_every_s=30, first_brake_s=0.5, db=db))
    return path


@pytest.fixture(scope="module")
def faulty_log(tmp_path_factory, db):
    """The clean traffic with one corrupted CRC and an unknown id."""
    frames = list(synthesize_vcas_trace(3.0, start_s=T0, brake_every_s=30, first_brake_s=0.5, db=db))
    i = next(i for i, f in enumerate(frames) if f.name == "BRAKE_ECU_STATUS" and f.timestamp_s > T0 + 1)
    frames[i] = frames[i]._replace(data=bytes([frames[i].data[0] ^ 1]) + frames[i].data[1:])
    frames.append(SynthFrame(frames[-1].timestamp_s + 0.001, "vcan0", 0x7FF, False, b"\x00", "?"))
    path = tmp_path_factory.mktemp("trace") / "faulty.log"
    write_candump_l(path, frames)
    return path


def cli(capsys, *argv):
    rc = main(["trace", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def one_error_line(err: str, *fragments: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vcas trace: error: "), err
    for f in fragments:
        assert f in lines[0], (f, lines[0])


# -- inspect ------------------------------------------------------------------------------------
def test_inspect_table(capsys, clean_log):
    rc, out, _ = cli(capsys, "inspect", clean_log)
    assert rc == 0
    assert "0x100  VCAS_BRAKE_REQUEST" in out and "0x310  VCAS_HEARTBEAT" in out
    assert "brake timeline" in out and "REQUEST_MODE PREFILL" not in out
    assert "brake request PARTIAL>FULL at 1.001 s" in out
    assert out.rstrip().endswith("violations: none")


@pytest.mark.parametrize("args, rc_expected", [
    ((), 0), (("--strict",), 1), (("--strict-unknown",), 1),
])
def test_strict_exit_codes_on_a_faulty_trace(capsys, faulty_log, args, rc_expected):
    rc, out, _ = cli(capsys, "inspect", faulty_log, *args)
    assert rc == rc_expected
    assert "crc:1" in out and "e2e_crc 1" in out
    assert ("unknown_ids 1" in out) == ("--strict-unknown" in args)


def test_strict_on_clean_trace_and_unknown_ids_alone(capsys, clean_log, tmp_path):
    assert cli(capsys, "inspect", clean_log, "--strict")[0] == 0
    lines = clean_log.read_text().splitlines()
    path = tmp_path / "unknown.log"
    last_t = float(lines[-1][1:lines[-1].index(")")])
    path.write_text("\n".join(lines + [f"({last_t + 0.001:.6f}) vcan0 7FF#00"]) + "\n")
    assert cli(capsys, "inspect", path, "--strict")[0] == 0  # unknown ids are not a violation
    assert cli(capsys, "inspect", path, "--strict-unknown")[0] == 1


def test_inspect_json_document(capsys, faulty_log):
    rc, out, _ = cli(capsys, "inspect", faulty_log, "--json", "--strict")
    assert rc == 1
    doc = json.loads(out)  # exactly one JSON document on stdout
    jsonschema.validate(doc, INSPECT_SCHEMA)
    assert doc["schema"] == "vcas.trace.inspect/2" and doc["violation_count"] == 1
    assert doc["violations"]["e2e_crc"] == 1 and doc["unknown"]["frames"] == 1
    status = next(m for m in doc["messages"] if m["name"] == "BRAKE_ECU_STATUS")
    assert status["e2e"]["crc_errors"] == 1 and status["e2e"]["examples"][0]["kind"] == "crc"


def test_inspect_several_dbcs(capsys, tmp_path):
    frames = [SynthFrame(T0 + 0.02 * k, "can0", 0x400, False, bytes(8), "WHEEL_SPEEDS") for k in range(20)]
    path = tmp_path / "f.log"
    write_candump_l(path, frames)
    rc, out, _ = cli(capsys, "inspect", path, "--dbc", DBC_PATH, "--dbc", DATA / "foreign_body.dbc", "--json")
    doc = json.loads(out)
    assert rc == 0 and [m["name"] for m in doc["messages"]] == ["WHEEL_SPEEDS"]
    assert doc["dbc"] == [str(DBC_PATH), str(DATA / "foreign_body.dbc")]


@pytest.mark.parametrize("argv, fragments", [
    (("inspect", "missing.log"), ("missing.log", "no such file")),
    (("inspect", "x.mf9"), ("unknown log suffix",)),
    (("inspect", DATA / "candump_L.log", "--dbc", DATA / "broken.dbc"), ("broken.dbc", "cannot load DBC")),
    (("inspect", DATA / "candump_L.log", "--dbc", "nope.dbc"), ("DBC file not found",)),
    (("inspect", DATA / "candump_L.log", "--gap-cycles", "0.5"), ("--gap-cycles",)),
    (("inspect", DATA / "foreign_body.dbc"), ("unknown log suffix '.dbc'",)),
])
def test_user_mistakes_are_one_line(capsys, tmp_path, monkeypatch, argv, fragments):
    monkeypatch.chdir(tmp_path)
    if argv[1] == "x.mf9":
        Path("x.mf9").write_text("x")
    rc, out, err = cli(capsys, *argv)
    assert rc == 2 and out == ""
    one_error_line(err, *fragments)


def test_unreadable_log_is_one_line(capsys, tmp_path):
    path = tmp_path / "garbage.log"
    path.write_text("garbage\n(1.0) can0 12#ZZ\n")
    rc, _, err = cli(capsys, "inspect", path)
    assert rc == 2
    one_error_line(err, "nothing readable", "2 corrupt line(s)", "first at line 1")


UNUSABLE = [(suffix, kind) for suffix in (".log", ".asc", ".blf", ".trc", ".csv", ".mf4", ".log.gz")
            for kind in ("empty", "garbage", "directory")] + [(".blf", "short-blf")]


@pytest.mark.parametrize("command", ["inspect", "decode", "plot", "convert"])
@pytest.mark.parametrize("suffix, kind", UNUSABLE)
def test_unusable_input_is_one_line_for_every_command(capsys, tmp_path, command, suffix, kind):
    # a 0-byte .blf gave a struct.error traceback from python-can's BLFReader before the fix;
    # every other case must stay one line, exit 2, and leave no output file behind
    import random
    path = tmp_path / f"in{suffix}"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        junk = random.Random(suffix).randbytes(3000)
        # past the gzip magic check, so that the gzip reader itself meets the garbage
        path.write_bytes((b"\x1f\x8b" if suffix.endswith(".gz") else b"") + junk)
    elif kind == "directory":
        path.mkdir()
    else:  # BLF signature, then the header cut short
        path.write_bytes(b"LOGG" + bytes(40))
    out = tmp_path / ("out.png" if command == "plot" else "out.asc")
    argv = {"inspect": ("inspect", path), "decode": ("decode", path),
            "plot": ("plot", path, "-o", out), "convert": ("convert", path, out)}[command]
    rc, stdout, err = cli(capsys, *argv)
    assert rc == 2 and stdout == "" and "Traceback" not in err
    one_error_line(err, str(path))
    assert not out.exists()


def test_corrupt_line_is_reported_not_fatal(capsys, clean_log, tmp_path):
    lines = clean_log.read_text().splitlines()
    lines.insert(9, "(1700000000.05) vcan0 100#12345")  # odd number of hex digits
    path = tmp_path / "c.log"
    path.write_text("\n".join(lines) + "\n")
    rc, out, _ = cli(capsys, "inspect", path, "--strict")
    assert rc == 1 and "corrupt lines: 1" in out and "line 10:" in out
    assert "violations: 1 (corrupt_lines 1)" in out


# -- decode -------------------------------------------------------------------------------------
def test_decode_matches_cantools_decode_line_for_line(capsys):
    rc, out, _ = cli(capsys, "decode", DATA / "candump_L.log")
    assert rc == 0
    with open(DATA / "candump_L.log") as f:
        ref = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             stdin=f, capture_output=True, text=True, check=True).stdout
    ours = out.splitlines()
    theirs = [line for line in ref.splitlines() if line]  # cantools echoes the empty line
    assert len(ours) == len(theirs) == 12
    for a, b in zip(ours, theirs):
        if "20000080#" in b:  # cantools prints error frames undecoded
            assert a == b + " :: Error frame"
        else:
            assert a == b
    assert ours[4].endswith("VCAS_BRAKE_REQUEST(CRC: 111, COUNTER: 1, REQUEST_MODE: PARTIAL, "
                            "TARGET_DECEL: 4.0 m/s^2, CONFIDENCE: 72.5 %, PWM_DUTY: 72.5 %, "
                            "TTC: 1.25 s, REASON: TTC)")
    assert ours[6].endswith(f":: Unknown frame id {0x18DAF110} (0x18daf110)")


def test_decode_default_format_matches_cantools(capsys):
    rc, out, _ = cli(capsys, "decode", DATA / "candump_default.log")
    with open(DATA / "candump_default.log") as f:
        ref = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             stdin=f, capture_output=True, text=True, check=True).stdout
    for a, b in zip(out.splitlines(), ref.splitlines()):
        assert a == b or (a == b + " :: Error frame" and "ERRORFRAME" in b)


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc", ".csv", MF4])
def test_decode_every_format_gives_the_same_decoded_frames(capsys, tmp_path, clean_log, suffix):
    frames = list(open_trace(clean_log))[:60]
    write_frames(tmp_path / f"x{suffix}", frames)
    rc, out, _ = cli(capsys, "decode", tmp_path / f"x{suffix}")
    assert rc == 0
    lines = out.splitlines()
    expect = [f.text.strip() for f in frames]  # the candump line of each frame
    assert len(lines) == 60
    for line, fr, text in zip(lines, frames, expect):
        prefix, sep, decoded = line.partition(" :: ")
        assert sep and prefix.split(" ", 2)[2] == text.split(" ", 2)[2]  # id#data, channel aside
        assert float(prefix[1:prefix.index(")")]) == pytest.approx(fr.timestamp_s, abs=1e-3)
        assert decoded.split("(")[0] in ("VCAS_BRAKE_REQUEST", "BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS",
                                         "VCAS_HEARTBEAT")


def test_decode_id_filter_by_name_and_hex(capsys, clean_log):
    rc, out, _ = cli(capsys, "decode", clean_log, "--id", "BRAKE_ECU_STATUS", "--id", "0x310")
    names = {line.split(" :: ")[1].split("(")[0] for line in out.splitlines()}
    assert rc == 0 and names == {"BRAKE_ECU_STATUS", "VCAS_HEARTBEAT"}
    rc, out, _ = cli(capsys, "decode", clean_log, "--id", "120")  # bare hex like candump
    assert {line.split(" :: ")[1].split("(")[0] for line in out.splitlines()} == {"VEHICLE_DYNAMICS"}
    rc, out, err = cli(capsys, "decode", clean_log, "--id", "NOT_A_MESSAGE")
    assert rc == 2
    one_error_line(err, "--id 'NOT_A_MESSAGE'", "hex id")


def test_decode_wrong_dlc_and_raw_values(capsys, tmp_path):
    path = tmp_path / "d.log"
    path.write_text(f"({T0:.6f}) can0 101#00112233445566\n")
    rc, out, _ = cli(capsys, "decode", path)
    assert out.strip().endswith(":: Wrong data size: 7 instead of 8 bytes")
    path.write_text((DATA / "candump_L.log").read_text().splitlines()[4] + "\n")
    rc, out, _ = cli(capsys, "decode", path, "--no-decode-choices")
    assert "REQUEST_MODE: 3," in out and "REASON: 1)" in out


def test_decode_reports_corrupt_lines_on_stderr(capsys, tmp_path):
    path = tmp_path / "d.log"
    path.write_text((DATA / "candump_L.log").read_text() + "(xx) broken\n")
    rc, out, err = cli(capsys, "decode", path)
    assert rc == 0 and len(out.splitlines()) == 12
    assert "1 corrupt line(s) skipped, first at line 14" in err


# -- plot ---------------------------------------------------------------------------------------
def test_plot_default_vcas_signals(capsys, clean_log, tmp_path):
    out_png = tmp_path / "p.png"
    rc, out, err = cli(capsys, "plot", clean_log, "-o", out_png)
    assert rc == 0 and err == ""
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out_png.stat().st_size > 20_000
    for sig in ("CONFIDENCE", "REQUEST_MODE", "TARGET_DECEL", "ACTUAL_DECEL", "EGO_SPEED"):
        assert sig in out
    assert "4 panel(s)" in out


def test_plot_named_signals_and_foreign_dbc(capsys, tmp_path):
    import cantools
    fdb = cantools.database.load_file(str(DATA / "foreign_body.dbc"))
    wheels = fdb.get_message_by_name("WHEEL_SPEEDS")
    frames = [SynthFrame(T0 + 0.02 * k, "can0", wheels.frame_id, False,
                         wheels.encode({"WHEEL_FL": k, "WHEEL_FR": k, "YAW_RATE": 0, "ABS_ACTIVE": 0}),
                         "WHEEL_SPEEDS") for k in range(50)]
    path = tmp_path / "w.blf"
    write_frames(path, frames)
    out_png = tmp_path / "w.png"
    rc, out, _ = cli(capsys, "plot", path, "--dbc", DATA / "foreign_body.dbc", "-o", out_png,
                     "--signal", "WHEEL_SPEEDS.WHEEL_FL,WHEEL_SPEEDS.WHEEL_FR", "--signal", "DOOR_STATUS.LOCK_STATE")
    assert rc == 0 and out_png.is_file()
    assert "WHEEL_SPEEDS.WHEEL_FL 50" in out and "DOOR_STATUS.LOCK_STATE 0" in out
    assert "2 panel(s)" in out
    # no --signal with a DBC that is not ours: one clear line
    rc, _, err = cli(capsys, "plot", path, "--dbc", DATA / "foreign_body.dbc", "-o", out_png)
    assert rc == 2
    one_error_line(err, "--signal MESSAGE.SIGNAL")


@pytest.mark.parametrize("signal, fragments", [
    ("VCAS_BRAKE_REQUEST.NOPE", ("message VCAS_BRAKE_REQUEST has no signal NOPE", "it has: CRC, COUNTER")),
    ("NO_SUCH_MSG.X", ("no message NO_SUCH_MSG",)),
    ("TARGET_DECEL", ("expected MESSAGE.SIGNAL",)),
])
def test_plot_missing_signal_is_one_line(capsys, clean_log, tmp_path, signal, fragments):
    rc, out, err = cli(capsys, "plot", clean_log, "-o", tmp_path / "p.png", "--signal", signal)
    assert rc == 2 and not (tmp_path / "p.png").exists()
    one_error_line(err, *fragments)


def test_plot_signal_without_frames_warns(capsys, tmp_path, db):
    fac = FrameFactory(db)
    path = tmp_path / "only_req.log"
    write_candump_l(path, [fac.frame("VCAS_BRAKE_REQUEST", T0 + 0.01 * k) for k in range(10)])
    rc, out, err = cli(capsys, "plot", path, "-o", tmp_path / "p.png")
    assert rc == 0 and "warning: BRAKE_ECU_STATUS.ACTUAL_DECEL: no frames" in err


# -- convert ------------------------------------------------------------------------------------
PRECISION_S = {".log": 1e-6, ".asc": 1e-3, ".blf": 1e-6, ".trc": 2e-6, ".csv": 1e-9, ".mf4": 1e-6}


@pytest.mark.parametrize("suffix", [*sorted(set(PRECISION_S) - {".mf4"}), MF4])
def test_convert_round_trip(capsys, tmp_path, clean_log, suffix):
    src = list(open_trace(clean_log))
    jittered = tmp_path / "j.log"  # microsecond timestamps that are not round numbers
    write_candump_l(jittered, [f._replace(timestamp_s=f.timestamp_s + (i * 7919 % 997) * 1e-6)
                               for i, f in enumerate(src)])
    src = list(open_trace(jittered))
    mid = tmp_path / f"m{suffix}"
    back = tmp_path / "back.log"
    rc, out, _ = cli(capsys, "convert", jittered, mid)
    assert rc == 0 and f"wrote {mid}: {len(src)} of {len(src)} frame(s)" in out
    assert cli(capsys, "convert", mid, back)[0] == 0
    got = list(open_trace(back))
    assert len(got) == len(src)
    assert [(f.arbitration_id, f.is_extended_id, f.data) for f in got] == [
        (f.arbitration_id, f.is_extended_id, f.data) for f in src]
    tol = PRECISION_S[suffix]
    assert max(abs(a.timestamp_s - b.timestamp_s) for a, b in zip(got, src)) <= tol + 1e-7
    assert max(abs((a.timestamp_s - got[0].timestamp_s) - (b.timestamp_s - src[0].timestamp_s))
               for a, b in zip(got, src)) <= 2e-6
    if suffix == ".log":
        assert {f.channel for f in got} == {"vcan0"}


def test_convert_chain_through_every_format(capsys, tmp_path):
    path = DATA / "candump_default.log"  # the default text format converts too
    for suffix in (".asc", ".blf", ".csv", ".log"):
        nxt = tmp_path / f"c{suffix}"
        assert cli(capsys, "convert", path, nxt)[0] == 0
        path = nxt
    got = [f for f in open_trace(path)]
    want = list(open_trace(DATA / "candump_default.log"))
    assert [(f.arbitration_id, f.is_remote_frame, f.data) for f in got if not f.is_error_frame] == [
        (f.arbitration_id, f.is_remote_frame, f.data) for f in want if not f.is_error_frame]


def test_convert_reports_what_a_format_cannot_hold(capsys, tmp_path):
    rc, out, err = cli(capsys, "convert", DATA / "candump_L.log", tmp_path / "x.trc")
    assert rc == 0 and "wrote" in out and "9 of 12 frame(s)" in out
    assert "1 frame(s) not written: remote frames" in err
    assert "1 frame(s) not written: error frames" in err and "1 frame(s) not written: CAN FD" in err


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc", MF4])
def test_convert_numbers_channel_names_the_format_cannot_hold(capsys, tmp_path, suffix):
    # a HIL virtual channel ends in hex digits: python-can alone would write 2689115 + 1 into
    # BLF's 16-bit channel field and crash; two names must never merge into one channel
    ff = FrameFactory()
    names = ["vcas-hil-68e5c2689115", "can1", "bench", "vcan0", "can0"]
    src = tmp_path / "channels.log"
    write_candump_l(src, [ff.frame("VCAS_HEARTBEAT", 0.1 * i, channel=names[i % 5])
                          for i in range(20)])
    dst = tmp_path / f"channels{suffix}"
    rc, out, err = cli(capsys, "convert", src, dst)
    assert rc == 0 and "20 of 20 frame(s)" in out
    assert "4 frame(s): channel 'vcas-hil-68e5c2689115' written as channel 1" in err
    assert "channel 'bench' written as channel 3" in err
    assert "'can1'" not in err  # it keeps python-can's own number (2)
    got = list(open_trace(dst))
    by_name: dict = {}
    for i, f in enumerate(got):
        by_name.setdefault(names[i % 5], set()).add(f.channel)
    assert all(len(chs) == 1 for chs in by_name.values())
    assert len(set.union(*by_name.values())) == 5  # five channels stay five


@given(st.lists(st.one_of(st.none(), st.text(max_size=12),
                          st.from_regex(r"[a-z]{0,4}[0-9]{1,12}", fullmatch=True)),
                max_size=80))
def test_channel_numbers_are_stable_distinct_and_fit_the_formats(names):
    numbers = ChannelNumbers()
    got = {}
    for name in names:
        n = numbers(name)
        assert 0 <= n <= ChannelNumbers.MAX
        assert got.setdefault(name, n) == n  # the same name always gets the same number
    assert len(set(got.values())) == len(got)  # different names never share one
    for name, n in got.items():
        if name is not None and name not in numbers.renamed:  # python-can's own number
            digits = re.fullmatch(r".*?(\d+)", name)
            assert n == (int(digits.group(1)) if digits else 0)  # no number: channel 1, as it


def test_channel_numbers_refuse_more_channels_than_a_format_holds():
    numbers = ChannelNumbers()
    for i in range(ChannelNumbers.MAX + 1):
        numbers(f"bus{i}")
    with pytest.raises(TraceError, match="more than 255 channels"):
        numbers("one-too-many")


@pytest.mark.parametrize("suffix", [".log.gz", ".asc.gz", ".trc.gz", ".csv.gz"])
def test_convert_to_gzip_and_inspect_it_directly(capsys, tmp_path, clean_log, suffix):
    packed = tmp_path / f"clean{suffix}"
    rc, out, _ = cli(capsys, "convert", clean_log, packed)
    assert rc == 0 and packed.read_bytes()[:2] == b"\x1f\x8b"
    n = len(list(open_trace(clean_log)))
    assert f"{n} of {n} frame(s)" in out
    docs = []
    for path in (clean_log, packed):
        rc, out, _ = cli(capsys, "inspect", path, "--json", "--strict")
        assert rc == 0
        doc = json.loads(out)
        for m in doc["messages"]:
            del m["channel"]  # TRC numbers channels, CSV has none
            del m["timing"]["largest_gap"]["line"]  # ASC, TRC, CSV have header lines
        docs.append({k: doc[k] for k in ("frames", "messages", "violations", "violation_count")})
    assert docs[0] == docs[1]
    assert docs[0]["frames"] == docs[1]["frames"] and docs[1]["violation_count"] == 0


@pytest.mark.parametrize("dst, fragments", [
    ("out.xyz", ("cannot write suffix '.xyz'",)),
    ("out.blf.gz", ("BLF compresses its own data",)),
    ("out.gz", ("cannot write suffix '.gz'",)),
    ("missing_dir/out.asc", ("does not exist",)),
])
def test_convert_mistakes_are_one_line(capsys, tmp_path, clean_log, dst, fragments):
    rc, _, err = cli(capsys, "convert", clean_log, tmp_path / dst)
    assert rc == 2
    one_error_line(err, *fragments)


def test_convert_refuses_to_overwrite_its_input_and_needs_timestamps(capsys, clean_log, tmp_path):
    rc, _, err = cli(capsys, "convert", clean_log, clean_log)
    assert rc == 2 and clean_log.stat().st_size > 0
    one_error_line(err, "output is the input")
    rc, _, err = cli(capsys, "convert", DATA / "candump_default_no_time.log", tmp_path / "x.asc")
    assert rc == 2 and not (tmp_path / "x.asc").exists()
    one_error_line(err, "no timestamps")


# -- traces written by the HIL bench ------------------------------------------------------------
HIL = importlib.util.find_spec("hil") is not None and importlib.util.find_spec("hil.runner") is not None


def hil_run(tmp_path, *faults):
    out = tmp_path / "hil"
    argv = ["hil", "run", "ccrs", "--out", str(out), "--no-plot", "--json"]
    for f in faults:
        argv += ["--fault", f]
    assert main(argv) == 0
    return json.loads((out / "report.json").read_text()), out / "trace.log"


def inspect_json(capsys, trace):
    capsys.readouterr()
    rc, out, _ = cli(capsys, "inspect", trace, "--json", "--strict")
    doc = json.loads(out)
    jsonschema.validate(doc, INSPECT_SCHEMA)
    return rc, doc


def by_name(doc, name):
    return next(m for m in doc["messages"] if m["name"] == name)


ZERO = {"cycle": 0, "gaps": 0, "e2e_crc": 0, "e2e_repeated": 0, "e2e_wrong_sequence": 0, "dlc": 0,
        "missing_messages": 0, "corrupt_lines": 0, "unknown_ids": 0}


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
def test_hil_clean_run_inspects_clean(capsys, tmp_path):
    report, trace = hil_run(tmp_path)
    rc, doc = inspect_json(capsys, trace)
    assert rc == 0 and doc["violations"] == ZERO
    assert {m["id_hex"]: m["count"] for m in doc["messages"]} == report["frames_recorded"]
    assert doc["frames"] == sum(report["frames_recorded"].values())
    modes = [c["to"] for c in doc["timeline"]["mode_changes"]]
    assert modes[0] == "NONE" and ("PARTIAL" in modes or "FULL" in modes)
    (ev, *_) = doc["timeline"]["brake_requests"]
    assert ev["ecu_active_latency_s"] is not None and ev["decel_latency_s"] is not None


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
def test_hil_gzip_trace_inspects_like_the_plain_one(capsys, tmp_path):
    out = tmp_path / "hil"
    assert main(["hil", "run", "ccrs", "--out", str(out), "--no-plot", "--json",
                 "--trace", "trace.log.gz", "--fault", "corrupt-crc:5%"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["trace"].endswith("trace.log.gz")
    rc, doc = inspect_json(capsys, out / "trace.log.gz")
    assert rc == 1 and doc["violations"] == {**ZERO, "e2e_crc": report["fault_stats"]["corrupt-crc"]}
    assert {m["id_hex"]: m["count"] for m in doc["messages"]} == report["frames_recorded"]


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
@pytest.mark.parametrize("name, fragment", [("trace.mdf", "cannot write suffix '.mdf'"),
                                            ("trace.blf.gz", "BLF compresses its own data"),
                                            pytest.param("trace.mf4", "writing MF4 needs the asammdf",
                                                         marks=pytest.mark.skipif(
                                                             importlib.util.find_spec("asammdf")
                                                             is not None,
                                                             reason="asammdf is installed"))])
def test_hil_trace_name_the_recorder_cannot_write_is_refused_up_front(capsys, tmp_path, name,
                                                                       fragment):
    out = tmp_path / "hil"
    assert main(["hil", "run", "ccrs", "--out", str(out), "--trace", name]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0] and not out.exists()  # nothing ran, nothing made


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
@pytest.mark.parametrize("fault, expected", [
    ("corrupt-crc:5%", lambda n: {"e2e_crc": n}),
    ("stuck-counter", lambda n: {"e2e_repeated": n - 1}),  # the first frozen frame is still in sequence
    ("skip-counter", lambda n: {"e2e_wrong_sequence": n - 1}),
    ("drop-burst:200ms", lambda n: {"gaps": 1}),
])
def test_hil_bus_faults_are_reported_exactly(capsys, tmp_path, fault, expected):
    report, trace = hil_run(tmp_path, fault)
    applied = report["fault_stats"][fault.split(":")[0]]
    assert applied > 0
    rc, doc = inspect_json(capsys, trace)
    assert rc == 1 and doc["violations"] == {**ZERO, **expected(applied)}
    req = by_name(doc, "VCAS_BRAKE_REQUEST")
    assert req["violation_count"] == doc["violation_count"]  # all on the faulted message
    if fault.startswith("drop-burst"):
        assert req["e2e"]["lost_frames"] == applied  # every dropped frame accounted for


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
def test_hil_fault_at_the_trace_start_is_a_gap_from_the_start(capsys, tmp_path):
    # the first 20 request frames never reach the bus: before the fix "violations: none"
    report, trace = hil_run(tmp_path, "drop-burst:200ms@0")
    applied = report["fault_stats"]["drop-burst"]
    assert applied > 0
    rc, doc = inspect_json(capsys, trace)
    assert rc == 1 and doc["violations"] == {**ZERO, "gaps": 1}
    (gap,) = by_name(doc, "VCAS_BRAKE_REQUEST")["gaps"]["examples"]
    assert gap["from_trace_start"] and not gap["to_trace_end"]
    assert gap["start_s"] == doc["start_s"] and gap["missing_frames_est"] == applied
    rc, out, _ = cli(capsys, "inspect", trace)
    assert "VCAS_BRAKE_REQUEST: gap trace start -> 0.200 s" in out


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
def test_hil_ecu_silent_from_the_start_is_a_missing_message(capsys, tmp_path):
    _, trace = hil_run(tmp_path, "ecu-silent:0")
    rc, doc = inspect_json(capsys, trace)
    assert rc == 1 and doc["violations"] == {**ZERO, "missing_messages": 1}
    assert [m["name"] for m in doc["missing_messages"]] == ["BRAKE_ECU_STATUS"]
    assert "BRAKE_ECU_STATUS" in doc["absent_messages"]
    rc, out, _ = cli(capsys, "inspect", trace, "--strict")
    assert rc == 1 and "violations: 1 (missing_messages 1)" in out
    assert re.search(r"^0x101 +BRAKE_ECU_STATUS +0 +10 ms .* MISSING$", out, re.M)
    assert "not in the trace" not in out  # that line is for absences that are no violation


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
def test_hil_random_drops_are_lost_frames_not_wrong_sequences(capsys, tmp_path):
    # single frames lost next to the immediate frames of REQUEST_MODE changes come back with
    # counter + 2 on time: tolerated (max_delta_counter 2), not wrong sequences (3 before the fix)
    report, trace = hil_run(tmp_path, "drop:30%")
    applied = report["fault_stats"]["drop"]
    rc, doc = inspect_json(capsys, trace)
    req = by_name(doc, "VCAS_BRAKE_REQUEST")
    assert doc["violations"]["e2e_wrong_sequence"] == 0 and req["e2e"]["wrong_sequence"] == 0
    # every dropped frame accounted for, but one dropped after the last recorded request frame
    # leaves no gap to see
    assert applied - 1 <= req["e2e"]["lost_frames"] <= applied


@pytest.mark.skipif(not HIL, reason="hil/ not available in this checkout")
def test_hil_ecu_silent_and_second_sender(capsys, tmp_path):
    _, trace = hil_run(tmp_path, "ecu-silent:3.0")
    rc, doc = inspect_json(capsys, trace)
    assert rc == 1 and doc["violations"] == {**ZERO, "gaps": 1}
    gap = by_name(doc, "BRAKE_ECU_STATUS")["gaps"]["examples"][0]
    assert gap["to_trace_end"] and 2.98 <= gap["start_s"] <= 3.0
    _, trace = hil_run(tmp_path / "b", "second-sender")
    rc, doc = inspect_json(capsys, trace)
    e = by_name(doc, "VCAS_BRAKE_REQUEST")["e2e"]
    assert rc == 1 and e["second_sender_suspected"] and e["interleaved"] > 100 and e["crc_errors"] == 0
    assert by_name(doc, "VCAS_BRAKE_REQUEST")["cycle"]["violations"] == ["mean"]


@pytest.mark.parametrize("suffix, fmt", [(".log", "candump-L"), (".asc", "asc"), (".blf", "blf"),
                                         (".trc", "trc"), (".csv", "csv"),
                                         pytest.param(".mf4", "mf4", marks=MF4.marks)])
def test_inspect_json_of_every_format_follows_the_schema(capsys, tmp_path, clean_log, suffix, fmt):
    path = tmp_path / f"clean{suffix}"
    assert cli(capsys, "convert", clean_log, path)[0] == 0
    rc, out, _ = cli(capsys, "inspect", path, "--json")
    assert rc == 0
    doc = json.loads(out)
    jsonschema.validate(doc, INSPECT_SCHEMA)
    assert doc["format"] == fmt


@pytest.mark.skipif(not HIL, reason="hil package not installed")
def test_readme_trace_examples_match_a_fresh_hil_run(capsys, tmp_path, monkeypatch):
    """The README's `vcas trace inspect out/hil/ccrs/trace.log` block and the plot sample counts
    are what the bench produces today (run it again, compare line by line)."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text().splitlines()
    _, trace = hil_run(tmp_path)
    monkeypatch.chdir(tmp_path)  # the README shows the path relative to the working directory
    (tmp_path / "out" / "hil").mkdir(parents=True)
    (tmp_path / "out" / "hil" / "ccrs").symlink_to(trace.parent)
    rel = "out/hil/ccrs/trace.log"
    capsys.readouterr()
    rc, out, _ = cli(capsys, "inspect", rel)
    start = readme.index(f"$ vcas trace inspect {rel}") + 1
    shown, got = readme[start:readme.index("```", start)], out.rstrip("\n").splitlines()
    # the DBC path is shown relative to the working directory: the repository root there
    assert shown[1] == "dbc    dbc/vcas.dbc" and got[1].endswith("/dbc/vcas.dbc")
    assert shown[:1] + shown[2:] == got[:1] + got[2:]
    cli(capsys, "convert", rel, "out/hil/ccrs/trace.blf")
    capsys.readouterr()
    rc, out, _ = cli(capsys, "plot", "out/hil/ccrs/trace.blf", "-o", "out/hil/ccrs/trace.png")
    i = readme.index("$ vcas trace plot out/hil/ccrs/trace.blf -o out/hil/ccrs/trace.png")
    assert rc == 0 and readme[i + 1] == out.strip()


def test_every_trace_subcommand_has_a_plain_text_description(capsys):
    from vcas.cli import build_parser

    parser = build_parser()
    trace = next(a for a in parser._actions if getattr(a, "choices", None) and "trace" in a.choices)
    trace_parser = trace.choices["trace"]
    sub = next(a for a in trace_parser._actions if getattr(a, "choices", None))
    assert set(sub.choices) == {"inspect", "decode", "plot", "convert", "monitor"}
    for name, p in [("trace", trace_parser), *sub.choices.items()]:
        text = p.format_help()
        assert p.description and len(p.description) > 40, name
        for markup in ("``", ":data:", ":func:", ":class:", ":mod:"):
            assert markup not in text, (name, markup)
    convert_help = sub.choices["convert"].format_help()
    assert ".mf4" in convert_help and ".gz" in convert_help
