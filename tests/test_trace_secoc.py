"""``vcas trace inspect --key FILE``: every SecOC MAC and freshness value of a trace verified, each
failure listed with id, time and why. The trace is recorded by the HIL bench with
``--bench secoc=true``; the tampered copies are what an attacker (or a broken node) would leave:
a payload changed with a valid CRC, an authenticator missing, a genuine pair sent again."""
from __future__ import annotations

import json
import re
import shutil

import jsonschema
import pytest

from dbc import load_database
from dbc.e2e import protect
from hil.faults import parse_faults
from hil.runner import BenchConfig, RunOptions, run
from hil.scenarios import apply_overrides, get_scenario
from vcas.cli import main
from vcas.tracetool import inspect_trace
from vcas.tracetool.schema import INSPECT_SCHEMA

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
LINE = re.compile(r"^\((?P<ts>[0-9.]+)\) (?P<ch>\S+) (?P<id>[0-9A-F]{3})#(?P<data>[0-9A-F]*)(?P<rest>.*)$")


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("trace-secoc") / "run"
    run(RunOptions(apply_overrides(get_scenario("fa-following-2s"), ["duration_s=1"]), out,
                   plot=False, faults=parse_faults([]), bench=BenchConfig(secoc=True)))
    return out / "trace.log", out / "secoc" / "TEST_ONLY_bench.key"


def _lines(trace):
    return trace.read_text().splitlines()


def _write(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def _check(report):
    jsonschema.validate(json.loads(json.dumps(report.to_dict())), INSPECT_SCHEMA)
    return report.secoc


def test_genuine_bench_trace_verifies_without_a_failure(bench_run):
    trace, key = bench_run
    sec = _check(inspect_trace(trace, key_file=key))
    assert sec["failures"] == 0 and sec["listed"] == [] and sec["unverified"] == 0
    assert sec["messages"] == ["BRAKE_ECU_STATUS", "VCAS_BRAKE_REQUEST", "VEHICLE_DYNAMICS"]
    n_req = sum(1 for x in _lines(trace) if " 100#" in x)
    n_data = sum(1 for x in _lines(trace) if re.search(r" (100|101|120)#", x))
    assert n_req > 90 and sec["authenticated"] == n_data  # every data frame, no more
    assert sec["synced"] >= 3  # one sync per message at the start


def test_report_without_key_has_no_secoc_section(bench_run):
    trace, _ = bench_run
    rep = inspect_trace(trace)
    assert rep.secoc is None and "secoc" not in rep.to_dict()
    assert "secoc" not in rep.to_dict()["violations"]
    jsonschema.validate(json.loads(json.dumps(rep.to_dict())), INSPECT_SCHEMA)


def test_tampered_copy_lists_each_failure_with_id_time_and_why(bench_run, tmp_path):
    trace, key = bench_run
    lines = _lines(trace)
    req_idx = [i for i, x in enumerate(lines) if " 100#" in x]
    # 1: a request's payload changed to FULL with its CRC recomputed: E2E cannot see it
    i = req_idx[30]
    m = LINE.match(lines[i])
    data = bytearray.fromhex(m["data"])
    sig = REQ.decode(bytes(data), decode_choices=False)
    sig.update(REQUEST_MODE=4, TARGET_DECEL=9.8)
    new = protect(REQ, REQ.encode(sig, strict=False), int(sig["COUNTER"]))
    lines[i] = f"({m['ts']}) {m['ch']} 100#{new.hex().upper()}{m['rest']}"
    forged_t = float(m["ts"])
    # 2: a request's authenticator deleted
    j = req_idx[50]
    assert " 102#" in lines[j + 1]
    missing_t = float(LINE.match(lines[j])["ts"])
    del lines[j + 1]
    # 3: an early genuine pair sent again later (same bytes, later time stamp)
    k = req_idx[10]
    late = LINE.match(lines[-1])["ts"]
    for x in lines[k:k + 2]:
        mm = LINE.match(x)
        lines.append(f"({late}) {mm['ch']} {mm['id']}#{mm['data']}{mm['rest']}")
    bad = _write(tmp_path / "tampered.log", lines)
    sec = _check(inspect_trace(bad, key_file=key))
    kinds = {(f["kind"], f["id_hex"]): f for f in sec["listed"]}
    assert sec["failures"] == 3, sec["listed"]
    assert kinds[("forged", "0x102")]["t_s"] == pytest.approx(forged_t)
    assert kinds[("forged", "0x102")]["why"] == "bad MAC"
    assert kinds[("unpaired", "0x100")]["t_s"] == pytest.approx(missing_t)
    assert "missing authenticator" in kinds[("unpaired", "0x100")]["why"]
    assert kinds[("replayed", "0x102")]["t_s"] == pytest.approx(float(late))
    assert sec["by_kind"]["forged"] == sec["by_kind"]["replayed"] == 1


def test_cli_text_and_json_and_strict(bench_run, tmp_path, capsys):
    trace, key = bench_run
    lines = _lines(trace)
    j = [i for i, x in enumerate(lines) if " 120#" in x][20]
    del lines[j + 1]  # a VEHICLE_DYNAMICS authenticator lost
    bad = _write(tmp_path / "t.log", lines)
    assert main(["trace", "inspect", str(trace), "--key", str(key), "--strict"]) == 0
    assert main(["trace", "inspect", str(bad), "--key", str(key), "--strict"]) == 1
    out = capsys.readouterr().out
    assert re.search(r"SecOC \(key id 1\): \d+ frames .* 1 failures", out)
    assert re.search(r"0x120 VEHICLE_DYNAMICS at [0-9.]+ s: secoc unpaired: missing authenticator",
                     out)
    assert main(["trace", "inspect", str(bad), "--key", str(key), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["violations"]["secoc"] == 1 and doc["secoc"]["listed"][0]["name"] == "VEHICLE_DYNAMICS"


def test_another_key_makes_every_frame_a_failure(bench_run, tmp_path):
    trace, _ = bench_run
    assert main(["keys", "new", "--out-dir", str(tmp_path / "k")]) == 0
    sec = _check(inspect_trace(trace, key_file=tmp_path / "k" / "ecu.key"))
    assert sec["authenticated"] == 0 and sec["synced"] == 0
    assert sec["failures"] > 0 and sec["by_kind"]["forged"] + sec["by_kind"]["wrong_key"] > 0


def test_trace_without_secoc_has_every_frame_missing_its_authenticator(tmp_path, bench_run):
    _, key = bench_run
    out = tmp_path / "plain"
    run(RunOptions(apply_overrides(get_scenario("fa-following-2s"), ["duration_s=0.5"]), out,
                   plot=False, faults=parse_faults([])))
    sec = _check(inspect_trace(out / "trace.log", key_file=key))
    n_data = sum(1 for x in _lines(out / "trace.log") if re.search(r" (100|101|120)#", x))
    assert sec["by_kind"]["unpaired"] == sec["failures"] == n_data
    assert sec["authenticated"] == 0


@pytest.mark.parametrize("make, needle", [
    (lambda d, k: str(d / "nope.key"), "SecOC key file not found"),
    (lambda d, k: _open_copy(d, k), "accessible by group or others"),
    (lambda d, k: _junk(d), "not a V-CAS key file"),
])
def test_bad_key_file_is_one_line(make, needle, bench_run, tmp_path, capsys):
    trace, key = bench_run
    assert main(["trace", "inspect", str(trace), "--key", make(tmp_path, key)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vcas trace: error: --key") and needle in err[0], err
    assert captured.out == ""  # refused before the trace is read


def _open_copy(d, key):
    p = d / "open.key"
    shutil.copy(key, p)
    p.chmod(0o644)
    return str(p)


def _junk(d):
    p = d / "junk.key"
    p.write_text("hello")
    p.chmod(0o600)
    return str(p)
