"""AUTOSAR E2E Profile 2 for the frames in the DBC: protect on send, check on receive.

Profile 2 layout (as in ``vcas.dbc``): CRC-8H2F in byte 0, a 4-bit counter in the low nibble of
byte 1, the CRC computed by :mod:`cantools.autosar` over bytes 1..n-1 followed by
``DataIDList[counter]``. The 16 data IDs of each message are the DBC message attribute
``E2E_DataIDList`` (16 comma-separated hex bytes), so any tool can verify a frame from the DBC
alone.

:class:`E2EReceiver` is the receiver side shared by the gateway (monitoring ``BRAKE_ECU_STATUS``)
and the brake ECU (checking ``VCAS_BRAKE_REQUEST``). It follows ``E2E_P02Check`` and the E2E
state machine ``E2E_SMCheck`` of the AUTOSAR E2E library (SWS_E2E_00299/00300, 00345), with the
receive cycle taken from the clock instead of a cyclic call:

Profile 2 check, per frame (``receive``)::

    ERROR          CRC (or length) wrong: nothing but the status changes
    INITIAL        first CRC-valid frame (after start or after a NODATA timeout): it only sets
                   the reference counter; its data is never used
    REPEATED       delta counter == 0: no new data. Not an error; it does not refresh the
                   NODATA timeout (a frozen counter times out like silence)
    OK             delta counter == 1
    OKSOMELOST     1 < delta <= MaxDeltaCounter
    WRONGSEQUENCE  delta > MaxDeltaCounter; with sync_counter_init > 0 the reference follows
                   the new counter and a SYNC phase starts
    SYNC           in-sequence frames during the SYNC phase (sync_counter_init of them, after a
                   WRONGSEQUENCE or after more than max_no_new_or_repeated_data cycles without
                   new data): the sequence is being confirmed, the data is not used yet
    NODATA         (``poll`` or the next ``receive``) no new data for ``timeout_s``: reference
                   reset, so the next frame is INITIAL again (time-based re-qualification)

``MaxDeltaCounter`` is ``max_delta_counter`` (MaxDeltaCounterInit) plus one per receive cycle
(``cycle_s``, from the DBC's GenMsgCycleTime) that passed without new data, at most 15, as in
E2E_P02Check: random loss therefore never looks like a wrong sequence; a counter that runs ahead
of the time that passed does.

State machine (E2E_SMCheck) over the last ``window_size`` statuses, OkCount = statuses mapped to
E2E_P_OK (OK, OKSOMELOST, and SYNC with ``profile_behavior_r42``, INITIAL without), ErrorCount =
ERROR statuses; REPEATED and WRONGSEQUENCE count as neither::

    NODATA  -> INIT     on any CRC-valid frame
    INIT    -> VALID    ErrorCount <= max_errors_init and OkCount >= min_ok_init
    INIT    -> INVALID  ErrorCount > max_errors_init
    VALID   -> INVALID  ErrorCount > max_errors_valid or OkCount < min_ok_valid
    INVALID -> VALID    ErrorCount <= max_errors_invalid and OkCount >= min_ok_invalid
    any     -> NODATA   no new data for timeout_s (window cleared)

Data is usable only in VALID and only for a frame whose status is OK or OKSOMELOST.
"""
from __future__ import annotations

import enum
import functools
import math
from collections import deque
from dataclasses import dataclass, field

from cantools.autosar import compute_profile2_crc

__all__ = [
    "E2EConfig",
    "E2EReceiver",
    "E2EState",
    "E2EStatus",
    "check_crc",
    "data_id_list",
    "protect",
]

ATTRIBUTE = "E2E_DataIDList"
COUNTER_MODULO = 16


def data_id_list(message) -> tuple[int, ...] | None:
    """The message's 16 data IDs from its ``E2E_DataIDList`` attribute, or None if it has none.

    Raises ValueError naming the message when the attribute is present but malformed.
    """
    dbc = getattr(message, "dbc", None)
    attrs = getattr(dbc, "attributes", None) or {}
    attr = attrs.get(ATTRIBUTE)
    if attr is None or not str(attr.value).strip():
        return None
    try:
        ids = tuple(int(tok.strip(), 16) for tok in str(attr.value).split(","))
    except ValueError:
        raise ValueError(f"{message.name}: {ATTRIBUTE} is not comma-separated hex bytes") from None
    if len(ids) != COUNTER_MODULO or any(not 0 <= i <= 0xFF for i in ids):
        raise ValueError(f"{message.name}: {ATTRIBUTE} must hold 16 bytes, has {len(ids)}")
    return ids


def _ids(message) -> tuple[int, ...]:
    cached = getattr(message, "_vcas_e2e_ids", None)
    if cached is None:
        cached = data_id_list(message)
        if cached is None:
            raise ValueError(f"{message.name} carries no {ATTRIBUTE}: not E2E protected")
        try:
            message._vcas_e2e_ids = cached
        except AttributeError:  # pragma: no cover - slotted Message in a future cantools
            pass
    return cached


@functools.lru_cache(maxsize=4096)
def _crc(data: bytes, data_id: int) -> int:
    """cantools' Profile 2 CRC, remembered per frame: a bus carries few distinct frames (16
    counters times the few contents of a steady message) and the CRC is pure Python (crccheck,
    about 20 us a frame). Bounded, so a flood of distinct frames only costs the computation."""
    return compute_profile2_crc(data, data_id)


def protect(message, payload: bytes | bytearray, counter: int) -> bytes:
    """Return ``payload`` with COUNTER (low nibble of byte 1) set to ``counter`` and the CRC in byte 0."""
    if len(payload) < 2:
        raise ValueError("E2E Profile 2 needs at least 2 bytes")
    counter %= COUNTER_MODULO
    data = bytearray(payload)
    data[1] = (data[1] & 0xF0) | counter
    data[0] = _crc(bytes(data), _ids(message)[counter])
    return bytes(data)


def counter_of(payload: bytes | bytearray) -> int:
    return payload[1] & 0x0F


def check_crc(message, payload: bytes | bytearray) -> bool:
    """True when byte 0 holds the Profile 2 CRC of the frame for its own counter."""
    if len(payload) < 2:
        return False
    data_id = _ids(message)[counter_of(payload)]
    return _crc(bytes(payload), data_id) == payload[0]


class E2EStatus(enum.Enum):
    OK = "OK"
    INITIAL = "INITIAL"
    OKSOMELOST = "OKSOMELOST"
    REPEATED = "REPEATED"
    WRONGSEQUENCE = "WRONGSEQUENCE"
    ERROR = "ERROR"
    NODATA = "NODATA"
    SYNC = "SYNC"

    @property
    def good(self) -> bool:
        """The frame's data may be used (if the state machine is VALID)."""
        return self in (E2EStatus.OK, E2EStatus.OKSOMELOST)


class E2EState(enum.Enum):
    NODATA = "NODATA"
    INIT = "INIT"
    VALID = "VALID"
    INVALID = "INVALID"


#: MaxDeltaCounter never exceeds this (a 4-bit counter cannot tell more lost frames apart).
MAX_DELTA_COUNTER_LIMIT = 15


def _int_in(obj, name: str, lo: int, hi: int) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer within {lo}..{hi}, got {value!r}")


@dataclass(frozen=True, slots=True)
class E2EConfig:
    """Receiver tolerances: E2E_P02ConfigType and E2E_SMConfigType, plus the NODATA timeout.

    ``max_delta_counter`` is MaxDeltaCounterInit. ``cycle_s`` None: the message's DBC
    GenMsgCycleTime. ``cycle_tolerance`` (fraction of a cycle) absorbs receive jitter when the
    missed cycles are counted from the clock. ``profile_behavior_r42``: the status mapping of
    E2E_P02MapStatusToSM (True: R4.2 and later, SYNC counts as OK and INITIAL does not; False:
    the legacy mapping, the other way round). ``None`` for ``max_errors_init`` /
    ``max_errors_invalid``: the value of ``max_errors_valid``.
    """

    max_delta_counter: int = 2  # MaxDeltaCounterInit: 2 tolerates one lost frame per cycle
    timeout_s: float = 0.05  # no new data for this long -> NODATA, reference reset
    window_size: int = 8
    max_errors_valid: int = 2  # more ERRORs than this within the window -> INVALID
    min_ok_init: int = 1  # OK statuses needed in INIT before data is used
    min_ok_invalid: int = 3  # OK statuses needed in the window to recover from INVALID
    min_ok_valid: int = 1  # fewer OK statuses than this in the window -> INVALID
    max_errors_init: int | None = None
    max_errors_invalid: int | None = None
    sync_counter_init: int = 1  # SyncCounterInit: frames confirmed after a WRONGSEQUENCE
    max_no_new_or_repeated_data: int = 14  # MaxNoNewOrRepeatedData: more -> SYNC phase
    cycle_s: float | None = None
    cycle_tolerance: float = 0.5
    profile_behavior_r42: bool = True

    def __post_init__(self) -> None:
        _int_in(self, "max_delta_counter", 1, 14)
        if isinstance(self.timeout_s, bool) or not isinstance(self.timeout_s, (int, float)) \
                or not self.timeout_s > 0 or not math.isfinite(self.timeout_s):
            raise ValueError("timeout_s must be > 0")
        _int_in(self, "window_size", 1, 64)
        _int_in(self, "max_errors_valid", 0, self.window_size - 1)
        for name in ("min_ok_init", "min_ok_invalid", "min_ok_valid"):
            _int_in(self, name, 0 if name == "min_ok_valid" else 1, self.window_size)
        for name in ("max_errors_init", "max_errors_invalid"):
            if getattr(self, name) is not None:
                _int_in(self, name, 0, self.window_size - 1)
        _int_in(self, "sync_counter_init", 0, 14)
        _int_in(self, "max_no_new_or_repeated_data", 0, 14)
        if self.cycle_s is not None and (isinstance(self.cycle_s, bool)
                                         or not isinstance(self.cycle_s, (int, float))
                                         or not 0 < self.cycle_s < math.inf):
            raise ValueError("cycle_s must be > 0 (or None: the DBC cycle time)")
        if isinstance(self.cycle_tolerance, bool) or not isinstance(self.cycle_tolerance, (int, float)) \
                or not 0 <= self.cycle_tolerance < 1:
            raise ValueError("cycle_tolerance must be within 0..1 (a fraction of a cycle)")

    @property
    def errors_init(self) -> int:
        return self.max_errors_valid if self.max_errors_init is None else self.max_errors_init

    @property
    def errors_invalid(self) -> int:
        return self.max_errors_valid if self.max_errors_invalid is None else self.max_errors_invalid


@dataclass
class E2EReceiver:
    """E2E Profile 2 check plus state machine for one message. Clock injected as ``now_s``.

    ``last_rx_s``: when the last new data (a CRC-valid frame that was not REPEATED) arrived.
    """

    message: object
    config: E2EConfig = field(default_factory=E2EConfig)
    state: E2EState = E2EState.NODATA
    last_status: E2EStatus = E2EStatus.NODATA
    last_rx_s: float | None = None
    counts: dict = field(default_factory=lambda: {s.name: 0 for s in E2EStatus})
    _last_counter: int | None = None
    _window: deque = field(default_factory=deque)
    _sync_counter: int = 0
    _no_new_or_repeated: int = 0
    _cycle_s: float = 0.01

    def __post_init__(self) -> None:
        _ids(self.message)  # fail at construction, not on the first frame
        cycle = self.config.cycle_s
        if cycle is None:
            ms = getattr(self.message, "cycle_time", None)
            if not ms:
                raise ValueError(f"{self.message.name} has no GenMsgCycleTime: give cycle_s")
            cycle = ms / 1000.0
        self._cycle_s = float(cycle)

    # -- per frame -------------------------------------------------------------------------
    def missed_cycles(self, now_s: float) -> int:
        """Receive cycles that passed without new data since the last new data (0 if none)."""
        ref = self.last_rx_s
        if ref is None or now_s <= ref:
            return 0
        cycles = int(math.floor((now_s - ref) / self._cycle_s + self.config.cycle_tolerance))
        return max(0, cycles - 1)

    def max_delta_counter(self, now_s: float) -> int:
        """MaxDeltaCounter at ``now_s``: MaxDeltaCounterInit + the cycles without new data."""
        return min(MAX_DELTA_COUNTER_LIMIT,
                   self.config.max_delta_counter + self.missed_cycles(now_s))

    def receive(self, payload: bytes | bytearray, now_s: float) -> E2EStatus:
        """Check one received frame of this message and update the state machine."""
        self.poll(now_s)  # silence first: a frame after a gap is judged as a new start
        if len(payload) != self.message.length or not check_crc(self.message, payload):
            self._record(E2EStatus.ERROR)
            return E2EStatus.ERROR
        cfg = self.config
        counter = counter_of(payload)
        if self._last_counter is None:
            status = E2EStatus.INITIAL
            self._last_counter = counter
            self._sync_counter = 0
            self._no_new_or_repeated = 0
        else:
            delta = (counter - self._last_counter) % COUNTER_MODULO
            missed = self.missed_cycles(now_s)
            if delta == 0:
                self._no_new_or_repeated = min(14, self._no_new_or_repeated + 1)
                self._record(E2EStatus.REPEATED)
                return E2EStatus.REPEATED
            if delta <= min(MAX_DELTA_COUNTER_LIMIT, cfg.max_delta_counter + missed):
                self._last_counter = counter
                no_new = self._no_new_or_repeated + missed
                self._no_new_or_repeated = 0
                if no_new > cfg.max_no_new_or_repeated_data:
                    self._sync_counter = cfg.sync_counter_init
                if self._sync_counter > 0:
                    self._sync_counter -= 1
                    status = E2EStatus.SYNC
                else:
                    status = E2EStatus.OK if delta == 1 else E2EStatus.OKSOMELOST
            else:
                status = E2EStatus.WRONGSEQUENCE
                self._no_new_or_repeated = 0
                self._sync_counter = cfg.sync_counter_init
                if cfg.sync_counter_init > 0:
                    self._last_counter = counter  # re-synchronise on the new sequence
        self.last_rx_s = now_s
        self._record(status)
        return status

    def poll(self, now_s: float) -> E2EStatus | None:
        """Call periodically: reports NODATA (once per outage) when no new data arrived for
        ``timeout_s``; the next frame is then INITIAL (its data not used)."""
        if self.state is E2EState.NODATA and self._last_counter is None:
            return None
        ref = self.last_rx_s
        if ref is not None and now_s - ref <= self.config.timeout_s:
            return None
        self._record(E2EStatus.NODATA)
        return E2EStatus.NODATA

    @property
    def usable(self) -> bool:
        """True when the state machine says the last frame's data may be acted on."""
        return self.state is E2EState.VALID and self.last_status.good

    @property
    def sync_counter(self) -> int:
        return self._sync_counter

    def reset(self) -> None:
        self.state = E2EState.NODATA
        self.last_status = E2EStatus.NODATA
        self.last_rx_s = None
        self._last_counter = None
        self._window.clear()
        self._sync_counter = 0
        self._no_new_or_repeated = 0

    # -- state machine ---------------------------------------------------------------------
    def _is_ok(self, status: E2EStatus) -> bool:
        if status in (E2EStatus.OK, E2EStatus.OKSOMELOST):
            return True
        if status is E2EStatus.SYNC:
            return self.config.profile_behavior_r42
        if status is E2EStatus.INITIAL:
            return not self.config.profile_behavior_r42
        return False

    def _record(self, status: E2EStatus) -> None:
        cfg = self.config
        self.counts[status.name] += 1
        self.last_status = status
        if status is E2EStatus.NODATA:
            self.state = E2EState.NODATA
            self.last_rx_s = None
            self._last_counter = None
            self._window.clear()
            self._sync_counter = 0
            self._no_new_or_repeated = 0
            return
        if self.state is E2EState.NODATA:
            if status is E2EStatus.ERROR:
                return  # garbage alone never brings a receiver out of NODATA
            self.state = E2EState.INIT
        self._window.append(status)
        while len(self._window) > cfg.window_size:
            self._window.popleft()
        oks = sum(1 for s in self._window if self._is_ok(s))
        errors = sum(1 for s in self._window if s is E2EStatus.ERROR)
        if self.state is E2EState.INIT:
            if errors > cfg.errors_init:
                self.state = E2EState.INVALID
            elif oks >= cfg.min_ok_init:
                self.state = E2EState.VALID
        elif self.state is E2EState.VALID:
            if errors > cfg.max_errors_valid or oks < cfg.min_ok_valid:
                self.state = E2EState.INVALID
        elif errors <= cfg.errors_invalid and oks >= cfg.min_ok_invalid:
            self.state = E2EState.VALID
