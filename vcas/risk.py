"""Collision risk: the ego corridor (the paper's "invisible grid") and the two scorers that turn
per-track motion into one :class:`~vcas.types.RiskAssessment` per frame.

Where this sits: tracks -> motion -> brake light -> **risk** -> actuation.policy. Inputs are
:class:`TrackInfo` records (one per track, built by :mod:`vcas.backend`); the output confidence is
what the brake policy stages (its 0.6 = the paper's "> 60 % -> brake").

Ego corridor
    The road rectangle ahead of the ego, |y| <= ego_width_m / 2 + corridor_margin_m for
    corridor_min_range_m <= x <= corridor_max_range_m (vehicle frame, flat road), is clipped to the
    part in front of each camera (depth >= 0.5 m) and projected into that camera's tile. A box is in
    the corridor by the overlap of its bottom edge with the polygon at the bottom row:
    overlap = |[x1, x2] n [u_left(y2), u_right(y2)]| / (x2 - x1); in_corridor = overlap >=
    corridor_min_overlap.

Collision targets are the roles in ``target_roles`` (default vehicles and pedestrians): a track
whose role (``TrackInfo.role``, from the detector's class map, see vcas.detect) is not one of
them is never a candidate of either scorer, whatever its motion. The "other" labels kept by
``keep_other_classes`` are tracked and drawn, never scored (defence in depth behind the
detector's class filter); ``target_roles = ["vehicle"]`` makes pedestrians display-only too.

Scorer ``paper`` (faithful to the paper)
    1. Candidates: target-role tracks in the corridor, coasting at most max_coast_frames, and
       at most max_coast_s (1/6 s) at the scorer's median frame interval (2 frames at 15 fps: a
       car passed in the next lane, coasting 5 frames after it left the image, was scored for
       1/3 s at 15 fps and braked).
    2. Brake light near: a candidate with its brake light "on" and range <= brake_light_near_m ->
       confidence 1, reason BRAKE_LIGHT_NEAR (emergency, speed estimation skipped).
    3. Otherwise, per candidate with a full Eq. 3 queue: c = clip(a / paper_accel_full_kmh, 0, 1),
       a the Eq. 3 value (km/h, see vcas.motion.paper_relative_acceleration); a = 0.6 *
       paper_accel_full_kmh is the 60 % threshold. The largest c wins, reason ACCEL_TREND. No
       smoothing (as the paper).

Scorer ``ttc`` (default): last-moment braking and a forward collision warning
    Symbols: r range (m), v_c closing speed (m/s, + approaching), a closing acceleration (m/s^2,
    + closing faster, e.g. a lead that brakes), A = available_decel_mps2 what the brake delivers,
    m = standstill_margin_m the gap to keep, and the delay from the frame's capture until the
    brake acts as if it were fully applied:

        T = decision_delay_s + brake_dead_time_s + brake_lag_s + brake_ramp_s

    (pipeline latency and debounce; the actuator's dead time; its first-order lag: a lag tau
    costs v*tau of distance once settled; half the policy's jerk-limited ramp to full).

    1. Candidates as above (target roles only), each weighted by
       w_ov = clip(overlap / corridor_full_overlap, 0, 1)^2 (squared: a car passed in the next
       lane, its box cut by the tile edge, covers the near corridor's edge in the image).
    2. Closing acceleration a_eff = a_c * clip((z - z0) / (z1 - z0), 0, 1) with z = a_c / sigma(a_c)
       the range filter's estimate and its significance, z0 = closing_accel_min_sigma,
       z1 = closing_accel_full_sigma; 0 for a_c <= 0 (never negative: a closing deceleration is mostly our own braking, and
       counting it would call the threat gone while the brake that makes it so is needed); with the brake light "on", at least brake_light_decel_mps2 (the light is
       evidence of deceleration before the range filter can see it).
    2b. Memory per track, while the confidence is at brake level: a_eff(t) >= a_eff(t - dt) -
       closing_accel_release_mps3 * dt. Once we brake, our own deceleration cancels the lead's in a_c; without the memory the lead's
       braking would vanish from the prediction the moment our brake starts to act.
    3. Closing rate rho_eff = rho - rate_sigma_margin * sigma_rho (rho the fused 1/TTC of scale
       and range, vcas.motion: a young or noisy track must first show it is closing); closing
       speed v_c = r * rho_eff. (The TTC reported in the assessment is the best estimate, from
       rho itself and a_c only where z >= z1; rho_eff and a_eff only feed the decisions.)
    4. TTC_eff = 2r / (v_c + sqrt(v_c^2 + 2 a_eff r)) (constant acceleration; equals the Mobileye
       form TTC (1 - sqrt(1 - 2C)) / C with C = -TTC a_eff / v_c, and r / v_c for a_eff = 0).
       Nothing (no brake, no warning) while TTC_eff > ttc_warn_s.
    5. Required deceleration if the brake is requested now (relative motion at constant a until
       the brake acts, then closing deceleration A_req - a)::

           v_T = v_c + a T,   r_T = r - v_c T - a T^2 / 2
           a_req = a + v_T^2 / (2 (r_T - m))          (inf when r_T <= m)

    6. Time to brake TTB: how long braking at A can wait. Full braking that starts after a wait
       w (s = w + T until it acts) leaves the gap D(s) = r(s) - m - v(s)^2 / (2 (A - a)) at the
       relative standstill, with r(s), v(s) the unbraked relative motion. D(s) = 0 is, times
       2 (A - a) / A, the quadratic

           a s^2 + 2 v_c s - K = 0,   K = (2 (A - a)(r - m) - v_c^2) / A

       whose first root s* = K / (v_c + sqrt(v_c^2 + a K)) gives TTB = s* - T (for v_c < 0 and
       a > 0, an opening gap that a braking lead turns round, the larger root (sqrt(v_c^2 + a K)
       - v_c) / a). TTB = +inf when it has none (not closing, or the relative motion stops by
       itself first); TTB = -T when K <= 0 while closing, or A <= a (too late already). TTB falls 1:1 with time while the motion stays as it is, and
       a_req >= A exactly when TTB <= 0. Without a range: TTB = TTC_eff - T -
       no_range_brake_margin_s.
    6b. Blind near zone, dead-reckoned: about 3.5 m ahead the box bottom leaves the image (the
       default rig) and range and closing speed jump (a car 3 m ahead seems to open at 4 m), and
       at low closing speeds the last moment lies in that zone (CCRs 10 km/h: 0.75 m);
       near_range_m (4.5 m) leaves a margin for a jittered range. The frame a candidate
       first has r <= near_range_m while closing (v_c > 0, TTC_eff <= ttc_warn_s) stores its TTB
       (after 6c and 7b) and time t_e; from then on, until the track is no longer a candidate,
       its TTB is min(TTB(t_e) - (t - t_e), TTB measured now): the motion at the entry held
       (TTB falls 1:1 with time, step 6) whatever perception measures, unless what it measures
       puts the last moment earlier (a range that freezes or jumps away when the box leaves the
       image cannot delay the brake; a closing speed under-read at the entry, as a real
       detector's boxes give at 2.8 m/s, is corrected by the ranges read from the box width).
    6c. With the ego's speed v_e (``assess(..., ego_speed_mps=...)``: VEHICLE_DYNAMICS as the
       gateway reads it; unknown, stale or not a finite number >= 0: skipped) the lead's own
       speed is known, so a lead that stops before the relative motion would is not assumed to
       brake for ever. With b = a (the closing acceleration: the lead's deceleration while the
       ego holds its speed), v_e' = max(v_e, v_c) (the lead does not reverse: a low ego speed is
       no excuse) and v_l = v_e' - v_c the lead's speed::

           d_l = v_l^2 / (2 b)     (0 for v_l = 0)   the lead's stopping distance
           s_stop = (r - m + d_l - v_e'^2 / (2 A)) / v_e'   the ego stops m behind it
           t_l = v_l / b,  t_x = (A s_stop + v_c) / (A - b)

       t_x is when braking from s_stop would end the relative motion were the lead still
       moving. If t_x >= t_l the lead stops first, the final gap is the smallest one and
       TTB = s_stop - T (>= the relative TTB of step 6, equal at t_x = t_l); else the relative
       motion stops first, while the lead moves, and step 6 is exact. Skipped (step 6 alone)
       when not closing, b >= A, or the lead moves and does not brake (b <= 0). Both forms fall
       with range, rise with neither closing speed nor b (property-tested against brute force).
    7. Brake confidence, piecewise linear and non-increasing in TTB::

           TTB >= fcw_lead_s: 0;  partial_lead_s: brake_confidence (0.6);  0: full_confidence
           (0.8);  <= -full_overshoot_s: 1

       so the policy's stages follow TTB: PREFILL a little before PARTIAL, PARTIAL (3..6 m/s^2,
       linear in c) from TTB = partial_lead_s, FULL (9 m/s^2) at the last moment TTB = 0.
       c_i = w_ov * c(TTB_i); the target is the candidate with the largest c_i; reason TTC, or
       CLOSING_ACCEL where a_eff > 0 made the difference.
    7b. Held threat: while the shown confidence is >= ttb_hold_confidence, a track's TTB may
       rise at most ttb_rise_per_s (s per s; it falls 1 s/s by itself; 1 = held at its minimum
       until the threat is no longer shown): TTB(t) <= TTB(t - dt) +
       (ttb_rise_per_s - 1) dt. Close ahead the box leaves the image (range and closing speed
       jump for a few frames), and once we brake the threat seems to go away because of our
       own braking; neither may release the brake at once.
    7c. Persistence scaled by the measured noise: vcas.motion measures per track how noisy its
       boxes are against the model, lambda = mean(d2^2) / (6 R_model) with d2 = z_k - 2 z_k-1
       + z_k-2 the second difference of three range (or box-scale) measurements in consecutive
       frames (white noise of variance R gives 6 R; a lead braking at 6 m/s^2 adds a_c dt^2 =
       7 mm at 30 fps, so a manoeuvre does not read as noise, as the filters' innovations
       would); lambda = max over the track's three filters, clipped to >= 1. The track's TTB
       (step 6, before 6b/7b) is the median over its last N frames of the TTB each predicts
       for now (TTB falls 1:1 with time)::

           TTB_7c(t) = median_{j < N} (TTB(t_j) - (t - t_j)),   no prediction = +inf
           N = min(2 ceil(k (sqrt(lambda) - 1)) + 1, ttb_median_max_frames,
               1 + floor(span / dt + 0.1)),
           k = ttb_median_frames_per_sigma, span = ttb_median_max_span_s (8/30 s), N odd
           (+ 0.1: a tenth of an interval of jitter, as in steps 1 and 8; 29.97 fps keeps 9)

       so N = 1 (the raw TTB) at the modelled noise, and a dip must last (N + 1) / 2 frames
       (5 at most: 0.17 s) to count; a steady fall is not delayed. (CCRm 30 km/h with 5 % box
       jitter: the closing acceleration read 3..11 m/s^2 for 0.4 s at 5..7 m and the brake came
       2.0 s before the limit; with the median 1.1 s. A longer window braked too late at 10 km/h.) The near zone's entry (6b) keeps the earlier of this and the
       near_entry_quantile (0.25) of the window: it is kept to the end, and a late one is a
       collision at 10 km/h. The window spans at most ttb_median_max_span_s (8/30 s) at the
       track's median frame interval (5 frames at 15 fps), and it guards only the start of a
       brake: once braking (c(t-1) >= brake_confidence) TTB_7c = min(TTB_7c, TTB(t)), so the
       escalation PARTIAL -> FULL is not delayed. The stds the filters report stay the model's (scaled by lambda, a
       real 2 m/s^2 deceleration at 20 m read insignificant under noise and the brake came too
       late: a collision, measured).
    8. Temporal: rise debounce c_deb(t) = min of the last N raw values (a single noisy frame
       cannot brake), N = min(debounce_frames, max(2, 1 + debounce_max_span_s / dt)) at the
       scorer's median frame interval dt: 3 frames at 30 fps, 2 at 15 fps, so the debounce
       delays a rise by the same 2/30 s that decision_delay_s budgets at any frame rate (a
       frame count delayed FULL by 0.2 s at 15 fps: CCRs 40 km/h collided at 5.3 km/h);
       release rate limit c(t) >= c(t-1) - release_rate_per_s * dt.
    9. Forward collision warning (``RiskAssessment.warning``, its own output): raw when a
       candidate with w_ov >= fcw_min_overlap_weight has TTB <= fcw_lead_s, its TTB computed with
       a_c only where significant (see below; no memory; its own median, step 7c, over its own
       raw TTBs), and its lateral
       position |y| <= ego_width_m / 2 + corridor_margin_m + fcw_target_half_width_m (a car
       passed in the next lane covers the near corridor in the image) (the time a driver
       needs, 1.2 s, plus partial_lead_s and a margin before the first brake request) and
       TTC_eff <= ttc_warn_s. Its evidence counts the measured noise (a driver warned by noise
       learns to ignore the warning): a_c counts only from z >= fcw_accel_min_sigma * sqrt(lambda)
       (1 sigma of the measured noise, lambda of step 7c), and
       only a track that was a candidate fcw_min_track_frames (10) frames in a row can warn (a
       young track's rate is its first noisy guess). On after fcw_debounce_frames raw frames in a row, or at once while
       the confidence is >= brake_confidence (a brake request always warns); off once neither
       has held for fcw_hold_s.
    9b. Headway (time gap) warning, with the ego's speed v_e >= fcw_headway_min_speed_mps
       (30 km/h): h = r / v_e; raw warning (the same in-path and track-age rules as step 9)
       once h < fcw_headway_s (1 s) has held fcw_headway_frames (10) frames in a row. A lead
       that brakes from a short gap leaves less than a driver's reaction time after its
       deceleration can be seen at all (CCRb 12 m / -6 m/s^2 at 50 km/h: the last moment is
       1.18 s after it starts to brake, the range filter sees it 0.6 s later), so only a
       warning before it brakes can lead the brake by 1.2 s there: the tailgating warning of
       production forward-collision cameras. Following at 2 s (fa-following-2s) never warns.
    No candidate / not closing -> confidence 0, no warning, valid True. Every step is monotone: a
    smaller range, a larger closing speed or acceleration never raises TTB nor lowers the
    confidence.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping

from vcas import risk_config as _config, risk_corridor as _corridor, risk_timing as _timing
from vcas.motion import ttc_kinematic_s
from vcas.types import RiskAssessment, RiskReason
# the stage's parts, re-exported here (``from vcas.risk import ...`` is the public path)
from vcas.risk_config import _INF, RiskConfig, TrackInfo
from vcas.risk_corridor import EgoCorridor  # noqa: F401  (re-exported)
from vcas.risk_timing import (brake_confidence_of_ttb, coast_frames_in_span,
                              debounce_frames_in_span, frame_interval_s, headway_s,
                              persistent_ttb_s, required_decel_now_mps2,
                              time_to_brake_lead_stops_s, time_to_brake_s, ttb_median_frames,
                              ttb_median_frames_in_span)

__all__ = ["PaperScorer", "RiskScorer", "SCORERS", "TtcScorer", "make_scorer",
           *_config.__all__, *_corridor.__all__, *_timing.__all__]


# -- scorers -------------------------------------------------------------------------------------
def _infos(infos) -> list[TrackInfo]:
    if isinstance(infos, Mapping):
        return list(infos.values())
    return list(infos)


class RiskScorer:
    """Base: ``assess(infos, timestamp_s, frame_index=0) -> RiskAssessment``; ``reset()``."""

    name = ""

    def __init__(self, config: RiskConfig = RiskConfig()) -> None:
        self.config = config
        self._ego_v: float | None = None  # the ego's speed (m/s) of the frame being assessed
        self._times: deque = deque(maxlen=5)  # the last frames' times: the frame interval
        self.frame_dt_s: float | None = None  # their median interval (None: fewer than two)

    def reset(self) -> None:
        self._times = deque(maxlen=5)
        self.frame_dt_s = None

    def candidates(self, infos: Iterable[TrackInfo]) -> list[TrackInfo]:
        """Tracks of a target role in the corridor, coasting at most max_coast_frames (and
        max_coast_s at the frame interval, step 1). Any other role is never a collision target,
        whatever its motion (see the module docstring)."""
        cfg = self.config
        roles = cfg.target_roles
        coast = coast_frames_in_span(self.frame_dt_s, cfg)
        return [i for i in infos if i.role in roles and i.in_corridor
                and i.time_since_update <= coast]

    def assess(self, infos, timestamp_s: float, frame_index: int = 0,
               ego_speed_mps: float | None = None) -> RiskAssessment:
        """``ego_speed_mps``: the ego's speed as the vehicle reports it (None: unknown; a value
        that is not a finite number >= 0 counts as unknown). Only the ``ttc`` scorer uses it
        (step 6c); without it every decision is the relative one."""
        if not math.isfinite(timestamp_s):
            return RiskAssessment.invalid(0.0, frame_index, self.name, "timestamp is not finite")
        v = ego_speed_mps
        self._ego_v = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) \
            and math.isfinite(v) and v >= 0 else None
        if not self._times or timestamp_s != self._times[-1]:
            if self._times and timestamp_s < self._times[-1]:  # time went back: a new recording
                self._times.clear()
            self._times.append(timestamp_s)
            self.frame_dt_s = frame_interval_s(self._times)
        return self._assess(self.candidates(_infos(infos)), timestamp_s, frame_index)

    def _assess(self, cands: list[TrackInfo], t: float, k: int) -> RiskAssessment:  # pragma: no cover
        raise NotImplementedError

    def invalid(self, timestamp_s: float, frame_index: int, why: str) -> RiskAssessment:
        self.reset()  # nothing learnt before bad input may leak into the next good frame
        return RiskAssessment.invalid(timestamp_s if math.isfinite(timestamp_s) else 0.0,
                                      frame_index, self.name, why)


class PaperScorer(RiskScorer):
    name = "paper"

    def _assess(self, cands, t, k):
        cfg = self.config
        near = [i for i in cands if i.brake_light == "on" and i.range_m is not None
                and i.range_m <= cfg.brake_light_near_m]
        if near:
            tgt = min(near, key=lambda i: i.range_m)
            return RiskAssessment(1.0, tgt.ttc_s, tgt.track_id, RiskReason.BRAKE_LIGHT_NEAR, True,
                                  t, k, self.name, {"range_m": tgt.range_m})
        best, best_c = None, 0.0
        for i in cands:
            if i.rel_accel is None:
                continue
            c = min(1.0, max(0.0, i.rel_accel / cfg.paper_accel_full_kmh))
            if c > best_c:
                best, best_c = i, c
        if best is None:
            return RiskAssessment(0.0, None, None, RiskReason.NONE, True, t, k, self.name,
                                  {"candidates": len(cands)})
        return RiskAssessment(best_c, best.ttc_s, best.track_id, RiskReason.ACCEL_TREND, True, t,
                              k, self.name, {"rel_accel": best.rel_accel, "candidates": len(cands)})


class TtcScorer(RiskScorer):
    name = "ttc"

    def __init__(self, config: RiskConfig = RiskConfig()) -> None:
        super().__init__(config)
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._raw: deque = deque(maxlen=self.config.debounce_frames)  # raw confidences
        self._last_c = 0.0
        self._last_t: float | None = None
        self._held: tuple = (None, None, RiskReason.NONE)  # target, ttc, reason behind _last_c
        self._fcw_run = 0  # raw warning frames in a row
        self._a_mem: dict[int, tuple[float, float]] = {}  # track -> (a_eff, time) step 2b
        self._ttb_mem: dict[int, tuple[float, float]] = {}  # track -> (TTB, time) step 7b
        self._near: dict[int, tuple[float, float]] = {}  # track -> (TTB, time) at entry, step 6b
        self._age: dict[int, int] = {}  # track -> frames in a row as a candidate (step 9)
        self._fcw_until: float | None = None  # the warning shows until this time
        self._hist: dict[int, tuple[deque, deque]] = {}  # track -> raw TTBs (brake, warning) 7c
        self._hw_run: dict[int, int] = {}  # track -> frames in a row below the headway (9b)

    @staticmethod
    def _ttc(r, rho, vc_fallback, a_eff, cv=True):
        """Steps 3-4: (TTC_eff, TTC at constant velocity, closing speed) from range and rate
        (``cv=False``: the constant-velocity TTC is not needed and not computed, None)."""
        if r is not None and rho is not None:
            vc = r * rho
        elif r is not None and vc_fallback is not None:
            vc = vc_fallback
        else:
            vc = None
        if r is not None and vc is not None:
            ttc = ttc_kinematic_s(r, vc, a_eff)
            ttc = None if math.isnan(ttc) else float(ttc)
            if not cv:
                return ttc, None, vc
            if a_eff == 0.0:
                return ttc, ttc, vc
            ttc_cv = ttc_kinematic_s(r, vc, 0.0)
            return ttc, None if math.isnan(ttc_cv) else float(ttc_cv), vc
        # no range: the (scale) rate alone, constant velocity
        t = (1.0 / rho) if rho is not None and rho > 0 else None
        return t, t, None

    def _ttb(self, r, vc, a, ttc):
        """Steps 6 and 6c (TTB) for one candidate; None when no collision is predicted."""
        cfg = self.config
        if ttc is None or ttc > cfg.ttc_warn_s:
            return None
        if r is None or vc is None:
            return ttc - cfg.brake_delay_s - cfg.no_range_brake_margin_s
        ttb = time_to_brake_s(r, vc, a, cfg.available_decel_mps2, cfg.brake_delay_s,
                              cfg.standstill_margin_m)
        if self._ego_v is not None and a > 0.0 and vc > 0.0:  # else step 6 alone (6c: None)
            ttb_stop = time_to_brake_lead_stops_s(r, vc, a, self._ego_v, cfg.available_decel_mps2,
                                                  cfg.brake_delay_s, cfg.standstill_margin_m)
            if ttb_stop is not None and ttb_stop > ttb:
                ttb = ttb_stop
        return None if ttb == math.inf else ttb

    def evaluate(self, info: TrackInfo, a_floor_mps2: float = 0.0, ttb_cap_s: float | None = None,
                 near_ttb_s: float | None = None, history: tuple | None = None
                 ) -> tuple[float, float | None, RiskReason, dict]:
        """Steps 1-7 for one candidate: (confidence, TTC_eff reported, reason, details). The
        decisions use the conservative closing rate (``details["ttb_s"]``, the time to brake),
        the reported TTC is the best estimate (no sigma margin), both with the closing
        acceleration. ``history``: (t_s, brake TTB deque, warning TTB deque) of the track,
        step 7c (the raw TTBs of this frame are appended); None: no persistence (raw TTB)."""
        cfg = self.config
        w_ov = min(1.0, info.corridor_overlap / cfg.corridor_full_overlap) ** 2
        a_meas = info.closing_accel_mps2
        a_std = info.closing_accel_std_mps2
        # decisions / reported TTC (only a significant a_c: z >= z1) / warning (z >= z_fcw)
        a_eff = a_rep = a_fcw = 0.0
        if a_meas is not None and a_std is not None and a_meas > 0:
            # closing faster only: a negative a_c is mostly our own braking, and counting it
            # would call the threat gone while the brake that makes it so is still needed.
            # Weighted by its significance z = a_c / sigma: 0 below min_sigma, all above
            # full_sigma, linear between (no jump of TTB when z crosses a threshold)
            z = a_meas / a_std if a_std > 0 else _INF
            lo, hi = cfg.closing_accel_min_sigma, cfg.closing_accel_full_sigma
            a_eff = a_meas * min(1.0, max(0.0, (z - lo) / (hi - lo)))
            a_rep = a_meas if z >= hi else 0.0
            # the warning's significance counts the measured noise (step 9): sigma times
            # sqrt(lambda) (a warning from noise is its failure mode; the brake keeps the model's
            # sigma: it must not come late for a lead that brakes for real)
            lam = info.noise_scale if info.noise_scale is not None and info.noise_scale > 1 else 1.0
            a_fcw = a_meas if z >= cfg.fcw_accel_min_sigma * math.sqrt(lam) else 0.0
        a_from_light = info.brake_light == "on" and cfg.brake_light_decel_mps2 > a_eff
        if a_from_light:
            a_eff = cfg.brake_light_decel_mps2
        a_rep = max(a_rep, cfg.brake_light_decel_mps2 if info.brake_light == "on" else 0.0)
        a_fcw = max(a_fcw, cfg.brake_light_decel_mps2 if info.brake_light == "on" else 0.0)
        a_eff = max(a_eff, a_floor_mps2)  # the lead's braking seen before ours masked it
        r = info.range_m
        # the closing rate rho = 1/TTC; for the decisions lowered by its uncertainty: a young or
        # noisy track has to show that it is closing before it counts. The reported TTC is the
        # best estimate (no margin).
        rho_best = None
        if info.rate_per_s is not None:
            rho_best = info.rate_per_s
        elif info.ttc_s is not None:
            rho_best = 1.0 / max(info.ttc_s, 1e-3)
        if ttb_cap_s is None and near_ttb_s is None and a_eff <= 0 and (rho_best is None or rho_best <= 0) and not (
                rho_best is None and r is not None and (info.closing_speed_mps or 0.0) > 0):
            # not closing and not closing faster: no collision predicted (the common case)
            if history is not None:
                history[1].append((None, history[0]))
                history[2].append((None, history[0]))
            return 0.0, None, RiskReason.NONE, {"a_eff_mps2": a_eff, "overlap_weight": w_ov,
                                                "brake_light_prior": a_from_light, "ttb_s": None,
                                                "ttb_fcw_s": None}
        rho = None if rho_best is None else rho_best - cfg.rate_sigma_margin * (
            info.rate_std_per_s or 0.0 if info.rate_per_s is not None else 0.0)
        ttc, ttc_cv, vc = self._ttc(r, rho, info.closing_speed_mps, a_eff)
        ttc_best = self._ttc(r, rho_best, info.closing_speed_mps, a_rep, False)[0]
        ttb = ttb_raw = self._ttb(r, vc, a_eff, ttc)
        n_med = 1
        if history is not None:  # step 7c: a dip must persist for half the window
            history[1].append((ttb, history[0]))
            n_med = ttb_median_frames_in_span(
                history[1], ttb_median_frames(info.noise_scale, cfg), cfg)
            ttb = persistent_ttb_s(history[1], history[0], n_med)
            if self._last_c >= cfg.brake_confidence and ttb_raw is not None:
                # already braking: the persistence guards the start of a brake against a dip
                # of noise, never its escalation (PARTIAL -> FULL waits for nothing)
                ttb = ttb_raw if ttb is None else min(ttb, ttb_raw)
        if ttb_cap_s is not None and (ttb is None or ttb > ttb_cap_s):
            ttb = ttb_cap_s  # step 7b: held while a threat is shown
        near_entry = (near_ttb_s is None and ttb is not None and r is not None and vc is not None
                      and vc > 0 and r <= cfg.near_range_m)
        if near_entry and history is not None and n_med > 1:
            # the entry's TTB is kept to the end: the earliest of the window (a late one is a
            # collision at low speed, where the last moment lies in the blind zone)
            low = persistent_ttb_s(history[1], history[0], n_med, cfg.near_entry_quantile)
            ttb = ttb if low is None else min(ttb, low)
        if near_ttb_s is not None:
            # step 6b: blind near zone, dead-reckoned from the entry; a measurement that puts
            # the last moment earlier still counts (never one that puts it later)
            ttb = near_ttb_s if ttb is None else min(near_ttb_s, ttb)
        # the warning (step 9) counts only a significant closing acceleration: a driver warned
        # by noise learns to ignore the warning
        if near_ttb_s is not None:
            ttb_fcw = ttb  # dead-reckoned: the brake's
        else:
            # its own raw TTB (with a_fcw) and its own median (step 7c): the brake's history
            # holds TTBs from accelerations the warning does not count
            fcw_raw = ttb_raw if a_fcw >= a_eff else self._ttb(
                r, vc, a_fcw, self._ttc(r, rho, info.closing_speed_mps, a_fcw, False)[0])
            ttb_fcw = fcw_raw
            if history is not None:
                history[2].append((fcw_raw, history[0]))
                ttb_fcw = persistent_ttb_s(history[2], history[0], n_med)
            if ttb_cap_s is not None and ttb is not None and (ttb_fcw is None or ttb_fcw > ttb):
                ttb_fcw = ttb  # held threat (step 7b): the warning holds with it
        c = w_ov * brake_confidence_of_ttb(ttb, cfg)
        a_req = None
        if r is not None and vc is not None:
            a_req = required_decel_now_mps2(r, vc, a_eff, cfg.brake_delay_s, cfg.standstill_margin_m)
        accel_matters = False
        if a_eff > 0 and c > 0:
            ttb_cv = self._ttb(r, vc, 0.0, ttc_cv)
            accel_matters = brake_confidence_of_ttb(ttb_cv, cfg) * w_ov < c - 1e-9
        reason = RiskReason.NONE if c <= 0 else (
            RiskReason.CLOSING_ACCEL if accel_matters else RiskReason.TTC)
        details = {"a_eff_mps2": a_eff, "a_req_mps2": a_req, "ttb_s": ttb, "ttb_fcw_s": ttb_fcw,
                   "ttb_raw_s": ttb_raw, "ttb_median_frames": n_med,
                   "near_entry": near_entry, "near": near_ttb_s is not None,
                   "overlap_weight": w_ov, "brake_light_prior": a_from_light,
                   "ttc_conservative_s": ttc}
        return float(min(1.0, max(0.0, c))), ttc_best, reason, details

    def _warning(self, raw: bool, c: float, t: float) -> bool:
        """Step 9: the forward collision warning's own debounce and hold."""
        cfg = self.config
        self._fcw_run = self._fcw_run + 1 if raw else 0
        if self._fcw_run >= cfg.fcw_debounce_frames or c >= cfg.brake_confidence:
            self._fcw_until = t + cfg.fcw_hold_s
        return self._fcw_until is not None and t <= self._fcw_until

    def _assess(self, cands, t, k):
        cfg = self.config
        best = (0.0, None, RiskReason.NONE, {}, None)
        fcw_raw, fcw_ttb, headway = False, None, None
        mem, rate = self._a_mem, cfg.closing_accel_release_mps3
        fcw_lateral_m = cfg.ego_width_m / 2 + cfg.corridor_margin_m + cfg.fcw_target_half_width_m
        for info in cands:
            a0, t0 = mem.get(info.track_id, (0.0, t))
            # only while braking: before, a_c is the lead's own and held noise would only warn
            floor = max(0.0, a0 - rate * max(0.0, t - t0)) \
                if self._last_c >= cfg.brake_confidence else 0.0
            held = self._ttb_mem.get(info.track_id) if self._last_c >= cfg.ttb_hold_confidence else None
            cap = None if held is None else held[0] + (cfg.ttb_rise_per_s - 1.0) * max(0.0, t - held[1])
            near = self._near.get(info.track_id)
            near_ttb = None if near is None else near[0] - max(0.0, t - near[1])
            hist = self._hist.get(info.track_id)
            if hist is None:
                m = cfg.ttb_median_max_frames
                hist = self._hist[info.track_id] = (deque(maxlen=m), deque(maxlen=m))
            c, ttc, reason, det = self.evaluate(info, floor, cap, near_ttb, (t, *hist))
            mem[info.track_id] = (det["a_eff_mps2"], t)
            if det.get("near_entry"):
                self._near[info.track_id] = (det["ttb_s"], t)
            if det.get("ttb_s") is not None:
                self._ttb_mem[info.track_id] = (det["ttb_s"], t)
            else:
                self._ttb_mem.pop(info.track_id, None)
            age = self._age[info.track_id] = self._age.get(info.track_id, 0) + 1
            ttb = det.get("ttb_fcw_s")
            in_path = age >= cfg.fcw_min_track_frames \
                and det["overlap_weight"] >= cfg.fcw_min_overlap_weight \
                and (info.lateral_m is None or abs(info.lateral_m) <= fcw_lateral_m)
            if ttb is not None and ttb <= cfg.fcw_lead_s and in_path:
                fcw_raw = True
                fcw_ttb = ttb if fcw_ttb is None else min(fcw_ttb, ttb)
            # 9b. headway: the time gap r / v_e below fcw_headway_s, fcw_headway_frames in a row
            gap = headway_s(info.range_m, self._ego_v, cfg)
            run = self._hw_run[info.track_id] = \
                self._hw_run.get(info.track_id, 0) + 1 if gap is not None and gap < cfg.fcw_headway_s else 0
            if run >= cfg.fcw_headway_frames and in_path:
                fcw_raw = True
                headway = gap if headway is None else min(headway, gap)
            if c > best[0] or (c == best[0] and c > 0 and ttc is not None
                               and (best[1] is None or ttc < best[1])):
                best = (c, ttc, reason, det, info)
        c_raw, ttc, reason, det, tgt = best
        for tid in [i for i in mem if mem[i][1] < t]:  # tracks no longer candidates
            del mem[tid]
            self._ttb_mem.pop(tid, None)
            self._near.pop(tid, None)
            self._age.pop(tid, None)
            self._hist.pop(tid, None)
            self._hw_run.pop(tid, None)
        # 8. temporal: rise debounce + release rate limit
        self._raw.append(c_raw)
        n_deb = debounce_frames_in_span(self.frame_dt_s, cfg)
        c_deb = min(list(self._raw)[-n_deb:]) if len(self._raw) >= n_deb else 0.0
        dt = 0.0 if self._last_t is None else max(0.0, t - self._last_t)
        c = max(c_deb, self._last_c - cfg.release_rate_per_s * dt)
        c = float(min(1.0, max(0.0, c)))
        self._last_c, self._last_t = c, t
        warning = self._warning(fcw_raw, c, t)
        if c <= 0.0:
            self._held = (None, None, RiskReason.NONE)
            return RiskAssessment(0.0, None if tgt is None else ttc,
                                  None if tgt is None else tgt.track_id, RiskReason.NONE, True, t,
                                  k, self.name, {"candidates": len(cands), "raw": c_raw,
                                                 "fcw_ttb_s": fcw_ttb, "headway_s": headway},
                                  warning)
        det = dict(det, candidates=len(cands), raw=c_raw, fcw_ttb_s=fcw_ttb, headway_s=headway)
        if c > c_deb + 1e-12 and self._held[0] is not None:
            # held up by the release limit: report what the confidence still stands for, with
            # that target's TTC of this frame (None once it is gone)
            target_id, _, reason = self._held
            same = [i for i in cands if i.track_id == target_id]
            ttc = self.evaluate(same[0])[1] if same else None
            det["held"] = True
        else:
            target_id = None if tgt is None else tgt.track_id
            if reason == RiskReason.NONE:
                reason = RiskReason.TTC
            self._held = (target_id, ttc, reason)
        return RiskAssessment(c, ttc, target_id, reason, True, t, k, self.name, det, warning)


SCORERS: dict[str, type[RiskScorer]] = {"ttc": TtcScorer, "paper": PaperScorer}


def make_scorer(name: str | None = None, config: RiskConfig = RiskConfig()) -> RiskScorer:
    """``"ttc"`` (default) or ``"paper"``; None takes ``config.scorer``. Unknown -> UserError."""
    from vcas.errors import UserError

    key = config.scorer if name is None else name
    cls = SCORERS.get(key)
    if cls is None:
        raise UserError(f"unknown risk scorer {key!r}: use one of {', '.join(SCORERS)}")
    return cls(config)
