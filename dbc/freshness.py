"""Freshness Value Manager (AUTOSAR SecOC FVM) shared by every node that sends or verifies.

Where it sits: :mod:`dbc.secoc` computes and checks MACs; it asks this module for the next
freshness value to send (:meth:`FreshnessManager.next_tx`) and for the last value accepted from a
message (:meth:`FreshnessManager.rx_last`), and reports each accepted one
(:meth:`FreshnessManager.accept_rx`). Nothing here knows CAN or keys.

Rules:

* **Monotonic per message.** A sender's value goes up by one per frame and never repeats; a
  receiver accepts a value only when it is greater than the last it accepted.
* **Persisted, write-ahead.** Values are reserved in blocks: a sender uses a value only when
  the store already holds a reservation above it (temporary file, fsync, atomic rename, fsync of
  the directory). Half-way through a block the next one is reserved by a background thread, so
  the send path normally never waits for the disk. A crash at any point (kill -9, power loss)
  leaves a reservation above every value used, and a restart resumes from it (plus a skip,
  below), so no value is ever sent twice. A receiver does the same with its accepted floor (on
  disk ``>= every accepted value``), so a replay of a pre-restart frame is still refused after
  the receiver restarts.
* **Restart skip.** A receiver's floor on disk is at most 1.5 ``rx_block`` above the last value
  it accepted, which is below the sender's reservation; a restarted sender starts at its
  reservation plus 2 ``rx_block``, above any receiver's floor. The jump is larger than the
  acceptance window, so a restarted sender first sends its sync frame (full value), which the
  receiver accepts when greater than its floor. A receiver that restarts alone ignores at most
  1.5 ``rx_block`` genuine frames per message (counted as stale) until the sender passes its
  floor.
* **Acceptance window.** Frames carry only the low bits; :func:`reconstruct` rebuilds the full
  value as the smallest one above the last accepted with those low bits, accepted when no more
  than ``window`` ahead (frames lost in between are allowed, up to the window).
* **Exhaustion.** At the top of the full range a sender refuses to send
  (:class:`FreshnessExhausted`): a new key must be provisioned, never a wrap to 0.

Without a path the manager keeps its state in memory only (tests, the bench): then a restart
forgets every value, which is why a deployment configures a path.
"""
from __future__ import annotations

import json
import os
import threading
from pathlib import Path

__all__ = [
    "FreshnessError",
    "FreshnessExhausted",
    "FreshnessManager",
    "RX_BLOCK",
    "TX_BLOCK",
    "reconstruct",
]

FORMAT = "vcas-secoc-freshness 1"
#: values a sender reserves per store write (10 s of a 10 ms message: one fsync per 10 s)
TX_BLOCK = 1000
#: values a receiver's persisted floor runs ahead (1 s of a 10 ms message); also what a restarted
#: sender skips, so its first value is above any receiver's floor
RX_BLOCK = 100


class FreshnessError(ValueError):
    """The freshness store cannot be read or written (one line, names the file)."""


class FreshnessExhausted(FreshnessError):
    """The full freshness range of a message is used up: provision a new key."""


def reconstruct(truncated: int, tx_bits: int, last: int) -> int:
    """The smallest full value greater than ``last`` whose low ``tx_bits`` are ``truncated``.

    The caller checks it against the acceptance window (``value - last <= window``); the value
    ``2**tx_bits`` lower is the most recent past value with the same low bits (replay check).
    """
    mod = 1 << tx_bits
    return last + ((truncated - last - 1) % mod) + 1


class FreshnessManager:
    """Per-message freshness for one node; thread-safe; persisted when ``path`` is given.

    Writes ahead in the background: when half of a reserved block is used, a daemon thread
    writes the next reservation, so the 10 ms send and receive paths wait for an fsync only
    when the background write has not finished in time (or failed: then the caller's own write
    raises :class:`FreshnessError`, and nothing beyond the durable mark is ever used).
    """

    def __init__(self, path: str | Path | None = None, *, tx_block: int = TX_BLOCK,
                 rx_block: int = RX_BLOCK, fsync: bool = True) -> None:
        if tx_block < 2 or rx_block < 2:
            raise ValueError("tx_block and rx_block must be >= 2")
        self.path = Path(path) if path is not None else None
        self.tx_block, self.rx_block, self._fsync = int(tx_block), int(rx_block), bool(fsync)
        self._lock = threading.Lock()        # state; never held while writing
        self._write_lock = threading.Lock()  # one store write at a time (taken before _lock)
        self._tx_next: dict[str, int] = {}
        self._tx_mark: dict[str, int] = {}     # reservation wanted: values < mark
        self._tx_durable: dict[str, int] = {}  # reservation on disk: values < durable may be used
        self._rx_last: dict[str, int] = {}
        self._rx_mark: dict[str, int] = {}     # floor wanted
        self._rx_durable: dict[str, int] = {}  # floor on disk: values <= durable may be accepted
        self.writes = 0
        self._kick = threading.Event()
        self._writer: threading.Thread | None = None
        self._closed = False
        if self.path is not None:
            tx, rx = self._load()
            # a receiver's floor runs at most 1.5 rx_block ahead of what it accepted (background
            # reservation), so skipping 2 rx_block puts a restarted sender above every floor
            for name, mark in tx.items():
                self._tx_next[name] = mark + 2 * self.rx_block
                self._tx_mark[name] = self._tx_durable[name] = self._tx_next[name]
            for name, mark in rx.items():  # everything up to the floor counts as accepted
                self._rx_last[name] = self._rx_mark[name] = self._rx_durable[name] = mark

    # -- sender --------------------------------------------------------------------------------
    def next_tx(self, name: str, max_value: int) -> int:
        """The next freshness value for ``name`` (never beyond what the store holds reserved)."""
        while True:
            with self._lock:
                v = self._tx_next.get(name, 0)
                if v > max_value:
                    raise FreshnessExhausted(f"freshness of {name} exhausted at {max_value}: "
                                             f"provision a new key (vcas keys new)")
                durable = self._tx_durable.get(name, 0)
                if v < durable:
                    self._tx_next[name] = v + 1
                    kick = (v >= durable - self.tx_block // 2
                            and self._tx_mark.get(name, 0) <= durable and durable <= max_value)
                    if kick:
                        self._tx_mark[name] = min(durable + self.tx_block, max_value + 1)
                    break
                self._tx_mark[name] = max(self._tx_mark.get(name, 0),
                                          min(v + self.tx_block, max_value + 1))
            self._flush()  # nothing reserved on disk for v yet: wait for the write
        if kick:
            self._background()
        return v

    # -- receiver ------------------------------------------------------------------------------
    def rx_last(self, name: str) -> int | None:
        """Last accepted value of ``name`` (None: never synchronised, accept a sync first)."""
        with self._lock:
            return self._rx_last.get(name)

    def accept_rx(self, name: str, value: int) -> None:
        """Record ``value`` as accepted; it must be greater than the last accepted one. Returns
        only once the store's floor is at or above ``value``."""
        while True:
            with self._lock:
                last = self._rx_last.get(name)
                if last is not None and value <= last:
                    raise ValueError(f"{name}: freshness {value} not above the last accepted "
                                     f"{last}")
                durable = self._rx_durable.get(name, -1)
                if value <= durable:
                    self._rx_last[name] = value
                    kick = (value > durable - self.rx_block // 2
                            and self._rx_mark.get(name, -1) <= durable)
                    if kick:
                        self._rx_mark[name] = durable + self.rx_block
                    break
                self._rx_mark[name] = max(self._rx_mark.get(name, -1), value + self.rx_block)
            self._flush()
        if kick:
            self._background()

    # -- writing ahead -------------------------------------------------------------------------
    def _flush(self) -> None:
        """Write the wanted marks; once on disk they become the durable ones."""
        with self._write_lock:
            with self._lock:
                tx, rx = dict(self._tx_mark), dict(self._rx_mark)
            self._save(tx, rx)
            with self._lock:
                for n, m in tx.items():
                    self._tx_durable[n] = max(self._tx_durable.get(n, 0), m)
                for n, m in rx.items():
                    self._rx_durable[n] = max(self._rx_durable.get(n, -1), m)

    def _background(self) -> None:
        if self.path is None:
            self._flush()  # memory only: no I/O to hide
            return
        if self._writer is None and not self._closed:
            self._writer = threading.Thread(target=self._write_loop, daemon=True,
                                            name="vcas-secoc-freshness")
            self._writer.start()
        self._kick.set()

    def _write_loop(self) -> None:
        while not self._closed:
            self._kick.wait()
            self._kick.clear()
            if self._closed:
                return
            try:
                self._flush()
            except FreshnessError:
                pass  # durable marks stay behind: the next caller writes itself and raises

    def close(self) -> None:
        """Stop the background writer (pending reservations are written first)."""
        self._closed = True
        self._kick.set()
        if self._writer is not None:
            self._writer.join(timeout=5.0)
            self._writer = None
        if self.path is not None:
            self._flush()

    # -- store ---------------------------------------------------------------------------------
    def _load(self) -> tuple[dict[str, int], dict[str, int]]:
        p = self.path
        assert p is not None
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {}, {}  # first start of this node
        except OSError as exc:
            raise FreshnessError(f"freshness store {p}: {exc.strerror}") from None
        try:
            obj = json.loads(text)
            if obj.get("format") != FORMAT:
                raise ValueError(f"format must be {FORMAT!r}")
            tx = {str(k): int(v) for k, v in obj["tx"].items()}
            rx = {str(k): int(v) for k, v in obj["rx"].items()}
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            # never start again from 0: that would reuse values a receiver has seen
            raise FreshnessError(f"freshness store {p} is damaged ({exc}); restore it or "
                                 f"provision a new key") from None
        return tx, rx

    def _save(self, tx: dict[str, int], rx: dict[str, int]) -> None:
        self.writes += 1
        if self.path is None:
            return
        p = self.path
        obj = {"format": FORMAT, "tx": dict(sorted(tx.items())), "rx": dict(sorted(rx.items()))}
        tmp = p.with_name(p.name + ".tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(json.dumps(obj) + "\n")
                fh.flush()
                if self._fsync:
                    os.fsync(fh.fileno())
            os.replace(tmp, p)
            if self._fsync:
                dfd = os.open(p.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
        except OSError as exc:
            raise FreshnessError(f"freshness store {p}: cannot write ({exc.strerror})") from None
