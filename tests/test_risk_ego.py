"""The ego's own speed in the brake decision (vcas.risk step 6c: the stopping-distance form when
the lead stops first), the blind near zone (step 6b: TTB dead-reckoned from the entry), the
warning's own evidence rules (step 9: closing acceleration from 1 sigma of the measured noise,
track age), and the path the ego speed takes:
VEHICLE_DYNAMICS -> BrakeRequester -> Supervisor -> PerceptionBackend -> assess.
"""
from __future__ import annotations

import math
from dataclasses import replace

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actuation.can_requester import BrakeRequester, CanConfig
from dbc.e2e import protect
from vcas.risk import (RiskConfig, TrackInfo, TtcScorer, brake_confidence_of_ttb,
                       time_to_brake_lead_stops_s, time_to_brake_s)

A, T, M = 9.0, 0.315, 0.5  # the default RiskConfig's available decel, brake delay, margin
CFG = RiskConfig()
V50 = 50 / 3.6


def combined_ttb(r, vc, b, ve):
    """What the ttc scorer uses with an ego speed: the stopping form where it holds."""
    rel = time_to_brake_s(r, vc, b, A, T, M)
    stop = time_to_brake_lead_stops_s(r, vc, b, ve, A, T, M)
    return rel if stop is None else max(rel, stop)


def min_gap_m(r, vc, b, ve, s):
    """Brute force: the smallest gap when the ego (at max(ve, vc)) brakes at A from time s on and
    the lead (at ve - vc, decelerating at b) stops and stays stopped."""
    ve = max(ve, vc)
    vl = ve - vc
    t_l = vl / b if b > 0 else math.inf
    t_end = max(s + ve / A, t_l if math.isfinite(t_l) else s + ve / A) + 0.1
    t = np.linspace(0.0, t_end, 40001)
    tl = np.minimum(t, t_l)
    x_lead = r + vl * tl - 0.5 * b * tl * tl
    tb = np.clip(t - s, 0.0, ve / A)
    x_ego = ve * np.minimum(t, s) + ve * tb - 0.5 * A * tb * tb
    return float(np.min(x_lead - x_ego))


# -- step 6c: the stopping-distance form ---------------------------------------------------------
def test_lead_stops_form_boundaries():
    # not closing, a lead braking at least as hard as we can, a moving lead that does not brake
    assert time_to_brake_lead_stops_s(30.0, 0.0, 6.0, V50, A, T, M) is None
    assert time_to_brake_lead_stops_s(30.0, -1.0, 6.0, V50, A, T, M) is None
    assert time_to_brake_lead_stops_s(30.0, 5.0, 9.0, V50, A, T, M) is None
    assert time_to_brake_lead_stops_s(30.0, 5.0, 0.0, V50, A, T, M) is None
    # a stationary lead (ego speed = closing speed): the ego's own stopping distance, and the same
    # as the relative form with no acceleration
    v = 10.0
    stop = time_to_brake_lead_stops_s(20.0, v, 0.0, v, A, T, M)
    assert stop == pytest.approx((20.0 - M - v * v / (2 * A)) / v - T)
    assert stop == pytest.approx(time_to_brake_s(20.0, v, 0.0, A, T, M))
    # an ego speed below the closing speed is no excuse: the lead does not reverse
    assert time_to_brake_lead_stops_s(20.0, v, 0.0, 3.0, A, T, M) == stop
    # a noisy lead deceleration does not matter once the lead stands
    assert time_to_brake_lead_stops_s(20.0, v, 5.0, v, A, T, M) == stop
    # CCRb 40 m / -6 m/s^2 as the bench saw it 1.5 s after the lead braked: 32.9 m, closing at
    # 9.26 m/s, a_c 6.3 m/s^2, ego at 50 km/h. The lead stops after 4.63^2 / 12.6 = 1.70 m
    vl = V50 - 9.26
    s = (32.9 - M + vl * vl / (2 * 6.3) - V50 * V50 / (2 * A)) / V50
    assert time_to_brake_lead_stops_s(32.9, 9.26, 6.3, V50, A, T, M) == pytest.approx(s - T)
    assert s - T > 1.2 > time_to_brake_s(32.9, 9.26, 6.3, A, T, M)  # relative: brake now
    # a lead that brakes gently from 50 km/h is still moving when the relative motion stops:
    # the relative form holds
    assert time_to_brake_lead_stops_s(25.0, 1.0, 1.0, V50, A, T, M) is None
    # too late even for a brake acting now: below -T (both forms agree it is too late)
    late = time_to_brake_lead_stops_s(3.0, 10.0, 0.0, 10.0, A, T, M)
    assert late is not None and late < -T


def test_lead_stops_form_at_the_switch_equals_the_relative_form():
    """Where the lead stops exactly when the relative motion would, both forms give one TTB (no
    jump in the decision when the case changes)."""
    ve, vc, b = V50, 2.0, 1.0  # a lead at 43 km/h braking gently: it stops after 71 m
    vl = ve - vc

    def t_rel_minus_t_lead(r):
        s = (r - M + vl * vl / (2 * b) - ve * ve / (2 * A)) / ve
        return (A * s + vc) / (A - b) - vl / b

    lo, hi = 5.0, 200.0
    assert t_rel_minus_t_lead(lo) < 0 < t_rel_minus_t_lead(hi)
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if t_rel_minus_t_lead(mid) < 0 else (lo, mid)
    stop = time_to_brake_lead_stops_s(hi, vc, b, ve, A, T, M)
    assert stop is not None
    assert stop == pytest.approx(time_to_brake_s(hi, vc, b, A, T, M), abs=1e-6)
    assert time_to_brake_lead_stops_s(lo - 1e-6, vc, b, ve, A, T, M) is None


_R = st.floats(1.0, 80.0)
_VC = st.floats(0.2, 25.0)
_B = st.floats(0.0, 8.5)
_VE = st.floats(0.0, 40.0)


@settings(max_examples=300, deadline=None)
@given(_R, _VC, _B, _VE)
def test_lead_stops_form_never_below_the_relative_form(r, vc, b, ve):
    stop = time_to_brake_lead_stops_s(r, vc, b, ve, A, T, M)
    if stop is not None and stop > -T:
        assert stop >= time_to_brake_s(r, vc, b, A, T, M) - 1e-9


@settings(max_examples=120, deadline=None)
@given(_R, _VC, st.floats(0.3, 8.5), _VE)
def test_combined_ttb_is_the_true_last_moment_of_a_lead_that_stops(r, vc, b, ve):
    """Against brute force: braking TTB later than now (s = TTB + T) leaves the standstill margin
    and no more (the smallest gap of the clamped motion is m there), whichever form holds."""
    ttb = combined_ttb(r, vc, b, ve)
    if not math.isfinite(ttb) or ttb <= 0.0 or ttb > 20.0:
        return
    s = ttb + T
    gap = min_gap_m(r, vc, b, ve, s)
    scale = max(ve, vc) * 2e-3 + 2e-3  # the brute force's time grid
    assert gap == pytest.approx(M, abs=scale + 1e-3)
    assert min_gap_m(r, vc, b, ve, s + 0.05) < M  # any later is too late


@settings(max_examples=300, deadline=None)
@given(_R, _VC, _B, _VE, st.floats(0.0, 5.0), st.floats(0.0, 5.0), st.floats(0.0, 3.0))
def test_combined_ttb_is_monotone(r, vc, b, ve, dr, dv, db):
    """With the ego speed: a smaller range, a larger closing speed or a harder-braking lead
    never leaves more time to brake."""
    base = combined_ttb(r, vc, b, ve)
    tol = 1e-7 * max(1.0, abs(base)) if math.isfinite(base) else 0.0
    assert combined_ttb(r + dr, vc, b, ve) >= base - tol
    assert combined_ttb(r, vc + dv, b, ve) <= base + tol
    assert combined_ttb(r, vc, b + db, ve) <= base + tol


# -- the scorer with and without the ego speed ---------------------------------------------------
def info(**kw) -> TrackInfo:
    base = dict(track_id=1, camera_id=1, in_corridor=True, corridor_overlap=1.0, range_m=20.0,
                rate_per_s=None, rate_std_per_s=0.0, closing_speed_mps=0.0,
                closing_accel_mps2=0.0, closing_accel_std_mps2=1.0)
    base.update(kw)
    return TrackInfo(**base)


def lead_stopping(r, vc, a):
    return info(range_m=r, rate_per_s=vc / r, closing_speed_mps=vc, closing_accel_mps2=a,
                closing_accel_std_mps2=0.5)


def test_ego_speed_delays_the_brake_for_a_lead_that_stops_first():
    inf = lead_stopping(32.9, 9.26, 6.3)
    c_without = TtcScorer().evaluate(inf)[0]
    sc = TtcScorer()
    sc.assess([inf], 0.0, 0, ego_speed_mps=V50)
    c_with, _, _, det = sc.evaluate(inf)
    assert c_without >= CFG.brake_confidence  # relative form: the lead brakes for ever
    assert c_with < CFG.brake_confidence  # it stops after 1.7 m: no brake yet
    ttb = time_to_brake_lead_stops_s(32.9, 9.26, 6.3, V50, A, T, M)
    assert det["ttb_s"] == pytest.approx(ttb)
    assert c_with == pytest.approx(brake_confidence_of_ttb(ttb, CFG))


@pytest.mark.parametrize("bad", [None, math.nan, math.inf, -1.0, True, "14"])
def test_an_unusable_ego_speed_is_the_relative_decision(bad):
    inf = lead_stopping(32.9, 9.26, 6.3)
    sc = TtcScorer()
    sc.assess([inf], 0.0, 0, ego_speed_mps=bad)
    assert sc._ego_v is None
    assert sc.evaluate(inf)[3]["ttb_s"] == TtcScorer().evaluate(inf)[3]["ttb_s"]


def test_ego_speed_changes_nothing_for_a_lead_that_keeps_moving():
    inf = lead_stopping(25.0, 3.0, 1.0)  # a lead at 40 km/h braking gently
    for ve in (V50, 0.0, 30.0):
        sc = TtcScorer()
        sc.assess([inf], 0.0, 0, ego_speed_mps=ve)
        assert sc.evaluate(inf)[3]["ttb_s"] == TtcScorer().evaluate(inf)[3]["ttb_s"]


# -- step 6b: the blind near zone ---------------------------------------------------------------
def _closing(t_s, r, vc=2.8, tid=1):
    return info(track_id=tid, range_m=r, rate_per_s=vc / r, closing_speed_mps=vc)


def test_near_zone_dead_reckons_the_ttb_from_the_entry():
    """CCRs 10 km/h: the track enters the near zone, then its box leaves the image and
    range and closing speed jump (opening at 4 m). The TTB goes on falling 1 s/s from the entry."""
    sc = TtcScorer()
    dt = 1 / 30
    t, r, vc = 0.0, 6.0, 2.8
    while r > CFG.near_range_m:
        sc.assess([_closing(t, r, vc)], t)
        t += dt
        r -= vc * dt
    out = sc.assess([_closing(t, r, vc)], t)
    ttb0, t0 = out.details["ttb_s"], t
    assert ttb0 == pytest.approx(time_to_brake_s(r, vc, 0.0, A, T, M), abs=1e-9)
    assert ttb0 > CFG.partial_lead_s + 0.2  # not braking yet: the old floor would have been
    seen = []
    for k in range(1, 40):
        t = t0 + k * dt
        junk = info(range_m=4.0, rate_per_s=-0.4, closing_speed_mps=-1.6)  # clipped box
        out = sc.assess([junk], t)
        seen.append((t - t0, out.details.get("ttb_s"), out.confidence))
    for el, ttb, _ in seen:
        assert ttb == pytest.approx(ttb0 - el, abs=1e-9)
    # PARTIAL (0.6) debounced once the dead-reckoned TTB passed partial_lead_s, never before
    first = next(el for el, _, c in seen if c >= CFG.brake_confidence)
    assert ttb0 - CFG.partial_lead_s <= first <= ttb0 - CFG.partial_lead_s + 3 * dt


def _enter_near_zone(vc_entry):
    """A scorer whose track 1 entered the near zone closing at ``vc_entry``; (scorer, t, r,
    TTB stored at the entry)."""
    sc = TtcScorer()
    dt = 1 / 30
    t, r = 0.0, 6.0
    while r > CFG.near_range_m:
        sc.assess([_closing(t, r, vc_entry)], t)
        t += dt
        r -= vc_entry * dt
    out = sc.assess([_closing(t, r, vc_entry)], t)
    assert out.details["near"] is False and 1 in sc._near
    return sc, t, r, out.details["ttb_s"]


def test_near_zone_takes_a_measured_earlier_last_moment():
    """The camera bench's CCRs 10 km/h: a real detector's boxes under-read the closing speed at
    the entry (2.0 m/s for 2.8), so the dead-reckoned TTB is late; the ranges read from the box
    width then show the car nearer than the entry's motion says. The TTB is the measured one
    where that is earlier, and the brake comes when the true motion needs it."""
    sc, t0, r0, ttb0 = _enter_near_zone(2.0)
    dt, v_true, r = 1 / 30, 2.8, r0
    for k in range(1, 30):
        t = t0 + k * dt
        r -= v_true * dt
        out = sc.assess([_closing(t, r, v_true)], t)
        measured = time_to_brake_s(r, v_true, 0.0, A, T, M)
        assert out.details["ttb_s"] == pytest.approx(min(ttb0 - k * dt, measured), abs=1e-9)
        if measured < ttb0 - k * dt - 0.05:
            break
    else:
        raise AssertionError("the measured TTB never fell below the dead-reckoned one")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.3, 6.0), st.floats(-3.0, 6.0)), min_size=1, max_size=25))
def test_near_zone_ttb_never_later_than_the_dead_reckoning(frames):
    """Whatever perception measures inside the near zone (ranges that freeze, jump away or
    come nearer; opening or closing), the TTB is never later than the entry's dead reckoning."""
    sc, t0, _, ttb0 = _enter_near_zone(2.8)
    for k, (r, vc) in enumerate(frames, start=1):
        t = t0 + k / 30
        out = sc.assess([info(range_m=r, rate_per_s=vc / r, closing_speed_mps=vc)], t)
        assert out.details["ttb_s"] <= ttb0 - (t - t0) + 1e-9


def test_near_zone_needs_a_closing_entry_and_forgets_a_lost_track():
    sc = TtcScorer()
    # inside the near zone but not closing: no memory, no threat
    out = sc.assess([info(range_m=2.0, rate_per_s=-0.1, closing_speed_mps=-0.2)], 0.0)
    assert out.confidence == 0.0 and sc._near == {}
    # just outside the zone while closing: no memory either
    sc.assess([_closing(0.1, CFG.near_range_m + 0.01)], 0.1)
    assert sc._near == {}
    sc.assess([_closing(0.2, CFG.near_range_m)], 0.2)
    assert 1 in sc._near
    sc.assess([], 0.3)  # the track is gone: so is its memory
    assert sc._near == {}


# -- step 9: the warning's evidence -------------------------------------------------------------
def _warn_frames(cfg, infos_at, n):
    sc = TtcScorer(cfg)
    return [sc.assess([infos_at(k)], k / 30).warning for k in range(n)]


def test_warning_waits_for_a_track_scored_min_frames():
    """A car 10 m ahead closing at 10 m/s (TTB 0.36 s would warn at once): not before the track
    was a candidate fcw_min_track_frames frames in a row (then the debounce)."""
    # keep the brake (which warns too) out of it
    cfg = replace(CFG, debounce_frames=100, debounce_max_span_s=100.0)
    ws = _warn_frames(cfg, lambda k: info(range_m=30.0, rate_per_s=12.0 / 30.0,
                                          closing_speed_mps=12.0), 20)
    first = ws.index(True)
    assert first == cfg.fcw_min_track_frames - 1 + cfg.fcw_debounce_frames - 1
    for n in (1, 5, 15):
        c = replace(cfg, fcw_min_track_frames=n)
        ws = _warn_frames(c, lambda k: info(range_m=30.0, rate_per_s=0.4,
                                            closing_speed_mps=12.0), 25)
        assert ws.index(True) == n - 1 + c.fcw_debounce_frames - 1


@pytest.mark.parametrize("z,lam,counts", [(0.99, None, False), (1.0, None, True), (3.0, None, True),
                                           (1.0, 1.0, True),
                                           (1.99, 4.0, False), (2.0, 4.0, True),
                                           (2.99, 9.0, False), (3.0, 9.0, True)])
def test_warning_counts_a_closing_acceleration_from_1_sigma_of_the_measured_noise(z, lam, counts):
    """Equal speeds 25 m apart, the lead's deceleration 5 m/s^2 at z model sigma: the warning
    predicts with it only from fcw_accel_min_sigma (1) times sqrt(lambda) on, lambda the measured
    noise over the modelled (the brake decision counts it from 0.3 model sigma)."""
    a = 5.0
    sc = TtcScorer()
    c, _, _, det = sc.evaluate(info(range_m=25.0, rate_per_s=0.0, closing_speed_mps=0.0,
                                    closing_accel_mps2=a, closing_accel_std_mps2=a / z,
                                    noise_scale=lam))
    assert det["ttb_s"] is not None and det["ttb_s"] < CFG.fcw_lead_s
    if counts:
        assert det["ttb_fcw_s"] == pytest.approx(det["ttb_s"])
    else:
        assert det["ttb_fcw_s"] is None  # no acceleration, no closing: no collision predicted


def test_new_config_keys_are_validated():
    with pytest.raises(ValueError, match="fcw_accel_min_sigma"):
        RiskConfig(fcw_accel_min_sigma=-0.1)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="fcw_min_track_frames"):
            RiskConfig(fcw_min_track_frames=bad)


# -- the ego speed's path: VEHICLE_DYNAMICS -> requester -> supervisor -> backend ---------------
def _dyn_msg(db, counter, speed_kmh, corrupt=False):
    m = db.get_message_by_name("VEHICLE_DYNAMICS")
    data = bytearray(protect(m, m.encode({"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed_kmh,
                                          "EGO_ACCEL": 0.0, "BRAKE_PEDAL": 0.0,
                                          "ACCEL_PEDAL": 0.0}, strict=False), counter))
    if corrupt:
        data[0] ^= 0xFF
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=bytes(data))


@pytest.fixture
def requester(db, request):
    bus = can.Bus(interface="virtual", channel=f"ego-{request.node.name}")
    clock = [0.0]
    req = BrakeRequester(bus, CanConfig(), db=db, clock=lambda: clock[0], scheduling="manual")
    try:
        yield req, clock
    finally:
        bus.shutdown()


def test_requester_gives_the_ego_speed_of_usable_fresh_frames(db, requester):
    req, clock = requester
    assert req.ego_speed_mps(0.0) is None
    for k in range(4):  # INITIAL, then OK frames: usable from the second
        clock[0] = 0.01 * k
        req._receive(_dyn_msg(db, k, 50.0), clock[0])
    assert req.ego_speed_mps(0.03) == pytest.approx(50 / 3.6, abs=0.01 / 3.6)
    timeout = req.config.ecu_timeout_s
    assert req.ego_speed_mps(0.03 + timeout) is not None
    assert req.ego_speed_mps(0.03 + timeout + 0.001) is None  # stale
    req._receive(_dyn_msg(db, 4, 51.0, corrupt=True), 0.04)  # a bad CRC: no speed at all
    assert req.ego_speed_mps(0.04) is None
    assert req.stats["dynamics_rx"] == 5


def test_with_secoc_only_an_authenticated_dynamics_frame_gives_an_ego_speed(db, tmp_path):
    """[can] secoc: the gateway verifies VEHICLE_DYNAMICS as it verifies the ECU status. A plain
    (unauthenticated) dynamics frame gives no ego speed, however valid its E2E; a frame followed
    by its authenticator from the vehicle gateway (ecu.key of `vcas keys new`) does."""
    from dbc.freshness import FreshnessManager
    from dbc.secoc import load_key_file
    from dbc.secoc_link import SecOCTransmitter
    from vcas.cli import main

    assert main(["keys", "new", "--out-dir", str(tmp_path / "keys")]) == 0
    bus = can.Bus(interface="virtual", channel="ego-secoc")
    try:
        req = BrakeRequester(bus, CanConfig(secoc=True,
                                            secoc_key_file=str(tmp_path / "keys" / "gateway.key")),
                             db=db, clock=lambda: 0.0, scheduling="manual")
        for k in range(4):
            req._receive(_dyn_msg(db, k, 50.0), 0.01 * k)
        assert req.ego_speed_mps(0.03) is None  # forged or not: no MAC, no speed
        vehicle = SecOCTransmitter(db, load_key_file(tmp_path / "keys" / "ecu.key"),
                                   FreshnessManager(), ["VEHICLE_DYNAMICS"])
        for k in range(4, 8):
            t = 0.01 * k
            frame = _dyn_msg(db, k, 72.0)
            for fid, data in vehicle.frames("VEHICLE_DYNAMICS", bytes(frame.data), t):
                req._receive(can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                                         timestamp=t), t)
        assert req.ego_speed_mps(0.07) == pytest.approx(20.0, abs=0.01)
        # a frame whose authenticator never comes is held, then dropped: the speed goes stale
        req._receive(_dyn_msg(db, 8, 10.0), 0.08)
        assert req.ego_speed_mps(0.08) == pytest.approx(20.0, abs=0.01)
    finally:
        bus.shutdown()


def test_supervisor_and_backend_pass_the_ego_speed_on(db, requester):
    from actuation.pwm import SimulatedPwm
    from actuation.policy import BrakePolicy
    from actuation.supervisor import Supervisor
    from vcas.backend import PerceptionBackend
    from vcas.geometry import default_rig
    from vcas.types import Detections

    req, clock = requester
    sup = Supervisor(BrakePolicy(), SimulatedPwm(lambda: clock[0]), req, clock=lambda: clock[0])
    for k in range(3):
        req._receive(_dyn_msg(db, k, 36.0), 0.01 * k)
    clock[0] = 0.02
    assert sup.ego_speed_mps() == pytest.approx(10.0, abs=0.01)
    assert Supervisor(BrakePolicy(), SimulatedPwm(lambda: 0.0), None,
                      clock=lambda: 0.0).ego_speed_mps() is None

    be = PerceptionBackend(default_rig(), 30.0, "ttc")
    seen = []
    orig = be.scorer.assess
    be.scorer.assess = lambda *a, **kw: (seen.append(kw.get("ego_speed_mps")), orig(*a, **kw))[1]
    be.update(Detections.empty(0.0, 0), 0.0)
    be.ego_speed_source = sup.ego_speed_mps
    be.update(Detections.empty(0.1, 1), 0.1)

    def broken():
        raise RuntimeError("bus gone")
    be.ego_speed_source = broken
    res = be.update(Detections.empty(0.2, 2), 0.2)
    assert res.risk.valid
    assert seen[0] is None and seen[1] == pytest.approx(10.0, abs=0.01) and seen[2] is None


def test_vcas_run_gives_its_backends_the_gateways_ego_speed():
    from vcas.cli.run import _with_ego_speed

    class Sup:
        def ego_speed_mps(self):
            return 7.0

    class Be:
        ego_speed_source = None

        def update(self, *a):
            pass

    sup, obj = Sup(), Be()
    assert _with_ego_speed(obj, sup) is obj and obj.ego_speed_source() == 7.0
    made = _with_ego_speed(lambda camera: Be(), sup)("cam")
    assert made.ego_speed_source() == 7.0
    assert _with_ego_speed(None, sup) is None
    assert _with_ego_speed(lambda camera: None, sup)("cam") is None
