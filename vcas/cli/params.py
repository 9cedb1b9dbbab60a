"""``--param SECTION.KEY=VALUE``: one config value on the command line, for every command that
reads a config file (``vcas run``, ``vcas hil run``, ``vcas hil sweep``). Values are TOML
(``risk.ttc_warn_s=3.0``, ``can.channel=can1`` as a bare word is the string ``"can1"``) and are
checked like the file's: unknown keys by name, wrong types and ranges in one line."""
from __future__ import annotations

import argparse
from pathlib import Path

from vcas.errors import UserError

__all__ = ["add_param_argument", "dotted", "load_config", "merge"]


def add_param_argument(parser) -> None:
    parser.add_argument("--param", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one config value, e.g. risk.ttc_warn_s=3.0 (repeatable; "
                             "over --config)")


def _toml_value(text: str):
    from vcas.config import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def dotted(items, option: str) -> dict:
    """["a.b=1", "c=x"] -> {"a": {"b": 1}, "c": "x"} with TOML-typed values."""
    out: dict = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise UserError(f"{option} {item!r}: expected key=value")
        parts = key.split(".")
        d = out
        for part in parts[:-1]:
            d = d.setdefault(part, {})
            if not isinstance(d, dict):
                raise UserError(f"{option} {item!r}: '{part}' is not a table")
        d[parts[-1]] = _toml_value(value.strip())
    return out


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(config: str | Path | None, params=(), *, validate: bool = True):
    """The AppConfig of ``--config FILE`` (else the defaults) with ``--param`` values over it."""
    from vcas.config import AppConfig, load_toml

    data = load_toml(config) if config else {}
    extra = dotted(params, "--param")
    for section, table in extra.items():
        if not isinstance(table, dict):
            raise UserError(f"--param {section}=...: expected SECTION.KEY=VALUE")
    source = str(config) if config else ("--param" if params else "defaults")
    app = AppConfig(merge(data, extra), source=source)
    return app.validate() if validate else app
