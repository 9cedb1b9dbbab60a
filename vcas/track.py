"""DeepSORT multi-object tracking: ``Detections`` of one stitched frame -> ``Tracks``.

Where this sits: detector (vcas.detect) -> **tracker** -> motion (vcas.motion) -> brake light ->
risk. One :class:`DeepSortTracker` serves all cameras of the rig; a track only ever matches
detections of its own camera (``camera_id``), so a car crossing from one tile into the next gets
a new id there.

Algorithm (Wojke et al. 2017, "Simple online and realtime tracking with a deep association
metric"; numbers are fields of :class:`TrackerConfig`):

1. **State.** Per track a Kalman filter with the constant-velocity state
   ``[cx, cy, a, h, vx, vy, va, vh]`` (box centre px, aspect w/h, height px; rates per second),
   all tracks' filters in one :class:`vcas.track_kalman.TrackFilters` (filterpy's
   ``KalmanFilter`` equations evaluated for all tracks at once; see that module).
   Noise is proportional to the box height h, DeepSORT's weights ``std_weight_position`` (1/20)
   and ``std_weight_velocity`` (1/160) per frame at ``reference_fps_hz``: Q grows linearly with
   the real time step dt (rate units per second, so a skipped frame is just a longer predict).
2. **Predict** every track to the frame's timestamp; ``time_since_update += 1``. Predict, gate
   and update each run for all tracks in one batched numpy step.
3. **Gate.** Squared Mahalanobis distance of each detection to each track's predicted
   measurement ``(H x, H P H^T + R)``; above the chi-square 0.95 quantile for 4 dof (9.4877) the
   pair is impossible. Pairs across cameras are impossible.
4. **Matching cascade** over confirmed tracks, most recently updated first (``time_since_update``
   = 1, 2, ... ``max_age_frames`` + 1): Hungarian assignment (``scipy.optimize.linear_sum_assignment``)
   on the cost
   * appearance available: cosine distance ``1 - max_k <f_k, f_det>`` to the track's gallery of
     its last ``gallery_budget`` features, accepted below ``max_cosine_distance``;
   * motion only (embedder "none", or no image this frame): ``d_mahalanobis^2 / 9.4877``,
     accepted below 1 (i.e. anything inside the gate; closest first).
5. **IoU matching** of the rest (unconfirmed tracks and confirmed tracks missed for exactly one
   frame) on ``1 - IoU``, accepted below ``max_iou_distance``.
6. **Lifecycle.** A matched track updates its filter and gallery. An unmatched detection starts a
   tentative track; ``n_init_frames`` consecutive hits confirm it; a tentative track that misses is
   deleted; a confirmed one can still be matched after ``max_age_frames`` missed frames and is
   deleted on the next miss (the original's cascade stops one level earlier, so there a track
   listed after ``max_age`` misses could no longer be matched).

Embedders (``TrackerConfig.embedder``, in vcas.track_embed, importable from here): ``"none"``
(motion only, the CPU default), ``"hist"`` (HSV colour histogram of the crop, needs the frame
image) and ``"torch:PATH"`` (a ReID CNN from a TorchScript file or a state dict of
:func:`reid_net`; torch is imported only then).

Bad input never raises: boxes with a non-positive size, a height under ``min_box_height_px``, a
score under ``min_score`` or a camera id outside the frame are dropped; with a frame given, boxes
are clipped to their camera's tile first.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from vcas.track_embed import (Embedder, HistogramEmbedder, TorchEmbedder, make_embedder,
                              reid_net)
from vcas.track_kalman import CHI2_95_4DOF, TrackFilters, iou_matrix, xyxy_to_xyah
from vcas.types import Detections, StitchedFrame, Track, Tracks

__all__ = [
    "CHI2_95_4DOF",
    "DeepSortTracker",
    "Embedder",
    "HistogramEmbedder",
    "TorchEmbedder",
    "TrackerConfig",
    "iou_matrix",
    "make_embedder",
    "reid_net",
]

_INFTY = 1e5



@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Numbers of the tracker ([tracker] in the config file)."""

    embedder: str = "none"  # "none" | "hist" | "torch:PATH"
    max_age_frames: int = 30  # a confirmed track survives this many frames without a match
    n_init_frames: int = 3  # consecutive hits that confirm a tentative track
    max_iou_distance: float = 0.7  # IoU stage accepts 1 - IoU below this
    max_cosine_distance: float = 0.2  # appearance stage accepts a cosine distance below this
    gallery_budget: int = 50  # features kept per track
    std_weight_position: float = 1.0 / 20  # DeepSORT position noise per frame, x box height
    std_weight_velocity: float = 1.0 / 160  # DeepSORT velocity noise per frame, x box height
    reference_fps_hz: float = 30.0  # the frame rate the two weights above are meant for
    history_length: int = 30  # (t, x1, y1, x2, y2) entries kept per track
    min_score: float = 0.0  # detections below this score are not tracked
    min_box_height_px: float = 4.0  # smaller boxes are dropped
    hist_bins_hue: int = 16  # "hist" embedder: hue bins
    hist_bins_saturation: int = 4  # "hist" embedder: saturation bins
    torch_input_width_px: int = 64  # "torch:" embedder: crop size fed to the network
    torch_input_height_px: int = 128

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "embedder":
                if not isinstance(v, str) or not (v in ("none", "hist") or v.startswith("torch:")):
                    raise ValueError(f"embedder must be 'none', 'hist' or 'torch:PATH', got {v!r}")
                if v.startswith("torch:") and not v[6:]:
                    raise ValueError("embedder 'torch:' needs a file: 'torch:PATH'")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
        for k in ("max_age_frames", "n_init_frames", "gallery_budget", "history_length",
                  "hist_bins_hue", "hist_bins_saturation", "torch_input_width_px",
                  "torch_input_height_px"):
            if not isinstance(getattr(self, k), int) or getattr(self, k) < 1:
                raise ValueError(f"{k} must be an integer >= 1, got {getattr(self, k)!r}")
        if not 0 < self.max_iou_distance <= 1:
            raise ValueError(f"max_iou_distance must lie in (0, 1], got {self.max_iou_distance}")
        if not 0 < self.max_cosine_distance <= 2:
            raise ValueError(f"max_cosine_distance must lie in (0, 2], got {self.max_cosine_distance}")
        for k in ("std_weight_position", "std_weight_velocity", "reference_fps_hz"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be > 0, got {getattr(self, k)}")
        if not 0 <= self.min_score <= 1:
            raise ValueError(f"min_score must lie in [0, 1], got {self.min_score}")
        if self.min_box_height_px < 1:
            raise ValueError(f"min_box_height_px must be >= 1, got {self.min_box_height_px}")

# -- tracks --------------------------------------------------------------------------------------
_TENTATIVE, _CONFIRMED, _DELETED = 1, 2, 3


class _KalmanTrack:
    """One DeepSORT track's bookkeeping; its Kalman filter is its row of the tracker's
    :class:`~vcas.track_kalman.TrackFilters` (the same index as in the tracker's track list)."""

    __slots__ = ("track_id", "camera_id", "class_name", "score", "hits", "age",
                 "time_since_update", "state", "features", "history", "_cfg", "_hist_tuple")

    def __init__(self, track_id: int, camera_id: int, class_name: str, score: float, t: float,
                 xyxy: tuple, feature, cfg: TrackerConfig) -> None:
        self.track_id = track_id
        self.camera_id = camera_id
        self.class_name = class_name
        self.score = score
        self._cfg = cfg
        self.hits = 1
        self.age = 1
        self.time_since_update = 0
        self.state = _TENTATIVE if cfg.n_init_frames > 1 else _CONFIRMED
        self.features: deque = deque(maxlen=cfg.gallery_budget)
        if feature is not None:
            self.features.append(feature)
        self.history: deque = deque(maxlen=cfg.history_length)
        self.history.append((t, *xyxy))
        self._hist_tuple: tuple | None = None

    def update(self, t: float, xyxy: tuple, class_name: str, score: float, feature) -> None:
        """The bookkeeping of a matched detection (the filter is updated by the tracker)."""
        if feature is not None:
            self.features.append(feature)
        self.history.append((t, *xyxy))
        self._hist_tuple = None
        self.class_name = class_name
        self.score = score
        self.hits += 1
        self.time_since_update = 0
        if self.state == _TENTATIVE and self.hits >= self._cfg.n_init_frames:
            self.state = _CONFIRMED

    def mark_missed(self) -> None:
        if self.state == _TENTATIVE or self.time_since_update > self._cfg.max_age_frames:
            self.state = _DELETED

    def to_track(self, xyxy: tuple, velocity: tuple) -> Track:
        if self._hist_tuple is None:  # rebuilt only when the history changed
            self._hist_tuple = tuple(self.history)
        return Track(
            track_id=self.track_id, xyxy=xyxy, camera_id=self.camera_id,
            class_name=self.class_name, score=self.score, age_frames=self.age, hits=self.hits,
            time_since_update=self.time_since_update, confirmed=self.state == _CONFIRMED,
            velocity_px_s=velocity, history=self._hist_tuple)


# -- the tracker ---------------------------------------------------------------------------------
class DeepSortTracker:
    """``update(dets, frame=None) -> Tracks`` once per stitched frame, timestamps increasing.

    ``frame`` (a StitchedFrame, or a plain BGR image) is needed by image embedders and lets boxes
    be clipped to their camera's tile. ``embedder`` overrides ``config.embedder`` with a ready
    :class:`Embedder` (tests, or sharing one network between trackers).
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(), embedder: Embedder | None | str = "config"):
        self.config = config
        self.embedder = make_embedder(config.embedder, config) if embedder == "config" else embedder
        self._tracks: list[_KalmanTrack] = []
        self._kf = TrackFilters(config.std_weight_position, config.std_weight_velocity,
                                config.reference_fps_hz)
        self._next_id = 1
        self._t_last: float | None = None
        self.dropped_detections = 0  # garbage rows dropped so far (for logs and tests)

    @property
    def gate(self) -> float:
        return CHI2_95_4DOF

    def reset(self) -> None:
        self._tracks.clear()
        self._kf.clear()
        self._t_last = None

    # -- input hygiene ---------------------------------------------------------------------
    def _clean(self, dets: Detections, frame) -> Detections:
        if len(dets) == 0:
            return dets
        xyxy = dets.xyxy.copy()
        cam = dets.camera_id.copy()
        keep = np.isfinite(xyxy).all(axis=1) & (dets.score >= self.config.min_score)
        if isinstance(frame, StitchedFrame):
            tiles = {t.camera_id: t for t in frame.tiles}
            for c in np.unique(cam).tolist():
                sel = cam == c
                t = tiles.get(c)
                if t is None:
                    if c == -1:  # unknown camera: take the tile under the box centre
                        for j in np.flatnonzero(sel):
                            tt = frame.tile_of_x((xyxy[j, 0] + xyxy[j, 2]) / 2)
                            if tt is None:
                                keep[j] = False
                            else:
                                cam[j] = tt.camera_id
                                xyxy[j, [0, 2]] = np.clip(xyxy[j, [0, 2]], tt.x_offset_px,
                                                          tt.x_offset_px + tt.width_px)
                                xyxy[j, [1, 3]] = np.clip(xyxy[j, [1, 3]], tt.y_offset_px,
                                                          tt.y_offset_px + tt.height_px)
                    else:
                        keep &= ~sel
                    continue
                xyxy[sel, 0::2] = np.clip(xyxy[sel, 0::2], t.x_offset_px, t.x_offset_px + t.width_px)
                xyxy[sel, 1::2] = np.clip(xyxy[sel, 1::2], t.y_offset_px, t.y_offset_px + t.height_px)
        elif isinstance(frame, np.ndarray) and frame.ndim >= 2:  # a plain image: clip to it
            h, w = frame.shape[:2]
            xyxy[:, 0::2] = np.clip(xyxy[:, 0::2], 0, w)
            xyxy[:, 1::2] = np.clip(xyxy[:, 1::2], 0, h)
        keep &= (xyxy[:, 2] - xyxy[:, 0] > 0.5) & (xyxy[:, 3] - xyxy[:, 1] >= self.config.min_box_height_px)
        dropped = int((~keep).sum())
        if not dropped and frame is None:  # nothing clipped, nothing dropped: the same rows
            return dets
        self.dropped_detections += dropped
        return Detections(xyxy[keep], dets.score[keep], dets.class_id[keep], dets.class_name[keep],
                          cam[keep], dets.timestamp_s, dets.frame_index)

    # -- one frame -------------------------------------------------------------------------
    def update(self, dets: Detections, frame: StitchedFrame | np.ndarray | None = None,
               timestamp_s: float | None = None, assume_clean: bool = False) -> Tracks:
        """One frame: predict every track to ``timestamp_s`` (default: the detections'), match,
        update, start and delete tracks. Returns every live track, tentative ones included
        (``Track.confirmed`` tells), coasting ones with their predicted box.

        ``assume_clean``: the caller has already clipped the boxes to their tiles and dropped bad
        camera ids (PerceptionBackend does), so only the score and size limits are applied."""
        t = dets.timestamp_s if timestamp_s is None else float(timestamp_s)
        if not math.isfinite(t):
            raise ValueError("timestamp_s must be finite")
        fr = self.config.reference_fps_hz
        if self._t_last is None or not (t > self._t_last):
            # no usable time step (first frame, or a timestamp that did not advance): one
            # nominal frame, so a replay with constant timestamps still tracks
            dt = 1.0 / fr
        else:
            dt = t - self._t_last
        self._t_last = t if self._t_last is None else max(t, self._t_last)

        dets = self._clean(dets, None if assume_clean else frame)
        self._predict_all(dt, count=True)

        image = frame.image if isinstance(frame, StitchedFrame) else frame
        feats = None
        if self.embedder is not None and len(dets) and image is not None:
            feats = self.embedder.embed(image, dets.xyxy)

        z = xyxy_to_xyah(dets.xyxy)  # (0, 4) without detections
        matches, unmatched_tracks, unmatched_dets = self._match(dets, z, feats)
        tracks = self._tracks
        boxes = dets.xyxy.tolist()
        names = dets.class_name.tolist()
        scores = dets.score.tolist()
        if matches:
            self._kf.update(np.array([ti for ti, _ in matches]), z[[di for _, di in matches]])
        for ti, di in matches:
            tracks[ti].update(t, tuple(boxes[di]), str(names[di]), float(scores[di]),
                              None if feats is None else feats[di])
        for ti in unmatched_tracks:
            tracks[ti].mark_missed()
        if unmatched_dets:
            cams = dets.camera_id.tolist()
            for di in unmatched_dets:
                tracks.append(_KalmanTrack(
                    self._next_id, int(cams[di]), str(names[di]), float(scores[di]), t,
                    tuple(boxes[di]), None if feats is None else feats[di], self.config))
                self._next_id += 1
            self._kf.append(z[unmatched_dets])
        keep = [trk.state != _DELETED for trk in tracks]
        if not all(keep):
            self._kf.keep(np.array(keep, bool))
            self._tracks = [trk for trk, k in zip(tracks, keep) if k]
        return Tracks(self._output(), t, dets.frame_index)

    def predict(self, timestamp_s: float, frame_index: int = 0) -> Tracks:
        """A frame without detections by design (the detector runs on alternate frames): every
        track's filter is carried to ``timestamp_s``, but nothing counts as a miss (age, hits and
        ``time_since_update`` stay), so the next :meth:`update` predicts on from here."""
        t = float(timestamp_s)
        if not math.isfinite(t):
            raise ValueError("timestamp_s must be finite")
        if self._t_last is not None and t > self._t_last:
            self._predict_all(t - self._t_last, count=False)
            self._t_last = t
        return Tracks(self._output(), t, frame_index)

    def _predict_all(self, dt: float, count: bool) -> None:
        """Kalman predict of every track to the new time (one batched step, vcas.track_kalman);
        ``count``: a frame with detections, so every track ages and misses one more frame until
        it is matched."""
        self._kf.predict(dt)
        if count:
            for trk in self._tracks:
                trk.age += 1
                trk.time_since_update += 1

    def _output(self) -> tuple[Track, ...]:
        """Every live track as a :class:`~vcas.types.Track`: box and velocity from its filter."""
        if not self._tracks:
            return ()
        boxes = self._kf.boxes().tolist()
        vel = self._kf.x[:, 4:6, 0].tolist()
        return tuple(trk.to_track(tuple(b), tuple(v))
                     for trk, b, v in zip(self._tracks, boxes, vel))

    # -- association -----------------------------------------------------------------------
    def _gating(self, track_idx: list[int], dets: Detections, z: np.ndarray) -> np.ndarray:
        """(T, D) squared Mahalanobis distances, infinite across cameras."""
        if not track_idx or not len(dets):
            return np.zeros((len(track_idx), len(dets)))
        d2 = self._kf.gate(track_idx, z)
        cams = np.array([self._tracks[ti].camera_id for ti in track_idx])
        d2[cams[:, None] != dets.camera_id[None, :]] = np.inf
        return d2

    def _appearance(self, track_idx: list[int], feats: np.ndarray) -> np.ndarray:
        cost = np.ones((len(track_idx), len(feats)))
        for k, ti in enumerate(track_idx):
            gal = self._tracks[ti].features
            if gal:
                sims = np.asarray(gal) @ feats.T
                cost[k] = 1.0 - sims.max(axis=0)
        return cost

    @staticmethod
    def _assign(cost: np.ndarray, max_cost: float, track_idx: list[int], det_idx: list[int]):
        if not track_idx or not det_idx:
            return [], list(track_idx), list(det_idx)
        c = np.where(np.isfinite(cost) & (cost <= max_cost), cost, max_cost + 1e-5)
        c = np.minimum(c, _INFTY)
        rows, cols = linear_sum_assignment(c)  # rows ascending
        ok = c[rows, cols] <= max_cost
        rows, cols = rows[ok], cols[ok]
        t_idx, d_idx = np.asarray(track_idx), np.asarray(det_idx)
        matches = list(zip(t_idx[rows].tolist(), d_idx[cols].tolist()))
        free_t = np.ones(len(track_idx), bool)
        free_t[rows] = False
        free_d = np.ones(len(det_idx), bool)
        free_d[cols] = False
        return matches, t_idx[free_t].tolist(), d_idx[free_d].tolist()

    def _match(self, dets: Detections, z: np.ndarray, feats: np.ndarray | None):
        cfg = self.config
        n_det = len(dets)
        confirmed = [i for i, t in enumerate(self._tracks) if t.state == _CONFIRMED]
        unconfirmed = [i for i, t in enumerate(self._tracks) if t.state != _CONFIRMED]
        unmatched_dets = list(range(n_det))
        matches: list[tuple[int, int]] = []
        d2_all = self._gating(confirmed, dets, z)
        row_of = {ti: k for k, ti in enumerate(confirmed)}
        appearance = feats is not None and feats.ndim == 2 and len(feats) == n_det
        app_all = self._appearance(confirmed, feats) if appearance and confirmed else None

        # matching cascade: most recently seen first
        levels = sorted({self._tracks[i].time_since_update for i in confirmed})
        for level in levels:
            if not unmatched_dets:
                break
            tracks_l = [i for i in confirmed if self._tracks[i].time_since_update == level]
            rows = [row_of[i] for i in tracks_l]
            d2 = d2_all[np.ix_(rows, unmatched_dets)]
            if app_all is not None:
                cost = app_all[np.ix_(rows, unmatched_dets)].copy()
                max_cost = cfg.max_cosine_distance
            else:
                cost = d2 / CHI2_95_4DOF
                max_cost = 1.0
            cost[d2 > CHI2_95_4DOF] = np.inf
            m, _, unmatched_dets = self._assign(cost, max_cost, tracks_l, unmatched_dets)
            matches += m
        matched_tracks = {ti for ti, _ in matches}
        unmatched_a = [i for i in confirmed if i not in matched_tracks]

        # IoU stage: unconfirmed tracks and those missed exactly one frame
        iou_candidates = unconfirmed + [i for i in unmatched_a if self._tracks[i].time_since_update == 1]
        unmatched_a = [i for i in unmatched_a if self._tracks[i].time_since_update != 1]
        if iou_candidates and unmatched_dets:
            tb = self._kf.boxes(iou_candidates)
            cost = 1.0 - iou_matrix(tb, dets.xyxy[unmatched_dets])
            cams = np.array([self._tracks[i].camera_id for i in iou_candidates])
            cost[cams[:, None] != dets.camera_id[unmatched_dets][None, :]] = np.inf
            m, unmatched_b, unmatched_dets = self._assign(cost, cfg.max_iou_distance,
                                                          iou_candidates, unmatched_dets)
            matches += m
        else:
            unmatched_b = iou_candidates
        return matches, unmatched_a + unmatched_b, unmatched_dets
