"""``vcas trace inspect --key FILE``: verify every SecOC authenticator and freshness value in a
trace, with the receiver the brake ECU and the gateway use (:class:`dbc.secoc_link.SecOCReceiver`).

Every message the DBC protects (``SecOC_AuthMessage``) is verified as a receiver on the bus would
have verified it, frame by frame in trace order, pairing by the trace's timestamps. Each frame a
receiver would not have used is one failure: which id, when, and why:

    forged         bad MAC (at every freshness value it could have)
    replayed       MAC right at a freshness value already accepted: a recorded frame sent again
    stale          MAC right at an older value never accepted: a delayed frame
    wrong_key      its KEY_ID is not in the key file (or retired at that time)
    unpaired       a data or sync frame without its authenticator within SecOC_PairTimeout, or an
                   authenticator without a frame (missing authenticator)
    out_of_window  MAC right, but beyond SecOC_AcceptanceWindow (a sync was lost)
    malformed      a protected id with a wrong length

Frames before a message's first sync frame cannot be verified (the full freshness value is not
known yet): they are counted ``unverified``, not failures; a trace recorded from the start of a
run has none. Needs ``dbc.secoc`` (the cryptography package) only when ``--key`` is given.
"""
from __future__ import annotations

import time

import can

__all__ = ["FAILURE_KINDS", "SecOCTraceError", "SecOCVerifier", "verify_trace"]

#: the rejection kinds that are failures (``unsynced`` is reported as unverified instead)
FAILURE_KINDS = ("forged", "replayed", "stale", "wrong_key", "unpaired", "out_of_window",
                 "malformed")
WHY = {
    "forged": "bad MAC",
    "replayed": "freshness value already accepted (a recorded frame sent again)",
    "stale": "stale freshness value (older than the last accepted)",
    "wrong_key": "key id not in the key file",
    "unpaired": "missing authenticator (none within the pair timeout)",
    "out_of_window": "freshness value beyond the acceptance window",
    "malformed": "wrong length, remote or extended frame on a protected id",
    "unsynced": "no sync frame yet: freshness unknown",
}
MAX_LISTED = 200


class SecOCTraceError(Exception):
    """A key file that cannot be used (one line)."""


class SecOCVerifier:
    """Feed every frame of a trace (:meth:`feed`, reader tuples), then :meth:`result`."""

    def __init__(self, dbcs, key_file) -> None:
        from dbc.freshness import FreshnessManager
        from dbc.secoc import KeyFileError, load_key_file, secoc_layouts
        from dbc.secoc_link import SecOCReceiver

        try:
            ring = load_key_file(key_file)
        except KeyFileError as exc:
            raise SecOCTraceError(f"--key: {str(exc).splitlines()[0]}") from None
        db = lays = None
        for cand in getattr(dbcs, "databases", [dbcs]):
            try:
                found = secoc_layouts(cand)
            except ValueError as exc:
                raise SecOCTraceError(f"--key: {exc}") from None
            if found:
                db, lays = cand, found
                break
        if not lays:
            raise SecOCTraceError("--key: the DBC protects no message with SecOC "
                                  "(no SecOC_AuthMessage attribute)")
        self.ring = ring
        self.lays = lays
        names = {lay.frame_id: n for n, lay in lays.items()}
        names.update({lay.auth_frame_id: f"{n}_AUTH" for n, lay in lays.items()})
        names.update({lay.sync_frame_id: f"{n}_SYNC" for n, lay in lays.items()})
        self.names = names
        self._t = 0.0
        #: (kind, t_s, can_id) of every frame the receiver did not use, in trace order
        self.failures: list[tuple[str, float, int]] = []
        self.rx = SecOCReceiver(db, ring, FreshnessManager(), list(lays), wall_clock=self._wall,
                                on_reject=lambda kind, fid, t: self.failures.append((kind, t, fid)))
        self.frames = 0
        self.last_t = 0.0

    def _wall(self) -> float:
        # key rotation windows by the trace's own time when it is UNIX time (a bench trace
        # starts at 0: then now)
        return self._t if self._t > 1e9 else time.time()

    def feed(self, fr) -> None:
        ts, aid, ext, data, _ch, _line, _dlc, rtr, err, _fd, _text = fr
        if err or ext or aid not in self.names:
            return
        self.frames += 1
        t = float(ts) if ts is not None else self.last_t
        self.last_t = max(self.last_t, t)
        self._t = t
        self.rx.receive(t, [can.Message(arbitration_id=aid, data=bytes(data),
                                        is_extended_id=False, is_remote_frame=bool(rtr),
                                        timestamp=ts or 0.0)])

    def result(self) -> dict:
        """The ``secoc`` section of the inspect report."""
        rx = self.rx
        rx.receive(self.last_t + 1.0, [])  # still held at the end: never got an authenticator
        counts = dict(rx.counts)
        failures = self._merged([(k, ts, fid) for k, ts, fid in self.failures
                                 if k in FAILURE_KINDS])
        listed = [{"id_hex": f"0x{fid:03X}", "name": self.names.get(fid, "?"),
                   "t_s": round(ts, 6), "kind": k, "why": WHY[k]}
                  for k, ts, fid in failures[:MAX_LISTED]]
        return {"key_id": self.ring.current.key_id, "messages": sorted(self.lays),
                "frames": self.frames, "authenticated": counts["accepted"],
                "synced": counts["synced"], "unverified": counts["unsynced"],
                "failures": len(failures),
                "by_kind": {k: sum(1 for f in failures if f[0] == k) for k in FAILURE_KINDS},
                "listed": listed}

    def _merged(self, failures):
        """One failure per bad frame: a data frame whose authenticator failed (bad MAC) is held
        until it expires and counted ``unpaired`` as well by the receiver; here it is the
        authenticator's failure only."""
        bad_auth = {}
        for k, ts, fid in failures:
            if k == "forged":
                bad_auth.setdefault(fid, []).append(ts)
        out = []
        for k, ts, fid in failures:
            if k == "unpaired":
                lay = next((x for x in self.lays.values() if x.frame_id == fid), None)
                if lay is not None and any(
                        0.0 <= t - ts <= lay.pair_timeout_s + 1e-9
                        for t in bad_auth.get(lay.auth_frame_id, ())):
                    continue
            out.append((k, ts, fid))
        return out


def verify_trace(reader, dbcs, key_file) -> dict:
    """Every frame of ``reader`` (a :class:`vcas.tracetool.readers.TraceReader`) through the
    SecOC receiver of every protected message; the ``secoc`` section of the inspect report."""
    v = SecOCVerifier(dbcs, key_file)
    for fr in reader:
        v.feed(fr)
    return v.result()
