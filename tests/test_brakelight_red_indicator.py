"""Red turn indicators (issue 15, item 3): on many US cars the indicator is the tail lamp
itself, flashing at brake-lamp brightness on one side. A brake lamp lights both sides (and the
CHMSL) and stays lit, an indicator lights one and blinks: by day and by night, on the render
sensor's pixels, from one picture and over time."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.render import RenderConfig, SceneRenderer
from hil.scenarios import apply_overrides, get_scenario, motion_signature
from hil.sensors import SensorConfig, truth_boxes
from hil.world import INDICATOR_HZ, EgoState, TargetScript, TargetState
from vcas.brakelight import (BrakeLightAnalyzer, BrakeLightConfig, RearLampObservation,
                             analyze_rear, steady_side)
from vcas.geometry import RigCalibration, default_rig

CFG = BrakeLightConfig()
RIG = default_rig()
EXACT = SensorConfig(noise_px=0.0, noise_rel_pct=0.0, dropout_pct=0.0)
EGO = EgoState(0.0, 10.0)


def _box(tgt, cut_top: float = 0.0):
    (tr,) = [q for q in truth_boxes(RIG, EGO, tgt, EXACT) if q.camera_id == 1]
    x1, y1, x2, y2 = tr.xyxy
    return x1, y1 + cut_top * (y2 - y1), x2, y2


def _images(rnd, t, brakes, side, x):
    """The images of ``rnd``'s cameras at ``t``: ``side`` "left" / "right" blinks red, "hazard"
    both."""
    on = (t * INDICATOR_HZ) % 1.0 < 0.5
    if side != "hazard":
        return rnd.render(EGO, TargetState(t, x, 0.0, 0.0, 0.0, brakes, side if on else "", side))
    # both sides: the left half of the left-indicating image beside the right half of the other
    a = rnd.render(EGO, TargetState(t, x, 0.0, 0.0, 0.0, brakes, "left" if on else "", "left"))
    b = rnd.render(EGO, TargetState(t, x, 0.0, 0.0, 0.0, brakes, "right" if on else "", "right"))
    half = np.arange(a[0].shape[1])[None, :, None] < a[0].shape[1] // 2
    return [np.where(half, ia, ib) for ia, ib in zip(a, b)]


CENTRE = RigCalibration((RIG.cameras[1],))  # the centre camera alone (the target's)
TILES = [(i * 640, 0, 640, 360) for i in range(3)]


def _sequence(night: bool, brakes: bool, side: str, x: float = 15.0, cut_top: float = 0.0,
              seconds: float = 3.0):
    """The analyser's state, frame by frame, of the target at ``x`` m: only the centre camera is
    drawn, the side tiles are blank and marked not ok (left out of the day / night check)."""
    rnd = SceneRenderer(CENTRE, RenderConfig(night=night, glare=False, red_indicators=True))
    an = BrakeLightAnalyzer()
    blank = np.zeros((360, 640, 3), np.uint8)
    out = []
    for k in range(int(seconds * 30)):
        t = k / 30
        x1, y1, x2, y2 = _box(TargetState(t, x, 0.0, 0.0, 0.0, brakes), cut_top)
        frame = np.hstack([blank, *_images(rnd, t, brakes, side, x), blank])
        out.append(an.update([1], np.array([[x1 + 640, y1, x2 + 640, y2]]), [1], frame,
                             tile_ok={0: False, 1: True, 2: False}, timestamp_s=t,
                             tiles=TILES)[1])
    assert an.night == night
    return out


# -- the world and the render ---------------------------------------------------------------------
def test_the_world_says_which_side_indicates_also_between_flashes():
    script = TargetScript(get_scenario("fa-lead-cut-out"))  # to the left from t = 0.5 s
    states = [script.at(t) for t in np.arange(0.0, 3.0, 0.01)]
    assert {s.indicating for s in states} == {"left"}
    assert {s.indicator for s in states} == {"", "left"}
    assert script.at(4.0).indicating == "" and TargetScript(get_scenario("ccrs")).at(1.0).indicating == ""


@pytest.mark.parametrize("night", [False, True])
def test_a_red_indicator_is_its_tail_lamp_lit_and_no_amber(night):
    rnd = SceneRenderer(RIG, RenderConfig(night=night, glare=False, red_indicators=True))
    amber = SceneRenderer(RIG, RenderConfig(night=night, glare=False))
    tgt = TargetState(0.0, 15.0, 0.0, 0.0, 0.0, False, "left", "left")
    x1, y1, x2, y2 = (int(round(v)) for v in _box(tgt))
    red = analyze_rear(rnd.render(EGO, tgt)[1][y1:y2, x1:x2], night=night)
    assert red.amber_left_frac == red.amber_right_frac == 0.0
    assert red.pair_left_value_u8 - red.pair_right_value_u8 >= CFG.red_indicator_min_dv_u8
    # where nothing is indicated the two colours draw the same picture
    plain = TargetState(0.0, 15.0, 0.0, 0.0, 0.0, True)
    assert all(np.array_equal(a, b) for a, b in zip(rnd.render(EGO, plain), amber.render(EGO, plain)))


def test_red_indicators_are_a_scenario_parameter_and_another_test():
    day = get_scenario("fa-lead-cut-out")
    red = apply_overrides(day, ["red_indicators=true"])
    assert red.red_indicators and not day.red_indicators
    assert motion_signature(red) != motion_signature(day)
    # without a lane change nothing indicates: the same test
    ccrs = get_scenario("ccrs")
    assert motion_signature(replace(ccrs, red_indicators=True)) == motion_signature(ccrs)


# -- one picture ----------------------------------------------------------------------------------
@pytest.mark.parametrize("night", [False, True])
@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("x", [8.0, 20.0, 35.0])
def test_one_lamp_lit_alone_is_an_indicator_not_a_brake_light(night, side, x):
    rnd = SceneRenderer(RIG, RenderConfig(night=night, glare=False, red_indicators=True))
    obs = {}
    for name, tgt in (("off", TargetState(0.0, x, 0.0, 0.0, 0.0, False)),
                      ("ind", TargetState(0.0, x, 0.0, 0.0, 0.0, False, side, side)),
                      ("brake", TargetState(0.0, x, 0.0, 0.0, 0.0, True)),
                      ("brake+ind off", TargetState(0.0, x, 0.0, 0.0, 0.0, True, "", side))):
        x1, y1, x2, y2 = (int(round(v)) for v in _box(tgt))
        obs[name] = analyze_rear(rnd.render(EGO, tgt)[1][y1:y2, x1:x2], night=night)
    assert obs["off"].red_side == "" and obs["brake"].red_side == ""
    # the flashing lamp is the brighter one without a lit CHMSL ...
    assert obs["ind"].red_side == side and obs["ind"].score < CFG.off_score
    assert obs["ind"].score == pytest.approx(obs["off"].score, abs=0.05)
    # ... and the darker one, between two flashes, of a car that brakes (its CHMSL lit)
    assert obs["brake+ind off"].red_side == side
    assert obs["brake+ind off"].score >= CFG.on_score and obs["brake"].score >= CFG.on_score


# -- over time ------------------------------------------------------------------------------------
@pytest.mark.parametrize("night", [False, True])
@pytest.mark.parametrize("side", ["left", "right"])
def test_a_red_indicator_is_reported_and_never_reads_as_braking(night, side):
    states = _sequence(night, False, side)
    assert {s.state for s in states} == {"off"}
    assert {s.indicator for s in states[45:]} == {side}  # from 1.5 s on, every frame


@pytest.mark.parametrize("night", [False, True])
def test_a_braking_car_with_a_red_indicator_stays_braking(night):
    states = _sequence(night, True, "right")
    assert {s.state for s in states} == {"on"}
    assert {s.indicator for s in states[45:]} == {"right"}


@pytest.mark.parametrize("night", [False, True])
def test_without_the_chmsl_the_steady_lamp_decides_once_the_blinking_one_is_known(night):
    # the top of the box cut off (the CHMSL out of the crop): one picture cannot tell a lit
    # indicator from a brake lamp between two flashes; once one lamp is seen blinking the other,
    # steady lamp says whether the car brakes
    braking = _sequence(night, True, "right", cut_top=0.2)
    assert {s.state for s in braking[60:]} == {"on"} and braking[-1].indicator == "right"
    cruising = _sequence(night, False, "left", cut_top=0.2)
    assert {s.state for s in cruising} == {"off"} and cruising[-1].indicator == "left"


@pytest.mark.parametrize("night", [False, True])
def test_red_hazard_lights_are_hazard_and_the_chmsl_decides(night):
    flashing = _sequence(night, False, "hazard")
    assert {s.indicator for s in flashing[60:]} == {"hazard"}
    assert {s.state for s in flashing[60:]} == {"off"}
    stopping = _sequence(night, True, "hazard")
    assert {s.indicator for s in stopping[60:]} == {"hazard"}
    assert {s.state for s in stopping[60:]} == {"on"}


def test_an_even_pair_is_read_as_before():
    rnd = SceneRenderer(RIG, RenderConfig(glare=False))
    for lamps in (False, True):
        tgt = TargetState(0.0, 15.0, 0.0, 0.0, 0.0, lamps)
        x1, y1, x2, y2 = (int(round(v)) for v in _box(tgt))
        obs = analyze_rear(rnd.render(EGO, tgt)[1][y1:y2, x1:x2])
        assert obs.red_side == ""
        assert abs(obs.pair_left_value_u8 - obs.pair_right_value_u8) < CFG.red_indicator_min_dv_u8
        assert min(obs.pair_left_value_u8, obs.pair_right_value_u8) <= obs.pair_value_u8 \
            <= max(obs.pair_left_value_u8, obs.pair_right_value_u8)
        assert obs.energy == pytest.approx(obs.other_energy + obs.pair_left_energy
                                           + obs.pair_right_energy)


_V = st.floats(0.0, 255.0)
_E = st.floats(0.0, 1.0)


@settings(max_examples=200, deadline=None)
@given(vl=_V, vr=_V, el=_E, er=_E, other=_E, chmsl=st.one_of(st.none(), _V),
       night=st.booleans(), side=st.sampled_from(["left", "right"]))
def test_steady_side_reads_the_other_lamp_and_is_idempotent(vl, vr, el, er, other, chmsl, night,
                                                            side):
    box = (0.0, 0.0, 1.0, 1.0)
    obs = RearLampObservation(0.3, other + el + er, night, (box, box),
                              None if chmsl is None else box, (vl + vr) / 2,
                              0.0 if chmsl is None else chmsl, 3, pair_left_value_u8=vl,
                              pair_right_value_u8=vr, pair_left_energy=el, pair_right_energy=er,
                              other_energy=other)
    once = steady_side(obs, side, CFG)
    keep_v, keep_e = (vr, er) if side == "left" else (vl, el)
    assert once.pair_value_u8 == keep_v and once.energy == pytest.approx(other + 2 * keep_e)
    assert 0.0 <= once.score <= 1.0
    assert steady_side(once, side, CFG) == once
    # a brighter steady lamp never reads as less braking
    brighter = replace(obs, **({"pair_right_value_u8": min(255.0, vr + 30)} if side == "left"
                               else {"pair_left_value_u8": min(255.0, vl + 30)}))
    assert steady_side(brighter, side, CFG).score >= once.score
    assert steady_side(obs, "", CFG) is obs and steady_side(replace(obs, pair=None), side, CFG).pair is None


def test_the_threshold_is_checked():
    with pytest.raises(ValueError, match="red_indicator_min_dv_u8"):
        BrakeLightConfig(red_indicator_min_dv_u8=0)
    with pytest.raises(ValueError, match="red_indicator_min_dv_u8"):
        BrakeLightConfig(red_indicator_min_dv_u8=300)

