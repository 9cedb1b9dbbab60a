"""`--help` everywhere: plain text (no reStructuredText such as ``x`` or :data:`y`, no Markdown
backticks), a description on every command and subcommand, help on every option; `vcas run`
takes --param like the hil commands; `python -m vcas.detect.onnx` speaks under its own name."""
from __future__ import annotations

import argparse
import re

import cv2
import numpy as np
import pytest

from vcas.cli import build_parser, main

MARKUP = re.compile(r"``[^`]*``|:[a-z]+:`[^`]*`|`[^`]*`")


def _walk(parser, path):
    yield " ".join(path), parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, [*path, name])


PARSERS = dict(_walk(build_parser(), ["vcas"]))


def test_the_walk_finds_every_command():
    assert {"vcas run", "vcas ecu", "vcas doctor", "vcas brakelight", "vcas config show",
            "vcas hil list", "vcas hil run", "vcas hil sweep", "vcas trace inspect",
            "vcas trace decode", "vcas trace plot", "vcas trace convert"} <= set(PARSERS)


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_help_is_plain_text_with_a_description(name):
    parser = PARSERS[name]
    text = parser.format_help()
    assert parser.description and len(parser.description.split()) >= 5, name
    assert not MARKUP.findall(text), (name, MARKUP.findall(text))
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        assert action.help and action.help != argparse.SUPPRESS, (name, action.option_strings)


def test_the_onnx_exporter_help_and_errors_use_its_own_name(capsys):
    from vcas.detect.onnx import main as export_main

    with pytest.raises(SystemExit):
        export_main(["--help"])
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m vcas.detect.onnx") and not MARKUP.findall(out)
    assert "--opset OPSET" in out and "ONNX opset" in out
    assert export_main(["/nonexistent-checkpoint", "x.onnx"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m vcas.detect.onnx: error: ")
    assert "vcas export" not in err[0]


def test_vcas_run_takes_param_like_the_hil_commands(tmp_path, capsys):
    src = tmp_path / "v.mp4"
    w = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (640, 360))
    for _ in range(3):
        w.write(np.full((360, 640, 3), 40, np.uint8))
    w.release()
    out = tmp_path / "o.mp4"
    rc = main(["run", "--source", str(src), "--param", "cameras.tile_width_px=320",
               "--param", "cameras.tile_height_px=180", "--out", str(out), "-q"])
    assert rc == 0, capsys.readouterr().err
    cap = cv2.VideoCapture(str(out))
    ok, img = cap.read()
    cap.release()
    assert ok and img.shape[:2] == (180, 320)  # the tile size came from --param


@pytest.mark.parametrize("param, fragment", [
    ("risk.ttc_warn=2", "--param: [risk] unknown key 'ttc_warn' (did you mean 'ttc_warn_s'?)"),
    ("policy.max_age_s=5", "--param: [policy] max_age_s must be a number in 0.01..1 s, got 5.0"),
    ("risk=2", "--param risk=...: expected SECTION.KEY=VALUE"),
    ("risk.ttc_warn_s", "--param 'risk.ttc_warn_s': expected key=value"),
])
def test_vcas_run_param_mistakes_are_one_line(capsys, param, fragment):
    assert main(["run", "--source", "x.mp4", "--param", param]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"vcas run: error: {fragment}"]
