"""Who is sending on the request id: counter sequences told apart, loss told apart from intruders.

One sender on ``VCAS_BRAKE_REQUEST`` produces one counter sequence: every CRC-valid frame
continues it, with a counter step no larger than the time since its previous frame allows (the
receive cycles that passed, plus ``max_delta_counter`` for an immediate frame and jitter). Frames
lost on the bus only ever make that step larger *and* the time longer, so loss never starts a
second sequence that goes on beside the first. A second node with its own counter does: its
frames do not continue the first sequence, and its next frames continue its own.
:class:`SequenceTracker` attributes each frame to a live sequence (or opens a new one), and
:meth:`SequenceTracker.interleaved` reports a foreign sender once two *confirmed* sequences (each
with at least ``confirm_frames`` frames) are both still sending (a frame within ``alive_s``) and
interleave (each has a frame after the other's first one). A sequence that a larger jump
replaced stops receiving frames, so it never interleaves with its successor.

A sender whose counter misbehaves on its own (frozen, or jumping by more than time allows on
every frame) confirms no second sequence: that is a sender fault for the E2E check (REPEATED,
WRONGSEQUENCE, then TIMEOUT), not a foreign node.

Pure and clock-injected, like the rest of the core; frames are judged by the time the caller
passes (the receive timestamp when the interface has one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Sequence", "SequenceTracker"]

_MODULO = 16
_MAX_DELTA = 15


@dataclass(slots=True)
class Sequence:
    """One counter sequence seen on the request id."""

    ident: int  # 1, 2, ... in order of appearance since power-up
    first_s: float
    last_s: float
    last_counter: int
    frames: int = 1
    last_mode: str = "NONE"


class SequenceTracker:
    """Attribute CRC-valid frames to counter sequences (see the module docstring).

    ``cycle_s``: the message's cycle time; ``max_delta_counter``: counter step always allowed;
    ``live_s``: a sequence without a frame for longer is forgotten; ``alive_s``: a sequence with
    a frame within this long is still sending; ``confirm_frames``: frames a
    sequence needs before it counts as a sender; ``cycle_tolerance``: fraction of a cycle of
    receive jitter.
    """

    def __init__(self, cycle_s: float, max_delta_counter: int, live_s: float,
                 confirm_frames: int, alive_s: float, cycle_tolerance: float = 0.5,
                 max_sequences: int = 4) -> None:
        self.cycle_s = float(cycle_s)
        self.alive_s = float(alive_s)
        self.max_delta_counter = int(max_delta_counter)
        self.live_s = float(live_s)
        self.confirm_frames = int(confirm_frames)
        self.cycle_tolerance = float(cycle_tolerance)
        self.max_sequences = int(max_sequences)
        self.reset()

    def reset(self) -> None:
        self.sequences: list[Sequence] = []
        self._next_ident = 1

    def allowed_delta(self, seq: Sequence, t_s: float) -> int:
        """Largest counter step one sender can make since ``seq``'s last frame."""
        dt = max(0.0, t_s - seq.last_s)
        missed = max(0, int(math.floor(dt / self.cycle_s + self.cycle_tolerance)) - 1)
        return min(_MAX_DELTA, self.max_delta_counter + missed)

    def expire(self, t_s: float) -> None:
        self.sequences = [s for s in self.sequences if t_s - s.last_s <= self.live_s]

    def feed(self, counter: int, t_s: float, mode: str = "NONE") -> Sequence:
        """Attribute one CRC-valid frame; returns the sequence it belongs to."""
        self.expire(t_s)
        best: Sequence | None = None
        best_delta = _MODULO
        for seq in self.sequences:
            delta = (counter - seq.last_counter) % _MODULO
            if delta <= self.allowed_delta(seq, t_s) and delta < best_delta:
                best, best_delta = seq, delta
        if best is None:
            best = Sequence(self._next_ident, t_s, t_s, counter % _MODULO, last_mode=mode)
            self._next_ident += 1
            self.sequences.append(best)
            if len(self.sequences) > self.max_sequences:
                self.sequences.pop(0)
            return best
        best.last_counter = counter % _MODULO
        best.last_s = t_s
        best.frames += 1
        best.last_mode = mode
        return best

    def interleaved(self, t_s: float) -> tuple[Sequence, Sequence] | None:
        """(older, newer) of two confirmed sequences still sending side by side, or None."""
        alive = [s for s in self.sequences
                 if s.frames >= self.confirm_frames and t_s - s.last_s <= self.alive_s]
        for i, a in enumerate(alive):
            for b in alive[i + 1:]:
                if a.last_s > b.first_s and b.last_s > a.first_s:
                    return a, b
        return None
