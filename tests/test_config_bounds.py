"""Every safety timeout and period has a stated plausible range: a value of the right type but
absurd size (1e300 s, a billion periods) would silently switch off the fail-safe it drives
(stale perception, ECU lost, start-up FAULT). Boundary tests just inside and just outside each
bound, the error naming the key and the range, and the README stating the same ranges."""
from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from actuation.can_requester import CAN_TIME_RANGES_S, CanConfig
from actuation.policy import POLICY_TIME_RANGES_S, PolicyConfig
from actuation.supervisor import MAX_WATCHDOG_TIMEOUT_S, SUPERVISOR_RANGES, SupervisorConfig
from vcas.config import load_app_config
from vcas.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]

# (section, key, low, high, integer)
BOUNDS = ([("policy", k, lo, hi, False) for k, (lo, hi) in POLICY_TIME_RANGES_S.items()]
          + [("can", k, lo, hi, False) for k, (lo, hi) in CAN_TIME_RANGES_S.items()]
          + [("supervisor", k, lo, hi, k == "watchdog_periods")
             for k, (lo, hi, _) in SUPERVISOR_RANGES.items()])
IDS = [f"{s}.{k}" for s, k, *_ in BOUNDS]


def test_the_issue_s_values_are_refused():
    """The values that switched the fail-safes off."""
    for section, key, value in [("policy", "max_age_s", 1e300), ("can", "ecu_timeout_s", 1e300),
                                ("supervisor", "watchdog_periods", 1_000_000_000),
                                ("supervisor", "startup_timeout_s", 1e300)]:
        cls = {"policy": PolicyConfig, "can": CanConfig, "supervisor": SupervisorConfig}[section]
        with pytest.raises(ValueError, match=key):
            cls(**{key: value})


def _inside_outside(lo, hi, integer):
    if integer:
        return [lo, hi], [lo - 1, hi + 1]
    eps = lambda v: max(abs(v) * 1e-9, 1e-12)  # noqa: E731
    inside = [lo, lo + eps(lo), hi - eps(hi), hi]
    outside = [hi + eps(hi), hi * 10, math.inf, math.nan]
    outside.append(lo - eps(lo)) if lo > 0 else outside.append(-1e-9)
    return inside, outside


def _toml(value):
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return repr(value)


def _settle_dependents(section, key, value):
    """Other keys of the section set so only ``key`` decides (the supervisor's watchdog time is
    periods / frame rate)."""
    if section == "supervisor" and key == "watchdog_periods":
        return {"frame_rate_hz": 240.0}
    if section == "supervisor" and key == "frame_rate_hz":
        return {"watchdog_periods": 1}
    return {}


@pytest.mark.parametrize("section, key, lo, hi, integer", BOUNDS, ids=IDS)
def test_each_bound_just_inside_is_accepted_just_outside_refused(tmp_path, section, key, lo, hi,
                                                                 integer):
    inside, outside = _inside_outside(lo, hi, integer)
    path = tmp_path / "vcas.toml"
    for value in inside:
        extra = _settle_dependents(section, key, value)
        body = "".join(f"{k} = {_toml(v)}\n" for k, v in {**extra, key: value}.items())
        path.write_text(f"[{section}]\n{body}")
        built = getattr(load_app_config(path, validate=False), section)
        assert getattr(built, key) == value
    for value in outside:
        extra = _settle_dependents(section, key, value)
        body = "".join(f"{k} = {_toml(v)}\n" for k, v in {**extra, key: value}.items())
        path.write_text(f"[{section}]\n{body}")
        with pytest.raises(ConfigError) as err:
            getattr(load_app_config(path, validate=False), section)
        msg = str(err.value)
        # one line, naming file, section, key and the range
        assert "\n" not in msg and msg.startswith(f"{path}: [{section}] {key} must be ")
        assert f"in {lo:g}..{hi:g}" in msg, msg


@pytest.mark.parametrize("periods, rate_hz, ok", [
    (3, 15.0, True),  # the default, 0.2 s
    (15, 15.0, True),  # exactly 1.0 s
    (16, 15.0, False),  # 1.07 s
    (30, 30.0, True),
    (30, 29.9, False),
    (1, 1.0, True),
    (2, 1.0, False),
])
def test_the_stale_perception_timeout_is_at_most_one_second(periods, rate_hz, ok):
    if ok:
        cfg = SupervisorConfig(watchdog_periods=periods, frame_rate_hz=rate_hz)
        assert cfg.watchdog_timeout_s <= MAX_WATCHDOG_TIMEOUT_S
    else:
        with pytest.raises(ValueError, match=r"watchdog_periods / frame_rate_hz .* at most 1 s"):
            SupervisorConfig(watchdog_periods=periods, frame_rate_hz=rate_hz)


@pytest.mark.parametrize("value", [True, "0.3", None])
def test_a_non_number_is_refused_by_the_range_check_too(value):
    with pytest.raises((ValueError, TypeError)):
        PolicyConfig(max_age_s=value)


def test_the_readme_states_every_range():
    """README, Configuration: one row per bounded key with the same numbers as the code."""
    text = (REPO / "README.md").read_text()
    section = text[text.index("\n## Configuration\n"):]
    section = section[:section.index("\n## ", 5)]
    for sec, key, lo, hi, _ in BOUNDS:
        row = re.search(rf"^\| `\[{sec}\] {key}` \| ([^|]+) \|", section, re.M)
        assert row, f"README Configuration has no row for [{sec}] {key}"
        assert f"{lo:g}..{hi:g}" in row.group(1), (key, row.group(1))
    assert f"at most {MAX_WATCHDOG_TIMEOUT_S:g} s" in section
