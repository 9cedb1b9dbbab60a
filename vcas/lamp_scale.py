"""Closing rate from the tail-lamp pair: time to collision by night, when the box is unreliable.

Where this sits: brake lights (:mod:`vcas.brakelight`, which finds the pair in a track's rear
crop) -> **lamp scale** -> the back end fuses its rate into the track's ``rate_per_s`` -> risk.

By night a car's body is dark and its box is a guess from the lamps and what the low beams
light, while the lit tail lamps are the brightest, sharpest thing in the image. Their
separation s (px) on the rear plane at range r is s = f S / r (f the focal length, S the
lamps' spacing in m), so the inverse separation u = 1 / s = r / (f S) is the range up to a
constant factor, whatever S is:

    rho = v_c / r = -u' / u = 1 / TTC,   a = -r'' = -(u'' / u) r

(v_c the closing speed, a the closing acceleration, both + closing). The rate needs neither
the car's width nor the ground plane; the acceleration needs the range only as a scale.

1. Separation: each lamp's centre is the centroid, weighted by its red excess
   max(R - max(G, B) - 20, 0), over its blob's box at full resolution (the pair search runs on
   a shrunk crop; its boxes are scaled back and widened by half their size into the whole
   frame, so a lamp that the crop cuts is measured whole; white glare and a grey body weigh
   nothing), s = the centres' distance in x (frame pixels).
2. Rate: a least-squares line u = u0 + u1 tau through the analyses of the last
   ``lamp_rate_window_s`` (tau = t_k - now; at least ``lamp_rate_min_points``, the pair found
   in each, u_k = s_last / s_k): rho = -u1 / u0, sigma_rho = sigma(u1) / u0, where sigma(u1) is
   the fit's standard error from its residual standard deviation (n - 2 degrees of freedom), at
   least ``lamp_rate_noise_rel`` (a floor: a handful of near-identical points must not claim a
   perfect rate). Exact at a constant closing speed (u is then linear in time).
2b. Acceleration: a parabola u = u0 + u1 tau + u2 tau^2 through the last
   ``lamp_accel_window_s`` (at least ``lamp_accel_min_points``): a = -2 u2 / u0 * r,
   sigma_a = 2 sigma(u2) / u0 * r with r the track's range (motion). Exact at a constant
   closing acceleration; its sigma grows with the range.
3. Fusion (the back end, by night only): the motion stage's rate rho_m +- sigma_m and the lamps'
   rho_l +- sigma_l, inverse-variance weighted:

       rho = (rho_m / sigma_m^2 + rho_l / sigma_l^2) / (1 / sigma_m^2 + 1 / sigma_l^2),
       sigma = (1 / sigma_m^2 + 1 / sigma_l^2)^(-1/2),   TTC = 1 / rho (rho > 0)

   and the same for the closing acceleration where sigma_a <= ``lamp_accel_max_std_mps2``
   (far away the lamps say little about an acceleration, and a false one is a false warning).
   By day the lamps are not used: the box is the better cue there, and day results stay as
   they were.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["LampScale", "fuse_rates", "pair_separation_px"]


def pair_separation_px(image_bgr: np.ndarray, origin_xy: tuple[int, int], pair, shrink: int,
                       min_excess_u8: int = 20, pad_frac: float = 0.5) -> float | None:
    """Step 1: the x distance (pixels) of the two lamps' weighted centres, or None when a lamp
    has no weight. ``pair``: the two blob boxes (x1, y1, x2, y2) in the shrunk pixels of the
    crop whose top-left corner is ``origin_xy`` in ``image_bgr``. Each box is widened by
    ``pad_frac`` of its size (at least one shrunk pixel) into the whole image: a lamp at the
    edge of a crop that cuts it is measured whole, so the separation does not shrink with
    the box's jitter."""
    h, w = image_bgr.shape[:2]
    ox, oy = origin_xy
    centres = []
    for x1, y1, x2, y2 in pair:
        px = max(1.0, pad_frac * (x2 - x1)) * shrink
        py = max(1.0, pad_frac * (y2 - y1)) * shrink
        xa, xb = max(0, int(ox + x1 * shrink - px)), min(w, int(math.ceil(ox + x2 * shrink + px)))
        ya, yb = max(0, int(oy + y1 * shrink - py)), min(h, int(math.ceil(oy + y2 * shrink + py)))
        if xb <= xa or yb <= ya:
            return None
        roi = image_bgr[ya:yb, xa:xb].astype(np.float64)
        # red excess R - max(G, B): a lamp's red, whatever its brightness; white glare and a
        # grey body weigh nothing (an over-exposed white core neither: its red rim, symmetric
        # about the same centre, does)
        v = roi[..., 2] - np.maximum(roi[..., 0], roi[..., 1]) - float(min_excess_u8)
        np.maximum(v, 0.0, out=v)
        total = v.sum()
        if not total > 0:
            return None
        col = v.sum(axis=0)
        centres.append(xa + float(col @ np.arange(xb - xa)) / total)
    return abs(centres[1] - centres[0])


def fuse_rates(rho_m: float | None, sigma_m: float | None, rho_l: float, sigma_l: float
               ) -> tuple[float, float]:
    """Step 3: (rho, sigma) of the two rates; the lamps' alone where motion has none."""
    if rho_m is None or sigma_m is None or not sigma_m > 0:
        return rho_l, sigma_l
    wm, wl = 1.0 / (sigma_m * sigma_m), 1.0 / (sigma_l * sigma_l)
    return (rho_m * wm + rho_l * wl) / (wm + wl), 1.0 / math.sqrt(wm + wl)


def _fit(tau: np.ndarray, u: np.ndarray, degree: int, noise_rel: float
         ) -> tuple[np.ndarray, np.ndarray] | None:
    """Least squares u = sum c_i tau^i: (coefficients, their standard errors), the residual
    standard deviation floored at ``noise_rel`` (u is about 1)."""
    n = len(tau)
    X = np.vander(tau, degree + 1, increasing=True)
    xtx = X.T @ X
    if abs(np.linalg.det(xtx)) < 1e-18:
        return None
    inv = np.linalg.inv(xtx)
    c = inv @ (X.T @ u)
    resid = u - X @ c
    e = max(math.sqrt(float(resid @ resid) / (n - degree - 1)), noise_rel)
    return c, e * np.sqrt(np.diag(inv))


class LampScale:
    """Steps 2 and 2b per track: the separations seen, and the rate and acceleration they give."""

    def __init__(self, window_s: float = 0.3, min_points: int = 5, noise_rel: float = 0.004,
                 accel_window_s: float = 0.5, accel_min_points: int = 9,
                 max_points: int = 64) -> None:
        if not (math.isfinite(window_s) and window_s > 0 and math.isfinite(accel_window_s)
                and accel_window_s > 0):
            raise ValueError("window_s and accel_window_s must be > 0")
        if min_points < 3 or accel_min_points < 4:
            raise ValueError("min_points must be >= 3 and accel_min_points >= 4 (a fit and its "
                             "residual)")
        if not (math.isfinite(noise_rel) and noise_rel > 0):
            raise ValueError("noise_rel must be > 0")
        self.window_s, self.min_points, self.noise_rel = window_s, min_points, noise_rel
        self.accel_window_s, self.accel_min_points = accel_window_s, accel_min_points
        self._max = max(max_points, min_points, accel_min_points)
        self._seen: dict[int, deque] = {}

    def reset(self) -> None:
        self._seen.clear()

    def forget_except(self, keep_ids) -> None:
        keep = set(int(k) for k in keep_ids)
        for k in [k for k in self._seen if k not in keep]:
            del self._seen[k]

    def observe(self, track_id: int, t_s: float, separation_px: float | None) -> None:
        """One analysis of the track at ``t_s``; a frame without a pair breaks the series (the
        lamps seen next may be another pair, e.g. after an occlusion)."""
        q = self._seen.setdefault(int(track_id), deque(maxlen=self._max))
        if separation_px is None or not separation_px > 0 or not math.isfinite(separation_px):
            q.clear()
            return
        q.append((float(t_s), float(separation_px)))

    def _fitted(self, track_id: int, t_s: float, window_s: float, min_points: int,
                degree: int):
        """The fit of degree ``degree`` through the inverse separations of the last
        ``window_s`` (u_k = s_last / s_k, tau = t_k - t_s), or None."""
        q = self._seen.get(int(track_id))
        if not q:
            return None
        pts = [(t, sep) for t, sep in q if t_s - t <= window_s + 1e-9]
        if len(pts) < min_points:
            return None
        tau = np.array([t for t, _ in pts]) - t_s
        s_last = pts[-1][1]
        fit = _fit(tau, np.array([s_last / sep for _, sep in pts]), degree, self.noise_rel)
        return fit if fit is not None and fit[0][0] > 0 else None

    def rate(self, track_id: int, t_s: float) -> tuple[float, float] | None:
        """(rho 1/s, sigma 1/s) now, from the analyses of the last window_s, or None."""
        fit = self._fitted(track_id, t_s, self.window_s, self.min_points, 1)
        if fit is None:
            return None
        (u0, u1), (_, s1) = fit
        return float(-u1 / u0), float(s1 / u0)

    def accel(self, track_id: int, t_s: float, range_m: float | None
              ) -> tuple[float, float] | None:
        """(closing acceleration m/s^2, sigma) now at ``range_m``, from a parabola through the
        inverse separations of the last accel_window_s, or None."""
        if range_m is None or not (math.isfinite(range_m) and range_m > 0):
            return None
        fit = self._fitted(track_id, t_s, self.accel_window_s, self.accel_min_points, 2)
        if fit is None:
            return None
        (u0, _, u2), (_, _, s2) = fit
        return float(-2.0 * u2 / u0 * range_m), float(2.0 * s2 / u0 * range_m)
