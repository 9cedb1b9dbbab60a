"""vcas.risk at other frame rates: the rise debounce (step 8) and the coasting limit (step 1) are
bounded in time at the scorer's own frame interval, so a 15 fps camera neither brakes later
(the debounce held FULL back by 0.2 s: CCRs 40 km/h collided) nor scores a predicted box for
twice as long (a car passed in the next lane braked) as at 30 fps."""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.runner import BenchConfig, RunOptions, run
from hil.scenarios import apply_overrides, get_scenario
from hil.sensors import SensorConfig
from vcas.risk import (PaperScorer, RiskConfig, TrackInfo, TtcScorer, coast_frames_in_span,
                       debounce_frames_in_span, frame_interval_s)

CFG = RiskConfig()


def info(**kw) -> TrackInfo:
    base = dict(track_id=1, camera_id=1, in_corridor=True, corridor_overlap=1.0, range_m=20.0,
                ttc_s=0.5, rate_per_s=2.0, rate_std_per_s=0.0, closing_speed_mps=0.0,
                closing_accel_mps2=0.0, closing_accel_std_mps2=1.0)
    base.update(kw)
    return TrackInfo(**base)


# -- the frame interval ----------------------------------------------------------------------------
def test_frame_interval_is_the_median_of_increasing_times():
    assert frame_interval_s([]) is None
    assert frame_interval_s([1.0]) is None
    assert frame_interval_s([1.0, 1.0]) is None  # no increasing pair
    assert frame_interval_s([0.0, 0.1]) == pytest.approx(0.1)
    # one dropped frame (0.2 s) among 0.1 s intervals does not move the median
    assert frame_interval_s([0.0, 0.1, 0.2, 0.4, 0.5]) == pytest.approx(0.1)
    # two values: the lower one (index (n - 1) // 2 of the sorted intervals)
    assert frame_interval_s([0.0, 0.05, 0.15]) == pytest.approx(0.05)


@pytest.mark.parametrize("fps, coast, debounce", [
    (60.0, 5, 3), (30.0, 5, 3), (29.0, 4, 3), (25.0, 4, 2), (20.0, 3, 2), (15.0, 2, 2),
    (10.0, 1, 2), (5.0, 0, 2), (1.0, 0, 2),
])
def test_frames_in_span_at_each_frame_rate(fps, coast, debounce):
    """Defaults: coasting at most 1/6 s (5 frames at 30 fps), the debounce window at most
    2/30 s (3 frames at 30 fps) and never fewer than 2 frames."""
    dt = 1.0 / fps
    assert coast_frames_in_span(dt, CFG) == coast
    assert debounce_frames_in_span(dt, CFG) == debounce


def test_frames_in_span_allow_a_tenth_of_an_interval_of_jitter():
    """A 30 fps camera whose median interval is 2 % long keeps its 5 and 3 frames; 11 % long
    (27 fps) it loses one each."""
    assert coast_frames_in_span(1.02 / 30, CFG) == 5
    assert debounce_frames_in_span(1.02 / 30, CFG) == 3
    assert coast_frames_in_span(1.11 / 30, CFG) == 4
    assert debounce_frames_in_span(1.11 / 30, CFG) == 2


def test_frames_in_span_without_an_interval_are_the_frame_counts():
    assert coast_frames_in_span(None, CFG) == CFG.max_coast_frames
    assert debounce_frames_in_span(None, CFG) == CFG.debounce_frames


def test_the_frame_counts_stay_the_upper_bounds():
    """A longer span never adds frames beyond the counts, and the counts 1 and 2 of the
    debounce are kept at any rate (2 is the floor only when more frames were asked for)."""
    long = RiskConfig(max_coast_s=10.0, debounce_max_span_s=10.0)
    assert coast_frames_in_span(1 / 30, long) == long.max_coast_frames
    assert debounce_frames_in_span(1 / 30, long) == long.debounce_frames
    for n in (1, 2):
        c = RiskConfig(debounce_frames=n)
        assert [debounce_frames_in_span(dt, c) for dt in (1 / 60, 1 / 15, 1.0)] == [n] * 3
    assert coast_frames_in_span(1 / 30, RiskConfig(max_coast_frames=0)) == 0


@settings(max_examples=300, deadline=None)
@given(st.floats(1.0, 240.0), st.integers(3, 20), st.integers(0, 20),
       st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_the_windows_never_span_longer_than_their_time(fps, n_deb, n_coast, span_deb, span_coast):
    """Whatever the frame rate: the debounce holds at least 2 and at most debounce_frames
    frames, and spans more than debounce_max_span_s only to keep its 2 frames; a track coasts
    at most max_coast_frames frames and at most max_coast_s (10 % of an interval of jitter)."""
    cfg = RiskConfig(debounce_frames=n_deb, max_coast_frames=n_coast,
                     debounce_max_span_s=span_deb, max_coast_s=span_coast)
    dt = 1.0 / fps
    n = debounce_frames_in_span(dt, cfg)
    assert 2 <= n <= n_deb
    assert n == 2 or (n - 1) * dt <= span_deb + 0.1 * dt + 1e-12
    assert n == n_deb or n == 2 or n * dt > span_deb - 0.1 * dt - 1e-12  # no frame given away
    c = coast_frames_in_span(dt, cfg)
    assert 0 <= c <= n_coast and c * dt <= span_coast + 0.1 * dt + 1e-12
    assert c == n_coast or (c + 1) * dt > span_coast + 0.1 * dt - 1e-12


# -- the scorer at 15 and 30 fps -------------------------------------------------------------------
def _confidences(scorer, frames, fps):
    return [scorer.assess(f, k / fps, k).confidence for k, f in enumerate(frames)]


def test_rise_debounce_holds_two_frame_intervals_at_30_fps_and_one_at_15():
    danger = {1: info(ttc_s=0.5)}
    assert _confidences(TtcScorer(), [danger] * 4, 30.0) == [0.0, 0.0, 1.0, 1.0]
    assert _confidences(TtcScorer(), [danger] * 4, 15.0) == [0.0, 1.0, 1.0, 1.0]


@pytest.mark.parametrize("fps", [10.0, 15.0, 30.0, 60.0])
def test_a_single_dangerous_frame_never_shows_at_any_frame_rate(fps):
    danger = {1: info(ttc_s=0.5)}
    got = _confidences(TtcScorer(), [{}, {}, danger, {}, {}, danger, {}], fps)
    assert got == [0.0] * 7


def test_coasting_is_bounded_in_time_at_15_fps():
    """A track unmatched for 3 frames: 0.1 s at 30 fps (scored), 0.2 s at 15 fps (not)."""
    cfg = RiskConfig(debounce_frames=1)
    for fps, tsu, scored in ((30.0, 5, True), (30.0, 6, False), (15.0, 2, True),
                             (15.0, 3, False)):
        s = TtcScorer(cfg)
        for k in range(3):  # the scorer learns the frame interval from its calls
            s.assess({}, k / fps, k)
        a = s.assess({1: info(ttc_s=0.5, time_since_update=tsu)}, 3 / fps, 3)
        assert (a.confidence == 1.0) is scored, (fps, tsu)


def test_the_paper_scorer_coasts_by_the_same_rule():
    s = PaperScorer()
    for k in range(3):
        s.assess({}, k / 15, k)
    hot = 2 * CFG.paper_accel_full_kmh
    assert s.assess({1: info(rel_accel=hot, time_since_update=2)}, 3 / 15, 3).confidence == 1.0
    assert s.assess({1: info(rel_accel=hot, time_since_update=3)}, 4 / 15, 4).confidence == 0.0


def test_time_going_back_starts_a_new_interval_and_reset_forgets_it():
    s = TtcScorer(RiskConfig(debounce_frames=1))
    for k in range(3):
        s.assess({}, 10.0 + k / 15, k)
    assert s.frame_dt_s == pytest.approx(1 / 15)
    s.assess({}, 10.0 + 2 / 15, 3)  # the same time again: ignored
    assert s.frame_dt_s == pytest.approx(1 / 15)
    s.assess({}, 0.0, 4)  # a new recording from 0
    assert s.frame_dt_s is None
    s.assess({}, 1 / 30, 5)
    assert s.frame_dt_s == pytest.approx(1 / 30)
    s.reset()
    assert s.frame_dt_s is None
    s.assess({}, 2 / 30, 6)
    assert s.frame_dt_s is None


def test_config_refuses_negative_spans():
    for k in ("max_coast_s", "debounce_max_span_s"):
        with pytest.raises(ValueError, match=f"^{k} must be >= 0"):
            RiskConfig(**{k: -1e-9})
        with pytest.raises(ValueError, match=f"^{k} must be a finite number"):
            RiskConfig(**{k: math.inf})
    assert RiskConfig(max_coast_s=0.0, debounce_max_span_s=0.0).max_coast_s == 0.0


# -- closed loop at 15 fps (the camera sweep's rate) -----------------------------------------------
BENCH_15 = BenchConfig(sensor=SensorConfig(fps_hz=15.0, tile_width_px=1280, tile_height_px=720))


@pytest.mark.timeout(120)
def test_ccrs_40_at_15_fps_is_avoided(tmp_path):
    """Was a collision at 5.3 km/h: PARTIAL at TTC 0.82 s, FULL three frames later."""
    scn = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=40"])
    rep = run(RunOptions(scn, tmp_path, bench=BENCH_15, plot=False))
    assert rep["outcome"] == "avoided" and rep["min_gap_m"] > 0.3
    assert rep["max_request_mode"] == "FULL"


@pytest.mark.timeout(120)
def test_a_car_passed_in_the_next_lane_at_15_fps_is_no_brake(tmp_path):
    """Was a false activation once the debounce held 2 frames: the passed car's track coasted
    5 frames (1/3 s at 15 fps) after it left the image and its predicted box was scored."""
    rep = run(RunOptions(get_scenario("fa-stationary-next-lane"), tmp_path, bench=BENCH_15,
                         plot=False))
    assert rep["false_activation"] is False and rep["brake_requested"] is False
