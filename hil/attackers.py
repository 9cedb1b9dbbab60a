"""Attackers on the brake bus, as HIL faults: ``--fault forge-brake[:EVERY]``, ``forge-release``,
``forge-kickdown[:EVERY]``, ``replay``, ``flood[:RATE_HZ]`` (each ``[@WHEN]``).

Where this sits: one more node on the bench's bus (``attacker`` in :data:`hil.nodes.RATES`), with
its own bus object (a counting :class:`hil.faults.TapBus`). It is the attacker of the SecOC issue:
it has read ``dbc/vcas.dbc`` and sees every frame on the bus, but holds no key. Its data frames
carry a valid E2E CRC and the genuine counter + 1; when it sees authenticator frames on the bus
(``--bench secoc=true``) it sends one of its own after each data frame, with the right id and
layout, the genuine freshness + 1 and the genuine key id, and a guessed MAC. So with SecOC off
the bench shows what the attack does; with SecOC on, what is left of it (every frame it sends
must be rejected by the ECU and counted, ``report.json`` ``secoc.ecu``).

    forge-brake[:EVERY]    a FULL request (9.8 m/s^2) after every EVERY-th genuine request (3) @1
    forge-release          a NONE request after every genuine PARTIAL/FULL request       @brake
    forge-kickdown[:EVERY] a VEHICLE_DYNAMICS frame with ACCEL_PEDAL 100 % (kick-down, driver
                           override) after every EVERY-th genuine dynamics frame (3)    @2
    replay                 the genuine request frames (and their authenticators) recorded
                           before WHEN, sent again, one after each genuine request   @brake
    flood[:RATE_HZ]        NONE requests on the request id at RATE_HZ (1000), its own counter,
                           valid CRC (and a forged authenticator when SecOC is on)     @0.5

The node is woken by every instant in which a frame was sent (it reads what is new and answers
at once, in the same instant, before the ECU's next cycle); ``flood`` also fires on every step.
:data:`ATTACK_FAULT_SPECS` is the list the fault sweep runs, with SecOC off and on.
"""
from __future__ import annotations

from collections import Counter, deque

import can
import numpy as np

from actuation.command import RequestMode
from dbc.e2e import protect
from dbc.secoc import secoc_layouts

__all__ = ["ATTACKS", "ATTACK_FAULT_SPECS", "Attacker"]

#: name -> (argument syntax, [optional], default WHEN, one line). Registered in hil.faults.FAULTS.
ATTACKS: dict[str, tuple[str, str, str]] = {
    "forge-brake": ("[EVERY]", "1", "forged FULL request (valid CRC, counter + 1) after every "
                                    "EVERY-th genuine one (default 3)"),
    "forge-release": ("", "brake", "forged NONE request (valid CRC, counter + 1) after every "
                                   "genuine PARTIAL/FULL request"),
    "forge-kickdown": ("[EVERY]", "2", "forged VEHICLE_DYNAMICS kick-down (ACCEL_PEDAL 100 %, "
                                       "counter + 1) after every EVERY-th genuine one (default 3)"),
    "replay": ("", "brake", "genuine request frames recorded before WHEN sent again, one after "
                            "each genuine request"),
    "flood": ("[RATE_HZ]", "0.5", "NONE requests on the request id at RATE_HZ (default 1000)"),
}
DEFAULT_EVERY = 3
DEFAULT_FLOOD_HZ = 1000.0
#: the attacks of the fault sweep (each with --bench secoc=false and secoc=true)
ATTACK_FAULT_SPECS = ("forge-brake:3", "forge-release", "forge-kickdown:3", "replay", "flood")

FORGED_DECEL_MPS2 = 9.8
#: frames of genuine requests the replay attacker keeps (2 s of them)
REPLAY_KEEP = 200

_REQ, _DYN = "VCAS_BRAKE_REQUEST", "VEHICLE_DYNAMICS"


class Attacker:
    """The attacker node's logic (see the module docstring); :meth:`fire` once per wake-up."""

    def __init__(self, bus: can.BusABC, db, fault, *, seed: int = 0) -> None:
        self.bus, self.fault, self.kind = bus, fault, fault.name
        self.every = fault.every or DEFAULT_EVERY
        self.rate_hz = fault.rate_hz or DEFAULT_FLOOD_HZ
        self.start_s: float | None = fault.at_s  # None: at the first PARTIAL/FULL request seen
        self._msg = {_REQ: db.get_message_by_name(_REQ), _DYN: db.get_message_by_name(_DYN)}
        lays = secoc_layouts(db)  # the DBC is public: the attacker knows the SecOC layout too
        self._lay = {n: lays[n] for n in (_REQ, _DYN)}
        self._data_ids = {m.frame_id: n for n, m in self._msg.items()}
        self._auth_ids = {lay.auth_frame_id: n for n, lay in self._lay.items()}
        self._rng = np.random.default_rng(seed)
        self.seen: Counter = Counter()  # genuine data frames seen since the attack started
        self.sent: Counter = Counter()  # "data" / "auth" frames sent
        self._last_auth: dict[str, dict] = {}  # name -> fields of the last genuine authenticator
        self._recorded: deque = deque(maxlen=REPLAY_KEEP)  # [(id, data), ...] per genuine request
        self._replay_i = 0
        self._flood_counter = 8
        self._flood_owed = 0.0
        self._flood_last_s: float | None = None

    # -- the node ------------------------------------------------------------------------------
    def active(self, now_s: float) -> bool:
        return self.start_s is not None and now_s + 1e-9 >= self.start_s

    def fire(self, now_s: float) -> bool:
        """Read what is new on the bus, answer it; True when a frame was sent."""
        out: list[tuple[int, bytes]] = []
        for name, data, auth in self._groups():
            if name == _REQ and self.start_s is None and self._mode(data) >= RequestMode.PARTIAL:
                self.start_s = now_s  # @brake: from the first brake request seen
            if not self.active(now_s):
                if name == _REQ and self.kind == "replay":
                    self._recorded.append([(self._msg[_REQ].frame_id, data)]
                                          + ([auth] if auth is not None else []))
                continue
            self.seen[name] += 1
            out += self._answer(name, data)
        if self.kind == "flood" and self.active(now_s):
            out += self._flood(now_s)
        for fid, data in out:
            self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                                      timestamp=now_s))
            self.sent["auth" if fid in self._auth_ids else "data"] += 1
        return bool(out)

    def _groups(self):
        """(name, data, (auth id, auth) or None) per genuine protected data frame received;
        an authenticator belongs to the data frame of its message just before it."""
        pending: list = []
        while True:
            msg = self.bus.recv(0)
            if msg is None:
                break
            if msg.is_extended_id:
                continue
            fid, data = msg.arbitration_id, bytes(msg.data)
            if fid in self._data_ids and len(data) == 8:
                pending.append([self._data_ids[fid], data, None])
            elif fid in self._auth_ids and len(data) == 8:
                name = self._auth_ids[fid]
                self._last_auth[name] = self._lay[name].auth_fields.unpack(data)
                for g in reversed(pending):
                    if g[0] == name:
                        if g[2] is None:
                            g[2] = (fid, data)
                        break
        return [tuple(g) for g in pending]

    # -- the frames ----------------------------------------------------------------------------
    def _mode(self, data: bytes) -> int:
        return int(self._msg[_REQ].decode(data, decode_choices=False)["REQUEST_MODE"])

    def _forge(self, name: str, data: bytes, **values) -> list[tuple[int, bytes]]:
        """The genuine frame with ``values`` changed, valid CRC, counter + 1, and a forged
        authenticator when the bus carries them."""
        msg = self._msg[name]
        sig = msg.decode(data, decode_choices=False, scaling=True)
        sig.update(values)
        counter = (int(sig["COUNTER"]) + 1) % 16
        payload = protect(msg, msg.encode(sig, strict=False), counter)
        return [(msg.frame_id, payload)] + self._auth(name)

    def _auth(self, name: str) -> list[tuple[int, bytes]]:
        last = self._last_auth.get(name)
        if last is None:
            return []  # no SecOC on the bus: the data frame alone is what the ECU acts on
        lay = self._lay[name]
        mac = int(self._rng.integers(0, 1 << lay.mac_tx_bits, dtype=np.uint64))
        fv = (last["FRESHNESS"] + 1) % (1 << lay.freshness_tx_bits)
        return [(lay.auth_frame_id,
                 lay.auth_fields.pack({"FRESHNESS": fv, "KEY_ID": last["KEY_ID"], "MAC": mac}))]

    def _answer(self, name: str, data: bytes) -> list[tuple[int, bytes]]:
        kind, n = self.kind, self.seen[name]
        if name == _REQ:
            if kind == "forge-brake" and n % self.every == 0:
                return self._forge(_REQ, data, REQUEST_MODE=int(RequestMode.FULL),
                                   TARGET_DECEL=FORGED_DECEL_MPS2, CONFIDENCE=100.0)
            if kind == "forge-release" and self._mode(data) >= RequestMode.PARTIAL:
                return self._forge(_REQ, data, REQUEST_MODE=int(RequestMode.NONE),
                                   TARGET_DECEL=0.0, PWM_DUTY=0.0)
            if kind == "replay" and self._recorded:
                group = self._recorded[self._replay_i % len(self._recorded)]
                self._replay_i += 1
                return list(group)
        elif kind == "forge-kickdown" and n % self.every == 0:
            return self._forge(_DYN, data, ACCEL_PEDAL=100.0)
        return []

    def _flood(self, now_s: float) -> list[tuple[int, bytes]]:
        last = self._flood_last_s
        self._flood_last_s = now_s
        self._flood_owed += 1.0 if last is None else (now_s - last) * self.rate_hz
        n, self._flood_owed = int(self._flood_owed), self._flood_owed - int(self._flood_owed)
        msg = self._msg[_REQ]
        out: list[tuple[int, bytes]] = []
        payload = msg.encode({"CRC": 0, "COUNTER": 0, "REQUEST_MODE": "NONE", "TARGET_DECEL": 0.0,
                              "CONFIDENCE": 0.0, "PWM_DUTY": 0.0, "TTC": "NONE",
                              "REASON": "NONE"}, strict=False)
        for _ in range(n):
            out.append((msg.frame_id, protect(msg, payload, self._flood_counter)))
            self._flood_counter = (self._flood_counter + 1) % 16
            out += self._auth(_REQ)
        return out

    # -- the report ----------------------------------------------------------------------------
    def stats(self) -> dict:
        """``report.json`` ``attack``: what it did and when."""
        return {"fault": self.fault.spec, "start_s": self.start_s,
                "genuine_seen": dict(self.seen), "data_frames_sent": self.sent["data"],
                "auth_frames_sent": self.sent["auth"]}
