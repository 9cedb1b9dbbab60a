"""SequenceTracker (firmware_sim.sequences) at its boundaries: the counter step time allows, the
tie-breaks and the limits that tell one sender's loss from a second sender.

Times are multiples of a 0.25 s cycle (exact in binary), so each boundary is hit exactly."""
from __future__ import annotations

import pytest

from firmware_sim.sequences import SequenceTracker

CYCLE = 0.25


def tracker(**kw) -> SequenceTracker:
    args = dict(cycle_s=CYCLE, max_delta_counter=1, live_s=1.0, confirm_frames=3, alive_s=5.0)
    args.update(kw)
    return SequenceTracker(**args)


@pytest.mark.parametrize("cycles, allowed", [
    (0.0, 1), (1.0, 1), (1.49, 1),  # one cycle and jitter below half a cycle: no frame missed
    (1.5, 2), (1.6, 2), (2.49, 2),  # half a cycle late rounds up: one frame may have been lost
    (2.5, 3), (10.0, 10), (20.0, 15),  # ... capped at the 4-bit counter's largest step
])
def test_allowed_step_grows_with_the_cycles_since_the_last_frame(cycles, allowed):
    tr = tracker()
    seq = tr.feed(0, 0.0)
    assert tr.allowed_delta(seq, cycles * CYCLE) == allowed


def test_a_time_before_the_last_frame_allows_only_the_immediate_step():
    tr = tracker(max_delta_counter=2)
    seq = tr.feed(0, 1.0)
    assert tr.allowed_delta(seq, 0.5) == 2


def test_a_step_equal_to_the_allowed_one_continues_the_sequence_one_more_starts_another():
    tr = tracker()
    a = tr.feed(0, 0.0)
    assert tr.feed(1, CYCLE) is a  # step 1 == allowed 1
    b = tr.feed(3, 2 * CYCLE)  # step 2 > allowed 1
    assert b is not a and [s.ident for s in tr.sequences] == [1, 2]


def test_a_sequence_is_kept_for_exactly_live_s_without_a_frame():
    tr = tracker(live_s=1.0)
    tr.feed(0, 0.0)
    tr.expire(1.0)
    assert len(tr.sequences) == 1
    tr.expire(1.0 + CYCLE)
    assert tr.sequences == []


def test_mode_is_remembered_per_sequence_and_defaults_to_none():
    tr = tracker()
    assert tr.feed(0, 0.0, "FULL").last_mode == "FULL"  # a new sequence
    assert tr.feed(1, CYCLE).last_mode == "NONE"  # a continued one, mode not given


def test_beyond_max_sequences_the_oldest_is_forgotten():
    tr = tracker(max_sequences=2)
    for counter in (0, 5, 10):  # no step fits another: three sequences
        tr.feed(counter, 0.0)
    assert [s.ident for s in tr.sequences] == [2, 3]


def confirmed(tr, counters_times):
    for c, t in counters_times:
        tr.feed(c, t)


def test_two_confirmed_sequences_one_after_the_other_do_not_interleave():
    tr = tracker(live_s=10.0)
    confirmed(tr, [(0, 0.0), (1, 0.25), (2, 0.5)])  # sequence 1 ends at 0.5
    confirmed(tr, [(9, 1.5), (10, 1.75), (11, 2.0)])  # sequence 2 starts later
    assert len(tr.sequences) == 2 and tr.interleaved(2.0) is None


def test_a_last_frame_at_the_instant_of_the_others_first_is_not_after_it():
    tr = tracker()
    confirmed(tr, [(0, 0.0), (1, 0.25), (2, 0.5)])
    confirmed(tr, [(9, 0.5), (10, 0.75), (11, 1.0)])
    assert tr.interleaved(1.0) is None
    tr.feed(3, 1.0)  # the first sender goes on: now each has a frame after the other's first
    a, b = tr.interleaved(1.0)
    assert (a.ident, b.ident) == (1, 2)


def test_a_single_frame_at_the_others_first_instant_is_not_interleaving():
    tr = tracker(confirm_frames=1)
    tr.feed(0, 0.0)
    tr.feed(8, 0.0)  # another counter at the same instant: a second sequence of one frame
    tr.feed(1, CYCLE)
    assert len(tr.sequences) == 2 and tr.interleaved(CYCLE) is None


def test_a_sequence_is_still_sending_for_exactly_alive_s_after_its_last_frame():
    tr = tracker(alive_s=1.0, live_s=10.0)
    confirmed(tr, [(0, 0.0), (8, 0.0), (1, 0.25), (9, 0.25), (2, 0.5), (10, 0.5),
                   (3, 0.75)])
    assert tr.interleaved(1.5) is not None  # sequence 2's last frame 0.5: exactly alive_s ago
    assert tr.interleaved(1.5 + CYCLE) is None
