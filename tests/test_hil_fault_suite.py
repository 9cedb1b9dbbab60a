"""`vcas hil sweep faults` (hil.fault_suite): the matrix, the row it makes of a report, and the
suite machinery on a 3-run subset (the full suite is not run here; README has its table)."""
from __future__ import annotations

import csv
import json

import pytest

from hil import fault_suite as fs
from hil.faults import FAULTS, parse_fault
from hil.sweep import plan, run_sweep, select_only
from vcas.errors import UserError


def test_every_fault_kind_is_in_the_matrix_at_the_issue_levels():
    kinds = {parse_fault(c.spec).name for c in fs.FAULT_CASES}
    assert kinds == set(FAULTS)  # a new fault kind must get its line
    specs = {c.spec for c in fs.FAULT_CASES}
    for p in (10, 20, 30, 40, 50, 60):
        assert f"drop:{p}%" in specs
    assert {"drop-burst:200ms", "drop-burst:1s", "delay:50ms", "delay:200ms"} <= specs
    assert len({c.case for c in fs.FAULT_CASES}) == len(fs.FAULT_CASES)
    assert {c.kind for c in fs.FAULT_CASES} <= {"can", "ecu", "camera", "attack"}


def test_plan_is_cases_x_scenarios_x_seeds_and_only_selects_a_case():
    specs = plan("faults")
    plain = [c for c in fs.FAULT_CASES if not c.secoc_axis]
    attacks = [c for c in fs.FAULT_CASES if c.secoc_axis]
    # attacks: SecOC off and on, on the three CCR scenarios and fa-following-2s
    assert len(attacks) == 5 and all(c.extra_scenarios == ("fa-following-2s",) for c in attacks)
    assert len(specs) == len(plain) * 3 * 3 + len(attacks) * 4 * 2 * 3
    assert len({s.run_id for s in specs}) == len(specs)
    assert {s.scenario.name for s in specs} == set(fs.SCENARIOS) | {"fa-following-2s"}
    assert {s.tags["fault_case"] for s in specs if s.scenario.name == "fa-following-2s"} == \
        {c.case for c in attacks}
    s = specs[0]
    assert s.faults == (fs.FAULT_CASES[0].spec,) and s.bench == {"sensor": {"seed": 1}}
    only = select_only("faults", specs, ["ecu-silent"])
    assert len(only) == 9 and all(x.tags["fault_case"] == "ecu-silent" for x in only)
    with pytest.raises(UserError, match="fault cases such as ecu-silent"):
        select_only("faults", specs, ["no-such-case"])


def test_an_attack_row_meets_the_target_only_without_false_brake_or_lost_aeb():
    base = {"state_changes": {}, "faults_not_fired": [], "outcome": "avoided",
            "brake_channels": {"gateway_first_brake_command_t_s": 2.0,
                               "can": {"first_applied_t_s": 2.05}}}
    ok = dict(base, attack={"false_brake": False, "aeb_lost": False},
              secoc={"ecu_rejected": 40})
    row = fs.fault_row(ok, "flood", "attack")
    assert row["detected"] and row["secoc_rejected"] == 40 and row["meets_target"]
    lost = dict(base, outcome="collision", collision=True,
                attack={"false_brake": False, "aeb_lost": True}, secoc={"ecu_rejected": 40})
    assert not fs.fault_row(lost, "flood", "attack")["meets_target"]
    fa = dict(base, outcome="false activation", attack={"false_brake": True, "aeb_lost": False})
    assert not fs.fault_row(fa, "forge-brake:3", "attack")["meets_target"]
    # an attack nobody saw but that changed nothing still meets the car's target
    unseen = dict(base, attack={"false_brake": False, "aeb_lost": False})
    row = fs.fault_row(unseen, "flood", "attack")
    assert not row["detected"] and row["meets_target"]
    summ = {c["fault_case"]: c for c in fs.case_summary(
        [dict(fault_case="flood", fault="flood", fault_kind="attack", secoc=s, **r) for s, r in
         ((False, fs.fault_row(lost, "flood", "attack")), (True, row))])}
    assert summ["flood secoc=False"]["aeb_lost"] == 1 and summ["flood secoc=True"]["aeb_lost"] == 0


def test_a_secoc_axis_case_runs_plain_and_with_secoc(monkeypatch):
    case = fs.FaultCase("forge", "second-sender", "attack", secoc_axis=True)
    monkeypatch.setattr(fs, "FAULT_CASES", (case,))
    specs = plan("faults")
    assert len(specs) == 3 * 3 * 2
    assert {s.bench.get(fs.SECOC_BENCH_KEY) for s in specs} == {False, True}
    assert {s.run_id.split(".")[2] for s in specs} == {"plain", "secoc"}


def _report(**kw):
    rep = {"faults_not_fired": [], "gateway_first_brake_t_s": 3.0, "collision": False,
           "outcome": "avoided", "impact_speed_kmh": 0.0, "first_warning_t_s": 1.3,
           "ecu_e2e": {"VCAS_BRAKE_REQUEST": {"OK": 100, "INITIAL": 1}},
           "brake_channels": {"pwm_brake": "backup", "braked_by": "pwm",
                              "gateway_first_brake_command_t_s": 3.0,
                              "can": {"first_applied_t_s": None, "peak_decel_mps2": 0.0},
                              "pwm": {"first_applied_t_s": 3.1, "first_armed_t_s": 0.61,
                                      "peak_decel_mps2": 10.0}},
           "state_changes": {"REQUEST_MODE": [[0.0, "NONE"], [3.0, "PARTIAL"], [4.0, "NONE"]],
                             "ECU_STATE": [[0.005, "INIT"], [0.055, "STANDBY"]],
                             "REJECT_REASON": [[0.005, "NONE"], [0.055, "REQUALIFYING"]],
                             "FAULT_CODE": [[0.0, "NONE"], [0.7, "ECU_LOST"]],
                             "SYSTEM_STATE": [[0.0, "INIT"], [0.1, "OK"], [0.7, "DEGRADED"]]}}
    rep.update(kw)
    return rep


def test_row_detection_who_and_after_how_long():
    row = fs.fault_row(_report(), "ecu-silent:0.5", "ecu")
    assert row["detected"] and row["injected_t_s"] == 0.5
    assert row["detection_delay_s"] == pytest.approx(0.11)  # the supervisor's decision at 0.61
    assert "FAULT_CODE ECU_LOST" in row["gateway_detected"]
    assert row["ecu_detected"] is None  # REQUALIFYING at start-up is no detection
    assert row["safe_state"] == "DEGRADED @0.700" and row["braked_by"] == "pwm"
    assert row["meets_target"] and row["unrequested_brake"] is None


def test_row_a_change_before_the_injection_is_no_detection_and_collisions_fail():
    rep = _report(collision=True, outcome="collision", impact_speed_kmh=40.0)
    rep["brake_channels"]["pwm"]["first_armed_t_s"] = None
    row = fs.fault_row(rep, "ecu-silent:0.9", "ecu")
    assert not row["detected"] and row["detection_delay_s"] is None
    assert row["safe_state"] == "OK (no reaction)"
    assert not row["meets_target"]


def test_row_counts_a_brake_nobody_asked_for():
    rep = _report()
    rep["brake_channels"]["can"]["first_applied_t_s"] = 2.0  # before the gateway's command
    row = fs.fault_row(rep, "ecu-silent:0.5", "ecu")
    assert row["unrequested_brake"] == "can" and not row["meets_target"]


def test_row_e2e_counts_alone_are_a_detection_without_a_time():
    rep = _report()
    rep["brake_channels"]["pwm"]["first_armed_t_s"] = None
    rep["state_changes"]["FAULT_CODE"] = [[0.0, "NONE"]]
    rep["ecu_e2e"]["VCAS_BRAKE_REQUEST"]["OKSOMELOST"] = 7
    row = fs.fault_row(rep, "drop:10%", "can")
    assert row["detected"] and row["detection_delay_s"] is None
    assert "OKSOMELOST x7" in row["detected_by"]


def test_camera_row_warned_driver_and_false_brake_inside_the_window():
    rep = _report()
    rep["state_changes"]["FAULT_CODE"] = [[0.0, "NONE"], [2.4, "CAMERA_LOST"]]
    row = fs.fault_row(rep, "camera-freeze:2.0", "camera")
    assert row["false_brakes"] == 1 and not row["meets_target"]  # the onset at 3.0 is >= 2.0
    assert "heartbeat FAULT_CODE CAMERA_LOST @2.400" in row["driver_warned"]
    row = fs.fault_row(rep, "detector-dropout:1.0:0.5", "camera")
    assert row["false_brakes"] == 0 and row["meets_target"]  # valid data again at 3.0
    rep["first_warning_t_s"] = None
    assert not fs.fault_row(rep, "detector-dropout:3.5:0.1", "camera")["meets_target"]


def test_faults_mini_sweep_writes_the_table(tmp_path):
    s = run_sweep("faults-mini", tmp_path, jobs=1, progress=False)
    assert s["planned_runs"] == s["finished_runs"] == 3 and s["totals"]["errors"] == 0
    rows = {r["fault_case"]: r for r in s["runs"]}
    ecu = rows["ecu-silent"]
    assert ecu["outcome"] == "avoided" and ecu["braked_by"] == "pwm" and ecu["meets_target"]
    assert "ECU_LOST" in ecu["gateway_detected"] and 0 < ecu["detection_delay_s"] < 0.3
    can = rows["stuck-counter"]
    assert can["detected"] and can["outcome"] == "avoided" and "pwm" in can["braked_by"]
    cam = rows["camera-freeze"]
    assert cam["false_brakes"] == 0 and cam["driver_warned"] and cam["meets_target"]
    with open(tmp_path / "faults.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [r["run"] for r in table] == [r["run"] for r in s["runs"]]
    assert (tmp_path / "faults.md").read_text().startswith("| run | scenario |")
    summ = json.loads((tmp_path / "summary.json").read_text())["fault_table"]["cases"]
    assert {c["fault_case"] for c in summ} == set(rows)
    assert not (tmp_path / "summary.png").exists()
