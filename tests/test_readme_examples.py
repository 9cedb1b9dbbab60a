"""The README's cheap examples, re-run: every `$ vcas brakelight ...` and `$ vcas config show ...`
session in a README code block is executed (after the block's own `python - <<'EOF'` snippets,
in an empty directory) and its output must be the README's, line for line. Examples that need
../shared are skipped without it."""
from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
CHEAP = ("vcas brakelight", "vcas config show")


def _sessions():
    """(commands and heredocs, [(command, expected lines)]) per README code block."""
    text = (REPO / "README.md").read_text()
    for block in re.findall(r"^```[a-z]*\n(.*?)^```", text, re.S | re.M):
        lines = block.splitlines()
        steps, i = [], 0
        while i < len(lines):
            line = lines[i]
            if line.startswith("$ python - <<'EOF'"):
                end = lines.index("EOF", i)
                steps.append(("python", "\n".join(lines[i + 1:end]), None))
                i = end + 1
                continue
            if line.startswith("$ "):
                out = []
                i += 1
                while i < len(lines) and not lines[i].startswith("$ "):
                    out.append(lines[i])
                    i += 1
                steps.append(("cmd", line[2:], out))
                continue
            i += 1
        if any(kind == "cmd" and cmd.startswith(CHEAP) for kind, cmd, _ in steps):
            yield steps


SESSIONS = list(_sessions())


def test_the_readme_has_such_examples():
    cmds = [c for s in SESSIONS for k, c, _ in s if k == "cmd"]
    assert sum(c.startswith("vcas brakelight") for c in cmds) >= 5
    assert any(c.startswith("vcas config show") for c in cmds)


@pytest.mark.parametrize("steps", SESSIONS, ids=lambda s: next(c for k, c, _ in s if k == "cmd"))
def test_readme_session_reproduces(steps, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    ran = 0
    for kind, cmd, expected in steps:
        if kind == "python":
            subprocess.run([sys.executable, "-"], input=cmd, text=True, cwd=tmp_path, env=env,
                           check=True, timeout=120)
            continue
        if not cmd.startswith(CHEAP):
            continue
        if "../shared/" in cmd:
            if not SHARED.is_dir():
                continue
            cmd = cmd.replace("../shared/", f"{SHARED}/")
        argv = shlex.split(cmd.split("  #")[0])
        res = subprocess.run([sys.executable, "-m", "vcas", *argv[1:]], capture_output=True,
                             text=True, cwd=tmp_path, env=env, timeout=120)
        got = (res.stdout + res.stderr).splitlines()
        assert got == expected, f"README: $ {cmd}"
        ran += 1
    assert ran
