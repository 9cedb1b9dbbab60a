"""Configuration and per-track input of the risk stage (:mod:`vcas.risk`): :class:`RiskConfig`
(``[risk]`` in the config file) and :class:`TrackInfo`, what the back end hands the scorer for
each track and frame. The equations these numbers enter are the docstring of :mod:`vcas.risk`."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from vcas.types import DETECTION_ROLES, INDICATORS

__all__ = ["RiskConfig", "TrackInfo"]


_SCORER_NAMES = ("ttc", "paper")


@dataclass(frozen=True, slots=True)
class RiskConfig:
    """Numbers of the risk stage ([risk] in the config file)."""

    scorer: str = "ttc"  # "ttc" | "paper"
    ego_width_m: float = 1.8
    corridor_margin_m: float = 0.3  # added on each side of the ego width
    corridor_min_range_m: float = 0.0  # from the front bumper
    corridor_max_range_m: float = 60.0
    corridor_min_overlap: float = 0.1  # fraction of the box bottom edge inside: in_corridor
    corridor_full_overlap: float = 0.3  # overlap giving full weight (ttc scorer)
    max_coast_frames: int = 5  # a track unmatched for longer is not scored ...
    max_coast_s: float = 5.0 / 30.0  # ... nor one unmatched for longer than this (step 1)
    # detector roles that can be a collision target ("vehicle", "pedestrian"); "other" never is
    target_roles: tuple[str, ...] = ("vehicle", "pedestrian")
    # ttc scorer: last-moment braking (module docstring, steps 4-7)
    ttc_warn_s: float = 3.5  # no brake and no warning while TTC_eff is above this
    brake_confidence: float = 0.6  # the paper's 60 % brake threshold (= the policy's PARTIAL)
    full_confidence: float = 0.8  # confidence at the last moment, TTB = 0 (= the policy's FULL)
    available_decel_mps2: float = 9.0  # A: what the brakes give (the policy's FULL request)
    decision_delay_s: float = 0.12  # capture -> request on the bus: 50 ms pipeline + debounce
    brake_dead_time_s: float = 0.03  # actuator dead time (../shared/REFERENCE.md: 20..50 ms)
    brake_lag_s: float = 0.12  # actuator first-order lag tau (pressure build-up)
    brake_ramp_s: float = 0.045  # half the policy's jerk-limited rise to A (9 / 100 m/s^3)
    standstill_margin_m: float = 0.5  # gap to keep when stopped
    partial_lead_s: float = 0.2  # PARTIAL this long before the last moment (staging)
    # step 6b: closer than this the box bottom leaves the image (default rig) and range and
    # closing speed become unreliable: a closing in-path object's TTB is dead-reckoned here
    near_range_m: float = 4.5  # step 6b: the TTB is dead-reckoned from here on
    ttb_hold_confidence: float = 0.4  # step 7b: from this shown confidence on, TTB is held ...
    ttb_rise_per_s: float = 1.0  # ... and may rise at most this fast (1: held at its minimum)
    full_overshoot_s: float = 0.25  # confidence 1 this long after the last moment
    no_range_brake_margin_s: float = 0.8  # without a range: TTB = TTC_eff - T - this
    fcw_lead_s: float = 2.4  # warning at TTB <= this: 1.2 s driver reaction + partial lead
    fcw_min_overlap_weight: float = 1.0  # a candidate must be at least this much in the path
    # ... and its centre within the corridor's half width plus this (a car passed in the next
    # lane, cut by the tile edge, can cover the near corridor in the image)
    fcw_target_half_width_m: float = 0.45
    fcw_debounce_frames: int = 2  # raw warning frames in a row before it shows
    # the warning counts a closing acceleration from this many std, the std times sqrt(lambda),
    # the measured noise (vcas.motion): a driver warned by noise learns to ignore the warning
    # (2 model stds were needed before the noise was measured; 1 misses less of a real lead
    # deceleration: CCRb 40 m / -6 m/s^2 warns 1.53 s before the brake, was 0.8 s)
    fcw_accel_min_sigma: float = 1.0
    # ... and only from a track scored this many frames in a row (a young track's closing rate
    # is its first noisy guess; 10 frames = 0.33 s at 30 fps)
    fcw_min_track_frames: int = 10
    fcw_hold_s: float = 1.0  # the warning stays this long after its last cause
    # step 9b: headway (time gap r / v_e) warning, with the ego speed known, above this speed
    fcw_headway_s: float = 1.0  # warn at a time gap below this (s) ...
    fcw_headway_frames: int = 10  # ... held this many frames in a row ...
    fcw_headway_min_speed_mps: float = 8.34  # ... at an ego speed of at least this (30 km/h)
    # step 7c: a track's TTB is the median of its last N dead-reckoned TTBs, N odd, growing
    # with the track's measured noise lambda: N = 2 ceil(k (sqrt(lambda) - 1)) + 1
    ttb_median_frames_per_sigma: float = 3.0  # k
    ttb_median_max_frames: int = 9  # N at most (a real step of TTB waits (N + 1) / 2 frames)
    # ... and the window spans at most this long (8 frame intervals at 30 fps): at a lower frame
    # rate it holds fewer frames, so a real step of TTB never waits longer than at 30 fps
    ttb_median_max_span_s: float = 8.0 / 30.0
    # step 6b with 7c: the near zone's entry TTB is this quantile of the window (not its median:
    # it is kept to the end, and a late one is a collision at low speed)
    near_entry_quantile: float = 0.25
    closing_accel_min_sigma: float = 0.3  # a_c counts from this many std ...
    closing_accel_full_sigma: float = 1.0  # ... fully from this many (linear between)
    closing_accel_release_mps3: float = 2.0  # a_eff seen falls at most this fast (step 2b)
    rate_sigma_margin: float = 1.0  # closing rate used = rho - this many std (young tracks wait)
    brake_light_decel_mps2: float = 2.0  # assumed closing acceleration behind a lit brake light
    debounce_frames: int = 3  # rise debounce: at most this many frames (step 8) ...
    # ... spanning at most this long (2 frame intervals at 30 fps), and at least 2 frames
    debounce_max_span_s: float = 2.0 / 30.0
    release_rate_per_s: float = 2.0  # confidence may fall at most this much per second
    # paper scorer
    paper_accel_full_kmh: float = 5.0  # Eq. 3 value (km/h, see vcas.motion) giving confidence 1
    brake_light_near_m: float = 10.0  # brake light on within this range -> emergency

    def __post_init__(self) -> None:
        if self.scorer not in _SCORER_NAMES:
            raise ValueError(f"scorer must be one of {', '.join(_SCORER_NAMES)}, got {self.scorer!r}")
        roles = tuple(self.target_roles) if isinstance(self.target_roles, (list, tuple)) else None
        if not roles or any(r not in ("vehicle", "pedestrian") for r in roles):
            raise ValueError(f"target_roles must be a non-empty list of 'vehicle', 'pedestrian', "
                             f"got {self.target_roles!r}")
        object.__setattr__(self, "target_roles", roles)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("scorer", "target_roles"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
        if self.ego_width_m <= 0 or self.corridor_margin_m < 0:
            raise ValueError("ego_width_m must be > 0 and corridor_margin_m >= 0")
        if not 0 <= self.corridor_min_range_m < self.corridor_max_range_m:
            raise ValueError("need 0 <= corridor_min_range_m < corridor_max_range_m")
        if not 0 < self.corridor_min_overlap <= self.corridor_full_overlap <= 1:
            raise ValueError("need 0 < corridor_min_overlap <= corridor_full_overlap <= 1")
        if not 0 < self.brake_confidence < self.full_confidence < 1:
            raise ValueError("need 0 < brake_confidence < full_confidence < 1, got "
                             f"{self.brake_confidence}, {self.full_confidence}")
        if not 0 < self.partial_lead_s < self.fcw_lead_s:
            raise ValueError("need 0 < partial_lead_s < fcw_lead_s, got "
                             f"{self.partial_lead_s}, {self.fcw_lead_s}")
        if not 0 <= self.near_entry_quantile <= 0.5:
            raise ValueError("near_entry_quantile must lie in [0, 0.5]")
        if not 0 <= self.closing_accel_min_sigma < self.closing_accel_full_sigma:
            raise ValueError("need 0 <= closing_accel_min_sigma < closing_accel_full_sigma")
        if self.fcw_accel_min_sigma < 0:
            raise ValueError("fcw_accel_min_sigma must be >= 0")
        if not 0 <= self.fcw_min_overlap_weight <= 1:
            raise ValueError("fcw_min_overlap_weight must lie in [0, 1]")
        for k in ("available_decel_mps2", "paper_accel_full_kmh", "release_rate_per_s",
                  "ttc_warn_s", "full_overshoot_s", "closing_accel_release_mps3",
                  "ttb_hold_confidence", "ttb_rise_per_s", "near_range_m"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be > 0")
        for k in ("decision_delay_s", "brake_dead_time_s", "brake_lag_s", "brake_ramp_s",
                  "standstill_margin_m", "brake_light_decel_mps2", "brake_light_near_m",
                  "rate_sigma_margin", "no_range_brake_margin_s", "fcw_hold_s",
                  "fcw_target_half_width_m", "fcw_headway_s", "fcw_headway_min_speed_mps",
                  "ttb_median_frames_per_sigma", "ttb_median_max_span_s", "debounce_max_span_s",
                  "max_coast_s"):
            if getattr(self, k) < 0:
                raise ValueError(f"{k} must be >= 0")
        for k, lo in (("max_coast_frames", 0), ("debounce_frames", 1), ("fcw_debounce_frames", 1),
                      ("fcw_min_track_frames", 1), ("fcw_headway_frames", 1),
                      ("ttb_median_max_frames", 1)):
            if isinstance(getattr(self, k), bool) or not isinstance(getattr(self, k), int) \
                    or getattr(self, k) < lo:
                raise ValueError(f"{k} must be an integer >= {lo}")

    @property
    def brake_delay_s(self) -> float:
        """T: capture -> the brake acts as if fully applied (module docstring)."""
        return self.decision_delay_s + self.brake_dead_time_s + self.brake_lag_s + self.brake_ramp_s


def _opt(v, name: str, lo: float | None = None) -> None:
    if v is None:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{name} must be None or finite, got {v!r}")
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo}, got {v!r}")


_INF = math.inf
_TI_SIGNED = ("speed_kmh", "rel_accel", "closing_speed_mps", "lateral_m", "closing_accel_mps2",
              "rate_per_s", "range_m")
_TI_NONNEG = ("ttc_s", "ttc_scale_s", "ttc_range_s", "closing_accel_std_mps2", "range_std_m",
              "rate_std_per_s", "noise_scale")


@dataclass(frozen=True, slots=True)
class TrackInfo:
    """Per-track motion, corridor and brake light of one frame (None = unknown)."""

    track_id: int
    camera_id: int
    speed_kmh: float | None = None  # Eq. 2
    rel_accel: float | None = None  # Eq. 3 (km/h; see vcas.motion.paper_relative_acceleration)
    ttc_s: float | None = None  # fused constant-velocity TTC (scale + range)
    range_m: float | None = None  # longitudinal, front bumper to the object's rear
    closing_speed_mps: float | None = None  # + approaching
    lateral_m: float | None = None  # + left
    in_corridor: bool = False
    brake_light: str = "unknown"  # "on" | "off" | "unknown"
    brake_light_score: float = 0.0
    indicator: str = "none"  # a blinking turn indicator: "left" | "right" | "hazard" | "none"
    closing_accel_mps2: float | None = None  # + closing faster
    closing_accel_std_mps2: float | None = None
    corridor_overlap: float = 0.0  # 0..1
    ttc_scale_s: float | None = None  # scale-change cue alone
    ttc_range_s: float | None = None  # range / closing speed cue alone
    range_std_m: float | None = None
    time_since_update: int = 0  # frames the track has been coasting
    rate_per_s: float | None = None  # fused closing rate rho = 1 / TTC (+ closing)
    rate_std_per_s: float | None = None
    # measured / modelled noise of the track's boxes (vcas.motion: the largest of its range and
    # two scale filters, lambda >= 1; None: unknown = 1)
    noise_scale: float | None = None
    # what the track is (vcas.types.DETECTION_ROLES); RiskConfig.target_roles can be targets
    role: str = "vehicle"

    def __post_init__(self) -> None:
        # one cheap pass over the optional numbers (built per track and frame); the slow path
        # with the field name only when something is wrong
        for v in (self.speed_kmh, self.rel_accel, self.closing_speed_mps, self.lateral_m,
                  self.closing_accel_mps2, self.rate_per_s, self.range_m):
            if v is not None and not (type(v) is float and -_INF < v < _INF):
                for k in _TI_SIGNED:
                    _opt(getattr(self, k), k)
        for v in (self.ttc_s, self.ttc_scale_s, self.ttc_range_s, self.closing_accel_std_mps2,
                  self.range_std_m, self.rate_std_per_s, self.noise_scale):
            if v is not None and not (type(v) is float and 0.0 <= v < _INF):
                for k in _TI_NONNEG:
                    _opt(getattr(self, k), k, 0.0)
        if self.brake_light not in ("on", "off", "unknown"):
            raise ValueError(f"brake_light must be on/off/unknown, got {self.brake_light!r}")
        if not (math.isfinite(self.brake_light_score) and 0 <= self.brake_light_score <= 1):
            raise ValueError("brake_light_score must lie in [0, 1]")
        if self.indicator not in INDICATORS:
            raise ValueError(f"indicator must be one of {', '.join(INDICATORS)}, got "
                             f"{self.indicator!r}")
        if not (math.isfinite(self.corridor_overlap) and 0 <= self.corridor_overlap <= 1):
            raise ValueError("corridor_overlap must lie in [0, 1]")
        if self.time_since_update < 0:
            raise ValueError("time_since_update must be >= 0")
        if self.role not in DETECTION_ROLES:
            raise ValueError(f"role must be one of {', '.join(map(repr, DETECTION_ROLES))}, "
                             f"got {self.role!r}")
