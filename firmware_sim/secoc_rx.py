"""SecOC verification in front of the brake ECU core: only authenticated frames reach it.

Where it sits: :class:`firmware_sim.node.EcuNode` drains the bus, hands the frames to this
filter (``EcuNode(..., rx_filter=EcuSecOC(...))``) and steps :class:`firmware_sim.core.BrakeEcu`
with what comes out. ``VCAS_BRAKE_REQUEST`` and ``VEHICLE_DYNAMICS`` frames are released only
when their authenticator frame arrives in time and verifies at a fresh freshness value
(:class:`dbc.secoc_link.SecOCReceiver`); every other frame passes untouched. So a node without
the key cannot brake, release, fake a driver override (kick-down) or make the core latch FAULT:
its frames never reach the core, they are counted in :attr:`EcuSecOC.counts` by kind (forged,
replayed, stale, wrong_key, unpaired, ...). Losing the genuine frames (a flood, a missing key)
ends in the core's own request timeout: brake released, never held.

Pure: no bus, no sleeps, the clock comes in with each call.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterable

from dbc.freshness import FreshnessManager
from dbc.secoc import KeyRing, load_key_file
from dbc.secoc_link import KINDS, SecOCReceiver

from .core import Frame

__all__ = ["ECU_PROTECTED", "EcuSecOC", "KINDS"]

#: what the ECU acts on and an attacker must not be able to send
ECU_PROTECTED = ("VCAS_BRAKE_REQUEST", "VEHICLE_DYNAMICS")


class EcuSecOC:
    """``filter(now_s, frames) -> frames`` for :class:`EcuNode`; counts each rejection kind."""

    def __init__(self, db, keys: KeyRing, fvm: FreshnessManager | None = None, *,
                 messages: Iterable[str] = ECU_PROTECTED,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.receiver = SecOCReceiver(db, keys, fvm if fvm is not None else FreshnessManager(),
                                      messages, wall_clock=wall_clock)

    @classmethod
    def from_files(cls, db, key_file: str | Path, freshness_file: str | Path | None = None,
                   **kw) -> "EcuSecOC":
        """From an ``ecu.key`` (``vcas keys new``) and the ECU's freshness store."""
        return cls(db, load_key_file(key_file), FreshnessManager(freshness_file), **kw)

    def __call__(self, now_s: float, frames: list[Frame]) -> list[Frame]:
        return self.receiver.receive(now_s, frames)

    @property
    def counts(self) -> dict[str, int]:
        """accepted, synced and one counter per rejection kind (:data:`KINDS`)."""
        return dict(self.receiver.counts)
