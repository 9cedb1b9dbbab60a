"""vcas.config's loader with the real sections, and the shipped deployment configs."""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from actuation.can_requester import CanConfig
from actuation.policy import PolicyConfig
from actuation.pwm import PwmConfig
from actuation.supervisor import SupervisorConfig
from vcas.config import SECTIONS, AppConfig, build, load_app_config
from vcas.errors import ConfigError, UserError

REPO = Path(__file__).resolve().parents[1]
JETSON = REPO / "configs" / "jetson-orin-nano.toml"
BENCH = REPO / "configs" / "bench-vcan.toml"


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "vcas.toml"
    p.write_text(text)
    return p


def load_section(tmp_path, text: str, section: str):
    return getattr(load_app_config(write(tmp_path, text), validate=False), section)


# -- errors are one line naming file and key ------------------------------------------------------
@pytest.mark.parametrize("text,section,expected", [
    ("[policy]\nbrake_confidance = 0.7\n", "policy",
     "[policy] unknown key 'brake_confidance' (did you mean 'brake_confidence'?)"),
    ("[pwm]\nfrequncy_hz = 50.0\n", "pwm", "[pwm] unknown key 'frequncy_hz' (did you mean 'frequency_hz'?)"),
    ("[can]\nbitrate = 500000\n", "can", "[can] unknown key 'bitrate' (did you mean 'bitrate_bps'?)"),
    ("[supervisor]\nwatchdog_period = 3\n", "supervisor",
     "[supervisor] unknown key 'watchdog_period' (did you mean 'watchdog_periods'?)"),
    ("[pwm]\nzzz = 1\n", "pwm", "[pwm] unknown key 'zzz'"),
])
def test_unknown_key_is_named_with_a_suggestion(tmp_path, text, section, expected):
    with pytest.raises(ConfigError) as err:
        load_section(tmp_path, text, section)
    msg = str(err.value)
    assert msg == f"{tmp_path / 'vcas.toml'}: {expected}"
    assert isinstance(err.value, UserError) and "\n" not in msg


def test_unknown_section_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown section '\[polcy\]' \(did you mean '\[policy\]'\?\)"):
        load_app_config(write(tmp_path, "[polcy]\nmin_hold_s = 1.0\n"), validate=False)


@pytest.mark.parametrize("text,section,fragment", [
    ('[pwm]\npin = "33"\n', "pwm", "[pwm] pin must be an integer, got '33'"),
    ("[pwm]\nfrequency_hz = true\n", "pwm", "[pwm] frequency_hz must be a number, got True"),
    ("[policy]\nmin_hold_s = \"0.5\"\n", "policy", "[policy] min_hold_s must be a number"),
    ("[can]\nbitrate_bps = 500000.5\n", "can", "[can] bitrate_bps must be an integer"),
    ("[supervisor]\nrestamp_assessments = 1\n", "supervisor", "must be true or false"),
    ("[can]\nchannel = 0\n", "can", "[can] channel must be a string"),
])
def test_wrong_type_is_named(tmp_path, text, section, fragment):
    with pytest.raises(ConfigError) as err:
        load_section(tmp_path, text, section)
    assert fragment in str(err.value)


@pytest.mark.parametrize("text,section,fragment", [
    ("[policy]\nbrake_confidence = 0.9\n", "policy", "thresholds must satisfy"),
    ("[policy]\nemergency_duty_pct = 150.0\n", "policy", "emergency_duty_pct must lie in 80..100"),
    ("[policy]\nhysteresis_confidence = -0.1\n", "policy", "hysteresis_confidence"),
    ("[pwm]\nbackend = \"jetson\"\npin = 12\n", "pwm", "BOARD pin 12 has no hardware PWM"),
    ("[pwm]\nbackend = \"gpiod\"\n", "pwm", "backend must be one of"),
    ("[pwm]\nfrequency_hz = -5.0\n", "pwm", "frequency_hz"),
    ("[can]\nrequest_period_s = 0.0\n", "can", "request_period_s"),
    ("[supervisor]\ntick_rate_hz = 10.0\n", "supervisor", "tick_rate_hz must be a number in 100..10000 Hz"),
])
def test_bad_value_is_one_line_with_the_section(tmp_path, text, section, fragment):
    with pytest.raises(ConfigError) as err:
        load_section(tmp_path, text, section)
    msg = str(err.value)
    assert f"[{section}]" in msg and fragment in msg and "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found: .*nope.toml"):
        load_app_config(tmp_path / "nope.toml")


def test_invalid_toml(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_app_config(write(tmp_path, "[pwm\nbackend = sim\n"))
    assert "not valid TOML" in str(err.value) and "\n" not in str(err.value)


def test_a_missing_section_gets_its_defaults(tmp_path):
    cfg = load_app_config(write(tmp_path, "[pwm]\npin = 15\n"), validate=False)
    assert cfg.policy == PolicyConfig() and cfg.pwm.pin == 15 and cfg.can == CanConfig()


def test_build_accepts_every_default_field_name():
    for cls in (PolicyConfig, PwmConfig, SupervisorConfig):
        defaults = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
        assert build(cls, defaults, where="x") == cls()


def test_sections_name_the_actuation_classes():
    for name, cls in (("policy", PolicyConfig), ("pwm", PwmConfig), ("supervisor", SupervisorConfig),
                      ("can", CanConfig)):
        assert getattr(AppConfig(), name) == cls()
        module, _, attr = SECTIONS[name].partition(":")
        assert (cls.__module__, cls.__name__) == (module, attr)


# -- the shipped configs ---------------------------------------------------------------------------
def test_jetson_config_builds_the_actuation_sections():
    cfg = load_app_config(JETSON, validate=False)
    assert (cfg.pwm.backend, cfg.pwm.pin, cfg.pwm.frequency_hz) == ("jetson", 33, 100.0)
    assert (cfg.can.interface, cfg.can.channel, cfg.can.bitrate_bps) == ("socketcan", "can0", 500000)
    assert cfg.policy.brake_confidence == 0.6 and cfg.policy.full_confidence == 0.8
    assert cfg.supervisor.watchdog_timeout_s == pytest.approx(0.2)
    raw = cfg.raw("cameras")
    assert len(raw["sources"]) == 3
    assert cfg.raw("detector")["spec"].startswith("rtdetr:")


def test_jetson_config_uses_every_section_that_applies():
    text = JETSON.read_text()
    for section in ("cameras", "detector", "policy", "pwm", "can", "supervisor"):
        assert f"[{section}]" in text


def test_shipped_configs_build_every_section():
    """Also catches a key that another area's section class renamed."""
    for path in (JETSON, BENCH):
        load_app_config(path, validate=True)


def test_bench_config():
    cfg = load_app_config(BENCH, validate=False)
    assert (cfg.pwm.backend, cfg.can.interface, cfg.can.channel) == ("sim", "socketcan", "vcan0")


# -- vcas config show --------------------------------------------------------------------------
def test_config_show_prints_every_key_and_loads_back_to_the_same(tmp_path, capsys):
    from vcas.cli import main
    from vcas.config import SECTIONS, AppConfig, load_app_config

    assert main(["config", "show"]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "all.toml"
    path.write_text(text)
    loaded, defaults = load_app_config(str(path)), AppConfig()
    for name in SECTIONS:
        section = getattr(defaults, name)
        assert getattr(loaded, name) == section, name
        for f in dataclasses.fields(section):  # every key is there (unset ones as comments,
            # tables of tables as [[section.key]])
            assert re.search(rf"^((# )?{f.name} = |\[\[?{name}\.{f.name}\]\]?$)", text,
                             re.M), (name, f.name)


def test_config_show_applies_the_file_and_selects_sections(tmp_path, capsys):
    from vcas.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[can]\nchannel = "can1"\n[policy]\nmin_hold_s = 1.5\n')
    assert main(["config", "show", "--config", str(cfg), "--section", "can",
                 "--section", "policy"]) == 0
    out = capsys.readouterr().out
    assert 'channel = "can1"' in out and "min_hold_s = 1.5" in out
    assert "[can]" in out and "[policy]" in out and "[risk]" not in out


@pytest.mark.parametrize("argv, fragment", [
    (["--section", "canbus"], "--section canbus: unknown section"),
    (["--config", "missing.toml"], "missing.toml"),
])
def test_config_show_mistakes_are_one_line(tmp_path, capsys, monkeypatch, argv, fragment):
    from vcas.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["config", "show", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vcas config: error:") and fragment in err[0]
