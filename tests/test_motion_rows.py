"""vcas.motion.MotionEstimator's row bookkeeping: the state rows follow the order of the track ids
(so a frame with the same tracks as the last one works on whole-array views). What a user relies
on: a track's estimates depend on that track's own boxes only, never on the order in which the
tracks come, on which other tracks come and go, or on where its row sits."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vcas.geometry import default_rig
from vcas.motion import MotionEstimator

RIG = default_rig(640, 360)
FIELDS = ("speed_kmh", "rel_accel", "range_m", "range_std_m", "lateral_m", "closing_speed_mps",
          "closing_accel_mps2", "closing_accel_std_mps2", "rate_per_s", "rate_std_per_s", "ttc_s",
          "ttc_scale_s", "ttc_range_s")


def _box(track: int, k: int) -> list[float]:
    """A car of track ``track`` at frame ``k``: approaching (growing) in the centre camera."""
    rng = np.random.default_rng(1000 * track + k)
    h = 20 + 3 * track + 0.4 * k
    cx = 150 + 90 * track + 0.5 * k
    return [cx - 0.65 * h + rng.normal(0, 0.5), 240 - h, cx + 0.65 * h, 240 + rng.normal(0, 0.5)]


def _run(schedule: list[list[int]], measured=lambda tid, k: (tid + k) % 5 != 0):
    """schedule[k] = the track ids (in that order) of frame k -> {(k, id): estimates tuple}."""
    est = MotionEstimator(RIG, 30.0)
    out = {}
    for k, ids in enumerate(schedule):
        e = est.update(k / 30, k, ids, [1] * len(ids), [_box(t, k) for t in ids],
                       [measured(t, k) for t in ids], ["car"] * len(ids))
        assert e.track_ids.tolist() == list(ids)
        for i, tid in enumerate(ids):
            out[(k, tid)] = tuple(getattr(e, f)[i] for f in FIELDS)
    return out


def _same(a, b):
    # numpy's vectorised loops (SIMD bodies and scalar tails, BLAS kernels) may round the last
    # bit of an element differently with the batch around it: equal to 1e-9, NaN where NaN
    return np.allclose(np.array(a), np.array(b), rtol=1e-9, atol=1e-12, equal_nan=True)


@settings(max_examples=40, deadline=None)
@given(st.randoms(use_true_random=False))
def test_estimates_do_not_depend_on_the_order_or_the_other_tracks(rnd):
    frames = 40
    # tracks 0..4 live over random spans; track 0 all the time
    spans = {0: (0, frames)}
    for t in range(1, 5):
        a = rnd.randrange(0, frames - 5)
        spans[t] = (a, rnd.randrange(a + 3, frames + 1))
    schedule = []
    for k in range(frames):
        ids = [t for t, (a, b) in spans.items() if a <= k < b]
        rnd.shuffle(ids)
        schedule.append(ids)
    together = _run(schedule)
    for t, (a, b) in spans.items():  # the same track alone, from its first frame
        alone = _run([[t] if a <= k < b else [] for k in range(frames)])
        for k in range(a, b):
            assert _same(together[(k, t)], alone[(k, t)]), (t, k)


def test_a_track_that_leaves_and_comes_back_with_its_id_starts_afresh():
    sched = [[0, 1]] * 10 + [[1]] * 3 + [[0, 1]] * 10
    out = _run(sched, measured=lambda tid, k: True)
    fresh = _run([[0]] * 10, measured=lambda tid, k: True)
    # back at frame 13: the same as a track seen for the first time (only the boxes differ, so
    # compare what does not depend on them: no speed and no rates before enough updates)
    assert np.isnan(out[(13, 0)][0]) and np.isnan(fresh[(0, 0)][0])
    assert np.isnan(out[(13, 0)][FIELDS.index("closing_speed_mps")])
    assert not np.isnan(out[(12, 1)][FIELDS.index("closing_speed_mps")])


def test_duplicate_track_ids_in_one_frame_are_refused():
    est = MotionEstimator(RIG, 30.0)
    est.update(0.0, 0, [1, 2], [1, 1], [_box(1, 0), _box(2, 0)], [True, True], ["car", "car"])
    with pytest.raises(ValueError, match="unique"):
        est.update(1 / 30, 1, [2, 2], [1, 1], [_box(2, 1), _box(2, 1)], [True, True],
                   ["car", "car"])


def test_many_tracks_grow_the_state_and_forget_except_keeps_the_rest():
    est = MotionEstimator(RIG, 30.0)
    ids = list(range(40))  # more than the initial 16 rows
    for k in range(8):
        e = est.update(k / 30, k, ids, [1] * 40, [_box(t % 6, k) for t in ids], [True] * 40,
                       ["car"] * 40)
    assert len(e) == 40 and np.isfinite(e.range_m).all()
    before = e.range_m[ids.index(7)]
    est.forget_except([7, 30])
    assert sorted(est._row) == [7, 30]
    e = est.update(8 / 30, 8, [30, 7], [1, 1], [_box(0, 8), _box(7 % 6, 8)], [False, False],
                   ["car", "car"])
    # coasting: range predicted on from its own state, not a fresh start
    assert np.isfinite(e.range_m[1]) and abs(e.range_m[1] - before) < 1.0
