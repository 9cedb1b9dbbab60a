"""report.png: ECU_STATE unknown while no status comes, fault-start markers, the brake threshold."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hil.report import ECU_STATUS_STALE_CYCLES, _ecu_axis, _fault_starts, ecu_state_series


def test_ecu_state_is_unknown_before_the_first_status_and_after_more_than_the_stale_time():
    status = np.round(np.arange(0.005, 2.5001, 0.01), 6)  # 10 ms cycle, last at 2.495 s
    t = np.array([0.0, 0.004, 0.005, 1.0, 2.495, 2.525, 2.5251, 3.0])
    got = ecu_state_series(t, np.full(len(t), 2), status, 0.03)
    assert got.tolist() == [-1, -1, 2, 2, 2, 2, -1, -1]


def test_ecu_state_comes_back_when_status_frames_return():
    status = np.array([0.0, 0.01, 0.02, 0.5, 0.51])
    t = np.array([0.02, 0.05, 0.0501, 0.2, 0.5, 0.52])
    got = ecu_state_series(t, [1, 1, 1, 1, 3, 3], status, 0.03)
    assert got.tolist() == [1, 1, -1, -1, 3, 3]


def test_no_status_at_all_is_unknown_throughout():
    assert ecu_state_series([0.0, 1.0], [-1, -1], [], 0.03).tolist() == [-1, -1]


def test_fault_starts_mark_timed_faults_and_brake_armed_ones_at_the_first_brake():
    rep = {"faults": ["ecu-silent:2.5", "drop-burst:200ms", "camera-freeze:9"],
           "gateway_first_brake_t_s": 2.61, "faults_not_fired": ["camera-freeze:9"]}
    assert _fault_starts(rep) == [("ecu-silent:2.5", 2.5), ("drop-burst:200ms", 2.61)]
    assert _fault_starts({"faults": ["stuck-counter"], "gateway_first_brake_t_s": None}) == []


@pytest.fixture(scope="module")
def silent_run(tmp_path_factory):
    from hil.faults import parse_faults
    from hil.runner import RunOptions, run
    from hil.scenarios import apply_overrides, get_scenario

    out = tmp_path_factory.mktemp("silent")
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=40"])
    return run(RunOptions(scn, out, faults=parse_faults(["ecu-silent:2.5"]), plot=True))


def test_after_ecu_silent_the_plot_draws_the_ecu_state_unknown_not_the_last_state(silent_run):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    rep = silent_run
    assert rep["plot"] and "policy_brake_confidence" not in rep  # report.json fields unchanged
    t = np.round(np.arange(0.0, rep["sim_time_s"], 0.01), 6)
    fig, ax = plt.subplots()
    try:
        _ecu_axis(ax, t, {"ecu_state": np.full(len(t), 2.0)}, rep)  # sampled: ACTIVE throughout
        known, unknown = ax.lines[0].get_ydata(), ax.lines[1].get_ydata()
        labels = [x.get_text() for x in ax.get_yticklabels()]
    finally:
        plt.close(fig)
    stale = 2.5 + ECU_STATUS_STALE_CYCLES * 0.01
    after = t > stale + 0.01
    before = (t > 0.05) & (t < 2.45)
    assert labels[0] == "unknown" and after.any() and before.any()
    assert all(math.isnan(v) for v in np.asarray(known)[after])
    assert (np.asarray(unknown)[after] == -1).all()
    assert (np.asarray(known)[before] == 2).all() and all(math.isnan(v) for v in
                                                          np.asarray(unknown)[before])


def test_the_plotted_brake_threshold_is_the_policys_own():
    from types import SimpleNamespace

    from hil.report import _brake_confidence
    from vcas.config import AppConfig

    assert _brake_confidence(None) == 0.6  # the default: the paper's 60 %
    app = AppConfig({"policy": {"brake_confidence": 0.7, "full_confidence": 0.9}}, source="t")
    assert _brake_confidence(SimpleNamespace(app_config=app)) == 0.7
