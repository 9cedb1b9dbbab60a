"""The CAN contract: load ``vcas.dbc`` and check that it holds what the code relies on.

``dbc/vcas.dbc`` is the single source of truth for every frame on the bus. The gateway
(``actuation``), the brake ECU simulator (``firmware_sim``), the HIL bench and the trace tools all
load it through :func:`load_database`, and pack/unpack frames by signal name only. E2E Profile 2
protection that any node can apply from the DBC alone lives in :mod:`dbc.e2e`; SecOC (layout,
CMAC, keys) in :mod:`dbc.secoc`, freshness in :mod:`dbc.freshness`, the sender and the
verifying receiver both ends share in :mod:`dbc.secoc_link`.
"""
from __future__ import annotations

from pathlib import Path

import cantools

from dbc.e2e import ATTRIBUTE, data_id_list
from dbc.secoc import validate_secoc

__all__ = [
    "DBC_PATH",
    "REQUIRED_SIGNALS",
    "ContractError",
    "load_database",
    "out_of_range",
    "validate_contract",
]

DBC_PATH = Path(__file__).with_name("vcas.dbc")

#: Every message and signal the code reads or writes by name. A DBC lacking one is rejected.
REQUIRED_SIGNALS: dict[str, tuple[str, ...]] = {
    "VCAS_BRAKE_REQUEST": (
        "CRC", "COUNTER", "REQUEST_MODE", "TARGET_DECEL", "CONFIDENCE", "PWM_DUTY", "TTC", "REASON",
    ),
    "BRAKE_ECU_STATUS": (
        "CRC", "COUNTER", "ECU_STATE", "ACTUAL_DECEL", "BRAKE_PRESSURE", "REQUEST_ACCEPTED",
        "REJECT_REASON", "COMMANDED_DECEL", "DTC", "FOREIGN_SENDER", "REQUEST_COUNTER_ECHO",
        "REQUEST_ECHO_VALID",
    ),
    "VCAS_HEARTBEAT": (
        "CRC", "COUNTER", "SYSTEM_STATE", "CAM_LEFT_OK", "CAM_CENTER_OK", "CAM_RIGHT_OK",
        "PERCEPTION_RATE", "FAULT_CODE", "PERCEPTION_STALE", "ECU_LOST", "CAN_DEGRADED",
        "PWM_ACTIVE", "ECU_IMPLAUSIBLE", "FOREIGN_REQUEST",
    ),
    "VEHICLE_DYNAMICS": (
        "CRC", "COUNTER", "EGO_SPEED", "EGO_ACCEL", "BRAKE_PEDAL", "ACCEL_PEDAL",
    ),
}


def _is_enumeration(sig) -> bool:
    """A signal whose values are names (a value table on a unit-less, unscaled integer)."""
    return bool(sig.choices) and not sig.unit and sig.scale == 1 and sig.offset == 0


#: distinct frames whose range verdict :func:`out_of_range` remembers per message
RANGE_MEMO_FRAMES = 1024


def out_of_range(message, data: bytes) -> list[str]:
    """Names of the signals of ``data`` outside their DBC range ``[minimum|maximum]``, or of
    enumerations (a value table on a unit-less integer) holding a value the table does not
    define. ``[]``: every signal is within the contract. Raw values are compared, so a physical
    maximum that the raw field can exceed (CONFIDENCE raw 255 = 127.5 % against 100 %) is caught
    exactly, without float rounding.

    The ECU asks this of every frame it receives; the verdict is remembered per distinct frame
    (at most :data:`RANGE_MEMO_FRAMES` per message, then forgotten all at once).
    """
    data = bytes(data)
    memo = getattr(message, "_vcas_range_memo", None)
    if memo is None:
        memo = message._vcas_range_memo = {}
    verdict = memo.get(data)
    if verdict is None:
        if len(memo) >= RANGE_MEMO_FRAMES:
            memo.clear()
        verdict = memo[data] = tuple(_out_of_range(message, data))
    return list(verdict)


def _out_of_range(message, data: bytes) -> list[str]:
    raw = message.decode(data, decode_choices=False, scaling=False)
    bad = []
    for sig in message.signals:
        value = raw[sig.name]
        if _is_enumeration(sig):
            if int(value) not in {int(k) for k in sig.choices}:
                bad.append(sig.name)
            continue
        phys = value * sig.scale + sig.offset
        tol = abs(sig.scale) / 4  # less than one raw step: float rounding only
        if sig.minimum is not None and phys < sig.minimum - tol:
            bad.append(sig.name)
        elif sig.maximum is not None and phys > sig.maximum + tol:
            bad.append(sig.name)
    return bad


class ContractError(ValueError):
    """The DBC cannot be loaded or lacks something the code relies on (one-line message)."""


_CACHE: dict[tuple[str, bool], cantools.database.can.Database] = {}

#: longest excerpt of a parser message in an error line
_MAX_ERROR_CHARS = 200


def _printable(text: str, limit: int = _MAX_ERROR_CHARS) -> str:
    """One terminal-safe line: whitespace runs become one space, every character outside
    printable ASCII becomes ``\\xNN`` / ``\\uNNNN`` (random bytes must not reach the terminal
    raw: control sequences, bells), cut at ``limit`` characters with an ellipsis."""
    out = []
    for ch in " ".join(text.split()):
        if " " <= ch <= "~":
            out.append(ch)
        elif ord(ch) < 0x100:
            out.append(f"\\x{ord(ch):02x}")
        else:
            out.append(f"\\u{ord(ch):04x}")
    line = "".join(out)
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _check_text(p: Path) -> None:
    """Refuse, in words, what is no DBC text at all: an empty file, binary data."""
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ContractError(f"{p}: cannot read DBC: {exc.strerror}") from None
    if not data.strip():
        raise ContractError(f"{p}: empty DBC ({len(data)} bytes{', whitespace only' if data else ''})")
    head = data[:4096]
    binary = sum(b < 0x20 and b not in b"\t\n\r\f" for b in head)
    if b"\x00" in head or binary > max(2, len(head) // 100):
        raise ContractError(f"{p}: not a DBC: binary data, not text (a DBC is a text file that "
                            f"starts with VERSION or NS_)")


def load_database(path: str | Path | None = None, *, validate: bool = True):
    """Load a DBC strictly (cantools ``strict=True``) and, for ours, check the contract.

    Loading the same path again returns the cached database: databases are treated as
    read-only once loaded.
    """
    p = Path(path) if path is not None else DBC_PATH
    key = (str(p.resolve()), validate)
    if key in _CACHE:
        return _CACHE[key]
    if not p.is_file():
        raise ContractError(f"DBC file not found: {p}")
    _check_text(p)
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several types; the user needs one line
        # one line, printable, cut: cantools often puts the point after a newline and quotes
        # the offending input, which may be anything
        text = _printable(str(exc)) or type(exc).__name__
        raise ContractError(f"{p}: cannot load DBC: {text}") from None
    if validate:
        validate_contract(db, source=str(p))
    _CACHE[key] = db
    return db


def validate_contract(db, *, source: str = "DBC") -> None:
    """Raise :class:`ContractError` naming the first required message or signal that is missing."""
    for msg_name, signals in REQUIRED_SIGNALS.items():
        try:
            msg = db.get_message_by_name(msg_name)
        except KeyError:
            raise ContractError(f"{source}: required message {msg_name} is missing") from None
        have = {s.name for s in msg.signals}
        for sig in signals:
            if sig not in have:
                raise ContractError(f"{source}: message {msg_name} lacks required signal {sig}")
        if msg.length != 8:
            raise ContractError(f"{source}: message {msg_name} must be 8 bytes, is {msg.length}")
        if not msg.cycle_time:
            raise ContractError(f"{source}: message {msg_name} has no GenMsgCycleTime")
        try:
            ids = data_id_list(msg)
        except ValueError as exc:
            raise ContractError(f"{source}: {exc}") from None
        if ids is None:  # E2E Profile 2 cannot protect or check the frame without it
            raise ContractError(f"{source}: message {msg_name} has no {ATTRIBUTE} attribute "
                                f"(16 hex data IDs for E2E Profile 2)")
    try:  # SecOC: authenticator and sync frames, widths and windows (dbc.secoc)
        validate_secoc(db)
    except ValueError as exc:
        raise ContractError(f"{source}: {exc}") from None
