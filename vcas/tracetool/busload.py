"""Bus load: the bits each frame takes on the wire, and the load per channel in time windows.

**Bits per frame** (classic CAN, ISO 11898-1). The stuffed region is the frame from SOF to the
end of the CRC sequence; the bits after it are never stuffed:

    standard data frame:  SOF 1, ID 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15 -> 34 + 8n
    extended data frame:  SOF 1, ID 11, SRR 1, IDE 1, ID 18, RTR 1, r1 1, r0 1, DLC 4, data 8n,
                          CRC 15                                              -> 54 + 8n
    then CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, intermission 3  -> 13

A remote frame has RTR recessive and no data field (its DLC still goes on the wire). The CRC is
CRC-15/CAN (polynomial 0x4599, initial value 0) over SOF..data, computed per frame. The stuff
bits are counted on the real bit stream: after five consecutive bits of one level the
transmitter inserts one of the other level, and that stuff bit starts the next run. For a run of
L equal bits that begins right after a stuff bit of its own level (carry c = 1, else 0),

    stuff bits in the run = (L + c) // 5,   carry to the next run = 1 if (L + c) % 5 == 0

So ``frame_bits = stuffed region + stuff bits + 13``; id 0x000 with no data is 34 + 6 + 13 =
53 bits. The worst case is ``(region - 1) // 4`` stuff bits (:func:`worst_case_bits`).

CAN FD frames are counted with the classic layout of their length and the worst-case stuffing,
all at the nominal bitrate: an upper bound (a bit-rate-switched data phase is shorter). Error
frames are not counted (their length depends on the error and the other nodes).

**Load** = bits / (window x bitrate). :class:`LoadMeter` adds each frame's bits to aligned
windows of 10 ms of the log's clock (window k covers [k * 10 ms, (k + 1) * 10 ms)); 100 ms and
1 s windows are sums of ten 10 ms or 100 ms windows. The mean is all bits over the 10 ms windows
from the channel's first frame to its last, both included; the peak of each
window size is the fullest window with its start time. A frame is counted in the window of its
timestamp (its start of transmission is a few hundred microseconds earlier: a frame near a
window edge can belong to the window before). Memory is constant; with ``keep_series`` the
10 ms windows are kept for the plot (8 bytes each).
"""
from __future__ import annotations

from array import array

__all__ = ["WINDOWS_S", "LoadMeter", "frame_bits", "stuff_bits", "worst_case_bits"]

#: the window sizes reported, in seconds (each a whole number of the one before)
WINDOWS_S = (0.01, 0.1, 1.0)
_TAIL_BITS = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF 7, intermission 3


def _crc15_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 7
        for _ in range(8):
            c = (c << 1) ^ 0x4599 if c & 0x4000 else c << 1
            c &= 0x7FFF
        table.append(c)
    return tuple(table)


_CRC15 = _crc15_table()


def _crc15(bits: int, nbits: int) -> int:
    """CRC-15/CAN of the ``nbits``-bit stream ``bits`` (MSB first): the leading ``nbits % 8``
    bits one at a time, then a table per byte."""
    crc = 0
    lead = nbits % 8
    for i in range(nbits - 1, nbits - 1 - lead, -1):
        inv = ((bits >> i) & 1) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if inv:
            crc ^= 0x4599
    t = _CRC15
    for byte in (bits & ((1 << (nbits - lead)) - 1)).to_bytes((nbits - lead) // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ t[((crc >> 7) ^ byte) & 0xFF]
    return crc


def _step(level: int, count: int, bit: int) -> tuple[int, int, int]:
    """One bit into the stuffing state (level and length of the current run, the stuff bit
    counted in its run): -> (level, count, stuff bits inserted)."""
    if bit == level:
        count += 1
    else:
        level, count = bit, 1
    if count == 5:
        return 1 - level, 1, 1
    return level, count, 0


def _stuff_table() -> tuple:
    # state = 5 * level + count (count 0..4); 0 is "nothing sent yet"
    table = []
    for state in range(10):
        row = []
        for byte in range(256):
            level, count, n = state // 5, state % 5, 0
            for k in range(7, -1, -1):
                level, count, s = _step(level, count, (byte >> k) & 1)
                n += s
            row.append((5 * level + count, n))
        table.append(tuple(row))
    return tuple(table)


_STUFF = _stuff_table()


def stuff_bits(bits: int, nbits: int) -> int:
    """Number of stuff bits the transmitter inserts into the ``nbits``-bit stream ``bits``
    (MSB first, starting at SOF): the leading ``nbits % 8`` bits one at a time, then a
    10-state x 256 table per byte."""
    level, count, stuffed = 1, 0, 0  # the idle bus is recessive; SOF starts the first run
    lead = nbits % 8
    for i in range(nbits - 1, nbits - 1 - lead, -1):
        level, count, s = _step(level, count, (bits >> i) & 1)
        stuffed += s
    state = 5 * level + count
    t = _STUFF
    for byte in (bits & ((1 << (nbits - lead)) - 1)).to_bytes((nbits - lead) // 8, "big"):
        state, s = t[state][byte]
        stuffed += s
    return stuffed


def _region(arbitration_id: int, extended: bool, data: bytes, remote: bool, dlc: int):
    """(bits, nbits) of the frame from SOF to the end of the data field (before the CRC)."""
    if extended:
        base, ext = arbitration_id >> 18 & 0x7FF, arbitration_id & 0x3FFFF
        # SOF 0, ID-A, SRR 1, IDE 1, ID-B, RTR, r1 0, r0 0, DLC
        v = (base << 1 | 1) << 1 | 1
        v = (v << 18 | ext) << 1 | (1 if remote else 0)
        v = (v << 2) << 4 | (dlc & 0xF)
        n = 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4
    else:
        # SOF 0, ID, RTR, IDE 0, r0 0, DLC
        v = ((arbitration_id & 0x7FF) << 1 | (1 if remote else 0)) << 2
        v = v << 4 | (dlc & 0xF)
        n = 1 + 11 + 1 + 2 + 4
    if not remote and data:
        v = v << 8 * len(data) | int.from_bytes(data, "big")
        n += 8 * len(data)
    return v, n


def frame_bits(arbitration_id: int, extended: bool, data: bytes, *, remote: bool = False,
               dlc: int | None = None, fd: bool = False) -> int:
    """Bits the frame occupies on the bus, stuff bits and intermission included."""
    if dlc is None:
        dlc = len(data)
    if fd:
        return worst_case_bits(extended, len(data))
    v, n = _region(arbitration_id, extended, data, remote, dlc)
    crc = _crc15(v, n)
    v, n = v << 15 | crc, n + 15
    return n + stuff_bits(v, n) + _TAIL_BITS


def worst_case_bits(extended: bool, n_bytes: int) -> int:
    """The longest a data frame of ``n_bytes`` can be: every fourth bit after the first a stuff
    bit, ``(region - 1) // 4``."""
    region = (54 if extended else 34) + 8 * n_bytes
    return region + (region - 1) // 4 + _TAIL_BITS


class LoadMeter:
    """Bits per window of one channel; ``add(t_s, bits)`` in time order. Windows are aligned to
    whole multiples of 10 ms of the log's clock: window k covers [k * 10 ms, (k + 1) * 10 ms)."""

    __slots__ = ("cur", "cur_bits", "bits", "untimed_bits", "frames", "first_w", "last_w",
                 "peaks", "acc", "series", "backwards", "_done")

    def __init__(self, keep_series: bool = False) -> None:
        self.cur = None  # index of the open 10 ms window
        self.cur_bits = 0
        self.bits = 0  # bits of the closed windows
        self.untimed_bits = 0  # frames without a timestamp (candump without -t)
        self.frames = 0  # frames given to add()
        self.first_w = self.last_w = None
        # per window size: [peak bits, window index]; acc: [index, bits] of the open 100 ms / 1 s
        self.peaks = [[0, 0], [0, 0], [0, 0]]
        self.acc = [[0, 0], [0, 0]]
        self.series = array("d") if keep_series else None
        self.backwards = 0
        self._done = False

    def add(self, t_s: float, bits: int) -> None:
        """One frame (the inspector inlines ``if w == cur: cur_bits += bits``)."""
        self.frames += 1
        w = int(t_s * 100.0)
        if w == self.cur:
            self.cur_bits += bits
        else:
            self.roll(w, bits)

    def roll(self, w: int, bits: int) -> None:
        """Close the open 10 ms window and open window ``w`` with ``bits``."""
        cur = self.cur
        if cur is None:
            self.first_w = self.cur = w
            self.cur_bits = bits
            self.acc = [[w // 10, 0], [w // 100, 0]]
            return
        if w < cur:  # timestamps going backwards: counted in the open window
            self.backwards += 1
            self.cur_bits += bits
            return
        self._close_10ms()
        if self.series is not None and w > cur + 1:
            self.series.extend([0.0] * min(w - cur - 1, 10_000_000))
        self.cur, self.cur_bits = w, bits

    def _close_10ms(self) -> None:
        w, b = self.cur, self.cur_bits
        self.bits += b
        self.last_w = w
        p = self.peaks[0]
        if b > p[0]:
            p[0], p[1] = b, w
        if self.series is not None:
            self.series.append(float(b))
        for level, div in ((0, 10), (1, 100)):
            a = self.acc[level]
            k = w // div
            if k != a[0]:
                pk = self.peaks[level + 1]
                if a[1] > pk[0]:
                    pk[0], pk[1] = a[1], a[0]
                a[0], a[1] = k, 0
            a[1] += b

    def finish(self) -> None:
        """Close the open windows (after the last frame; a second call does nothing)."""
        if self.cur is None or self._done:
            return
        self._done = True
        self._close_10ms()
        for level in (0, 1):
            a, pk = self.acc[level], self.peaks[level + 1]
            if a[1] > pk[0]:
                pk[0], pk[1] = a[1], a[0]
        self.cur_bits = 0

    def duration_s(self) -> float:
        """The 10 ms windows from the first frame's to the last frame's, both included."""
        if self.first_w is None or self.last_w is None:
            return 0.0
        return (self.last_w - self.first_w + 1) * 0.01

    def summary(self, bitrate_bps: float) -> dict:
        """Mean and peaks in percent of ``bitrate_bps`` (after :meth:`finish`)."""
        dur = self.duration_s()
        out = {"bits": self.bits + self.untimed_bits, "duration_s": round(dur, 6),
               "mean_pct": round(100.0 * self.bits / (dur * bitrate_bps), 3) if dur else None,
               "windows": {}}
        for (peak, idx), size, name in zip(self.peaks, WINDOWS_S, ("10ms", "100ms", "1s")):
            out["windows"][name] = {
                "peak_pct": round(100.0 * peak / (size * bitrate_bps), 3) if dur else None,
                "peak_start_s": round(idx * size, 6) if dur else None,
                "peak_bits": peak}
        return out
