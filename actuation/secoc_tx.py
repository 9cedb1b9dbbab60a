"""The gateway's SecOC sender: the authenticator (and sync) frames around each brake request.

Where it sits: :class:`actuation.can_requester.BrakeRequester` builds one when ``[can] secoc =
true`` and, in every send path (cyclic thread, immediate frame on a mode change, manual tick,
final NONE), sends ``before`` frames, the E2E-protected request, then ``after`` frames, in that
order and under the same bus lock::

    before = [VCAS_BRAKE_REQUEST_SYNC, VCAS_BRAKE_REQUEST_AUTH]   first frame, then every 1 s
    after  = [VCAS_BRAKE_REQUEST_AUTH]                            every frame

The key comes from ``[can] secoc_key_file`` (``gateway.key`` of ``vcas keys new``), the freshness
values from ``[can] secoc_freshness_file`` (:mod:`dbc.freshness`); layout and widths from the DBC
(:mod:`dbc.secoc`).
"""
from __future__ import annotations

import can

from dbc.freshness import FreshnessError, FreshnessManager
from dbc.secoc import KeyFileError, KeyRing, load_key_file
from dbc.secoc_link import SecOCReceiver, SecOCTransmitter
from vcas.errors import ConfigError

__all__ = ["GATEWAY_PROTECTED", "GatewaySecOC"]

GATEWAY_PROTECTED = ("VCAS_BRAKE_REQUEST",)
#: what the gateway monitors and must be able to trust: the ECU's status, and the vehicle's
#: dynamics whose ego speed shapes the brake decision (vcas.risk's stopping-distance form)
GATEWAY_VERIFIED = ("BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS")


class GatewaySecOC:
    """``split(frame_id, payload, now_s) -> (before, after)`` python-can messages for one
    frame; :attr:`rx` verifies the ECU's status and the vehicle's dynamics frames (:meth:`SecOCReceiver.receive`)."""

    def __init__(self, db, keys: KeyRing, fvm: FreshnessManager | None = None, *,
                 sync_period_s: float | None = None) -> None:
        self.tx = SecOCTransmitter(db, keys, fvm if fvm is not None else FreshnessManager(),
                                   GATEWAY_PROTECTED, sync_period_s=sync_period_s)
        self.frame_ids = {lay.frame_id: name for name, lay in self.tx.layouts.items()}
        # the ECU's status, verified over the same freshness store (one store per node)
        self.rx = SecOCReceiver(db, keys, self.tx.fvm, GATEWAY_VERIFIED)

    @classmethod
    def from_config(cls, db, can_cfg) -> "GatewaySecOC":
        """From ``[can] secoc_key_file`` / ``secoc_freshness_file``; a bad file is one line."""
        try:
            keys = load_key_file(can_cfg.secoc_key_file)
            fvm = FreshnessManager(can_cfg.secoc_freshness_file)
        except (KeyFileError, FreshnessError) as exc:
            raise ConfigError(f"[can] secoc: {exc}") from None
        return cls(db, keys, fvm)

    def split(self, frame_id: int, payload: bytes, now_s: float, timestamp: float = 0.0
              ) -> tuple[list[can.Message], list[can.Message]]:
        """Frames to send before and after the protected frame ``frame_id`` carrying ``payload``
        (nothing for a frame id SecOC does not protect). ``now_s`` paces the sync frames;
        ``timestamp`` is what the protected frame carries (a virtual bus with
        ``preserve_timestamps`` passes it on, and the receiver pairs by it)."""
        name = self.frame_ids.get(frame_id)
        if name is None:
            return [], []
        frames = self.tx.frames(name, payload, now_s)
        i = next(k for k, (fid, data) in enumerate(frames) if fid == frame_id)
        msgs = [can.Message(arbitration_id=fid, data=data, is_extended_id=False, timestamp=timestamp)
                for fid, data in frames]
        return msgs[:i], msgs[i + 1:]
