"""vcas.track_kalman: the batched DeepSORT Kalman filter against filterpy's KalmanFilter, the
reference it replaces (one filterpy object per track), over random sequences of predicts,
updates, misses, births and deaths."""
from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from vcas.track_kalman import (TrackFilters, iou_matrix, noise_bases, xyah_to_xyxy,
                               xyxy_to_xyah)

WP, WV, FR = 1 / 20, 1 / 160, 30.0
TOL = dict(rtol=1e-9, atol=1e-9)


class RefTrack:
    """DeepSORT's filter as one filterpy KalmanFilter: initiate, predict(F, Q), update(z, R)."""

    def __init__(self, xyah, wp=WP, wv=WV, fr=FR):
        self.q_h2, self.q_c, self.r_h2, self.r_c, p_h2, p_c = noise_bases(wp, wv, fr)
        self.fr = fr
        self.kf = KalmanFilter(dim_x=8, dim_z=4)
        self.kf.H = np.eye(4, 8)
        self.kf.x = np.concatenate([xyah, np.zeros(4)]).reshape(8, 1)
        self.kf.P = p_h2 * xyah[3] ** 2 + p_c

    def predict(self, dt):
        F = np.eye(8)
        F[:4, 4:] = np.eye(4) * dt
        h = max(float(self.kf.x[3, 0]), 1.0)
        self.kf.predict(F=F, Q=(self.q_h2 * h * h + self.q_c) * (dt * self.fr))

    def R(self):
        h = max(float(self.kf.x[3, 0]), 1.0)
        return self.r_h2 * h * h + self.r_c

    def update(self, z):
        self.kf.update(np.asarray(z, float).reshape(4, 1), R=self.R())

    def gate(self, z):
        S = self.kf.P[:4, :4] + self.R()
        d = np.asarray(z, float) - self.kf.x[:4, 0]
        return float(d @ np.linalg.solve(S, d))


def _box(rng):
    return np.array([rng.uniform(0, 1920), rng.uniform(100, 300), rng.uniform(0.6, 2.5),
                     rng.uniform(5, 200)])


def _check(kf: TrackFilters, refs: list[RefTrack]):
    assert len(kf) == len(refs)
    for i, ref in enumerate(refs):
        np.testing.assert_allclose(kf.x[i], ref.kf.x, **TOL)
        np.testing.assert_allclose(kf.P[i], ref.kf.P, **TOL)


def _run(seed: int, steps: int, wp=WP, wv=WV, fr=FR, check_every=1):
    rng = np.random.default_rng(seed)
    kf = TrackFilters(wp, wv, fr)
    refs: list[RefTrack] = []
    truth: list[np.ndarray] = []
    for k in range(steps):
        # births
        born = [_box(rng) for _ in range(rng.integers(0, 3 if k else 6))]
        if born:
            kf.append(np.array(born))
            refs += [RefTrack(b, wp, wv, fr) for b in born]
            truth += [b.copy() for b in born]
        # one shared step: a nominal frame, a skipped one, a long gap or a tiny one
        dt = float(rng.choice([1 / fr, 2 / fr, 0.5, 1e-4, rng.uniform(0.001, 0.2)]))
        kf.predict(dt)
        for r in refs:
            r.predict(dt)
        # this frame's measurement noise, from the predicted heights
        for i, r in enumerate(refs):
            np.testing.assert_allclose(kf.R[i], np.diagonal(r.R()), **TOL)
        # the gate of every row against a few measurements
        if len(refs):
            z = np.array([_box(rng) for _ in range(3)] + [t + rng.normal(0, 2, 4) for t in truth[:2]])
            d2 = kf.gate(list(range(len(refs))), z)
            want = np.array([[r.gate(zz) for zz in z] for r in refs])
            np.testing.assert_allclose(d2, want, rtol=1e-9, atol=1e-9)
        # updates of a random subset (the others miss); measurements near a drifting truth
        upd = np.flatnonzero(rng.random(len(refs)) < 0.7)
        rng.shuffle(upd)
        zs = []
        for i in upd:
            truth[i] = truth[i] + np.array([rng.normal(0, 5), rng.normal(0, 2), rng.normal(0, 0.02),
                                            rng.normal(0, 1)])
            truth[i][3] = abs(truth[i][3]) + 1
            truth[i][2] = abs(truth[i][2]) + 0.1
            zs.append(truth[i] + rng.normal(0, 1.5, 4))
            refs[i].update(zs[-1])
        kf.update(upd, np.array(zs).reshape(-1, 4))
        # deaths
        keep = rng.random(len(refs)) > 0.1
        kf.keep(keep)
        refs = [r for r, kp in zip(refs, keep) if kp]
        truth = [t for t, kp in zip(truth, keep) if kp]
        if k % check_every == 0:
            _check(kf, refs)
    _check(kf, refs)
    return kf


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1))
def test_batched_filter_matches_filterpy_over_random_sequences(seed):
    _run(seed, 40)


@pytest.mark.parametrize("weights", [(1 / 20, 1 / 160, 30.0), (0.1, 0.02, 10.0), (0.01, 0.001, 60.0)])
def test_batched_filter_matches_filterpy_for_other_noise_settings(weights):
    _run(7, 60, *weights, check_every=5)


def test_covariance_stays_block_diagonal_which_the_scalar_update_rests_on():
    kf = _run(3, 80)
    mask = np.zeros((8, 8), bool)
    j = np.arange(4)
    mask[j, j] = mask[j, j + 4] = mask[j + 4, j] = mask[j + 4, j + 4] = True
    assert len(kf) > 0
    assert np.all(kf.P[:, ~mask] == 0.0)


def test_an_update_changes_only_its_own_rows():
    rng = np.random.default_rng(1)
    kf = TrackFilters()
    kf.append(np.array([_box(rng) for _ in range(5)]))
    kf.predict(1 / 30)
    x0, p0 = kf.x.copy(), kf.P.copy()
    kf.update(np.array([3, 1]), np.array([_box(rng), _box(rng)]))
    for i in (0, 2, 4):
        assert np.array_equal(kf.x[i], x0[i]) and np.array_equal(kf.P[i], p0[i])
    for i in (1, 3):
        assert not np.array_equal(kf.x[i], x0[i])


def test_an_update_pulls_the_state_to_the_measurement_and_shrinks_its_variance():
    kf = TrackFilters()
    kf.append(np.array([[100.0, 200.0, 1.2, 50.0]]))
    kf.predict(1 / 30)
    var0 = kf.P[0, 0, 0]
    kf.update(np.array([0]), np.array([[110.0, 200.0, 1.2, 50.0]]))
    assert 100.0 < kf.x[0, 0, 0] < 110.0
    assert kf.P[0, 0, 0] < var0


def test_empty_filters_do_nothing():
    kf = TrackFilters()
    kf.predict(0.1)
    kf.update(np.zeros(0, int), np.zeros((0, 4)))
    kf.append(np.zeros((0, 4)))
    assert len(kf) == 0 and kf.boxes().shape == (0, 4)


def test_box_conversions_round_trip_and_clamp_a_collapsed_box():
    b = np.array([[10.0, 20.0, 70.0, 60.0], [0.0, 0.0, 5.0, 100.0]])
    np.testing.assert_allclose(xyah_to_xyxy(xyxy_to_xyah(b)), b)
    # a coasting filter can extrapolate the height / aspect below zero: at least 1 px, 1e-3
    out = xyah_to_xyxy(np.array([[50.0, 50.0, -1.0, -4.0]]))
    np.testing.assert_allclose(out, [[50 - 0.0005, 49.5, 50 + 0.0005, 50.5]])
    assert iou_matrix(b, b).diagonal().tolist() == [1.0, 1.0]
