"""``vcas config show [--config FILE] [--section NAME ...]``: the effective configuration as TOML.

Every key of every section (:data:`vcas.config.SECTIONS`) with the value ``vcas run``, ``vcas
hil`` and ``vcas doctor`` would use: the file's where it sets one, the built-in default
otherwise. The output is itself a valid config file (loading it gives the same sections), so
``vcas config show > my.toml`` is a complete, commented starting point. Keys whose default is
"unset" (None) are printed as comments, since TOML has no null. A bad file or section name is one
line, exit 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from typing import Any

from vcas.errors import UserError

__all__ = ["add_subparser", "handler", "to_toml"]


def _value(v: Any) -> str:
    """One TOML value (scalars, arrays of scalars, inline tables)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and bool(v) and all(dataclasses.is_dataclass(x) for x in v)


def _table(name: str, obj: Any, header: str) -> list[str]:
    lines = [f"{header}{name}{header[::-1].replace('[', ']')}"]
    nested: list[tuple[str, Any]] = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) or _is_table_list(v):
            nested.append((f.name, v))
        elif v is None:
            lines.append(f"# {f.name} = (unset)")
        else:
            lines.append(f"{f.name} = {_value(v)}")
    for key, v in nested:
        if dataclasses.is_dataclass(v):
            lines += [""] + _table(f"{name}.{key}", v, "[")
        else:
            for item in v:
                lines += [""] + _table(f"{name}.{key}", item, "[[")
    return lines


def to_toml(sections: dict[str, Any]) -> str:
    """``{section name: section dataclass}`` as a TOML document that loads back to the same."""
    out: list[str] = []
    for name, obj in sections.items():
        if out:
            out.append("")
        out += _table(name, obj, "[")
    return "\n".join(out) + "\n"


def handler(args: argparse.Namespace) -> int:
    from vcas.config import SECTIONS, load_app_config

    names = args.section or list(SECTIONS)
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise UserError(f"--section {unknown[0]}: unknown section (known: {', '.join(SECTIONS)})")
    app = load_app_config(args.config)  # one line on a missing file, a typo'd key, a bad value
    origin = f"{args.config} over the built-in defaults" if args.config else "the built-in defaults"
    sys.stdout.write(f"# vcas configuration: {origin}\n"
                     "# every key of every section; a file may set any subset of them\n\n")
    sys.stdout.write(to_toml({n: getattr(app, n) for n in names}))
    return 0


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "config", help="print the effective configuration (every key, as TOML)",
        description="Print the configuration in effect: the built-in defaults, or a --config "
                    "file over them. See 'vcas config show --help'.")
    sub = p.add_subparsers(dest="config_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    show = sub.add_parser("show", help="every section and key with the value in effect",
                          description="Every key of every section with the value that vcas run, "
                                      "vcas hil and vcas doctor would use: the file's where it "
                                      "sets one, the built-in default otherwise. The output is "
                                      "itself a valid config file (loading it gives the same "
                                      "sections), so 'vcas config show > my.toml' is a complete "
                                      "starting point. Keys whose default is unset are printed "
                                      "as comments, since TOML has no null.")
    show.add_argument("--config", metavar="FILE", default=None,
                      help="vcas TOML config to apply over the defaults")
    show.add_argument("--section", action="append", metavar="NAME", default=None,
                      help="only this section (repeatable), e.g. can, policy, risk")
    show.set_defaults(func=handler)
