"""What a user reads about a bad config key or a bad DBC.

One naming style for keys in every config error, the way the file writes them:
`vcas.toml: [can] ecu_timeout_s ...` for unknown keys, wrong types and out-of-range values alike
(type errors used to say `can.ecu_timeout_s`). A DBC of random bytes is never echoed raw to the
terminal; an empty one says "empty DBC". `[cameras] sources` takes device indices as integers.
"""
from __future__ import annotations

import random
import uuid

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from dbc import ContractError, load_database
from vcas.cli import main
from vcas.config import load_app_config
from vcas.errors import ConfigError


def _err(tmp_path, text, section):
    p = tmp_path / "vcas.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as err:
        getattr(load_app_config(p, validate=False), section)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{p}: ")
    return msg[len(f"{p}: "):]


# -- one style: [section] key ------------------------------------------------------------------
@pytest.mark.parametrize("text, section, expected", [
    # type error, range error, unknown key: the same "[can] ecu_timeout_s"
    ('[can]\necu_timeout_s = "fast"\n', "can", "[can] ecu_timeout_s must be a number, got 'fast'"),
    ("[can]\necu_timeout_s = 5.0\n", "can", "[can] ecu_timeout_s must be a number in 0.02..1 s, got 5.0"),
    ("[can]\necu_timeout = 0.1\n", "can",
     "[can] unknown key 'ecu_timeout' (did you mean 'ecu_timeout_s'?)"),
    ('[pwm]\nbackend = "gpiod"\n', "pwm", "[pwm] backend must be one of"),
    ("[cameras]\nsources = [0, 1.5]\n", "cameras",
     "[cameras] sources[1] must be a string or an integer, got 1.5"),
    ("[cameras]\nsources = 3\n", "cameras", "[cameras] sources must be an array, got int"),
    ("[[calibration.cameras]]\nfocal_pxx = 500\n", "calibration",
     "[calibration] cameras[0]: unknown key 'focal_pxx'"),
])
def test_every_config_error_names_the_key_as_section_and_key(tmp_path, text, section, expected):
    assert _err(tmp_path, text, section).startswith(expected)


def test_no_config_error_uses_the_dotted_form(tmp_path):
    cases = [('[can]\nchannel = 0\n', "can"), ('[policy]\nmin_hold_s = "1"\n', "policy"),
             ("[supervisor]\nrestamp_assessments = 1\n", "supervisor"),
             ("[pwm]\npin = 1.5\n", "pwm"), ("[risk]\nttc_brake = 2\n", "risk")]
    for text, section in cases:
        msg = _err(tmp_path, text, section)
        assert msg.startswith(f"[{section}] ") and f"{section}." not in msg, msg


# -- [cameras] sources: device indices as integers ----------------------------------------------
def test_device_indices_are_accepted_as_integers(tmp_path):
    p = tmp_path / "vcas.toml"
    p.write_text('[cameras]\nsources = [0, "x.mp4", 2]\n')
    assert load_app_config(p, validate=False).cameras.sources == (0, "x.mp4", 2)


@pytest.mark.parametrize("value, fragment", [
    ("[-1]", "sources[0] must be a device index (an integer >= 0)"),
    ('[""]', "sources[0] must be a device index"),
    ("[true]", "sources[0] must be a string or an integer, got True"),
])
def test_bad_sources_are_named(tmp_path, value, fragment):
    assert fragment in _err(tmp_path, f"[cameras]\nsources = {value}\n", "cameras")


def test_vcas_run_opens_an_integer_source_as_a_device(tmp_path, capsys):
    """[0, "x.mp4"]: the 0 reaches the camera layer as device 0 (none here: one clear line)."""
    video = tmp_path / "v.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 180))
    for _ in range(3):
        w.write(np.full((180, 320, 3), 40, np.uint8))
    w.release()
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[cameras]\nsources = [97, "{video}", "{video}"]\n')
    assert main(["run", "--config", str(cfg), "-q"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera 1: cannot open '97': no such camera device" in err[0], err


# -- bad DBC files --------------------------------------------------------------------------------
def _printable_one_line(msg: str) -> bool:
    return "\n" not in msg and all(" " <= c <= "~" for c in msg)


def test_an_empty_dbc_says_so(tmp_path):
    p = tmp_path / "empty.dbc"
    p.write_bytes(b"")
    with pytest.raises(ContractError, match=r"empty\.dbc: empty DBC \(0 bytes\)$"):
        load_database(p)
    p.write_text("  \n\t\n")
    with pytest.raises(ContractError, match=r"empty DBC \(5 bytes, whitespace only\)$"):
        load_database(p)


@pytest.mark.parametrize("seed", range(8))
def test_random_bytes_are_not_echoed_raw(tmp_path, seed):
    p = tmp_path / f"rand{seed}.dbc"
    p.write_bytes(random.Random(seed).randbytes(600))
    with pytest.raises(ContractError) as err:
        load_database(p)
    msg = str(err.value)
    assert _printable_one_line(msg) and len(msg) < len(str(p)) + 300, msg


def test_a_parse_error_quoting_odd_characters_shows_them_escaped(tmp_path):
    p = tmp_path / "odd.dbc"
    p.write_bytes(b'VERSION ""\n\nBO_ 1 X: 8 Y\n SG_ A : 0|8@1+ (1,0) [0|1] "" Y\n'
                  b"SG_ broken \xe9\x1b[31m\n")
    with pytest.raises(ContractError) as err:
        load_database(p)
    msg = str(err.value)
    assert _printable_one_line(msg) and "\\x1b" in msg and "cannot load DBC" in msg, msg


def test_a_long_parse_error_is_cut(tmp_path):
    p = tmp_path / "long.dbc"
    p.write_text('VERSION ""\n\nBO_ 1 X: 8 Y\n SG_ A : 0|8@1+ (1,0) [0|1] "" Y\n' + "!" * 5000 + "\n")
    with pytest.raises(ContractError) as err:
        load_database(p)
    msg = str(err.value)
    assert _printable_one_line(msg) and msg.endswith("...") and len(msg) <= len(str(p)) + 250


@settings(max_examples=60, deadline=None)
@given(data=st.binary(min_size=0, max_size=400))
def test_any_bytes_give_one_printable_line(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("dbc") / f"{uuid.uuid4().hex}.dbc"
    p.write_bytes(data)
    try:
        load_database(p, validate=False)
    except ContractError as exc:
        assert _printable_one_line(str(exc)) and len(str(exc)) < len(str(p)) + 300


def test_vcas_run_with_a_random_dbc_is_one_printable_line(tmp_path, capsys):
    video = tmp_path / "v.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 180))
    w.write(np.full((180, 320, 3), 40, np.uint8))
    w.release()
    bad = tmp_path / "rand.dbc"
    bad.write_bytes(random.Random(1).randbytes(2000))
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[can]\ndbc_path = "{bad}"\n')
    rc = main(["run", "--config", str(cfg), "--source", str(video), "--bus", "-i", "virtual",
               "-c", f"dbc-{uuid.uuid4().hex[:8]}", "--pwm", "sim", "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and _printable_one_line(err.rstrip("\n"))
    assert "not a DBC: binary data" in err
