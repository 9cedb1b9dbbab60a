"""Closed-loop runs end to end: a CCRs run, its report and its trace (decoded by cantools,
E2E verified from the DBC alone), false-activation cases, render mode, the CLI."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from cantools.autosar import compute_profile2_crc

import hil.runner
from hil.report import ECU_STATE_NAMES, MODE_NAMES, outcome_line
from hil.runner import BenchConfig, BusSpec, RunOptions, run
from hil.scenarios import SCENARIOS, apply_overrides, get_scenario
from hil.trace import read_trace
from vcas.cli import main

REPO = Path(__file__).resolve().parents[1]
DBC = REPO / "dbc" / "vcas.dbc"

REPORT_KEYS = ("scenario", "params", "collision", "impact_speed_kmh", "min_gap_m",
               "first_warning_ttc_s", "first_brake_ttc_s", "false_activation", "euro_ncap_points",
               "ecu_final_state", "e2e_errors", "trace", "plot")


@pytest.fixture(scope="module")
def ccrs(tmp_path_factory):
    out = tmp_path_factory.mktemp("ccrs")
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=40"])
    return run(RunOptions(scn, out)), out


def test_ccrs_avoids_the_collision_and_reports_every_key(ccrs):
    rep, out = ccrs
    for k in REPORT_KEYS:
        assert k in rep, k
    assert rep["collision"] is False and rep["impact_speed_kmh"] == 0.0
    assert rep["euro_ncap_points"] == 1.0 and rep["false_activation"] is None
    assert 0.0 < rep["min_gap_m"] < 40 / 3.6 * 4
    # it warned before it braked, and braked before the last moment an actuator with 30 ms dead
    # time and 120 ms lag can still avoid contact at 40 km/h (TTC 0.70 s, REFERENCE.md)
    assert rep["first_warning_ttc_s"] >= rep["first_brake_ttc_s"] > 0.70
    assert rep["ego_final_speed_kmh"] == 0.0 and rep["ecu_final_state"] == "STANDBY"
    assert rep["e2e_errors"] == 0
    assert json.loads((out / "report.json").read_text()) == rep
    assert Path(rep["plot"]).stat().st_size > 10_000 and Path(rep["trace"]).name == "trace.log"


def test_the_trace_holds_every_frame_that_was_on_the_bus(ccrs):
    rep, _ = ccrs
    assert rep["frames_recorded"] == rep["frames_sent"]
    for node in ("gateway", "ecu", "vehicle"):
        assert sum(rep["frames_sent_by_node"][node].values()) > 0
    lines = Path(rep["trace"]).read_text().splitlines()
    assert len(lines) == sum(rep["frames_sent"].values())


def test_trace_decodes_with_cantools(ccrs):
    rep, _ = ccrs
    text = Path(rep["trace"]).read_text()
    res = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DBC)], input=text,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    out = res.stdout
    for name in ("VCAS_BRAKE_REQUEST", "BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS", "VCAS_HEARTBEAT"):
        assert f"{name}(" in out
    assert "REQUEST_MODE: FULL" in out or "REQUEST_MODE: PARTIAL" in out
    assert "ECU_STATE: ACTIVE" in out
    # one decoded message per frame, none unknown
    assert out.count(" ::\n") == len(text.splitlines())
    assert "Unknown frame id" not in out


def test_every_frame_verifies_against_the_dbc_data_id_list(ccrs, db):
    rep, _ = ccrs
    last: dict[int, int] = {}
    frames = read_trace(rep["trace"])
    times = [m.timestamp for m in frames]
    assert times == sorted(times) and times[0] >= 0.0  # simulated time, from 0
    for m in frames:
        msg = db.get_message_by_frame_id(m.arbitration_id)
        ids = [int(x, 16) for x in msg.dbc.attributes["E2E_DataIDList"].value.split(",")]
        d = bytes(m.data)
        counter = d[1] & 0x0F
        assert compute_profile2_crc(d, ids[counter]) == d[0], (msg.name, m.timestamp)
        if m.arbitration_id in last:
            assert counter == (last[m.arbitration_id] + 1) % 16, (msg.name, m.timestamp)
        last[m.arbitration_id] = counter


def test_vehicle_dynamics_is_published_every_10ms_and_the_ego_follows_actual_decel(ccrs, db):
    rep, _ = ccrs
    dyn = db.get_message_by_name("VEHICLE_DYNAMICS")
    st = db.get_message_by_name("BRAKE_ECU_STATUS")
    t_dyn, speed, decel = [], [], []
    for m in read_trace(rep["trace"]):
        if m.arbitration_id == dyn.frame_id:
            t_dyn.append(m.timestamp)
            speed.append(dyn.decode(bytes(m.data))["EGO_SPEED"])
        elif m.arbitration_id == st.frame_id:
            decel.append((m.timestamp, st.decode(bytes(m.data))["ACTUAL_DECEL"]))
    gaps = {round(b - a, 6) for a, b in zip(t_dyn, t_dyn[1:])}
    assert gaps == {0.01}
    # the loop is closed through CAN: the published speed is the integral of the ACTUAL_DECEL
    # values reported on the bus (held from frame to frame, 1 ms steps), nothing else
    v0 = speed[0] / 3.6
    k, a, v = 0, 0.0, v0
    expected = {}
    for step in range(int(round(t_dyn[-1] / 0.001)) + 1):
        t = step * 0.001
        expected[round(t, 6)] = v
        while k < len(decel) and decel[k][0] <= t + 1e-9:
            a = decel[k][1]
            k += 1
        v = max(0.0, v - a * 0.001)
    for t, kmh in zip(t_dyn, speed):
        assert kmh == pytest.approx(expected[round(t, 6)] * 3.6, abs=0.011), t


@pytest.mark.parametrize("name", ["fa-lead-cut-out", "fa-stationary-next-lane",
                                  "fa-lead-gentle-brake"])
def test_false_activation_cases_send_no_brake_request(tmp_path, db, name):
    rep = run(RunOptions(SCENARIOS[name], tmp_path, plot=False))
    assert rep["false_activation"] is False and rep["collision"] is False
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    modes = {str(req.decode(bytes(m.data))["REQUEST_MODE"]) for m in read_trace(rep["trace"])
             if m.arbitration_id == req.frame_id}
    assert not modes & {"PARTIAL", "FULL"}
    assert rep["max_actual_decel_mps2"] == 0.0 and rep["max_pwm_duty_pct"] == 0.0
    assert rep["sim_time_s"] == pytest.approx(SCENARIOS[name].duration_s, abs=0.002)


def test_render_mode_runs_the_pixels_through_ingest_and_brake_light_analysis(tmp_path):
    # CCRb: the target brakes, its lamps light, the brake-light analysis must see them
    scn = apply_overrides(get_scenario("ccrb"), ["gap_m=40", "target_accel_mps2=-6",
                                                 "duration_s=4"])
    bench = BenchConfig()
    rep = run(RunOptions(scn, tmp_path, sensor="render", plot=False, bench=bench))
    assert rep["sensor"] == "render" and rep["perception_frames"] > 90
    assert rep["sensor_detections"] > 90
    assert rep["brake_request_frames"] > 0


@pytest.mark.parametrize("name", ["trace.asc", "trace.blf", "trace.trc", "trace.log.gz",
                                  pytest.param("trace.mf4", marks=pytest.mark.skipif(
                                      importlib.util.find_spec("asammdf") is None,
                                      reason="asammdf not installed (the mf4 extra)"))])
def test_every_trace_format_whatever_the_virtual_channel_is_called(tmp_path, name):
    # the default virtual channel is "vcas-hil-<12 hex>": when its hex ends in digits python-can
    # would store them as the channel number, which overflows BLF's 16-bit field (a CI failure).
    # The trace names the bus "vcas-hil" whatever the rendezvous channel is called.
    scn = apply_overrides(SCENARIOS["fa-following-2s"], ["duration_s=0.5"])
    rep = run(RunOptions(scn, tmp_path, plot=False, trace_name=name,
                         bus=BusSpec("virtual", "vcas-hil-68e5c2689115")))
    frames = list(can.LogReader(str(tmp_path / name)))
    assert len(frames) == sum(rep["frames_sent"].values()) > 100
    assert len({f.channel for f in frames}) == 1
    if name.startswith("trace.log"):
        assert {f.channel for f in frames} == {"vcas-hil"}


def test_realtime_paces_the_simulated_clock(tmp_path):
    scn = apply_overrides(SCENARIOS["fa-following-2s"], ["duration_s=0.5"])
    t0 = time.perf_counter()
    rep = run(RunOptions(scn, tmp_path, plot=False, realtime=True))
    assert time.perf_counter() - t0 >= 0.5
    assert rep["realtime_factor"] <= 1.05


def test_paper_scorer_runs_the_same_loop(tmp_path):
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=30", "ttc_start_s=3"])
    rep = run(RunOptions(scn, tmp_path, scorer="paper", plot=False))
    assert rep["scorer"] == "paper" and rep["frames_recorded"] == rep["frames_sent"]
    assert rep["e2e_errors"] == 0


# -- CLI ----------------------------------------------------------------------------------------
def test_cli_run_prints_one_paragraph(tmp_path, capsys):
    rc = main(["hil", "run", "ccrs", "--set", "ego_speed_kmh=20", "--set", "ttc_start_s=3",
               "--out", str(tmp_path), "--no-plot"])
    out = capsys.readouterr().out.strip()
    assert rc == 0 and "\n" not in out
    assert out.startswith("ccrs (CCRs, ego 20 km/h")
    for words in ("min gap", "first warning at TTC", "first brake request at TTC",
                  "Euro NCAP points", str(tmp_path / "trace.log")):
        assert words in out
    assert (tmp_path / "report.json").is_file() and not (tmp_path / "report.png").exists()


def test_cli_list_names_every_scenario_and_fault(capsys):
    assert main(["hil", "list"]) == 0
    out = capsys.readouterr().out
    for name in SCENARIOS:
        assert name in out
    for f in ("drop:PCT%", "ecu-silent:AT_S", "detector-dropout:AT_S:DURATION_S"):
        assert f in out
    assert main(["hil", "list", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["ccrs"]["parameters"]["ttc_start_s"] == 4.0


@pytest.mark.parametrize("argv, words", [
    (["hil", "run", "ccrz"], "unknown scenario 'ccrz'"),
    (["hil", "run", "ccrs", "--set", "speed=3"], "unknown parameter 'speed'"),
    (["hil", "run", "ccrs", "--set", "ego_speed_kmh=fast"], "expected a number"),
    (["hil", "run", "ccrs", "--fault", "explode"], "unknown fault 'explode'"),
    (["hil", "run", "ccrs", "--fault", "drop:200%"], "0..100"),
    (["hil", "run", "ccrs", "--bus", "slcan:/dev/x"], "virtual"),
    (["hil", "run", "ccrs", "--param", "risk.ttc_brake=2"], "[risk] unknown key 'ttc_brake'"),
    (["hil", "run", "ccrs", "--bench", "step=0.1"], "unknown key 'step'"),
    (["hil", "sweep", "euro-ncep"], "unknown suite"),
])
def test_cli_user_errors_are_one_line(argv, words, capsys, tmp_path):
    rc = main(argv + ["--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert len(err.splitlines()) == 1 and words in err and err.startswith("vcas hil: error:")


def test_an_aeb_run_is_followed_until_its_outcome_is_decided(tmp_path):
    # duration_s is shorter than the approach: the run goes on until the ego stopped (or hit)
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=30", "ttc_start_s=3",
                                                 "duration_s=1"])
    rep = run(RunOptions(scn, tmp_path / "a", plot=False))
    assert rep["decided"] is True and rep["sim_time_s"] > 2.0
    assert rep["collision"] or rep["ego_final_speed_kmh"] == 0.0
    # ... up to overrun_max_s past duration_s; then the report says it was cut
    rep = run(RunOptions(scn, tmp_path / "b", plot=False, bench=BenchConfig(overrun_max_s=0.2)))
    assert rep["decided"] is False and rep["sim_time_s"] == pytest.approx(1.2, abs=0.0015)
    assert rep["outcome"] == "undecided" and rep["euro_ncap_points"] == 0.0
    assert "UNDECIDED" in outcome_line(rep)


def test_cli_out_that_is_a_file_is_one_line_and_nothing_runs(tmp_path, capsys):
    f = tmp_path / "report.txt"
    f.write_text("keep me\n")
    for out in (f, f / "sub"):
        rc = main(["hil", "run", "ccrs", "--out", str(out), "--no-plot"])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("vcas hil: error: --out")
        assert str(f) in err and "a file" in err
    assert f.read_text() == "keep me\n" and sorted(tmp_path.iterdir()) == [f]


def test_plot_series_run_to_the_end_of_the_recording(tmp_path, monkeypatch):
    # report.png is drawn from the timeline: it must end with what the last frames said (the
    # gateway's final NONE request and the ECU's STANDBY answer), not at the end of the loop
    seen = {}

    def capture(path, timeline, rep):
        seen["d"] = timeline.arrays()

    monkeypatch.setattr(hil.runner, "write_plot", capture)
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=40"])
    rep = run(RunOptions(scn, tmp_path))
    d = seen["d"]
    frames = read_trace(rep["trace"])
    # the last sample: when the recording stopped, after the last frame
    assert frames[-1].timestamp <= d["t_s"][-1] <= frames[-1].timestamp + 0.01
    assert all(b > a for a, b in zip(d["t_s"], d["t_s"][1:]))
    assert ECU_STATE_NAMES[int(d["ecu_state"][-1])] == rep["ecu_final_state"] == "STANDBY"
    assert MODE_NAMES[int(d["req_mode"][-1])] == "NONE" and d["req_decel_mps2"][-1] == 0.0
    assert "ACTIVE" in [ECU_STATE_NAMES[int(v)] for v in d["ecu_state"] if v >= 0]
    assert d["t_s"][-1] > rep["sim_time_s"]  # the shutdown tail is in the plot


def test_outcome_line_without_an_ecu_or_a_ttc(ccrs):
    rep = dict(ccrs[0])
    line = outcome_line({**rep, "ecu_final_state": None})
    assert "ECU never heard" in line and "None" not in line
    # a brake request sent while not closing (e.g. fa-lead-cut-out with the paper scorer)
    line = outcome_line({**rep, "first_brake_ttc_s": None, "first_brake_t_s": 6.517,
                         "first_warning_ttc_s": None, "first_warning_t_s": 5.0})
    assert "first brake request at t=6.52 s (no TTC)" in line
    assert "first warning at t=5.00 s (no TTC)" in line and "none" not in line
    line = outcome_line({**rep, "first_brake_ttc_s": None, "first_brake_t_s": None,
                         "first_warning_ttc_s": None, "first_warning_t_s": None})
    assert "no warning, no brake request" in line
    assert f"first brake request at TTC {rep['first_brake_ttc_s']:.2f} s" in outcome_line(rep)


def test_duration_s_is_nominal_for_aeb_tests_and_a_hard_stop_for_false_activation(tmp_path):
    # what Scenario.duration_s documents: an AEB test decided early ends settle_s after that ...
    rep = run(RunOptions(get_scenario("ccrs"), tmp_path / "a", plot=False))
    assert rep["decided"] and rep["sim_time_s"] < get_scenario("ccrs").duration_s - 1.0
    # ... one still closing at duration_s is followed until decided (not cut at 0.5 s) ...
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=200", "duration_s=0.5"])
    rep = run(RunOptions(scn, tmp_path / "b", plot=False))
    assert rep["decided"] and 0.5 + 1.0 < rep["sim_time_s"] < 0.5 + BenchConfig().overrun_max_s
    assert rep["collision"] or rep["ego_final_speed_kmh"] == 0.0
    # ... and a false-activation case stops exactly there
    scn = apply_overrides(SCENARIOS["fa-following-2s"], ["duration_s=0.5"])
    rep = run(RunOptions(scn, tmp_path / "c", plot=False))
    assert rep["sim_time_s"] == pytest.approx(0.5, abs=0.002)


@pytest.mark.parametrize("command", [["run", "ccrs"], ["sweep", "euro-ncap", "--only", "ccrs-10"]])
def test_a_config_dbc_that_breaks_the_contract_is_one_line_before_anything_runs(
        tmp_path, capsys, command):
    """The HIL gateway uses [can] dbc_path like vcas run (it used the packaged DBC silently)."""
    from dbc import DBC_PATH

    bad = tmp_path / "no_ttc.dbc"
    bad.write_text("".join(ln for ln in DBC_PATH.read_text().splitlines(keepends=True)
                           if not (ln.startswith(" SG_ TTC ") or " 256 TTC " in ln)))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[can]\ndbc_path = "{bad}"\n')
    out = tmp_path / "out"
    assert main(["hil", *command, "--config", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lacks required signal TTC" in err[0]
    assert not out.exists()
