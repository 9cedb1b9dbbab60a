"""Detection quality against ground truth (hil.detection_quality): hand-made boxes with known
IoU, the range bins, duplicates, precision, first detection, pooling and the sweep's table."""
from __future__ import annotations

import numpy as np
import pytest

from hil.detection_quality import (IOU_MATCH, DetectionQuality, beside_table, bin_name, iou,
                                   pool)
from hil.sensors import Truth
from vcas.types import Detections

W = 640  # tile width: camera i's boxes sit at x + i * W in the stitched frame


def dets(rows, roles=None):
    """rows: (camera, x1, y1, x2, y2) in tile pixels."""
    if not rows:
        return Detections.empty(0.0, 0)
    xyxy = np.array([(x1 + c * W, y1, x2 + c * W, y2) for c, x1, y1, x2, y2 in rows], float)
    n = len(rows)
    return Detections(xyxy, np.full(n, 0.8), np.zeros(n, np.int64),
                      np.array(["car"] * n, dtype=object),
                      np.array([r[0] for r in rows], np.int64), 0.0, 0,
                      None if roles is None else np.array(roles, dtype=object))


def truth(x1, y1, x2, y2, cam=1, rng=15.0):
    return Truth(cam, (x1, y1, x2, y2), rng, False)


@pytest.mark.parametrize("a,b,want", [
    ((0, 0, 10, 10), (0, 0, 10, 10), 1.0),
    ((0, 0, 10, 10), (0, 0, 10, 5), 0.5),  # half the box: 50 / 100
    ((0, 0, 10, 10), (5, 0, 15, 10), 50 / 150),
    ((0, 0, 10, 10), (10, 0, 20, 10), 0.0),  # touching edges
    ((0, 0, 10, 10), (2, 2, 8, 8), 0.36),
])
def test_iou_of_hand_made_boxes(a, b, want):
    assert iou(a, b) == pytest.approx(want)
    assert iou(b, a) == pytest.approx(want)


def test_a_match_needs_iou_at_least_one_half_in_the_same_tile():
    q = DetectionQuality(W)
    t = truth(100, 100, 200, 200)
    q.add([t], dets([(1, 100, 100, 200, 150)]), 15.0)  # IoU exactly 0.5: a match
    q.add([t], dets([(1, 100, 100, 200, 149)]), 15.0)  # IoU 0.49: not
    q.add([t], dets([(0, 100, 100, 200, 200)]), 15.0)  # same pixels, other tile: not
    b = q.report()["bins"]["10-20m"]
    assert IOU_MATCH == 0.5
    assert (b["truths"], b["matched"], b["detections"], b["correct"]) == (3, 1, 3, 1)
    assert b["recall"] == pytest.approx(1 / 3, abs=1e-4)
    assert b["precision"] == pytest.approx(1 / 3, abs=1e-4)
    assert b["mean_iou"] == pytest.approx(0.5)


def test_mean_iou_is_over_matched_truths_with_the_best_box():
    q = DetectionQuality(W)
    t = truth(0, 0, 100, 100)
    # two boxes on the target (car and truck of the same object): best IoU counts, the second
    # box is correct but a duplicate
    q.add([t], dets([(1, 0, 0, 100, 80), (1, 0, 0, 100, 100)]), 25.0)
    q.add([t], dets([(1, 0, 0, 100, 60)]), 25.0)
    b = q.report()["bins"]["20-40m"]
    assert b["matched"] == 2 and b["duplicates"] == 1 and b["correct"] == 3
    assert b["mean_iou"] == pytest.approx((1.0 + 0.6) / 2)
    assert b["precision"] == 1.0


def test_false_positives_lower_precision_and_only_vehicles_count():
    q = DetectionQuality(W)
    t = truth(0, 0, 100, 100)
    q.add([t], dets([(1, 0, 0, 100, 100), (1, 300, 0, 400, 100), (1, 0, 0, 100, 100)],
                    roles=["vehicle", "vehicle", "pedestrian"]), 5.0)
    b = q.report()["bins"]["0-10m"]
    assert b["detections"] == 2 and b["correct"] == 1 and b["precision"] == 0.5
    assert b["recall"] == 1.0


def test_range_bins_and_first_detection():
    q = DetectionQuality(W)
    for rng, hit in [(95.0, False), (70.0, False), (45.0, True), (39.9, True), (10.0, True),
                     (9.99, False)]:
        t = truth(0, 0, 50, 50, rng=rng)
        q.add([t], dets([(1, 0, 0, 50, 50)] if hit else []), rng, t_s=100 - rng)
    r = q.report()
    assert r["first_detected_range_m"] == 45.0 and r["first_detected_t_s"] == 55.0
    bins = r["bins"]
    assert list(bins) == ["0-10m", "10-20m", "20-40m", "40-80m", "beyond"]
    assert bins["beyond"]["truths"] == 1 and bins["beyond"]["recall"] == 0.0
    assert bins["40-80m"]["truths"] == 2 and bins["40-80m"]["recall"] == 0.5
    assert bins["20-40m"]["recall"] == 1.0 and bins["10-20m"]["recall"] == 1.0
    assert bins["0-10m"]["recall"] == 0.0 and bins["0-10m"]["precision"] is None
    assert bin_name(10.0, 20.0) == "10-20m"


def test_no_truth_and_no_detection_give_none_not_zero():
    q = DetectionQuality(W)
    q.add([], dets([]), 50.0)
    b = q.report()["bins"]["40-80m"]
    assert b["recall"] is None and b["precision"] is None and b["mean_iou"] is None
    assert q.report()["first_detected_range_m"] is None


def test_pool_sums_counts_and_recomputes_rates():
    a, b = DetectionQuality(W), DetectionQuality(W)
    t = truth(0, 0, 100, 100)
    a.add([t], dets([(1, 0, 0, 100, 100)]), 15.0)
    b.add([t], dets([]), 15.0)
    b.add([t], dets([(1, 0, 0, 100, 50)]), 15.0)
    p = pool([a.report(), None, b.report()])
    bb = p["bins"]["10-20m"]
    assert p["runs"] == 2 and p["frames"] == 3
    assert (bb["truths"], bb["matched"]) == (3, 2) and bb["recall"] == pytest.approx(2 / 3,
                                                                                    abs=1e-4)
    assert bb["mean_iou"] == pytest.approx(0.75)
    assert p["first_detected_range_m_min"] == 15.0 and p["runs_never_detected"] == 0
    assert pool([None, None]) is None


def test_the_sweep_table_puts_both_sensors_of_a_run_side_by_side():
    obj = [{"run": "ccrs-10", "outcome": "avoided", "impact_speed_kmh": 0.0,
            "first_brake_ttc_s": 1.2, "false_activation": None},
           {"run": "fa-x", "outcome": "no brake request", "impact_speed_kmh": 0.0,
            "first_brake_ttc_s": None, "false_activation": False, "false_warning": False}]
    cam = [{"run": "ccrs-10", "family": "CCRs", "outcome": "collision", "impact_speed_kmh": 7.5,
            "first_brake_ttc_s": 0.4, "false_activation": None, "first_detected_range_m": 12.0},
           {"run": "fa-x", "family": "false-activation", "outcome": "no brake request",
            "impact_speed_kmh": 0.0, "first_brake_ttc_s": None, "false_activation": False,
            "false_warning": True, "first_detected_range_m": 40.0}]
    rows, md = beside_table(obj, cam)
    assert rows[0]["outcome_objects"] == "avoided" and rows[0]["outcome_camera"] == "collision"
    lines = md.splitlines()
    assert lines[0].count("|") == len(lines[1].split("|")) - 1 == 13
    assert lines[2] == ("| ccrs-10 | avoided | 0.0 | 1.20 | - | - | collision | 7.5 | 0.40 | - | "
                        "- | 12.0 |")
    # a false-activation case: no brake either way, but the camera's detector warned
    assert lines[3] == ("| fa-x | no brake request | 0.0 | - | no | no | no brake request | 0.0 | "
                        "- | no | yes | 40.0 |")
    assert rows[1]["false_warning_camera"] is True and rows[1]["false_warning_objects"] is False


def test_a_render_run_reports_the_oracle_s_detection_quality_and_objects_none(tmp_path):
    """Every sensor where a detector reads pixels carries it in report.json; the objects sensor
    (no pixels, no detector) does not."""
    from hil.runner import RunOptions, run
    from hil.scenarios import apply_overrides, get_scenario

    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=20", "ttc_start_s=2.5"])
    rep = run(RunOptions(scn, tmp_path / "r", sensor="render", plot=False))
    dq = rep["detection_quality"]
    assert dq["frames"] == rep["perception_frames"]
    b = dq["bins"]["10-20m"]
    # the oracle: the objects sensor's boxes (0.5 px + 0.5 % noise, 2 % dropouts) on the truth
    assert b["truths"] > 10 and b["recall"] >= 0.9 and b["precision"] == 1.0
    assert b["mean_iou"] > 0.9
    assert dq["first_detected_range_m"] == pytest.approx(scn.start_gap_m, abs=0.5)
    rep = run(RunOptions(scn, tmp_path / "o", sensor="objects", plot=False))
    assert "detection_quality" not in rep
