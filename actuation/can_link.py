"""State of a CAN network interface, and the check that a socketcan channel is there and up.

:func:`can_link` reads sysfs (and ``ip -details -json link show``), :func:`check_can_link`
turns a missing or down socketcan channel into one line with the fix (:class:`CanLinkError`).
Used by :meth:`actuation.supervisor.Supervisor.from_config` before it opens the bus, by
``vcas doctor`` and by the HIL bench. Split out of :mod:`actuation.supervisor`, which
re-exports every name.
"""
from __future__ import annotations

import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from vcas.errors import UserError

__all__ = ["CanLink", "CanLinkError", "can_link", "check_can_link"]


class CanLinkError(UserError):
    exit_code = 1


# -- CAN link state (also used by `vcas doctor`) ---------------------------------------------
@dataclass(frozen=True, slots=True)
class CanLink:
    channel: str
    exists: bool
    up: bool = False
    operstate: str = ""
    kind: str = ""  # "can", "vcan", ... from `ip -details -json link show`
    bitrate_bps: int | None = None
    can_state: str = ""  # ERROR-ACTIVE, BUS-OFF, ...


def can_link(channel: str, sysfs_net: str | os.PathLike = "/sys/class/net",
             ip_cmd: str | None = "ip") -> CanLink:
    """State of network interface ``channel`` from sysfs (up flag, operstate) and, when ``ip_cmd``
    is given, its kind and bitrate from ``ip -details -json link show``. Never raises."""
    base = Path(sysfs_net) / channel
    if not base.exists():
        return CanLink(channel, False)
    try:
        flags = int((base / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        flags = 0
    try:
        operstate = (base / "operstate").read_text().strip()
    except OSError:
        operstate = ""
    kind, bitrate, state = "", None, ""
    if ip_cmd:
        try:
            out = subprocess.run([ip_cmd, "-details", "-json", "link", "show", channel],
                                 capture_output=True, text=True, timeout=2.0, check=False).stdout
            info = (json.loads(out or "[]") or [{}])[0].get("linkinfo", {})
            kind = str(info.get("info_kind", ""))
            data = info.get("info_data", {}) or {}
            bitrate = (data.get("bittiming") or {}).get("bitrate")
            state = str(data.get("state", ""))
        except (OSError, ValueError, subprocess.SubprocessError, IndexError, AttributeError):
            pass
    # IFF_UP (0x1) is what `ip link set up` sets; vcan reports operstate "unknown" when up.
    up = bool(flags & 0x1) and operstate != "down"
    return CanLink(channel, True, up, operstate, kind, int(bitrate) if bitrate else None, state)


def check_can_link(interface: str | None, channel: str | None,
                   sysfs_net: str | os.PathLike = "/sys/class/net") -> None:
    """For socketcan: raise :class:`CanLinkError` (one line with the fix) if ``channel`` is missing
    or down. Other interfaces are not checked here (python-can reports them on open)."""
    interface = interface or os.environ.get("CAN_INTERFACE")
    channel = channel or os.environ.get("CAN_CHANNEL")
    if interface != "socketcan" or not channel:
        return
    link = can_link(channel, sysfs_net, ip_cmd=None)
    vcan = channel.startswith("vcan")
    fix = f"sudo deploy/setup-can.sh {'--vcan ' + channel if vcan else channel}"
    if not link.exists:
        raise CanLinkError(f"CAN channel '{channel}' does not exist -> fix: {fix}")
    if not link.up:
        raise CanLinkError(f"CAN channel '{channel}' is down -> fix: {fix}")

