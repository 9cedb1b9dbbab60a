"""The timing of the ttc scorer (:mod:`vcas.risk`, whose docstring gives the equations by step):
the deceleration a brake requested now must give, the time to brake (TTB) for a lead that keeps
braking or stops, the persistence of a TTB dip over time-bounded frame windows, the headway,
and the mapping of TTB to a brake confidence. Pure functions of numbers and a
:class:`~vcas.risk_config.RiskConfig`."""
from __future__ import annotations

import math
from collections.abc import Iterable

from vcas.risk_config import _INF, RiskConfig

__all__ = [
    "brake_confidence_of_ttb",
    "coast_frames_in_span",
    "debounce_frames_in_span",
    "frame_interval_s",
    "headway_s",
    "persistent_ttb_s",
    "required_decel_now_mps2",
    "time_to_brake_lead_stops_s",
    "time_to_brake_s",
    "ttb_median_frames",
    "ttb_median_frames_in_span",
]


def required_decel_now_mps2(range_m: float, closing_speed_mps: float, closing_accel_mps2: float,
                            delay_s: float, margin_m: float) -> float:
    """Step 5 of the ttc scorer: the deceleration a brake requested now must give once it acts
    (after ``delay_s``) to stop the relative motion ``margin_m`` short; inf when that is too late;
    0 when the relative motion stops by itself before the gap is gone."""
    r, v, a, T = float(range_m), float(closing_speed_mps), float(closing_accel_mps2), float(delay_s)
    vT = v + a * T
    rT = r - v * T - 0.5 * a * T * T
    if vT <= 0.0:
        # the relative motion has stopped (or never closed) by the time the brake acts; with
        # a <= 0 nothing more is needed, with a > 0 the lead still brakes: hold the gap
        return max(a, 0.0) if rT > margin_m else math.inf
    if rT <= margin_m:
        return math.inf
    return a + vT * vT / (2.0 * (rT - margin_m))


def time_to_brake_s(range_m: float, closing_speed_mps: float, closing_accel_mps2: float,
                    available_decel_mps2: float, delay_s: float, margin_m: float) -> float:
    """Step 6 of the ttc scorer: how long full braking at ``available_decel_mps2`` can still wait
    (TTB, s). +inf: no collision predicted; <= 0: the last moment has come (or passed)."""
    r, v, a = float(range_m), float(closing_speed_mps), float(closing_accel_mps2)
    A, T = float(available_decel_mps2), float(delay_s)
    B = A - a
    if B <= 0.0:
        # the lead brakes at least as hard as we can: only a relative motion that stops by
        # itself (never, with a >= A > 0) could save it; closing at all means too late
        return -T if (v > 0.0 or a > 0.0) else math.inf
    K = (2.0 * B * (r - margin_m) - v * v) / A
    disc = v * v + a * K
    if v >= 0.0:
        if v == 0.0 and a <= 0.0:
            return math.inf  # not closing and not closing faster
        if K <= 0.0:
            return -T
        if disc < 0.0:
            return math.inf  # closing, but the relative motion stops (a < 0) before D reaches 0
        den = v + math.sqrt(disc)
        if den <= 0.0:
            # v = 0 and a K underflowed to 0 (a denormal a): the root sqrt(K / a) is beyond any
            # float, i.e. no collision predicted, as for a = 0
            return math.inf
        return K / den - T
    # opening now: only a lead that brakes (a > 0) turns it round, at s0 = -v / a; the same
    # quadratic's larger root is the first one after s0
    if a <= 0.0:
        return math.inf
    if disc < 0.0:
        return -T  # the gap at the turn-round is below the margin already
    return (-v + math.sqrt(disc)) / a - T


def time_to_brake_lead_stops_s(range_m: float, closing_speed_mps: float, lead_decel_mps2: float,
                               ego_speed_mps: float, available_decel_mps2: float, delay_s: float,
                               margin_m: float) -> float | None:
    """Step 6c of the ttc scorer: TTB (s) when the lead comes to a stop before the relative motion
    would (the stopping-distance form, from the ego's own speed); None when the relative motion
    stops first (while the lead still moves: :func:`time_to_brake_s` is exact then), the target
    is not closing, or the lead does not brake. Never below what :func:`time_to_brake_s` gives
    for the same lead deceleration."""
    r, vc, b, A, T = range_m, closing_speed_mps, lead_decel_mps2, available_decel_mps2, delay_s
    if b < 0.0:
        b = 0.0
    if not vc > 0.0 or not b < A:
        return None
    ve = ego_speed_mps if ego_speed_mps > vc else vc  # the lead does not reverse: a low speed is no excuse
    vl = ve - vc
    if vl > 0.0 and b <= 0.0:
        return None  # a lead that does not brake never stops
    d_lead = vl * vl / (2.0 * b) if vl > 0.0 else 0.0
    s = (r - margin_m + d_lead - ve * ve / (2.0 * A)) / ve
    if not math.isfinite(s):
        return None  # a deceleration too small to stop the lead in any distance we know of
    if s <= 0.0:
        return s - T  # too late even for a brake acting now (both forms say so)
    t_lead = vl / b if vl > 0.0 else 0.0
    t_rel = (A * s + vc) / (A - b)  # relative standstill of that braking, were the lead still moving
    return s - T if t_rel >= t_lead else None


def ttb_median_frames(noise_scale: float | None, config: RiskConfig = RiskConfig()) -> int:
    """Step 7c: the number N (odd, 1..ttb_median_max_frames) of frames whose dead-reckoned TTBs
    a track's TTB is the median of, from the track's measured noise scale lambda (None: 1):
    N = 2 ceil(k (sqrt(lambda) - 1)) + 1; 1 (no filter) at or below the modelled noise."""
    cfg = config
    lam = 1.0 if noise_scale is None or not noise_scale > 1.0 else float(noise_scale)
    x = cfg.ttb_median_frames_per_sigma * (math.sqrt(min(lam, 1e6)) - 1.0)
    n = 2 * math.ceil(x - 1e-9) + 1
    top = cfg.ttb_median_max_frames if cfg.ttb_median_max_frames % 2 else cfg.ttb_median_max_frames - 1
    return max(1, min(n, top))


def ttb_median_frames_in_span(history: Iterable[tuple[float | None, float]], n_frames: int,
                              config: RiskConfig = RiskConfig()) -> int:
    """Step 7c: ``n_frames`` capped so that the window spans at most ``ttb_median_max_span_s``
    at the track's frame interval (the median interval of its recent entries (TTB_j, t_j)):
    N <= 1 + span / dt, odd. At 30 fps the 9 frames of the cap span 8/30 s, at 15 fps 5 frames
    the same time."""
    dt = frame_interval_s(tj for _, tj in list(history)[-max(2, n_frames):])
    if n_frames <= 1 or dt is None:
        return max(1, n_frames)
    # a tenth of an interval of jitter, as the other windows (a 29.97 fps camera keeps its 9)
    cap = 1 + _span_frames(config.ttb_median_max_span_s, dt)
    cap = cap if cap % 2 else cap - 1
    return max(1, min(n_frames, cap))


def frame_interval_s(times: Iterable[float]) -> float | None:
    """The median interval of increasing frame times (oldest first); None with fewer than two
    (steps 1 and 8 then use their frame counts as they are)."""
    ts = list(times)
    dts = sorted(b - a for a, b in zip(ts, ts[1:]) if b > a)
    return dts[(len(dts) - 1) // 2] if dts else None


def _span_frames(span_s: float, dt_s: float) -> int:
    """Whole frame intervals of ``dt_s`` in ``span_s``, allowing 10 % of an interval of jitter."""
    return int(span_s / dt_s + 0.1)


def coast_frames_in_span(dt_s: float | None, config: RiskConfig = RiskConfig()) -> int:
    """Step 1: a track may coast at most this many frames: max_coast_frames, capped at
    max_coast_s / dt (5 frames at 30 fps, 2 at 15 fps), so a predicted box is never scored for
    longer than 1/6 s at a lower frame rate."""
    n = config.max_coast_frames
    return n if dt_s is None else min(n, _span_frames(config.max_coast_s, dt_s))


def debounce_frames_in_span(dt_s: float | None, config: RiskConfig = RiskConfig()) -> int:
    """Step 8: the number N of raw confidences the rise debounce takes the minimum of:
    debounce_frames, capped at 1 + debounce_max_span_s / dt, but never below 2 frames (nor
    above debounce_frames): 3 at 30 fps, 2 at 15 fps and below."""
    n = config.debounce_frames
    if n <= 2 or dt_s is None:
        return n
    return max(2, min(n, 1 + _span_frames(config.debounce_max_span_s, dt_s)))


def persistent_ttb_s(history: Iterable[tuple[float | None, float]], t_s: float,
                     n_frames: int, quantile: float = 0.5) -> float | None:
    """Step 7c: the median over the last ``n_frames`` entries (TTB_j, t_j) of ``history``
    (oldest first) of TTB_j - (t_s - t_j), the TTB each frame predicts for now (TTB falls 1:1
    with time while the motion holds); None (no collision predicted) counts as +inf. With fewer
    entries, the median of those (the upper one of an even count). None when that is +inf.
    ``quantile``: another order statistic, the sorted value at index round(q (n - 1)) (0: the
    smallest; the near zone's entry takes near_entry_quantile, step 6b)."""
    h = list(history)[-n_frames:] if n_frames > 0 else []
    if not h:
        return None
    vals = sorted(_INF if v is None else v - (t_s - tj) for v, tj in h)
    m = vals[min(len(vals) - 1, max(0, int(quantile * (len(vals) - 1) + 0.5)))]
    return None if m == _INF else m


def headway_s(range_m: float | None, ego_speed_mps: float | None,
              config: RiskConfig = RiskConfig()) -> float | None:
    """Step 9b: the time gap r / v_e (s) to an object ahead; None without a range or an ego
    speed, or below fcw_headway_min_speed_mps (no headway warning in slow traffic)."""
    if range_m is None or ego_speed_mps is None or not ego_speed_mps >= config.fcw_headway_min_speed_mps:
        return None
    return max(0.0, range_m) / ego_speed_mps


def brake_confidence_of_ttb(ttb_s: float | None, config: RiskConfig = RiskConfig()) -> float:
    """Step 7 of the ttc scorer: piecewise linear, non-increasing in TTB; None/NaN -> 0."""
    cfg = config
    if ttb_s is None or ttb_s != ttb_s:
        return 0.0
    t = float(ttb_s)
    if t >= cfg.fcw_lead_s:
        return 0.0
    if t >= cfg.partial_lead_s:
        return cfg.brake_confidence * (cfg.fcw_lead_s - t) / (cfg.fcw_lead_s - cfg.partial_lead_s)
    if t >= 0.0:
        return cfg.full_confidence - (cfg.full_confidence - cfg.brake_confidence) * t / cfg.partial_lead_s
    if t <= -cfg.full_overshoot_s:
        return 1.0
    return cfg.full_confidence + (1.0 - cfg.full_confidence) * (-t) / cfg.full_overshoot_s
