"""The motion stage's filters (:mod:`vcas.motion`): linear Kalman filters of one model, one row
per track, all rows predicted and updated by one numpy call per frame."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["BatchKalman"]


class BatchKalman:
    """Linear Kalman filters of one model, one row per track, scalar position measurement.

    Model: 2 states (position, rate; white acceleration) or 3 states (position, rate, accel;
    white jerk). All rows predict with the same dt (one stitched frame, one timestamp); each row
    may have its own process-noise scale and measurement variance. ``rows`` is an index array or
    a slice (a slice of all rows in use reads and writes in place, without a gather and a scatter;
    each row's result is the same either way).
    """

    def __init__(self, dim: int) -> None:
        if dim not in (2, 3):
            raise ValueError("dim must be 2 or 3")
        self.dim = dim
        self.x = np.zeros((0, dim))
        self.P = np.zeros((0, dim, dim))
        self._fq_of: tuple = (None, None, None)  # (dt, F, Q) of the last predict

    def resize(self, n: int) -> None:
        if n > len(self.x):
            self.x = np.concatenate([self.x, np.zeros((n - len(self.x), self.dim))])
            self.P = np.concatenate([self.P, np.repeat(np.eye(self.dim)[None], n - len(self.P), 0)])

    def _fq(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self._fq_of[0] == dt:  # one stitched frame after another: the same step
            return self._fq_of[1], self._fq_of[2]
        if self.dim == 2:
            F = np.array([[1.0, dt], [0.0, 1.0]])
            Q = np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        else:
            F = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
            Q = np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                          [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                          [dt ** 3 / 6, dt ** 2 / 2, dt]])
        self._fq_of = (dt, F, Q)
        return F, Q

    def init(self, rows: np.ndarray, z: np.ndarray, var_z: np.ndarray, init_std: Sequence) -> None:
        self.x[rows] = 0.0
        self.x[rows, 0] = z
        P = np.zeros((len(z), self.dim, self.dim))
        P[:, 0, 0] = var_z
        for i, s in enumerate(init_std, start=1):
            P[:, i, i] = np.asarray(s, dtype=float) ** 2
        self.P[rows] = P

    def predict(self, rows, dt: float, q_scale) -> None:
        """``q_scale``: the process-noise scale, one number for all rows or (m, 1, 1)."""
        F, Q = self._fq(dt)
        self.x[rows] = self.x[rows] @ F.T
        self.P[rows] = F @ self.P[rows] @ F.T + q_scale * Q

    def update(self, rows, z: np.ndarray, var_z: np.ndarray) -> None:
        P = self.P[rows]
        x = self.x[rows]
        S = P[:, 0, 0] + var_z
        K = P[:, :, 0] / S[:, None]
        x = x + K * (z - x[:, 0])[:, None]
        # Joseph-free form is fine for a scalar measurement; symmetrise against round-off.
        P = P - K[:, :, None] * P[:, 0, :][:, None, :]
        self.x[rows] = x
        self.P[rows] = (P + np.transpose(P, (0, 2, 1))) / 2
