"""Euro NCAP overlap moves the target laterally, the corridor keeps it in the path at every
overlap (and the next lane out of it), and every run of the Euro NCAP suite is a distinct test."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hil.runner import RunOptions, run
from hil.scenarios import (EGO_WIDTH_M, LANE_WIDTH_M, OVERLAPS_PCT, TARGET_WIDTH_M,
                           apply_overrides, count_distinct, distinct_groups, euro_ncap_matrix,
                           get_scenario, lateral_offset_m, motion_signature)
from hil.sensors import SensorConfig, truth_boxes
from hil.world import EgoState, World, target_state
from vcas.geometry import default_rig
from vcas.risk import EgoCorridor, RiskConfig


@pytest.mark.parametrize("overlap, y", [(100, 0.0), (75, -0.45), (50, -0.9), (-50, 0.9),
                                        (-75, 0.45), (10, -1.62), (-1, 1.782)])
def test_overlap_offsets_the_target_by_one_minus_overlap_times_the_width(overlap, y):
    assert lateral_offset_m(overlap) == pytest.approx(y)
    scn = replace(get_scenario("ccrs"), overlap_pct=overlap)
    assert scn.target_start_y_m == pytest.approx(y)
    assert World(scn).target.y_m == pytest.approx(y) == target_state(scn, 3.0).y_m
    # the two footprints share |overlap| % of the ego's width (equal widths)
    shared = min(EGO_WIDTH_M / 2, y + TARGET_WIDTH_M / 2) - max(-EGO_WIDTH_M / 2,
                                                               y - TARGET_WIDTH_M / 2)
    assert shared == pytest.approx(abs(overlap) / 100 * EGO_WIDTH_M)
    # positive overlap: the target is to the ego's right (-y), as the matrix's ids say
    assert (y < 0) == (0 < overlap < 100) and (y > 0) == (overlap < 0)


def _boxes(y_m: float, range_m: float):
    cfg = SensorConfig()
    rig = default_rig(cfg.tile_width_px, cfg.tile_height_px)
    tgt = target_state(replace(get_scenario("ccrs"), gap_m=range_m, overlap_pct=100.0), 0.0)
    tgt = replace(tgt, y_m=y_m)
    return rig, truth_boxes(rig, EgoState(0.0, 10.0), tgt, cfg)


@pytest.mark.parametrize("range_m", [4.0, 10.0, 20.0, 40.0])
def test_the_corridor_holds_the_target_at_every_overlap_and_not_in_the_next_lane(range_m):
    cfg = RiskConfig()
    seen = {}
    for ov in OVERLAPS_PCT:
        rig, truths = _boxes(lateral_offset_m(ov), range_m)
        assert truths, (ov, range_m)
        corridor = EgoCorridor(rig, cfg)
        frac = corridor.overlap(np.array([t.camera_id for t in truths]),
                                np.array([t.xyxy for t in truths]))
        # full weight in the ttc scorer: as much a threat at -75 % as at 100 %
        assert frac.max() >= cfg.corridor_full_overlap, (ov, range_m, frac)
        seen[ov] = truths[0].xyxy
    # the sensor sees the offset: the boxes move with the overlap, mirrored by its sign
    assert len({round(b[0], 3) for b in seen.values()}) == len(OVERLAPS_PCT)
    for side in (-1.0, 1.0):
        rig, truths = _boxes(side * LANE_WIDTH_M, range_m)
        if truths:
            frac = EgoCorridor(rig, cfg).overlap(np.array([t.camera_id for t in truths]),
                                                 np.array([t.xyxy for t in truths]))
            assert frac.max() < cfg.corridor_min_overlap, (side, range_m, frac)


def test_the_euro_ncap_suite_counts_its_repeats():
    runs = euro_ncap_matrix()
    assert len(runs) == 126
    groups = distinct_groups(runs)
    assert count_distinct(runs) == len(groups) == 81
    # the repeats are exactly the CCRm runs at v, each the CCRs run at v - 20 km/h
    repeats = sorted(tuple(sorted(s.name for s in g)) for g in groups if len(g) > 1)
    assert len(repeats) == 45
    for ccrm, ccrs in repeats:
        fam_m, v_m, ov_m = ccrm.split("-")
        fam_s, v_s, ov_s = ccrs.split("-")
        assert (fam_m, fam_s, ov_m) == ("ccrm", "ccrs", ov_s)
        assert int(v_m[:-3]) - 20 == int(v_s[:-3])


def test_the_signature_sees_through_a_galilean_shift():
    ccrm60 = next(s for s in euro_ncap_matrix() if s.name == "ccrm-60kmh-100pct")
    faster = replace(ccrm60, name="x", ego_speed_kmh=70.0, target_speed_kmh=30.0)
    assert motion_signature(faster) == motion_signature(ccrm60)
    assert count_distinct([ccrm60, faster]) == 1
    ccrs40 = next(s for s in euro_ncap_matrix() if s.name == "ccrs-40kmh-100pct")
    assert count_distinct([ccrm60, ccrs40]) == 1
    # overlap, lane offset and a lane change each make a different test
    for change in ({"overlap_pct": 50.0}, {"overlap_pct": -50.0}, {"lane_offset_m": 0.5},
                   {"lane_change_at_s": 1.0, "lane_change_m": 1.0}):
        assert count_distinct([ccrs40, replace(ccrs40, **change)]) == 2, change


@pytest.mark.slow
def test_ccrs_and_ccrm_with_the_same_relative_motion_end_the_same(tmp_path):
    # why the ECU's arming band is not in the signature: the brake in force is held to
    # standstill, so the CCRs ego braking down through 5 km/h runs as the CCRm ego does
    reps = {}
    for name, v in (("ccrs", 50), ("ccrm", 70)):
        scn = apply_overrides(get_scenario(name), [f"ego_speed_kmh={v}"])
        reps[name] = run(RunOptions(scn, tmp_path / name, plot=False))
    for key in ("first_brake_ttc_s", "first_warning_ttc_s", "collision", "min_gap_m"):
        assert reps["ccrs"][key] == reps["ccrm"][key], key
