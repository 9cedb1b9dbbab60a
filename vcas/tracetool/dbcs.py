"""The DBC side of the trace tools: one or several DBC files merged into a frame lookup.

Besides DBC, ``.arxml`` (AUTOSAR), ``.kcd`` and ``.sym`` files load through cantools (by
suffix); everything downstream sees cantools messages either way.

Our own ``dbc/vcas.dbc`` (and any DBC that defines one of our messages, e.g. a modified copy)
is loaded with the contract check of :func:`dbc.load_database`: a copy that breaks the
contract is refused with one line. Any other DBC is a *foreign* DBC and loaded with
``validate=False``: the trace tools work on buses that are not ours.

When several DBCs define the same frame id, the first one named wins and the clash is listed in
:attr:`DbcSet.conflicts` (the report shows it).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import dbc as dbc_contract
from dbc import DBC_PATH, REQUIRED_SIGNALS, ContractError

from .errors import TraceError

__all__ = ["EXT_FLAG", "DbcSet", "frame_key", "load_dbcs"]

#: Lookup keys: the 29-bit id with this bit set for extended frames, the 11-bit id otherwise.
EXT_FLAG = 0x80000000

#: The messages and signals the brake timeline and the default plot read.
VCAS_TIMELINE = {
    "VCAS_BRAKE_REQUEST": ("REQUEST_MODE", "TARGET_DECEL"),
    "BRAKE_ECU_STATUS": ("ECU_STATE", "ACTUAL_DECEL"),
}


def frame_key(arbitration_id: int, is_extended: bool) -> int:
    return arbitration_id | EXT_FLAG if is_extended else arbitration_id


@dataclass(frozen=True)
class DbcSet:
    """Merged view of the DBCs given on the command line (read-only)."""

    paths: tuple[Path, ...]
    databases: tuple
    by_key: dict = field(repr=False)  # frame_key -> cantools Message
    source: dict = field(repr=False)  # message name -> DBC path it came from
    conflicts: tuple[str, ...] = ()

    def lookup(self, arbitration_id: int, is_extended: bool):
        """The DBC message for a frame, or None for an id none of the DBCs defines."""
        return self.by_key.get(frame_key(arbitration_id, is_extended))

    def message_by_name(self, name: str):
        for db in self.databases:
            try:
                return db.get_message_by_name(name)
            except KeyError:
                pass
        return None

    def message(self, name_or_id: str):
        """A message by name, or by hex frame id (``0x100`` / ``100``); None if there is none."""
        msg = self.message_by_name(name_or_id)
        if msg is not None:
            return msg
        try:
            ident = int(name_or_id, 16)
        except ValueError:
            return None
        return self.by_key.get(ident) or self.by_key.get(ident | EXT_FLAG)

    def source_of_key(self, key: int) -> str | None:
        """The path of the DBC that defines frame key ``key`` (None for an unknown id)."""
        msg = self.by_key.get(key)
        return None if msg is None else self.source.get(msg.name)

    def baudrates(self) -> dict:
        """Path -> the bitrate the file declares (DBC attribute ``Baudrate``, a KCD/ARXML bus
        baudrate), or None; in --dbc order."""
        out = {}
        for p, db in zip(self.paths, self.databases):
            out[str(p)] = database_bitrate(db)
        return out

    def message_names(self) -> list[str]:
        return [m.name for db in self.databases for m in db.messages]

    @property
    def is_vcas(self) -> bool:
        """True when the DBCs hold what the brake timeline needs (our messages and signals)."""
        for name, signals in VCAS_TIMELINE.items():
            msg = self.message_by_name(name)
            if msg is None or not set(signals) <= {s.name for s in msg.signals}:
                return False
        return True


def database_bitrate(db) -> int | None:
    """The bitrate a database declares: the DBC attribute ``Baudrate``, else the first bus
    with a baudrate (KCD, ARXML), else None."""
    attrs = getattr(getattr(db, "dbc", None), "attributes", None) or {}
    attr = attrs.get("Baudrate")
    try:
        if attr is not None and int(attr.value) > 0:
            return int(attr.value)
    except (TypeError, ValueError):
        pass
    for bus in getattr(db, "buses", None) or ():
        if getattr(bus, "baudrate", None):
            return int(bus.baudrate)
    return None


#: description formats read through cantools besides DBC, by suffix
OTHER_FORMATS = {".arxml": "arxml", ".kcd": "kcd", ".sym": "sym"}


def _load_other(p: Path, fmt: str):
    import cantools

    if not p.is_file():
        raise TraceError(f"{p}: no such file")
    try:
        return cantools.database.load_file(str(p), database_format=fmt, strict=True)
    except Exception as exc:  # cantools raises several types; the user needs one line
        text = " ".join(str(exc).split()) or type(exc).__name__
        text = "".join(ch if ch.isprintable() else "?" for ch in text)
        raise TraceError(f"{p}: cannot load {fmt.upper()}: {text[:300]}") from None


def _is_ours(path: Path, db) -> bool:
    try:
        if path.resolve() == DBC_PATH.resolve():
            return True
    except OSError:
        pass
    names = {m.name for m in db.messages}
    return bool(names & set(REQUIRED_SIGNALS))


def load_one(path: str | os.PathLike):
    """Load one DBC: contract-checked if it is ours (or defines our messages), plain otherwise."""
    p = Path(path)
    fmt = OTHER_FORMATS.get(p.suffix.lower())
    if fmt is not None:
        db = _load_other(p, fmt)
        if _is_ours(p, db):
            try:
                dbc_contract.validate_contract(db, source=str(p))
            except ContractError as exc:
                raise TraceError(str(exc).splitlines()[0]) from None
        return db
    try:
        db = dbc_contract.load_database(p, validate=False)
        if _is_ours(p, db):
            dbc_contract.validate_contract(db, source=str(p))
    except ContractError as exc:
        raise TraceError(str(exc).splitlines()[0]) from None
    return db


def load_dbcs(paths: Sequence[str | os.PathLike] | None = None) -> DbcSet:
    """Load and merge DBC files (default: ours, ``dbc.DBC_PATH``). Raises TraceError (one line)
    for a DBC that does not load or, for ours, breaks the contract."""
    plist = [Path(p) for p in (paths or [DBC_PATH])]
    databases = []
    by_key: dict = {}
    source: dict = {}
    conflicts: list[str] = []
    for p in plist:
        db = load_one(p)
        databases.append(db)
        for msg in db.messages:
            key = frame_key(msg.frame_id, msg.is_extended_frame)
            if key in by_key:
                first = by_key[key]
                if first is not msg:
                    conflicts.append(f"id 0x{msg.frame_id:X}: {msg.name} in {p} ignored, "
                                     f"{first.name} from {source[first.name]} used")
                continue
            by_key[key] = msg
            source.setdefault(msg.name, str(p))
    return DbcSet(tuple(plist), tuple(databases), by_key, source, tuple(conflicts))
