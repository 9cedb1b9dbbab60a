"""Open a python-can bus the python-can way, with one-line errors.

Selection follows python-can conventions: explicit ``interface``/``channel``/``bitrate`` win;
whatever is not given comes from ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` or a
``can.conf`` file (see python-can's configuration docs). So ``socketcan`` can0/vcan0, ``slcan``
(through pyserial), ``virtual`` and ``remote`` (python-can-remote on 127.0.0.1) all work.
"""
from __future__ import annotations

import os

import can

from vcas.errors import UserError

__all__ = ["BusOpenError", "NO_INTERFACE", "describe", "open_bus"]

#: python-can found no interface in the arguments, its environment or a can.conf
NO_INTERFACE = ("no CAN interface: give -i/--interface, CAN_INTERFACE or can.conf "
                "([can] interface in a --config file)")


class BusOpenError(UserError):
    exit_code = 1


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _config_source() -> str:
    """Where python-can took its settings from, for an error line."""
    env = [k for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")
           if os.environ.get(k)]
    files = [f for f in can.util.CONFIG_FILES if os.path.isfile(os.path.expanduser(f))]
    found = [f"${k}" for k in env] + files
    return ", ".join(found) if found else "python-can's defaults"


def describe(interface: str | None, channel: object | None) -> str:
    return f"interface={interface or '(from can.conf/env)'} channel={channel if channel is not None else '(from can.conf/env)'}"


def open_bus(interface: str | None = None, channel: object | None = None,
             bitrate: int | None = None, **kwargs) -> can.BusABC:
    """``can.Bus(...)`` that raises :class:`BusOpenError` with one line saying what and where."""
    params = {k: v for k, v in dict(kwargs).items() if v is not None}
    if interface is not None:
        params["interface"] = interface
    if channel is not None:
        params["channel"] = channel
    if bitrate is not None:
        params["bitrate"] = int(bitrate)
    if interface is not None and interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"unknown CAN interface '{interface}' (known: {known})")
    try:
        cfg = can.util.load_config(config={k: v for k, v in params.items()
                                           if k in ("interface", "channel", "bitrate")})
    except can.CanInterfaceNotImplementedError as exc:  # an unknown name from env or a file
        if interface is None and 'type "None"' in str(exc):  # no name anywhere: not "unknown"
            raise BusOpenError(NO_INTERFACE) from None
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"{_one_line(exc)} in {_config_source()} (known: {known})") from None
    except Exception as exc:  # noqa: BLE001 - malformed can.conf (configparser), CAN_CONFIG (json)
        raise BusOpenError(f"cannot read python-can's configuration ({_config_source()}): "
                           f"{type(exc).__name__}: {_one_line(exc)}") from None
    iface = cfg.get("interface")
    if not iface:
        raise BusOpenError(NO_INTERFACE)
    if iface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"unknown CAN interface '{iface}' (known: {known})")
    try:
        return can.Bus(**params)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        text = _one_line(exc)
        raise BusOpenError(
            f"cannot open CAN bus ({describe(cfg.get('interface'), cfg.get('channel'))}): {text}"
        ) from None
