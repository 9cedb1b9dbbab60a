"""DeepSORT's Kalman filter for all tracks at once, and the box geometry of the tracker.

Where this sits: vcas.track's :class:`~vcas.track.DeepSortTracker` keeps one :class:`TrackFilters`
(rows aligned with its tracks) and asks it to predict, gate and update; nothing here knows about
track lifecycles or matching.

Model (Wojke et al. 2017; the numbers are :class:`~vcas.track.TrackerConfig` fields): the state of
a track is ``[cx, cy, a, h, vx, vy, va, vh]`` (box centre px, aspect w/h, height px; the last four
per second), constant velocity, measurement ``z = H x = [cx, cy, a, h]``::

    predict   x = F x,  P = F P F^T + Q,      F = [[I, dt I], [0, I]]
              Q = (Q_h * h^2 + Q_c) * dt * reference_fps    (h = max(x_h, 1) before the step)
    measure   R = R_h * h^2 + R_c                           (h = max(x_h, 1) after predict)
    update    S = H P H^T + R,  K = P H^T S^-1,  x = x + K (z - H x),
              P = (I - K H) P (I - K H)^T + K R K^T         (Joseph form)
    gate      d^2 = (z - H x)^T S^-1 (z - H x)

``Q_h``, ``Q_c``, ``R_h``, ``R_c`` and the initial ``P_h``, ``P_c`` are diagonal (DeepSORT's
``std_weight_position`` / ``std_weight_velocity`` as variances, :func:`noise_bases`).

**Why it is vectorised the way it is.** F, Q, R and the initial P couple each measured coordinate
only with its own rate, so P stays four independent 2 x 2 blocks ``[[P_pp, P_pv], [P_vp, P_vv]]``
(coordinate j and its rate 4 + j) and every other entry of P is exactly zero. The update is then a
scalar measurement per coordinate; it is evaluated below as elementwise numpy over all updated
tracks and all four coordinates at once::

    S = P_pp + R,  K_p = P_pp (1/S),  K_v = P_vp (1/S),  y = z - x_p
    x_p += K_p y,  x_v += K_v y,  a = 1 - K_p,  b = -K_v
    M = (I - K H) P:      M_pp = a P_pp,  M_pv = a P_pv,  M_vp = b P_pp + P_vp,  M_vv = b P_pv + P_vv
    P = M (I - K H)^T + K R K^T:
        P_pp = a M_pp + R K_p K_p,  P_pv = (b M_pp + M_pv) + R K_p K_v,
        P_vp = a M_vp + R K_v K_p,  P_vv = (b M_vp + M_vv) + R K_v K_v

with the products and sums in the order in which filterpy's ``KalmanFilter.update`` (its matrix
products, ``inv(S)`` of a diagonal S) forms them, so on this numpy / OpenBLAS build the result is
filterpy's to the last bit (tests/test_track_kalman.py checks 1e-9 against filterpy over random
sequences, which is the contract; the HIL golden digests check the bits). The predict stays a
batched matrix product (``F @ x``, ``F @ P @ F^T``: its sums of two products are formed by the
BLAS kernel, with a fused multiply-add where it has one, and numpy has no elementwise fma to
reproduce that). The gate uses ``S^-1/2 = diag(1 / sqrt(S))``, the Cholesky factor of a diagonal S
(the solve with it multiplies by the reciprocal of the diagonal, as LAPACK's triangular solve does).

Per frame this is about forty numpy calls however many tracks there are, where one filterpy
object per track cost two dozen numpy calls per track (bench/tracking.py, 30 objects: about
half of the tracker's 2 ms went to filterpy's update alone; the tracker now takes 0.6 ms).
"""
from __future__ import annotations

import numpy as np

__all__ = ["CHI2_95_4DOF", "TrackFilters", "iou_matrix", "noise_bases", "xyah_to_xyxy",
           "xyxy_to_xyah"]

#: chi-square 0.95 quantile, 4 degrees of freedom (cx, cy, a, h): DeepSORT's gate.
CHI2_95_4DOF = 9.4877

_J = np.arange(4)  # position (measured) coordinates
_V = _J + 4  # their rates
_NOISE_CACHE: dict = {}


# -- geometry ------------------------------------------------------------------------------------
def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) boxes -> (N, M) intersection over union."""
    a = np.asarray(a_xyxy, dtype=float).reshape(-1, 4)
    b = np.asarray(b_xyxy, dtype=float).reshape(-1, 4)
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def xyxy_to_xyah(b: np.ndarray) -> np.ndarray:
    """(N, 4) boxes x1, y1, x2, y2 -> (N, 4) centre x, centre y, aspect w/h, height."""
    w = b[:, 2] - b[:, 0]
    h = b[:, 3] - b[:, 1]
    return np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2, w / h, h], axis=1)


def xyah_to_xyxy(m: np.ndarray) -> np.ndarray:
    """(N, >= 4) states or measurements -> (N, 4) boxes. The height is at least 1 px and the
    aspect at least 1e-3: a filter can extrapolate a shrinking box below zero while coasting."""
    m = np.atleast_2d(np.asarray(m, dtype=float))
    h = np.maximum(m[:, 3], 1.0)
    w = np.maximum(m[:, 2], 1e-3) * h
    cx, cy = m[:, 0], m[:, 1]
    return np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)


def noise_bases(std_weight_position: float, std_weight_velocity: float,
                reference_fps_hz: float) -> tuple[np.ndarray, ...]:
    """DeepSORT's noise as ``base_h2 * h^2 + base_c`` (diagonal 8 x 8 / 4 x 4 matrices): Q per
    reference frame, R, the initial P; rates are per second, hence the factor ``fr``. Returns
    (Q_h, Q_c, R_h, R_c, P_h, P_c). Cached: they are the same for every frame."""
    key = (std_weight_position, std_weight_velocity, reference_fps_hz)
    got = _NOISE_CACHE.get(key)
    if got is None:
        wp, wv, fr = key
        q_std_h = np.array([wp, wp, 0, wp, wv * fr, wv * fr, 0, wv * fr])
        q_std_c = np.array([0, 0, 1e-2, 0, 0, 0, 1e-5 * fr, 0])
        r_std_h = np.array([wp, wp, 0, wp])
        r_std_c = np.array([0, 0, 1e-1, 0])
        p_std_h = np.array([2 * wp, 2 * wp, 0, 2 * wp, 10 * wv * fr, 10 * wv * fr, 0, 10 * wv * fr])
        p_std_c = np.array([0, 0, 1e-2, 0, 0, 0, 1e-5 * fr, 0])
        got = tuple(np.diag(v ** 2) for v in (q_std_h, q_std_c, r_std_h, r_std_c, p_std_h, p_std_c))
        _NOISE_CACHE[key] = got
    return got


# -- the filters ---------------------------------------------------------------------------------
class TrackFilters:
    """The Kalman filters of all tracks: row i is track i of the tracker's list.

    ``x`` (n, 8, 1) and ``P`` (n, 8, 8) are the states; after :meth:`predict`, ``R`` (n, 4) holds
    each row's measurement variances (the diagonal of R) for this frame's gate and update.
    """

    def __init__(self, std_weight_position: float = 1.0 / 20, std_weight_velocity: float = 1.0 / 160,
                 reference_fps_hz: float = 30.0) -> None:
        self.reference_fps_hz = float(reference_fps_hz)
        q_h2, q_c, r_h2, r_c, p_h2, p_c = noise_bases(std_weight_position, std_weight_velocity,
                                                      reference_fps_hz)
        self._q = (q_h2, q_c)
        self._r = (np.diagonal(r_h2).copy(), np.diagonal(r_c).copy())
        self._p0 = (p_h2, p_c)
        self.x = np.zeros((0, 8, 1))
        self.P = np.zeros((0, 8, 8))
        self.R = np.zeros((0, 4))

    def __len__(self) -> int:
        return len(self.x)

    def clear(self) -> None:
        self.x = np.zeros((0, 8, 1))
        self.P = np.zeros((0, 8, 8))
        self.R = np.zeros((0, 4))

    def append(self, xyah: np.ndarray) -> None:
        """New rows at the end: x = [z, 0], P = P_h * h^2 + P_c (DeepSORT's initiate)."""
        z = np.asarray(xyah, dtype=float).reshape(-1, 4)
        if not len(z):
            return
        x = np.zeros((len(z), 8, 1))
        x[:, :4, 0] = z
        h = z[:, 3]
        p_h2, p_c = self._p0
        P = p_h2 * (h * h)[:, None, None] + p_c
        self.x = np.concatenate([self.x, x])
        self.P = np.concatenate([self.P, P])
        self.R = np.concatenate([self.R, self._measurement_var(h)])

    def keep(self, mask: np.ndarray) -> None:
        """Drop the rows where ``mask`` is False."""
        self.x, self.P, self.R = self.x[mask], self.P[mask], self.R[mask]

    def _measurement_var(self, h: np.ndarray) -> np.ndarray:
        r_h2, r_c = self._r
        h = np.maximum(h, 1.0)
        return r_h2 * (h * h)[:, None] + r_c

    def predict(self, dt: float) -> None:
        """Every row one step of ``dt`` seconds ahead (filterpy's ``KalmanFilter.predict``
        equations with DeepSORT's height-scaled Q accumulated over dt); R for the new heights."""
        if not len(self.x):
            return
        q_h2, q_c = self._q
        F = np.eye(8)
        F[:4, 4:] = np.eye(4) * dt
        h = np.maximum(self.x[:, 3, 0], 1.0)
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + (q_h2 * (h * h)[:, None, None] + q_c) * (dt * self.reference_fps_hz)
        self.R = self._measurement_var(self.x[:, 3, 0])

    def _rows(self, rows):
        """Row indices as given, or a slice when they are all rows in order (views instead of
        copies; the same numbers either way)."""
        n = len(self.x)
        if len(rows) == n and n and rows[0] == 0 and rows[-1] == n - 1 \
                and (np.diff(rows) == 1).all():
            return slice(0, n)
        return rows

    def boxes(self, rows=None) -> np.ndarray:
        """(n, 4) x1, y1, x2, y2 of the states (all rows, or ``rows``)."""
        x = self.x[:, :, 0] if rows is None else self.x[rows, :, 0]
        return xyah_to_xyxy(x)

    def gate(self, rows, z: np.ndarray) -> np.ndarray:
        """(len(rows), len(z)) squared Mahalanobis distances of measurements ``z`` (N, 4 xyah) to
        the projected state of each row, (z - H x)^T S^-1 (z - H x) with S = H P H^T + R."""
        rows = self._rows(rows)
        x = self.x[rows, :4, 0]
        S = np.diagonal(self.P, axis1=1, axis2=2)[rows, :4] + self.R[rows]
        inv_sd = 1.0 / np.sqrt(S)
        s = (z[None, :, :] - x[:, None, :]) * inv_sd[:, None, :]
        s = s * s
        return ((s[..., 0] + s[..., 1]) + s[..., 2]) + s[..., 3]

    def update(self, rows: np.ndarray, z: np.ndarray) -> None:
        """Measurement ``z[k]`` (xyah) for row ``rows[k]`` (distinct rows), the Joseph-form update
        of the module docstring."""
        if not len(rows):
            return
        rows = self._rows(rows)
        x = self.x[rows, :, 0]
        P = self.P[rows]
        R = self.R[rows]
        pp, pv, vp, vv = P[:, _J, _J], P[:, _J, _V], P[:, _V, _J], P[:, _V, _V]
        si = 1.0 / (pp + R)
        kp, kv = pp * si, vp * si
        y = z - x[:, :4]
        x[:, :4] = x[:, :4] + kp * y
        x[:, 4:] = x[:, 4:] + kv * y
        a, b = 1.0 - kp, -kv
        m_pp, m_pv, m_vp, m_vv = a * pp, a * pv, b * pp + vp, b * pv + vv
        kr_p, kr_v = kp * R, kv * R
        P[:, _J, _J] = m_pp * a + kr_p * kp
        P[:, _J, _V] = (m_pp * b + m_pv) + kr_p * kv
        P[:, _V, _J] = m_vp * a + kr_v * kp
        P[:, _V, _V] = (m_vp * b + m_vv) + kr_v * kv
        self.x[rows, :, 0] = x
        self.P[rows] = P
