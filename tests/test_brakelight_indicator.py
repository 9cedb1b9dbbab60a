"""Turn indicators told apart from brake lights (issue 15, item 3): amber, blinking at 1-2 Hz,
one side; by day and by night, on the render sensor's pixels."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.render import RenderConfig, SceneRenderer
from hil.scenarios import get_scenario
from hil.sensors import SensorConfig, truth_boxes
from hil.world import INDICATOR_HZ, INDICATOR_LEAD_S, EgoState, TargetScript, TargetState
from vcas.brakelight import (BrakeLightAnalyzer, BrakeLightConfig, BrakeLightState,
                             analyze_rear, blinking)
from vcas.geometry import default_rig
from vcas.risk import TrackInfo

CFG = BrakeLightConfig()
RIG = default_rig()
EXACT = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0)
EGO = EgoState(0.0, 10.0)


def square_wave(hz: float, duty: float, fps: float, t_end: float, t0: float = 0.0):
    """(t, lit) samples of a lamp blinking at ``hz`` from ``t0``, sampled at ``fps``."""
    n = int(round(t_end * fps))
    return [(k / fps, k / fps >= t0 and ((k / fps - t0) * hz) % 1.0 < duty) for k in range(n + 1)]


# -- blinking(): the temporal rule ----------------------------------------------------------------
@pytest.mark.parametrize("hz", [1.0, 1.5, 2.0])
@pytest.mark.parametrize("fps", [15.0, 30.0])
def test_a_lamp_blinking_at_1_to_2_hz_is_an_indicator(hz, fps):
    s = square_wave(hz, 0.5, fps, 3.0)
    assert blinking(s, 3.0, CFG)


@pytest.mark.parametrize("hz", [0.3, 5.0, 10.0])
def test_too_slow_or_too_fast_is_not(hz):
    assert not blinking(square_wave(hz, 0.5, 30.0, 4.0), 4.0, CFG)


def test_a_steady_lamp_is_not_an_indicator():
    on = [(k / 30, True) for k in range(90)]
    off = [(k / 30, False) for k in range(90)]
    assert not blinking(on, 3.0, CFG) and not blinking(off, 3.0, CFG) and not blinking([], 0.0)


def test_one_flash_is_not_enough_two_are():
    s = square_wave(1.5, 0.5, 30.0, 3.0, t0=1.0)
    # the first flash starts at 1.0 s, the second at 1.667 s
    assert not blinking([p for p in s if p[0] <= 1.6], 1.6, CFG)
    assert blinking([p for p in s if p[0] <= 1.7], 1.7, CFG)


def test_a_lamp_that_stopped_blinking_is_no_indicator_after_one_long_phase():
    # blinking until 1.9 s (in a pause from 1.667 s), then dark
    s = square_wave(1.5, 0.5, 30.0, 1.9) + [(1.9 + k / 30, False) for k in range(1, 60)]
    last_on = max(t for t, lit in s if lit)
    assert blinking([p for p in s if p[0] <= last_on + 0.5], last_on + 0.5, CFG)
    assert not blinking(s, last_on + CFG.indicator_max_phase_s + 0.1, CFG)


def test_a_brake_lamp_lit_once_is_not_an_indicator():
    s = [(k / 30, 1.0 <= k / 30 <= 1.3) for k in range(90)]  # one 0.3 s flash (a tap)
    assert not blinking(s, 3.0, CFG) and not blinking([p for p in s if p[0] <= 1.4], 1.4, CFG)


@settings(max_examples=200, deadline=None)
@given(hz=st.floats(1.0, 2.1), duty=st.floats(0.4, 0.6),
       fps=st.sampled_from([15.0, 25.0, 30.0, 60.0]), phase=st.floats(0.0, 1.0))
def test_every_legal_indicator_is_found_and_held(hz, duty, fps, phase):
    # UN R48: 90 +- 30 flashes a minute, i.e. 1.0 .. 2.0 Hz; found once two flashes were seen
    # (by 2 periods after the first), and held at every instant after that
    t0 = phase / hz
    s = square_wave(hz, duty, fps, 5.0, t0=t0)
    for now in np.arange(t0 + 2.0 / hz + 0.1, 5.0, 0.1):
        assert blinking([p for p in s if p[0] <= now], now, CFG)


@settings(max_examples=200, deadline=None)
@given(hz=st.one_of(st.floats(0.05, 0.55), st.floats(4.5, 14.0)),
       fps=st.sampled_from([30.0, 60.0]))
def test_no_flicker_and_no_slow_pulsing_is_an_indicator(hz, fps):
    assert not blinking(square_wave(hz, 0.5, fps, 4.0), 4.0, CFG)


# -- the world and the render ---------------------------------------------------------------------
def test_the_lead_indicates_before_and_during_its_lane_change():
    scn = get_scenario("fa-lead-cut-out")  # lane change left from t = 0.5 s, 2.5 s long
    script = TargetScript(scn)
    ts = np.arange(0.0, 5.0, 0.01)
    ind = [script.at(t).indicator for t in ts]
    assert set(ind) == {"", "left"}
    lit = [t for t, i in zip(ts, ind) if i]
    # from INDICATOR_LEAD_S before the change (t = -0.5 s): the first flash that lies in the
    # run starts a period after that, the last one ends with the change
    assert min(lit) == pytest.approx(1 / INDICATOR_HZ - (INDICATOR_LEAD_S - 0.5), abs=0.011)
    assert max(lit) <= 0.5 + 2.5 + 1e-9
    # half of each period lit
    cyc = [(t + INDICATOR_LEAD_S - 0.5) * INDICATOR_HZ % 1.0 for t in lit]
    assert max(cyc) < 0.5 + 1e-6
    assert all(script.at(t).indicator == "" for t in np.arange(3.1, 6.0, 0.1))
    assert TargetScript(get_scenario("ccrs")).at(1.0).indicator == ""


@pytest.mark.parametrize("night", [False, True])
@pytest.mark.parametrize("x", [8.0, 20.0, 35.0])
def test_an_amber_indicator_is_seen_on_its_side_and_does_not_read_as_a_brake_light(night, x):
    rnd = SceneRenderer(RIG, RenderConfig(night=night, glare=False))
    out = {}
    for ind in ("", "left", "right"):
        tgt = TargetState(0.0, x, 0.0, 0.0, 0.0, False, ind)
        (tr,) = [t for t in truth_boxes(RIG, EGO, tgt, EXACT) if t.camera_id == 1]
        x1, y1, x2, y2 = (int(round(v)) for v in tr.xyxy)
        out[ind] = analyze_rear(rnd.render(EGO, tgt)[1][y1:y2, x1:x2], night=night)
    f = CFG.indicator_min_frac
    assert out[""].amber_left_frac < f and out[""].amber_right_frac < f
    assert out["left"].amber_left_frac >= f and out["left"].amber_right_frac < f
    assert out["right"].amber_right_frac >= f and out["right"].amber_left_frac < f
    for ind in ("left", "right"):  # the brake-light evidence is what it is without it
        assert out[ind].score == pytest.approx(out[""].score, abs=0.05)
        assert out[ind].score < CFG.off_score


def _sequence(night: bool, lamps: bool, indicator: str, seconds: float = 3.0, x: float = 15.0):
    rnd = SceneRenderer(RIG, RenderConfig(night=night, glare=False))
    an = BrakeLightAnalyzer()
    states = []
    for k in range(int(seconds * 30)):
        t = k / 30
        lit = indicator if indicator and (t * INDICATOR_HZ) % 1.0 < 0.5 else ""
        if indicator == "hazard" and lit:
            lit = "both"
        tgt = TargetState(t, x, 0.0, 0.0, 0.0, lamps, lit)
        images = rnd.render(EGO, tgt) if lit != "both" else _hazard(rnd, tgt)
        (tr,) = [q for q in truth_boxes(RIG, EGO, tgt, EXACT) if q.camera_id == 1]
        x1, y1, x2, y2 = tr.xyxy
        frame = np.hstack(images)
        states.append(an.update([1], np.array([[x1 + 640, y1, x2 + 640, y2]]), [1], frame,
                                timestamp_s=t)[1])
    return states


def _hazard(rnd, tgt):
    """Both indicators lit: the left one's image with the right one's amber pasted in."""
    from dataclasses import replace

    a = rnd.render(EGO, replace(tgt, indicator="left"))
    b = rnd.render(EGO, replace(tgt, indicator="right"))
    out = []
    for ia, ib in zip(a, b):
        amber = (ib[..., 2].astype(int) - ib[..., 0] > 150) & (ib[..., 1] > 100)
        img = ia.copy()
        img[amber] = ib[amber]
        out.append(img)
    return out


@pytest.mark.parametrize("night", [False, True])
@pytest.mark.parametrize("side", ["left", "right"])
def test_the_analyzer_reports_the_blinking_side_and_no_brake_light(night, side):
    states = _sequence(night, False, side)
    assert {s.indicator for s in states[45:]} == {side}  # from 1.5 s on, every frame
    assert {s.state for s in states} == {"off"}


@pytest.mark.parametrize("night", [False, True])
def test_a_braking_car_that_indicates_shows_both(night):
    states = _sequence(night, True, "right")
    assert states[-1].state == "on" and states[-1].indicator == "right"


def test_hazard_lights_are_both_sides():
    states = _sequence(False, False, "hazard")
    assert states[-1].indicator == "hazard" and states[-1].state == "off"


def test_without_timestamps_there_is_no_indicator():
    rnd = SceneRenderer(RIG)
    an = BrakeLightAnalyzer()
    for k in range(90):
        t = k / 30
        tgt = TargetState(t, 15.0, 0.0, 0.0, 0.0, False, "left" if (t * 1.5) % 1 < 0.5 else "")
        (tr,) = [q for q in truth_boxes(RIG, EGO, tgt, EXACT) if q.camera_id == 1]
        x1, y1, x2, y2 = tr.xyxy
        st_ = an.update([1], np.array([[x1 + 640, y1, x2 + 640, y2]]), [1],
                        np.hstack(rnd.render(EGO, tgt)))[1]
    assert st_.indicator == "none"


# -- types and settings ---------------------------------------------------------------------------
def test_indicator_values_are_checked():
    with pytest.raises(ValueError, match="indicator"):
        BrakeLightState("off", 0.0, "", "up")
    with pytest.raises(ValueError, match="indicator"):
        TrackInfo(track_id=1, camera_id=0, indicator="up")
    assert TrackInfo(track_id=1, camera_id=0).indicator == "none"


@pytest.mark.parametrize("kw", [{"amber_hue_min_deg": 15.0}, {"amber_hue_max_deg": 95.0},
                                {"indicator_min_phase_s": 0.9}, {"indicator_min_flashes": 0},
                                {"indicator_window_s": 0.1}, {"indicator_min_frac": 1.5}])
def test_bad_indicator_settings_are_refused(kw):
    with pytest.raises(ValueError):
        BrakeLightConfig(**kw)


def test_the_default_phases_cover_un_r48():
    # 90 +- 30 flashes a minute at about half on: phases of 0.25 .. 0.5 s
    lo, hi = 60 / 120 / 2, 60 / 60 / 2
    assert CFG.indicator_min_phase_s < lo and CFG.indicator_max_phase_s > hi
    assert math.isclose(INDICATOR_HZ, 1.5)
