"""Every command that prints ends quietly when its reader goes away (`vcas config show | head -2`):
no BrokenPipeError traceback, no "Exception ignored" at exit, exit status 0. Tested with real
pipes: one whose read end is closed before the command writes (so the write fails every time)
and a real `head` in a `set -o pipefail` shell."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(REPO))

COMMANDS = [
    ["config", "show"],
    ["config", "show", "--section", "pwm"],
    ["hil", "list"],
    ["hil", "list", "--all"],
    ["hil", "list", "--json"],
    ["--help"],
    ["hil", "run", "--help"],
    ["--version"],
]


@pytest.mark.parametrize("argv", COMMANDS, ids=" ".join)
def test_reader_gone_before_the_first_write_is_a_quiet_end(argv):
    proc = subprocess.Popen([sys.executable, "-m", "vcas", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, cwd=REPO, env=ENV)
    proc.stdout.close()  # the command starts in ~0.3 s: every write it makes hits EPIPE
    _, err = proc.communicate(timeout=120)
    assert err.decode() == "" and proc.returncode == 0


@pytest.mark.skipif(shutil.which("head") is None or shutil.which("bash") is None,
                    reason="no head/bash")
@pytest.mark.parametrize("pipeline, lines", [
    ("config show | head -2", 2),
    ("hil list | head -1", 1),
    ("hil list --json | head -c 600", None),
])
def test_the_issue_s_pipelines_through_head(pipeline, lines):
    cmd = f"set -o pipefail; {sys.executable} -m vcas {pipeline}"
    res = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, cwd=REPO, env=ENV,
                         timeout=120)
    assert res.returncode == 0 and res.stderr == ""
    if lines is None:
        assert len(res.stdout) == 600
    else:
        assert len(res.stdout.splitlines()) == lines


def test_in_process_output_is_unchanged(capsys):
    """The flush added at the end of main() changes nothing for a normal run."""
    from vcas.cli import main

    assert main(["hil", "list"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ccrs") or "ccrs" in out.splitlines()[0]
