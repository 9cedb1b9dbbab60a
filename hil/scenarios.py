"""HIL scenarios as data: Euro NCAP AEB car-to-car tests and false-activation cases.

Where this sits: the first input of the closed-loop bench. A :class:`Scenario` says, with units,
how the ego vehicle (the vehicle under test, VUT) and one target vehicle start and move; the
world model (:mod:`hil.world`) turns it into trajectories, everything downstream is the real
perception and actuation code. Nothing here depends on a stage.

Euro NCAP AEB Car-to-Car (protocol v3.0.2, figures from ../shared/REFERENCE.md):

    CCRs  ego 10..50 km/h in 5 km/h steps, target stationary
    CCRm  ego 30..80 km/h in 5 km/h steps, target 20 km/h
    CCRb  ego and target 50 km/h, gap 12 or 40 m, target decelerates at 2 or 6 m/s^2
    overlap -75, -50, 50, 75, 100 %; a CCRs/CCRm run starts at TTC 4 s:
        gap_0 = (v_ego - v_target) * ttc_start_s

Overlap convention (documented, used by the world and the sensors): ``overlap_pct`` is the part
of the ego's width covered by the target. 100 % = centred; a positive value shifts the target to
the ego's right (-y), a negative one to its left (+y):

    target_y = lane_offset_m - sign(overlap) * (1 - |overlap| / 100) * ego_width_m

False-activation cases (``expect_brake=False``): no PARTIAL or FULL brake request may appear on
the bus (warnings are allowed and counted).

Parameters are overridden by name with :func:`apply_overrides` (``--set key=value``): values are
parsed to the field's type, unknown keys are rejected with the list of valid ones.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from dataclasses import dataclass, replace

from vcas.errors import UserError

__all__ = [
    "EGO_WIDTH_M",
    "LANE_WIDTH_M",
    "SCENARIOS",
    "Scenario",
    "ScenarioError",
    "apply_overrides",
    "count_distinct",
    "distinct_groups",
    "euro_ncap_matrix",
    "get_scenario",
    "lateral_offset_m",
    "motion_signature",
    "night_matrix",
    "parse_assignments",
    "settable_keys",
]

LANE_WIDTH_M = 3.5
EGO_WIDTH_M = 1.8
TARGET_WIDTH_M = 1.8  # Euro NCAP Global Vehicle Target is about 1.8 m wide
OVERLAPS_PCT = (-75.0, -50.0, 50.0, 75.0, 100.0)


class ScenarioError(UserError):
    """Unknown scenario, unknown parameter or a value that does not parse."""


@dataclass(frozen=True, slots=True)
class Scenario:
    """One closed-loop test. Times are seconds from the start of the run."""

    name: str
    family: str  # "CCRs" | "CCRm" | "CCRb" | "false-activation"
    description: str
    ego_speed_kmh: float
    target_speed_kmh: float = 0.0
    overlap_pct: float = 100.0  # part of the ego width covered by the target, sign = side
    lane_offset_m: float = 0.0  # centre of the target's lane, +left (3.5 = the next lane left)
    ttc_start_s: float = 4.0  # start gap = closing speed * ttc_start_s (unless gap_m/headway_s)
    gap_m: float | None = None  # explicit start gap (target rear to ego front bumper, may be < 0
    #                             beside us in another lane); None = from headway_s / ttc_start_s
    headway_s: float = 0.0  # start gap = headway_s * ego speed when > 0
    target_accel_mps2: float = 0.0  # target longitudinal acceleration, negative = braking
    target_accel_at_s: float = 0.0  # when that acceleration starts
    target_final_speed_kmh: float = -1.0  # acceleration stops at this speed; -1 = 0 / no limit
    lane_change_at_s: float = -1.0  # target starts a lateral move; -1 = never
    lane_change_m: float = 0.0  # lateral displacement of that move, +left
    lane_change_duration_s: float = 2.5
    accel_pedal_pct: float = 0.0  # driver accelerator pedal sent in VEHICLE_DYNAMICS
    # nominal run length. A false-activation case (expect_brake False) stops here. An AEB test
    # stops settle_s after its outcome is decided (contact, ego stopped, CCRm slowed to the
    # target), at the latest here, unless the ego is still closing on the target at duration_s:
    # then it is followed until decided, at most BenchConfig.overrun_max_s (30 s) more, and
    # reported decided=False if cut (so a short duration_s does not cut an AEB test short)
    duration_s: float = 10.0
    expect_brake: bool = True  # False: a false-activation case, no brake request allowed
    # light: True = at night. The render sensor draws a night scene (dark road and body lit by
    # the ego's low beams, tail lamps always lit, brake lamps and CHMSL brighter, an oncoming
    # car's headlights as glare) and every sensor's detector model adds its night box noise
    # and dropouts (hil.sensors.SensorConfig.night_*)
    night: bool = False
    # the target's turn indicators are red and share its tail lamps (as on many US cars): the
    # lamp of the indicated side flashes at brake-lamp brightness instead of an amber lamp
    # below it (render sensor; True matters only in runs with a lane change)
    red_indicators: bool = False

    def __post_init__(self) -> None:
        def finite(k):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ScenarioError(f"scenario {self.name}: {k} must be a finite number, got {v!r}")
            return v

        for k in ("ego_speed_kmh", "target_speed_kmh", "overlap_pct", "lane_offset_m",
                  "ttc_start_s", "headway_s", "target_accel_mps2", "target_accel_at_s",
                  "target_final_speed_kmh", "lane_change_at_s", "lane_change_m",
                  "lane_change_duration_s", "accel_pedal_pct", "duration_s"):
            finite(k)
        if not 0 < self.ego_speed_kmh <= 200:
            raise ScenarioError(f"scenario {self.name}: ego_speed_kmh must lie in (0, 200]")
        if not 0 <= self.target_speed_kmh <= 200:
            raise ScenarioError(f"scenario {self.name}: target_speed_kmh must lie in [0, 200]")
        if not (-100 <= self.overlap_pct <= 100) or abs(self.overlap_pct) < 1:
            raise ScenarioError(f"scenario {self.name}: overlap_pct must lie in -100..-1 or 1..100")
        if self.gap_m is not None:
            finite("gap_m")
        if self.headway_s < 0 or self.ttc_start_s <= 0:
            raise ScenarioError(f"scenario {self.name}: headway_s must be >= 0, ttc_start_s > 0")
        if not 0.5 <= self.duration_s <= 120:
            raise ScenarioError(f"scenario {self.name}: duration_s must lie in 0.5..120")
        if self.lane_change_duration_s <= 0:
            raise ScenarioError(f"scenario {self.name}: lane_change_duration_s must be > 0")
        if not 0 <= self.accel_pedal_pct <= 100:
            raise ScenarioError(f"scenario {self.name}: accel_pedal_pct must lie in 0..100")
        in_lane = abs(self.target_start_y_m) < (EGO_WIDTH_M + TARGET_WIDTH_M) / 2
        if in_lane and self.start_gap_m <= 0.5:
            raise ScenarioError(
                f"scenario {self.name}: the start gap in the ego's path is {self.start_gap_m:.2f} m"
                " (> 0.5 m needed); without closing speed give gap_m or headway_s")

    # -- derived start conditions ----------------------------------------------------------
    @property
    def ego_speed_mps(self) -> float:
        return self.ego_speed_kmh / 3.6

    @property
    def target_speed_mps(self) -> float:
        return self.target_speed_kmh / 3.6

    @property
    def start_gap_m(self) -> float:
        """Longitudinal gap at t = 0 (target rear bumper minus ego front bumper)."""
        if self.gap_m is not None:
            return self.gap_m
        if self.headway_s > 0:
            return self.headway_s * self.ego_speed_mps
        return (self.ego_speed_mps - self.target_speed_mps) * self.ttc_start_s

    @property
    def target_start_y_m(self) -> float:
        """Lateral position of the target's centre at t = 0 (vehicle frame, +left)."""
        return self.lane_offset_m + lateral_offset_m(self.overlap_pct)

    @property
    def scored(self) -> bool:
        return self.family in ("CCRs", "CCRm", "CCRb")

    def parameters(self) -> dict[str, typing.Any]:
        """The settable parameters and their values (``--set`` keys)."""
        return {k: getattr(self, k) for k in settable_keys()}


def lateral_offset_m(overlap_pct: float, width_m: float = EGO_WIDTH_M) -> float:
    """Where an ``overlap_pct`` puts the target's centre relative to the ego's (+left):
    ``(1 - |overlap|/100) * width`` to the right for a positive overlap, to the left for a
    negative one; 100 % is centred. The two footprints then share ``|overlap| %`` of the ego's
    width: at +-50 % the target's inner edge is on the ego's centre line."""
    return -math.copysign((1.0 - abs(overlap_pct) / 100.0) * width_m, overlap_pct)


def _target_final_kmh(s: "Scenario") -> float:
    """The target's speed once its scripted acceleration is over (km/h; inf: no limit)."""
    a = s.target_accel_mps2
    if a == 0:
        return s.target_speed_kmh
    if a < 0:
        return max(s.target_final_speed_kmh, 0.0)
    return s.target_final_speed_kmh if s.target_final_speed_kmh >= 0 else math.inf


def motion_signature(s: "Scenario") -> tuple:
    """What the closed loop can tell apart between two runs; equal signatures are the same test.

    The camera sees only the target relative to the ego, so the absolute speeds cancel out
    (a Galilean shift). The ECU does see EGO_SPEED (it honours a new request only above its
    5 km/h arming speed), but the policy holds a brake in force to standstill, so that band never
    decides a run: CCRm at v runs exactly as CCRs at v - 20 km/h (same first brake TTC, same
    final gap; tests/test_hil_overlap.py runs the pair). The signature: relative speed, start
    gap, the target's speed profile (acceleration, when, by how much), its lateral geometry
    (overlap, lane offset, lane change), the driver's pedal, the run's kind,
    (false-activation cases, where it is a hard stop) its length, day or night (another
    image, another detector model) and the colour of the target's indicators where it changes
    lanes (another image).
    """
    final = _target_final_kmh(s)
    r6 = lambda x: round(x, 6)  # noqa: E731 - the same number typed two ways
    lane = (r6(s.lane_change_at_s), r6(s.lane_change_m), r6(s.lane_change_duration_s)) \
        if s.lane_change_at_s >= 0 else None
    return (r6(s.ego_speed_kmh - s.target_speed_kmh), r6(s.start_gap_m),
            r6(s.target_accel_mps2), r6(s.target_accel_at_s) if s.target_accel_mps2 else 0.0,
            r6(final - s.target_speed_kmh) if math.isfinite(final) else math.inf,
            r6(s.target_start_y_m), lane, r6(s.accel_pedal_pct),
            None if s.expect_brake else r6(s.duration_s), s.expect_brake, s.night,
            s.red_indicators and lane is not None)


def distinct_groups(scenarios: typing.Iterable["Scenario"]) -> list[list["Scenario"]]:
    """The runs grouped by :func:`motion_signature`, in first-seen order: one group per
    distinct test, a group of more than one lists runs that repeat each other."""
    groups: dict[tuple, list[Scenario]] = {}
    for s in scenarios:
        groups.setdefault(motion_signature(s), []).append(s)
    return list(groups.values())


def count_distinct(scenarios: typing.Iterable["Scenario"]) -> int:
    """How many distinct tests a suite holds (runs with equal :func:`motion_signature` once)."""
    return len(distinct_groups(scenarios))


def settable_keys() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(Scenario)
                 if f.name not in ("name", "family", "description"))


# -- the catalogue ------------------------------------------------------------------------------
def _ccrs(ego_kmh: float = 40.0, overlap_pct: float = 100.0) -> Scenario:
    return Scenario(
        name="ccrs", family="CCRs",
        description="Car-to-Car Rear stationary: ego approaches a stationary car, start at TTC 4 s",
        ego_speed_kmh=ego_kmh, target_speed_kmh=0.0, overlap_pct=overlap_pct, duration_s=8.0)


def _ccrm(ego_kmh: float = 50.0, overlap_pct: float = 100.0) -> Scenario:
    return Scenario(
        name="ccrm", family="CCRm",
        description="Car-to-Car Rear moving: ego approaches a car driving at 20 km/h, start at TTC 4 s",
        ego_speed_kmh=ego_kmh, target_speed_kmh=20.0, overlap_pct=overlap_pct, duration_s=9.0)


def _ccrb(gap_m: float = 12.0, decel_mps2: float = 6.0, overlap_pct: float = 100.0) -> Scenario:
    return Scenario(
        name="ccrb", family="CCRb",
        description="Car-to-Car Rear braking: both at 50 km/h, the target brakes hard after 1 s",
        ego_speed_kmh=50.0, target_speed_kmh=50.0, gap_m=gap_m, overlap_pct=overlap_pct,
        target_accel_mps2=-decel_mps2, target_accel_at_s=1.0, duration_s=9.0)


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    _ccrs(),
    _ccrm(),
    _ccrb(),
    Scenario(
        name="fa-lead-pulling-away", family="false-activation",
        description="lead 15 m ahead at 50 km/h accelerates away at 2 m/s^2 to 80 km/h",
        ego_speed_kmh=50.0, target_speed_kmh=50.0, gap_m=15.0, target_accel_mps2=2.0,
        target_accel_at_s=0.5, target_final_speed_kmh=80.0, duration_s=7.0, expect_brake=False),
    Scenario(
        name="fa-stationary-next-lane", family="false-activation",
        description="stationary car in the next lane to the right, passed at 50 km/h",
        ego_speed_kmh=50.0, target_speed_kmh=0.0, gap_m=60.0, lane_offset_m=-LANE_WIDTH_M,
        duration_s=6.0, expect_brake=False),
    Scenario(
        name="fa-overtaking-next-lane", family="false-activation",
        description="a car at 80 km/h overtakes in the next lane to the left (starts beside us)",
        ego_speed_kmh=50.0, target_speed_kmh=80.0, gap_m=-6.0, lane_offset_m=LANE_WIDTH_M,
        duration_s=6.0, expect_brake=False),
    Scenario(
        name="fa-lead-cut-out", family="false-activation",
        description="lead at 30 km/h, 40 m ahead, changes to the left lane in 2.5 s from t = 0.5 s",
        ego_speed_kmh=50.0, target_speed_kmh=30.0, gap_m=40.0, lane_change_at_s=0.5,
        lane_change_m=LANE_WIDTH_M, lane_change_duration_s=2.5, duration_s=7.0,
        expect_brake=False),
    Scenario(
        name="fa-following-2s", family="false-activation",
        description="following a car at 2 s headway, both at 50 km/h",
        ego_speed_kmh=50.0, target_speed_kmh=50.0, headway_s=2.0, duration_s=8.0,
        expect_brake=False),
    Scenario(
        name="fa-lead-gentle-brake", family="false-activation",
        description="lead at 2 s headway brakes gently (1 m/s^2, brake lights on) from 50 to "
                    "40 km/h; the gap stays above 14 m (TTC > 5 s)",
        ego_speed_kmh=50.0, target_speed_kmh=50.0, headway_s=2.0, target_accel_mps2=-1.0,
        target_accel_at_s=1.0, target_final_speed_kmh=40.0, duration_s=7.0, expect_brake=False),
)}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        close = difflib.get_close_matches(name, list(SCENARIOS), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ScenarioError(f"unknown scenario '{name}'{hint}; known: {', '.join(SCENARIOS)}") \
            from None


# -- overrides ----------------------------------------------------------------------------------
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def _parse_value(key: str, text: str, tp) -> typing.Any:
    if tp is bool:
        low = text.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ScenarioError(f"--set {key}={text}: expected true or false")
    if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if text.strip().lower() in ("none", "null", ""):
            return None
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return _parse_value(key, text, inner[0])
    if tp is float or tp is int:
        try:
            value = float(text)
        except ValueError:
            raise ScenarioError(f"--set {key}={text}: expected a number") from None
        if not math.isfinite(value):
            raise ScenarioError(f"--set {key}={text}: expected a finite number")
        return value if tp is float else int(value)
    return text


def parse_assignments(items: typing.Iterable[str], *, option: str = "--set") -> dict[str, str]:
    """``["a=1", "b=x"]`` -> ``{"a": "1", "b": "x"}``; a malformed item raises ScenarioError."""
    out: dict[str, str] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise ScenarioError(f"{option} {item!r}: expected key=value")
        out[key] = value.strip()
    return out


def apply_overrides(scenario: Scenario, assignments: typing.Mapping[str, str] | typing.Iterable[str]
                    ) -> Scenario:
    """Return ``scenario`` with parameters replaced by name, values parsed to the field types."""
    if not isinstance(assignments, typing.Mapping):
        assignments = parse_assignments(assignments)
    if not assignments:
        return scenario
    hints = typing.get_type_hints(Scenario)
    keys = settable_keys()
    changes = {}
    for key, text in assignments.items():
        if key not in keys:
            close = difflib.get_close_matches(key, keys, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ScenarioError(f"--set: unknown parameter '{key}' for {scenario.name}{hint}; "
                                f"valid: {', '.join(keys)}")
        changes[key] = _parse_value(key, text, hints[key])
    return replace(scenario, **changes)


# -- the Euro NCAP matrix -----------------------------------------------------------------------
def _pct_tag(overlap_pct: float) -> str:
    return f"{'m' if overlap_pct < 0 else ''}{abs(overlap_pct):.0f}pct"


def euro_ncap_matrix(overlaps_pct: typing.Sequence[float] = OVERLAPS_PCT) -> list[Scenario]:
    """Every CCRs, CCRm and CCRb test point at every overlap, plus every false-activation case.

    Run ids: ``ccrs-40kmh-100pct``, ``ccrm-55kmh-m50pct``, ``ccrb-12m-6mps2-75pct``,
    ``fa-lead-cut-out``.
    """
    runs: list[Scenario] = []
    for ov in overlaps_pct:
        for v in range(10, 55, 5):
            s = _ccrs(float(v), ov)
            runs.append(replace(s, name=f"ccrs-{v}kmh-{_pct_tag(ov)}"))
    for ov in overlaps_pct:
        for v in range(30, 85, 5):
            s = _ccrm(float(v), ov)
            runs.append(replace(s, name=f"ccrm-{v}kmh-{_pct_tag(ov)}"))
    for ov in overlaps_pct:
        for gap in (12.0, 40.0):
            for dec in (2.0, 6.0):
                s = _ccrb(gap, dec, ov)
                runs.append(replace(s, name=f"ccrb-{gap:.0f}m-{dec:.0f}mps2-{_pct_tag(ov)}"))
    runs.extend(s for s in SCENARIOS.values() if s.family == "false-activation")
    return runs


def night_matrix() -> list[Scenario]:
    """Night variants (``night=True``, run id ``night-`` + the day id) of the Euro NCAP tests at
    100 % overlap: CCRs 10..50 km/h, CCRm 30..60 km/h, CCRb {12, 40 m} x {2, 6 m/s^2}, and every
    false-activation case: 19 runs."""
    day = {s.name: s for s in euro_ncap_matrix()}
    names = [f"ccrs-{v}kmh-100pct" for v in range(10, 55, 10)]
    names += [f"ccrm-{v}kmh-100pct" for v in range(30, 65, 10)]
    names += [f"ccrb-{g}m-{d}mps2-100pct" for g in (12, 40) for d in (2, 6)]
    names += [s.name for s in SCENARIOS.values() if s.family == "false-activation"]
    return [replace(day[n], name=f"night-{n}", night=True,
                    description=day[n].description + " (at night)") for n in names]
