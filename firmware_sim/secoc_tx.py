"""SecOC on the brake ECU's own frames: each ``BRAKE_ECU_STATUS`` followed by its authenticator.

Where it sits: :class:`firmware_sim.node.EcuNode` hands the frames the core returns to this
filter (``EcuNode(..., tx_filter=EcuStatusAuth(...))``) and sends what comes out, in order:
the sync pair first and then every second, each status frame, its authenticator. The gateway
verifies them (``[can] secoc = true``), so a node without the key cannot fake the ECU's state.
:func:`ecu_secoc` builds the receive filter and this one over one freshness store (one file
per node: two managers must never share a file).
"""
from __future__ import annotations

from pathlib import Path

from dbc.freshness import FreshnessManager
from dbc.secoc import KeyRing, load_key_file
from dbc.secoc_link import SecOCTransmitter

from .core import Frame
from .secoc_rx import EcuSecOC

__all__ = ["ECU_SENT", "EcuStatusAuth", "ecu_secoc"]

ECU_SENT = ("BRAKE_ECU_STATUS",)


class EcuStatusAuth:
    """``filter(now_s, frames) -> frames`` adding SecOC frames after each status frame."""

    def __init__(self, db, keys: KeyRing, fvm: FreshnessManager | None = None, *,
                 sync_period_s: float | None = None) -> None:
        self.tx = SecOCTransmitter(db, keys, fvm if fvm is not None else FreshnessManager(),
                                   ECU_SENT, sync_period_s=sync_period_s)
        self._ids = {lay.frame_id: name for name, lay in self.tx.layouts.items()}

    def __call__(self, now_s: float, frames: list[Frame]) -> list[Frame]:
        out: list[Frame] = []
        for f in frames:
            name = None if f.is_extended else self._ids.get(f.can_id)
            if name is None:
                out.append(f)
                continue
            out += [Frame(i, d) for i, d in self.tx.frames(name, f.data, now_s)]
        return out


def ecu_secoc(db, key_file: str | Path, freshness_file: str | Path | None = None
              ) -> tuple[EcuSecOC, EcuStatusAuth]:
    """(rx_filter, tx_filter) for an ECU node from its ``ecu.key`` and freshness store."""
    keys = load_key_file(key_file)
    fvm = FreshnessManager(freshness_file)
    return EcuSecOC(db, keys, fvm), EcuStatusAuth(db, keys, fvm)
