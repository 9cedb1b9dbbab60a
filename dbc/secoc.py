"""AUTOSAR SecOC for the frames in the DBC: layout, CMAC-AES-128 authenticator, key files.

Where it sits: both ends (the gateway's :mod:`actuation.secoc_tx` and the brake ECU's
:mod:`firmware_sim.secoc_rx`) build on this module and on :mod:`dbc.freshness` (the Freshness
Value Manager), and on nothing else they do not share, so a frame authenticated by one end is
verified by the other from the DBC alone.

Layout (classic CAN, no FD needed). A protected message (``VCAS_BRAKE_REQUEST``,
``BRAKE_ECU_STATUS``, ``VEHICLE_DYNAMICS``) keeps its E2E-protected 8-byte payload unchanged and
is followed, in the same send path, by its authenticator frame (``SecOC_AuthMessage``)::

    FRESHNESS  low bits of the full freshness value (width: the DBC signal, 12 bits)
    KEY_ID     id of the key the MAC was made with (4 bits; rotation)
    MAC        leading bits of CMAC-AES-128 (width: the DBC signal, 48 bits)

    MAC input = SecOC_DataID (16 bit) || 8-byte E2E-protected payload || full freshness
                (SecOC_FreshnessLength bits), big-endian, zero-padded to a whole byte

which is exactly what :func:`cantools.autosar.secoc.compute_authenticator` feeds its
authenticator function (payload length 8, freshness length 48), tested for equality. With 48
bits the input is 16 bytes, one AES block. A sync message (``SecOC_SyncMessage``) carries the
full freshness value; it is authenticated by the next authenticator frame of its message with
the sync's own data id. The receiver uses a frame only when its authenticator arrives within
``SecOC_PairTimeout`` ms (see :mod:`firmware_sim.secoc_rx`). The sync frame goes out before
the first protected frame and then every ``SecOC_SyncPeriod`` ms (not a ``GenMsgCycleTime``:
with SecOC off it is not on the bus at all).

Every width, id and window comes from DBC attributes and signal lengths, checked by
:func:`validate_secoc` as part of :func:`dbc.validate_contract`.
"""
from __future__ import annotations

import json
import os
import stat
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

__all__ = [
    "KeyFileError",
    "KeyRing",
    "SecOCKey",
    "SecOCLayout",
    "authenticator_input",
    "cmac_aes128",
    "load_key_file",
    "secoc_layouts",
    "truncated_mac",
    "validate_secoc",
    "write_key_file",
]

ATTR_DATA_ID = "SecOC_DataID"
ATTR_AUTH = "SecOC_AuthMessage"
ATTR_SYNC = "SecOC_SyncMessage"
ATTR_FV_LENGTH = "SecOC_FreshnessLength"
ATTR_WINDOW = "SecOC_AcceptanceWindow"
ATTR_PAIR_MS = "SecOC_PairTimeout"
ATTR_SYNC_MS = "SecOC_SyncPeriod"

#: messages whose authenticity the code relies on: the contract requires SecOC on each.
PROTECTED = ("VCAS_BRAKE_REQUEST", "BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS")
AUTH_SIGNALS = ("FRESHNESS", "KEY_ID", "MAC")
#: below this a forger's chance per frame (2**-bits) is not small enough for a brake request
MIN_MAC_BITS = 32


@dataclass(frozen=True, slots=True)
class SecOCLayout:
    """Everything one end needs to protect or verify one message, read from the DBC."""

    name: str
    frame_id: int
    data_id: int
    auth_name: str
    auth_frame_id: int
    sync_name: str
    sync_frame_id: int
    sync_data_id: int
    freshness_bits: int        # full freshness value, kept by both ends
    freshness_tx_bits: int     # truncated value in the authenticator frame
    key_id_bits: int
    mac_tx_bits: int           # truncated MAC in the authenticator frame
    acceptance_window: int     # frames that may be lost between two accepted ones
    pair_timeout_s: float
    sync_period_s: float       # the sender repeats the sync frame this often (and at start)
    auth_message: object       # cantools Message of the authenticator frame
    sync_message: object
    auth_fields: RawFields     # FRESHNESS, KEY_ID, MAC of the authenticator frame
    sync_fields: RawFields     # FRESHNESS of the sync frame

    @property
    def freshness_max(self) -> int:
        return (1 << self.freshness_bits) - 1


class RawFields:
    """Pack and unpack unsigned raw signals of one 8-byte frame without cantools' per-call
    overhead (the authenticator is on the 10 ms path of both ends). Bit positions come from the
    DBC signals (Intel and Motorola numbering); tests check it against cantools encode/decode."""

    __slots__ = ("length", "_fields")

    def __init__(self, message, names) -> None:
        self.length = message.length
        bits = 8 * message.length
        fields = {}
        for n in names:
            sig = message.get_signal_by_name(n)
            if sig.is_signed or sig.scale != 1 or sig.offset != 0:
                raise ValueError(f"{message.name}.{n} must be an unsigned raw value (scale 1)")
            if sig.byte_order == "little_endian":  # bit i of the little-endian frame integer
                fields[n] = (True, sig.start, (1 << sig.length) - 1)
            else:  # DBC start bit = the MSB; count from the MSB of the big-endian integer
                msb = (sig.start // 8) * 8 + (7 - sig.start % 8)
                fields[n] = (False, bits - msb - sig.length, (1 << sig.length) - 1)
        self._fields = fields

    def pack(self, values: dict[str, int]) -> bytes:
        le = be = 0
        for n, v in values.items():
            little, shift, mask = self._fields[n]
            if little:
                le |= (v & mask) << shift
            else:
                be |= (v & mask) << shift
        return (int.from_bytes(le.to_bytes(self.length, "little"), "big") | be).to_bytes(
            self.length, "big")

    def unpack(self, data: bytes) -> dict[str, int]:
        le, be = int.from_bytes(data, "little"), int.from_bytes(data, "big")
        return {n: ((le if little else be) >> shift) & mask
                for n, (little, shift, mask) in self._fields.items()}


def _attr(message, name):
    attrs = getattr(getattr(message, "dbc", None), "attributes", None) or {}
    a = attrs.get(name)
    return None if a is None else a.value


def _build_layouts(db) -> dict[str, SecOCLayout]:
    out: dict[str, SecOCLayout] = {}
    data_ids: dict[int, str] = {}
    for msg in db.messages:
        auth_name = _attr(msg, ATTR_AUTH)
        if not auth_name:
            continue
        name = msg.name

        def need(cond, text):
            if not cond:
                raise ValueError(f"message {name}: {text}")

        data_id = _attr(msg, ATTR_DATA_ID)
        need(data_id is not None and 0 < int(data_id) <= 0xFFFF, f"{ATTR_DATA_ID} must be 1..65535")
        try:
            auth = db.get_message_by_name(auth_name)
        except KeyError:
            raise ValueError(f"message {name}: {ATTR_AUTH} {auth_name} is not in the DBC") from None
        sync_name = _attr(msg, ATTR_SYNC)
        try:
            sync = db.get_message_by_name(sync_name)
        except KeyError:
            raise ValueError(f"message {name}: {ATTR_SYNC} {sync_name!r} is not in the DBC") from None
        sig = {s.name: s for s in auth.signals}
        for s in AUTH_SIGNALS:
            need(s in sig, f"authenticator {auth_name} lacks signal {s}")
        need(auth.length == 8 and sync.length == 8, "authenticator and sync frames must be 8 bytes")
        need(auth.senders == msg.senders and sync.senders == msg.senders,
             f"{auth_name} and {sync_name} must have the sender of {name}")
        fv_bits = int(_attr(msg, ATTR_FV_LENGTH) or 0)
        fv_tx, mac_tx = sig["FRESHNESS"].length, sig["MAC"].length
        need(16 <= fv_bits <= 64, f"{ATTR_FV_LENGTH} must be 16..64 bits")
        need(fv_tx < fv_bits, "truncated FRESHNESS must be shorter than the full value")
        need(mac_tx >= MIN_MAC_BITS and mac_tx <= 128, f"MAC must be {MIN_MAC_BITS}..128 bits")
        need(sig["MAC"].byte_order == "big_endian", "MAC must be big-endian (leading CMAC bits)")
        sync_fv = {s.name: s for s in sync.signals}.get("FRESHNESS")
        need(sync_fv is not None and sync_fv.length == fv_bits,
             f"sync {sync_name} needs FRESHNESS of {fv_bits} bits")
        window = int(_attr(msg, ATTR_WINDOW) or 0)
        # the full value is rebuilt as the next one with these low bits: more than half the
        # truncated range ahead and a replay could alias a future value
        need(0 < window < (1 << (fv_tx - 1)),
             f"{ATTR_WINDOW} must be 1..{(1 << (fv_tx - 1)) - 1} for a {fv_tx}-bit FRESHNESS")
        pair_ms = int(_attr(msg, ATTR_PAIR_MS) or 0)
        need(pair_ms > 0, f"{ATTR_PAIR_MS} must be > 0 ms")
        sync_ms = int(_attr(msg, ATTR_SYNC_MS) or 0)
        need(sync_ms > 0, f"{ATTR_SYNC_MS} must be > 0 ms")
        sync_id = _attr(sync, ATTR_DATA_ID)
        need(sync_id is not None and 0 < int(sync_id) <= 0xFFFF,
             f"sync {sync_name} needs its own {ATTR_DATA_ID}")
        for i in (int(data_id), int(sync_id)):
            need(i not in data_ids, f"SecOC data id 0x{i:04X} also used by {data_ids.get(i)}")
            data_ids[i] = name
        out[name] = SecOCLayout(
            name=name, frame_id=msg.frame_id, data_id=int(data_id), auth_name=auth.name,
            auth_frame_id=auth.frame_id, sync_name=sync.name, sync_frame_id=sync.frame_id,
            sync_data_id=int(sync_id), freshness_bits=fv_bits, freshness_tx_bits=fv_tx,
            key_id_bits=sig["KEY_ID"].length, mac_tx_bits=mac_tx, acceptance_window=window,
            pair_timeout_s=pair_ms / 1000.0, sync_period_s=sync_ms / 1000.0, auth_message=auth, sync_message=sync,
            auth_fields=RawFields(auth, AUTH_SIGNALS), sync_fields=RawFields(sync, ("FRESHNESS",)))
    return out


def validate_secoc(db) -> None:
    """Raise ValueError (one line) when a SecOC attribute or frame is inconsistent, or a message
    in :data:`PROTECTED` is not protected."""
    layouts = _build_layouts(db)
    for name in PROTECTED:
        if name not in layouts:
            raise ValueError(f"message {name} has no {ATTR_AUTH} attribute (SecOC)")


def secoc_layouts(db) -> dict[str, SecOCLayout]:
    """``{message name: SecOCLayout}`` for every protected message of ``db`` (cached per db)."""
    cached = getattr(db, "_vcas_secoc_layouts", None)
    if cached is None:
        cached = _build_layouts(db)
        try:
            db._vcas_secoc_layouts = cached
        except AttributeError:  # pragma: no cover - slotted Database in a future cantools
            pass
    return cached


# -- authenticator ---------------------------------------------------------------------------
def authenticator_input(data_id: int, payload: bytes, freshness: int, freshness_bits: int) -> bytes:
    """Data ID (16 bit) || payload || freshness (``freshness_bits``), big-endian, byte-padded."""
    n = len(payload) * 8
    total = 16 + n + freshness_bits
    value = ((data_id & 0xFFFF) << (n + freshness_bits)) \
        | (int.from_bytes(payload, "big") << freshness_bits) \
        | (freshness & ((1 << freshness_bits) - 1))
    pad = -total % 8
    return (value << pad).to_bytes((total + pad) // 8, "big")


_CMAC = None  # (CMAC, AES) from cryptography, imported on first use (DBC loading needs neither)


def cmac_aes128(key: bytes, data: bytes) -> bytes:
    """Full 16-byte CMAC-AES-128 (RFC 4493) of ``data`` (``cryptography``)."""
    global _CMAC
    if _CMAC is None:
        from cryptography.hazmat.primitives.ciphers.algorithms import AES
        from cryptography.hazmat.primitives.cmac import CMAC

        _CMAC = (CMAC, AES)
    cmac_cls, aes = _CMAC
    c = cmac_cls(aes(key))
    c.update(data)
    return c.finalize()


def truncated_mac(key: bytes, data_id: int, payload: bytes, freshness: int,
                  freshness_bits: int, mac_bits: int) -> int:
    """The leading ``mac_bits`` of the CMAC as an integer (the value of the DBC signal MAC)."""
    full = cmac_aes128(key, authenticator_input(data_id, payload, freshness, freshness_bits))
    return int.from_bytes(full, "big") >> (128 - mac_bits)


# -- keys ------------------------------------------------------------------------------------
KEY_FORMAT = "vcas-secoc-key 1"
KEY_ID_MAX = 15  # the DBC's 4-bit KEY_ID


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, readable by others, malformed): one line."""


@dataclass(frozen=True, slots=True)
class SecOCKey:
    key_id: int
    key: bytes
    accept_until: float | None = None  # wall-clock UNIX time a retired key stops being accepted

    def __post_init__(self) -> None:
        if not 0 <= self.key_id <= KEY_ID_MAX:
            raise KeyFileError(f"key id {self.key_id} outside 0..{KEY_ID_MAX}")
        if len(self.key) != 16:
            raise KeyFileError(f"key {self.key_id}: AES-128 needs 16 bytes, has {len(self.key)}")

    def __repr__(self) -> str:  # never print key material
        return f"SecOCKey(key_id={self.key_id}, accept_until={self.accept_until})"


@dataclass(frozen=True, slots=True)
class KeyRing:
    """The key a node sends with and the keys it accepts: the current one, plus retired ones
    until their ``accept_until`` (the rotation window)."""

    current: SecOCKey
    previous: tuple[SecOCKey, ...] = ()
    role: str = ""

    def __post_init__(self) -> None:
        ids = [self.current.key_id] + [k.key_id for k in self.previous]
        if len(set(ids)) != len(ids):
            raise KeyFileError(f"key ids must differ, have {ids}")

    def accepted(self, wall_time_s: float | None = None) -> dict[int, bytes]:
        """``{key_id: key}`` accepted at ``wall_time_s`` (default: now)."""
        now = time.time() if wall_time_s is None else wall_time_s
        out = {self.current.key_id: self.current.key}
        for k in self.previous:
            if k.accept_until is not None and now < k.accept_until:
                out[k.key_id] = k.key
        return out

    @classmethod
    def single(cls, key: bytes, key_id: int = 1) -> "KeyRing":
        return cls(SecOCKey(key_id, key))


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _from_iso(text: str) -> float:
    return datetime.strptime(text, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc).timestamp()


def _key_from_json(obj, where: str, *, retired: bool) -> SecOCKey:
    if not isinstance(obj, dict) or "key_id" not in obj or "key" not in obj:
        raise KeyFileError(f"{where}: needs key_id and key")
    try:
        key = bytes.fromhex(str(obj["key"]))
        kid = int(obj["key_id"])
        until = _from_iso(str(obj["accept_until"])) if retired else None
    except KeyError:
        raise KeyFileError(f"{where}: a previous key needs accept_until (UTC, "
                           f"YYYY-MM-DDTHH:MM:SSZ)") from None
    except (ValueError, TypeError) as exc:
        raise KeyFileError(f"{where}: {exc}") from None
    try:
        return SecOCKey(kid, key, until)
    except KeyFileError as exc:
        raise KeyFileError(f"{where}: {exc}") from None


def check_key_permissions(path: str | Path) -> None:
    """Raise :class:`KeyFileError` when the key file is missing or readable by group or others."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KeyFileError(f"SecOC key file not found: {p}") from None
    except OSError as exc:
        raise KeyFileError(f"SecOC key file {p}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"SecOC key file {p} is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"SecOC key file {p} is accessible by group or others (mode "
                           f"{mode:04o}); run: chmod 600 {p}")


def load_key_file(path: str | Path) -> KeyRing:
    """Load a key file written by :func:`write_key_file` (``vcas keys new``); permissions first."""
    p = Path(path)
    check_key_permissions(p)
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise KeyFileError(f"SecOC key file {p}: not a V-CAS key file ({exc})") from None
    if not isinstance(obj, dict) or obj.get("format") != KEY_FORMAT:
        raise KeyFileError(f"SecOC key file {p}: not a V-CAS key file (format must be "
                           f"{KEY_FORMAT!r})")
    cur = _key_from_json(obj, f"SecOC key file {p}", retired=False)
    prev = obj.get("previous", [])
    if not isinstance(prev, list):
        raise KeyFileError(f"SecOC key file {p}: previous must be a list")
    old = tuple(_key_from_json(o, f"SecOC key file {p}: previous key", retired=True) for o in prev)
    try:
        return KeyRing(cur, old, str(obj.get("role", "")))
    except KeyFileError as exc:
        raise KeyFileError(f"SecOC key file {p}: {exc}") from None


def write_key_file(path: str | Path, ring: KeyRing) -> None:
    """Write ``ring`` to ``path`` with mode 0600 (created so, never widened), refusing to
    overwrite an existing file."""
    p = Path(path)
    obj = {"format": KEY_FORMAT, "role": ring.role, "key_id": ring.current.key_id,
           "key": ring.current.key.hex(),
           "previous": [{"key_id": k.key_id, "key": k.key.hex(),
                         "accept_until": _iso(k.accept_until or 0.0)} for k in ring.previous]}
    text = json.dumps(obj, indent=2) + "\n"
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{p} exists; not overwriting a key file") from None
    except OSError as exc:
        raise KeyFileError(f"cannot create {p}: {exc.strerror}") from None
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
