"""hil.report's physical limit (the latest brake request that still avoids contact with the
bench's actuator), restated against ../shared/REFERENCE.md, and the warning/brake report fields."""
from __future__ import annotations

from dataclasses import replace

import pytest

from hil.report import physical_limit
from hil.scenarios import SCENARIOS, get_scenario

CCRS, CCRM, CCRB = get_scenario("ccrs"), get_scenario("ccrm"), get_scenario("ccrb")


@pytest.mark.parametrize("kmh,ttc_s", [(10, 0.26), (20, 0.41), (30, 0.56), (40, 0.70), (50, 0.84)])
def test_ccrs_limit_is_the_reference_ttc(kmh, ttc_s):
    t, ttc = physical_limit(replace(CCRS, ego_speed_kmh=float(kmh)))
    assert ttc == pytest.approx(ttc_s, abs=0.01)


@pytest.mark.parametrize("kmh,ttc_s", [(30, 0.26), (50, 0.56), (80, 0.98)])
def test_ccrm_limit_is_the_reference_ttc(kmh, ttc_s):
    assert physical_limit(replace(CCRM, ego_speed_kmh=float(kmh)))[1] == pytest.approx(ttc_s, abs=0.01)


@pytest.mark.parametrize("gap_m,decel,after_s", [(12, 6, 1.18), (12, 2, 2.96), (40, 6, 3.20),
                                                 (40, 2, 5.5)])
def test_ccrb_limit_follows_the_target_braking_by_the_reference_time(gap_m, decel, after_s):
    scn = replace(CCRB, gap_m=float(gap_m), target_accel_mps2=-float(decel))
    t, _ = physical_limit(scn)
    assert t - scn.target_accel_at_s == pytest.approx(after_s, abs=0.02)


def test_limit_moves_with_the_actuator_and_is_none_without_a_threat():
    base = physical_limit(CCRS)[0]
    assert physical_limit(CCRS, tau_s=0.3)[0] < base < physical_limit(CCRS, dead_s=0.0, tau_s=0.01)[0]
    assert physical_limit(SCENARIOS["fa-following-2s"]) is None  # never a contact
    assert physical_limit(SCENARIOS["fa-stationary-next-lane"]) is None  # not in the path
