"""The bus arguments every bus-using subcommand shares, defined once (python-can style).

``--bus`` has one meaning in every command: the CAN bus to use, ``--bus INTERFACE[:CHANNEL]``
being the short form of ``-i INTERFACE -c CHANNEL`` (``-i``/``-c`` win where both are given). In
``vcas run`` it also switches the CAN output on, so there a bare ``--bus`` means "the bus of
``-i/-c``, else ``[can]``, can.conf or CAN_INTERFACE"; in ``vcas hil run`` a bare ``--bus`` is the
bench's default, a fresh in-process virtual bus.
"""
from __future__ import annotations

import argparse

BUS_METAVAR = "INTERFACE[:CHANNEL]"


def split_bus_spec(spec: str | None) -> tuple[str | None, str | None]:
    """``"socketcan:vcan0"`` -> ("socketcan", "vcan0"), ``"virtual"`` -> ("virtual", None),
    a bare ``--bus`` (True / None / "") -> (None, None)."""
    if not isinstance(spec, str) or not spec.strip():
        return None, None
    interface, _, channel = spec.strip().partition(":")
    return interface.strip() or None, channel.strip() or None


def add_bus_arguments(parser: argparse.ArgumentParser, *, default_interface: str | None = None,
                      default_channel: str | None = None) -> None:
    g = parser.add_argument_group("CAN bus (python-can; unset values come from CAN_INTERFACE/"
                                  "CAN_CHANNEL/CAN_BITRATE or can.conf)")
    g.add_argument("-i", "--interface", default=default_interface,
                   help="python-can interface: socketcan, virtual, slcan, remote, ..."
                        + (f" (default: {default_interface})" if default_interface else ""))
    g.add_argument("-c", "--channel", default=default_channel,
                   help="channel: can0, vcan0, /dev/ttyACM0@115200, ws://127.0.0.1:54701/, ..."
                        + (f" (default: {default_channel})" if default_channel else ""))
    g.add_argument("-b", "--bitrate", type=_bitrate, default=None,
                   help="bitrate in bit/s where the interface sets it (the DBC says 500000)")


def _bitrate(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number of bit/s: {text!r}") from None
    if not 10_000 <= value <= 8_000_000:  # CAN classic 10 kbit/s .. CAN FD data phase 8 Mbit/s
        raise argparse.ArgumentTypeError(f"must lie in 10000..8000000 bit/s, got {value}")
    return value


def open_bus_from_args(args: argparse.Namespace, can_config=None):
    """The bus of ``-i/-c/-b``; what they leave out comes from ``can_config`` ([can] of a
    ``--config`` file) when given, then from python-can's environment and can.conf."""
    from actuation.bus import open_bus

    interface, channel, bitrate = args.interface, args.channel, args.bitrate
    if can_config is not None:
        interface = interface or can_config.interface
        channel = channel or can_config.channel
        if bitrate is None:
            bitrate = can_config.bitrate_bps
    return open_bus(interface, channel, bitrate)
