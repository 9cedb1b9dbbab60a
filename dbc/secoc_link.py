"""SecOC on the bus: the sender that adds authenticator and sync frames, the receiver that pairs
and verifies them. Shared by every node (firmware_sim and actuation only share dbc/).

Where it sits: a sender calls :meth:`SecOCTransmitter.frames` with a protected message's
E2E-protected payload and sends what it returns, in order, in the same send path::

    [SYNC, AUTH(sync)]   at the first frame and every SecOC_SyncPeriod (DBC)
    DATA, AUTH(data)

A receiver runs every received frame through :meth:`SecOCReceiver.receive` before its own logic
sees it. Frames of ids that SecOC does not protect pass through untouched; a protected data or
sync frame is held until its authenticator arrives (the pairing rule below) and is released
only when the MAC verifies at a fresh value; authenticator and sync frames are consumed.

Pairing rule: an authenticator frame is paired with one of the last ``max_pending`` held frames
of its message (newest first; the MAC decides which), received no more than
``SecOC_PairTimeout`` before it (bus timestamps when both frames carry one, else the receiver's
clock at ``receive``). A held frame that no authenticator claims in time is dropped as
``unpaired``; a frame that fails verification stays held, so an attacker's bad authenticator
cannot make the receiver drop the genuine frame before its genuine authenticator.

Each frame that is not used is counted once under one kind:

    forged         MAC wrong at every value it could have (including a wrong key with a key
                   id the receiver accepts)
    replayed       MAC right at a value already accepted (a recorded frame sent again)
    stale          MAC right at an older value that was never accepted (a delayed frame)
    wrong_key      KEY_ID not accepted (unknown, or retired after its rotation window)
    unpaired       data/sync frame without authenticator in time, or authenticator alone
    out_of_window  MAC right, but more than SecOC_AcceptanceWindow values ahead (sync needed)
    unsynced       no freshness value known yet for the message (waiting for its sync)
    malformed      a protected id with the wrong length, a remote or an extended frame
"""
from __future__ import annotations

import time
from collections import deque
from typing import Any, Callable, Iterable

from dbc.freshness import FreshnessManager, reconstruct
from dbc.secoc import KeyRing, SecOCLayout, secoc_layouts, truncated_mac

__all__ = ["KINDS", "SecOCReceiver", "SecOCTransmitter"]

KINDS = ("forged", "replayed", "stale", "wrong_key", "unpaired", "out_of_window", "unsynced",
         "malformed")


def _layouts_for(db, messages: Iterable[str]) -> dict[str, SecOCLayout]:
    all_ = secoc_layouts(db)
    out = {}
    for name in messages:
        if name not in all_:
            raise ValueError(f"{name} is not SecOC-protected in the DBC")
        out[name] = all_[name]
    return out


class SecOCTransmitter:
    """Authenticator (and sync) frames for the protected messages one node sends."""

    def __init__(self, db, keys: KeyRing, fvm: FreshnessManager, messages: Iterable[str], *,
                 sync_period_s: float | None = None) -> None:
        self.layouts = _layouts_for(db, messages)
        self.keys, self.fvm = keys, fvm
        # None: each message's SecOC_SyncPeriod from the DBC
        self.sync_period_s = None if sync_period_s is None else float(sync_period_s)
        self._last_sync: dict[str, float] = {}
        self.frames_authenticated = 0

    def _auth(self, lay: SecOCLayout, data_id: int, payload: bytes, fv: int) -> bytes:
        key = self.keys.current
        mac = truncated_mac(key.key, data_id, payload, fv, lay.freshness_bits, lay.mac_tx_bits)
        return lay.auth_fields.pack({"FRESHNESS": fv, "KEY_ID": key.key_id, "MAC": mac})

    def sync_frames(self, name: str) -> list[tuple[int, bytes]]:
        """``[(sync id, sync), (auth id, auth)]`` announcing the next full freshness value."""
        lay = self.layouts[name]
        fv = self.fvm.next_tx(name, lay.freshness_max)
        sync = lay.sync_fields.pack({"FRESHNESS": fv})
        return [(lay.sync_frame_id, sync),
                (lay.auth_frame_id, self._auth(lay, lay.sync_data_id, sync, fv))]

    def frames(self, name: str, payload: bytes, now_s: float) -> list[tuple[int, bytes]]:
        """Everything to send for one frame of ``name``, in order: a sync pair when due, the
        data frame itself, its authenticator."""
        lay = self.layouts[name]
        out: list[tuple[int, bytes]] = []
        last = self._last_sync.get(name)
        period = lay.sync_period_s if self.sync_period_s is None else self.sync_period_s
        if last is None or now_s - last >= period or now_s < last:
            out += self.sync_frames(name)
            self._last_sync[name] = now_s
        fv = self.fvm.next_tx(name, lay.freshness_max)
        payload = bytes(payload)
        out.append((lay.frame_id, payload))
        out.append((lay.auth_frame_id, self._auth(lay, lay.data_id, payload, fv)))
        self.frames_authenticated += 1
        return out


def _frame_fields(f) -> tuple[int, bytes, bool, bool, float | None]:
    """(can_id, data, is_extended, is_remote, timestamp_s) of a firmware_sim Frame or a
    python-can Message."""
    if hasattr(f, "can_id"):
        return f.can_id, bytes(f.data), bool(f.is_extended), bool(f.is_remote), f.timestamp_s
    return (f.arbitration_id, bytes(f.data), bool(f.is_extended_id), bool(f.is_remote_frame),
            getattr(f, "timestamp", None) or None)


class _Held:
    __slots__ = ("item", "data", "sync", "seen_s", "ts")

    def __init__(self, item, data: bytes, sync: bool, seen_s: float, ts: float | None) -> None:
        self.item, self.data, self.sync, self.seen_s, self.ts = item, data, sync, seen_s, ts


class SecOCReceiver:
    """Pairs and verifies the protected messages one node receives (pure; clock injected)."""

    def __init__(self, db, keys: KeyRing, fvm: FreshnessManager, messages: Iterable[str], *,
                 wall_clock: Callable[[], float] = time.time, max_pending: int = 4,
                 history: int = 256,
                 on_reject: Callable[[str, int, float], None] | None = None) -> None:
        """``on_reject(kind, can_id, t_s)`` is told of every frame not used: the kind (a key of
        :attr:`counts`), the id of the frame the verdict is about and when it was received
        (``now_s`` of its :meth:`receive` call), e.g. to list a trace's failures."""
        self.layouts = _layouts_for(db, messages)
        self.keys, self.fvm, self.wall_clock = keys, fvm, wall_clock
        self.max_pending = int(max_pending)
        self._by_data = {lay.frame_id: lay for lay in self.layouts.values()}
        self._by_sync = {lay.sync_frame_id: lay for lay in self.layouts.values()}
        self._by_auth = {lay.auth_frame_id: lay for lay in self.layouts.values()}
        self._held: dict[str, deque[_Held]] = {n: deque() for n in self.layouts}
        # values accepted lately: a frame verifying at one of them is a replay, else stale
        self._accepted: dict[str, deque[int]] = {n: deque(maxlen=history) for n in self.layouts}
        self._accepted_set: dict[str, set[int]] = {n: set() for n in self.layouts}
        self.counts: dict[str, int] = dict.fromkeys(("accepted", "synced") + KINDS, 0)
        self.on_reject = on_reject

    def _reject(self, kind: str, can_id: int, t_s: float) -> None:
        self.counts[kind] += 1
        if self.on_reject is not None:
            self.on_reject(kind, can_id, t_s)

    # -- per call ------------------------------------------------------------------------------
    def receive(self, now_s: float, frames: Iterable[Any]) -> list[Any]:
        """The frames the node may use, in order: unprotected ones as they came, protected data
        frames once verified (sync and authenticator frames are consumed)."""
        self._expire(now_s)
        out: list[Any] = []
        for item in frames:
            can_id, data, ext, remote, ts = _frame_fields(item)
            lay = None if ext else (self._by_data.get(can_id) or self._by_sync.get(can_id)
                                    or self._by_auth.get(can_id))
            if lay is None:  # not SecOC's (an extended id is another id than the standard one)
                out.append(item)
                continue
            if remote or len(data) != 8:
                self._reject("malformed", can_id, now_s)
                continue
            if can_id == lay.auth_frame_id:
                released = self._verify(lay, data, now_s, ts)
                if released is not None:
                    out.append(released)
                continue
            held = self._held[lay.name]
            held.append(_Held(item, data, can_id == lay.sync_frame_id, now_s, ts))
            while len(held) > self.max_pending:
                self._reject_held(lay, held.popleft())
        return out

    def _expire(self, now_s: float) -> None:
        for name, held in self._held.items():
            limit = self.layouts[name].pair_timeout_s + 1e-9
            while held and now_s - held[0].seen_s > limit:
                self._reject_held(self.layouts[name], held.popleft())

    def _reject_held(self, lay: SecOCLayout, h: _Held) -> None:
        """A held data or sync frame whose authenticator never came."""
        self._reject("unpaired", lay.sync_frame_id if h.sync else lay.frame_id, h.seen_s)

    # -- one authenticator ---------------------------------------------------------------------
    def _mac(self, key: bytes, lay: SecOCLayout, h: _Held, fv: int) -> int:
        data_id = lay.sync_data_id if h.sync else lay.data_id
        return truncated_mac(key, data_id, h.data, fv, lay.freshness_bits, lay.mac_tx_bits)

    def _verify(self, lay: SecOCLayout, auth: bytes, now_s: float, ts: float | None):
        fields = lay.auth_fields.unpack(auth)
        t, key_id, mac = fields["FRESHNESS"], fields["KEY_ID"], fields["MAC"]
        key = self.keys.accepted(self.wall_clock()).get(key_id)
        if key is None:
            self._reject("wrong_key", lay.auth_frame_id, now_s)
            return None
        held = self._held[lay.name]
        limit = lay.pair_timeout_s + 1e-9
        cands = [h for h in reversed(held)
                 if h.ts is None or ts is None or 0.0 <= ts - h.ts <= limit]
        if not cands:
            self._reject("unpaired", lay.auth_frame_id, now_s)
            return None
        last = self.fvm.rx_last(lay.name)
        mod = 1 << lay.freshness_tx_bits
        for h in cands:
            if h.sync:
                fv = lay.sync_fields.unpack(h.data)["FRESHNESS"]
                if fv % mod != t or self._mac(key, lay, h, fv) != mac:
                    continue
                held.remove(h)
                if last is not None and fv <= last:
                    self._reject("replayed" if fv in self._accepted_set[lay.name] else "stale",
                                 lay.auth_frame_id, now_s)
                    return None
                self._accept(lay, fv)
                self.counts["synced"] += 1
                return None
            if last is None:
                continue
            fv = reconstruct(t, lay.freshness_tx_bits, last)
            if fv - last <= lay.acceptance_window and self._mac(key, lay, h, fv) == mac:
                held.remove(h)
                self._accept(lay, fv)
                self.counts["accepted"] += 1
                return h.item
        kind, matched = self._classify(lay, key, cands, t, mac, last)
        if matched is not None:  # identified (a genuine frame, old): it is not waiting for more
            held.remove(matched)
        self._reject(kind, lay.auth_frame_id, now_s)
        return None

    def _accept(self, lay: SecOCLayout, fv: int) -> None:
        self.fvm.accept_rx(lay.name, fv)
        hist, seen = self._accepted[lay.name], self._accepted_set[lay.name]
        if len(hist) == hist.maxlen:
            seen.discard(hist[0])
        hist.append(fv)
        seen.add(fv)

    def _classify(self, lay, key, cands, t, mac, last) -> tuple[str, _Held | None]:
        """Why no held frame verified, and the held frame the MAC does belong to, if any (only
        on failure, so the extra MACs cost only attackers)."""
        data = [h for h in cands if not h.sync]
        if not data:
            return "forged", None
        if last is None:
            # before the first sync the frame cannot be verified, but its authenticator came:
            # it is consumed with it (the newest held one, as a sender sends), not left to
            # expire as "unpaired" as well
            return "unsynced", data[0]
        mod = 1 << lay.freshness_tx_bits
        fv_next = reconstruct(t, lay.freshness_tx_bits, last)
        past = fv_next - mod  # the latest value at or below the last accepted with these bits
        for h in data:
            if past >= 0 and self._mac(key, lay, h, past) == mac:
                return ("replayed" if past in self._accepted_set[lay.name] else "stale"), h
            if fv_next - last > lay.acceptance_window and self._mac(key, lay, h, fv_next) == mac:
                return "out_of_window", h
        return "forged", None
