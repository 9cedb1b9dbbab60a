"""One TOML configuration format for all of ``vcas``.

Sections are typed dataclasses whose field names carry units (``frequency_hz``, ``timeout_s``).
:func:`build` turns a TOML table into such a dataclass, recursively, and rejects unknown keys by
name (with a suggestion), wrong types, and values the dataclass's own ``__post_init__`` refuses,
always as one :class:`~vcas.errors.ConfigError` line naming the file, the section and the key
the way the file writes them (``vcas.toml: [can] ecu_timeout_s must be ...``).

The sections that make up a whole ``vcas`` config file are listed in :data:`SECTIONS` as
``"module:Class"`` strings, imported only when used, so this module depends on no stage.
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib
import sys
import types
import typing
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 on the Jetson
    import tomli as tomllib

from vcas.errors import ConfigError

__all__ = ["AppConfig", "SECTIONS", "build", "check_range", "load_app_config", "load_toml"]

#: section name -> "module:DataclassName". Every field of every section has a default.
SECTIONS: dict[str, str] = {
    "cameras": "vcas.ingest:IngestConfig",
    "detector": "vcas.detect:DetectorConfig",
    "tracker": "vcas.track:TrackerConfig",
    "calibration": "vcas.geometry:RigCalibration",
    "motion": "vcas.motion:MotionConfig",
    "brakelight": "vcas.brakelight:BrakeLightConfig",
    "risk": "vcas.risk:RiskConfig",
    "policy": "actuation.policy:PolicyConfig",
    "pwm": "actuation.pwm:PwmConfig",
    "can": "actuation.can_requester:CanConfig",
    "supervisor": "actuation.supervisor:SupervisorConfig",
}


def check_range(name: str, value: Any, lo: float, hi: float, unit: str = "",
                integer: bool = False) -> None:
    """Raise ValueError naming ``name`` and its range unless ``lo <= value <= hi``.

    For the safety timeouts and periods: a value that merely has the right type (``1e300``) would
    switch off the fail-safe it drives, so each has a stated plausible range (README,
    *Configuration*)."""
    what = "an integer" if integer else "a number"
    ok_type = not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
    unit_s = f" {unit}" if unit else ""
    if not ok_type or not (lo <= value <= hi):  # NaN fails the comparison
        raise ValueError(f"{name} must be {what} in {lo:g}..{hi:g}{unit_s}, got {value!r}")


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None


def _label(path: str) -> str:
    """A key in error messages, the way the file writes it: ``can.ecu_timeout_s`` ->
    ``[can] ecu_timeout_s``, ``cameras.sources[0]`` -> ``[cameras] sources[0]``. One style for
    type, range and unknown-key errors alike. A path without a section (``--bench`` keys) stays."""
    head, dot, rest = path.partition(".")
    return f"[{head}] {rest}" if dot else path


def _within(where: str) -> str:
    """Prefix for a message about a key inside ``where`` (a section or a nested table)."""
    if not where:
        return ""
    return f"{_label(where)}: " if "." in where else f"[{where}] "


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str, src: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where, src)
            except ConfigError as exc:
                errors.append(str(exc))
        simple = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}
        alts = [a for a in args if a is not type(None)]
        if len(alts) > 1 and all(a in simple for a in alts):  # str | int: name both
            raise ConfigError(f"{src}: {_label(where)} must be {' or '.join(simple[a] for a in alts)}, "
                              f"got {value!r}")
        raise ConfigError(errors[0] if errors else f"{src}: {_label(where)}: invalid value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{src}: {_label(where)} must be a table, got {type(value).__name__}")
        return build(tp, value, where=where, source=src)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{src}: {_label(where)} must be an array, got {type(value).__name__}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            items = [_convert(v, args[0], f"{where}[{i}]", src) for i, v in enumerate(value)]
        elif origin is tuple and args:
            if len(args) != len(value):
                raise ConfigError(f"{src}: {_label(where)} must have {len(args)} entries, has {len(value)}")
            items = [_convert(v, a, f"{where}[{i}]", src) for i, (v, a) in enumerate(zip(value, args))]
        else:
            inner = args[0] if args else Any
            items = [_convert(v, inner, f"{where}[{i}]", src) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{src}: {_label(where)} must be a table")
        return dict(value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{src}: {_label(where)} must be one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{src}: {_label(where)} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{src}: {_label(where)} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{src}: {_label(where)} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{src}: {_label(where)} must be a string, got {value!r}")
        return value
    if isinstance(tp, type) and issubclass(tp, __import__("enum").Enum):
        try:
            return tp[value] if isinstance(value, str) else tp(value)
        except (KeyError, ValueError):
            names = ", ".join(m.name for m in tp)
            raise ConfigError(f"{src}: {_label(where)} must be one of {names}, got {value!r}") from None
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{src}: {_label(where)} must be {_type_name(tp)}, got {value!r}")
    return value


def build(cls, data: dict[str, Any] | None, *, where: str = "", source: str = "config"):
    """Construct dataclass ``cls`` from a TOML table, rejecting unknown keys by name."""
    data = data or {}
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not f.name.startswith("_")}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{where}.{key}" if where else key
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"{source}: {_within(where)}unknown key '{key}'{hint}")
        kwargs[key] = _convert(value, hints[key], dotted, source)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{source}: {_within(where) or f'[{cls.__name__}] '}{exc}") from None


def _section_class(name: str):
    module, _, attr = SECTIONS[name].partition(":")
    return getattr(importlib.import_module(module), attr)


class AppConfig:
    """All sections of a ``vcas`` config file; a section missing from the file gets its defaults.

    Sections are built on first access, so a command that needs only the CAN section does not
    import torch.
    """

    def __init__(self, data: dict[str, Any] | None = None, source: str = "defaults") -> None:
        data = dict(data or {})
        for key in data:
            if key not in SECTIONS:
                close = difflib.get_close_matches(key, list(SECTIONS), n=1)
                hint = f" (did you mean '[{close[0]}]'?)" if close else ""
                raise ConfigError(f"{source}: unknown section '[{key}]'{hint}")
            if not isinstance(data[key], dict):
                raise ConfigError(f"{source}: '{key}' must be a table ([{key}])")
        self._data = data
        self._built: dict[str, Any] = {}
        self.source = source

    def __getattr__(self, name: str):
        if name.startswith("_") or name not in SECTIONS:
            raise AttributeError(name)
        if name not in self._built:
            self._built[name] = build(_section_class(name), self._data.get(name), where=name,
                                      source=self.source)
        return self._built[name]

    def replace(self, name: str, **changes) -> Any:
        """Override fields of one section (e.g. from command-line options), validated like the
        file's values; returns the new section."""
        section = getattr(self, name)
        try:
            self._built[name] = dataclasses.replace(section, **changes)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"[{name}] {exc}") from None
        return self._built[name]

    def validate(self) -> "AppConfig":
        """Build every section now, so that a typo anywhere fails at start-up."""
        for name in SECTIONS:
            getattr(self, name)
        return self

    def raw(self, name: str) -> dict[str, Any]:
        return dict(self._data.get(name, {}))


def load_app_config(path: str | Path | None, *, validate: bool = True) -> AppConfig:
    if path is None:
        return AppConfig()
    cfg = AppConfig(load_toml(path), source=str(path))
    return cfg.validate() if validate else cfg
