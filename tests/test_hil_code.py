"""The bench stays readable: no function in hil/ over 80 lines (issue 14)."""
from __future__ import annotations

import ast
from pathlib import Path

HIL = Path(__file__).resolve().parents[1] / "hil"
MAX_LINES = 80


def test_no_function_in_hil_is_longer_than_80_lines():
    long = []
    for path in sorted(HIL.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES:
                    long.append(f"{path.name}:{node.lineno} {node.name} ({n} lines)")
    assert not long, long
