"""The perception back end: ``Detections`` of one stitched frame -> tracks, per-track motion,
brake lights and one collision confidence.

Where this sits: ingest -> detect -> **backend** (track -> motion -> brake light -> risk) ->
actuation (policy, supervisor). ``vcas run`` and the HIL bench call :meth:`PerceptionBackend.update`
once per frame; everything inside runs on the timestamps it is given (no clock of its own), so a
simulated camera at 30 fps and a replayed file behave the same.

Per frame:

1. Input check. A timestamp that is not finite or does not increase, or a frame whose tiles do not
   match the calibration (camera count; tile size, unless the calibration can be rescaled to it
   with the same aspect ratio) -> ``RiskAssessment.invalid`` with the reason; no state changes.
2. Garbage rows are dropped: camera ids outside the rig (-1 = take the tile under the box
   centre), boxes clipped to their camera's tile, boxes left with no area. Their count goes into
   ``risk.details["dropped_detections"]`` and the run totals :attr:`PerceptionBackend.stats`.
   Boxes that lie outside the image (the centre in no tile, or nothing left after clipping to
   their tile: detections made for another camera layout or tile size) are logged once, with
   the count and that likely cause, at the first frame that drops any. Boxes of the
   brake-light classes are set aside.
3. Tracking (vcas.track.DeepSortTracker), all cameras in one tracker, a track per camera. Every
   track has a role: the ``Detections.role`` its detector gave (vcas.detect's class map) or,
   where none was stated, the role of its class name under ``classes`` (a DetectorConfig:
   ``[detector]``'s class map; default the built-in one). Only the roles in ``[risk]
   target_roles`` (vehicle, pedestrian) can become a collision target (step 7, vcas.risk);
   "other" labels are tracked, not scored.
4. Motion (vcas.motion.MotionEstimator) on every track in its camera's tile pixels; a matched
   track measures the detection box it matched (not the tracker's Kalman box, so the motion filters
   see independent noise), a coasting track only predicts.
5. Corridor overlap (vcas.risk.EgoCorridor) of every track's bottom edge.
6. Brake lights (vcas.brakelight.BrakeLightAnalyzer) of confirmed vehicle tracks: those in the
   corridor first (nearest first), the rest of the per-frame crop budget in turn over the others.
   By night (the stage's scene check; ``[brakelight] lamp_rate``) the tail-lamp pair's
   separation in each crop analysed feeds vcas.lamp_scale, and where it gives a closing rate
   that rate is fused into the track's ``rate_per_s`` / ``ttc_s`` (inverse-variance), and its
   closing acceleration into ``closing_accel_mps2`` where its sigma is at most
   ``[brakelight] lamp_accel_max_std_mps2``: the box of a dark car is a guess, its lit lamps
   are sharp. By day nothing changes (unless ``lamp_rate = "always"``).
7. Risk (the configured scorer) from the confirmed tracks' :class:`~vcas.risk.TrackInfo`.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vcas.brakelight import BrakeLightAnalyzer, BrakeLightConfig
from vcas.detect import DetectorConfig, role_of_label
from vcas.errors import ConfigError, UserError
from vcas.geometry import RigCalibration
from vcas.lamp_scale import LampScale, fuse_rates
from vcas.motion import MotionConfig, MotionEstimator, check_frame_rate
from vcas.risk import EgoCorridor, RiskConfig, RiskScorer, TrackInfo, make_scorer
from vcas.track import DeepSortTracker, Embedder, TrackerConfig
from vcas.types import Detections, RiskAssessment, StitchedFrame, Tracks

__all__ = ["PerceptionBackend", "PerceptionResult", "TrackInfo"]

log = logging.getLogger("vcas.backend")


@dataclass(frozen=True, slots=True)
class PerceptionResult:
    """What the back end says about one frame."""

    tracks: Tracks
    info: dict[int, TrackInfo]  # confirmed tracks only
    risk: RiskAssessment
    dropped_detections: int = 0  # garbage rows dropped in step 2
    lamp_detections: Detections | None = field(default=None, compare=False)  # brake_on/off boxes


#: MotionEstimates arrays copied into TrackInfo fields of the same name
_INFO_FIELDS = ("speed_kmh", "rel_accel", "ttc_s", "range_m", "closing_speed_mps", "lateral_m",
                "closing_accel_mps2", "closing_accel_std_mps2", "ttc_scale_s", "ttc_range_s",
                "range_std_m", "rate_per_s", "rate_std_per_s", "noise_scale")


_INF = math.inf


def _nan_to_none(arr: np.ndarray) -> list:
    return [v if -_INF < v < _INF else None for v in arr.tolist()]  # NaN compares False


class PerceptionBackend:
    """Tracking + motion + brake light + risk (see the module docstring).

    ``rig``: the calibration of the cameras, in the stitched frame's tile order; ``fps_hz``: the
    nominal frame rate (the paper's time_const in Eq. 2; filters use the real timestamps); a value
    <= 0 raises :class:`vcas.motion.InvalidFrameRate` (a UserError and a ValueError).
    ``scorer``: "ttc" | "paper" | a ready RiskScorer | None (= ``risk.scorer``).
    ``classes``: the class map for detections whose role is not stated (``[detector]``).
    """

    def __init__(self, rig: RigCalibration, fps_hz: float, scorer: str | RiskScorer | None = "ttc",
                 tracker: TrackerConfig = TrackerConfig(), motion: MotionConfig = MotionConfig(),
                 brakelight: BrakeLightConfig = BrakeLightConfig(), risk: RiskConfig = RiskConfig(),
                 embedder: Embedder | None | str = "config",
                 classes: DetectorConfig | None = None) -> None:
        if not isinstance(rig, RigCalibration):
            raise UserError("perception needs the camera calibration ([calibration]); got "
                            f"{type(rig).__name__}")
        self.fps_hz = check_frame_rate(fps_hz, "fps_hz")
        self.rig = rig
        self.configs = {"tracker": tracker, "motion": motion, "brakelight": brakelight, "risk": risk}
        self.tracker = DeepSortTracker(tracker, embedder=embedder)
        self.motion = MotionEstimator(rig, self.fps_hz, motion)
        self.brakelights = BrakeLightAnalyzer(brakelight)
        self.lamp_scale = LampScale(brakelight.lamp_rate_window_s, brakelight.lamp_rate_min_points,
                                    brakelight.lamp_rate_noise_rel, brakelight.lamp_accel_window_s,
                                    brakelight.lamp_accel_min_points)
        self.scorer = scorer if isinstance(scorer, RiskScorer) else make_scorer(scorer, risk)
        self._corridors: dict[tuple, EgoCorridor] = {}
        self._rigs: dict[tuple, RigCalibration] = {}
        self._t_last: float | None = None
        self._lamp_classes = {brakelight.brake_on_class, brakelight.brake_off_class}
        self.classes = classes if classes is not None else DetectorConfig()
        self._roles: dict[str, str] = {}  # class name -> role, as the detector stated it
        self._fallback_roles: dict[str, str] = {}  # class name -> role from self.classes
        #: where the ego's speed comes from: a callable -> m/s or None (unknown, stale), e.g. the
        #: gateway's ``Supervisor.ego_speed_mps`` (VEHICLE_DYNAMICS on the bus); asked once a
        #: frame, for the risk stage (vcas.risk, step 6c). None: risk decides without it
        self.ego_speed_source: Callable[[], float | None] | None = None
        #: milliseconds per stage of the last frame (track, motion, brakelight, risk), for benches
        self.last_timings_ms: dict[str, float] = {}
        #: run totals for a summary: frames, detections in, dropped in step 2 and of those the
        #: ones outside the image
        self.stats: dict[str, int] = {"frames": 0, "detections": 0, "dropped_detections": 0,
                                      "outside_detections": 0}

    # -- construction from the config file ------------------------------------------------
    @classmethod
    def from_config(cls, app_config, fps_hz: float, scorer: str | None = None) -> "PerceptionBackend":
        """From a :class:`vcas.config.AppConfig`: [calibration], [tracker], [motion],
        [brakelight], [risk], checked against [cameras] (tile size, number of sources).
        Inconsistencies are a ConfigError (one line)."""
        rig = app_config.calibration
        cams = getattr(app_config, "cameras", None)
        if cams is not None:
            sources = tuple(getattr(cams, "sources", ()) or ())
            if sources and len(sources) != len(rig.cameras):
                raise ConfigError(f"{app_config.source}: [cameras] has {len(sources)} sources but "
                                  f"[calibration] has {len(rig.cameras)} cameras")
            tw, th = getattr(cams, "tile_width_px", None), getattr(cams, "tile_height_px", None)
            if tw and th:
                try:
                    rig = _rig_for(rig, [(tw, th)] * len(rig.cameras))
                except ValueError as exc:
                    raise ConfigError(f"{app_config.source}: [calibration] does not fit the "
                                      f"{tw}x{th} tiles of [cameras]: {exc}") from None
        risk = app_config.risk
        return cls(rig, fps_hz, risk.scorer if scorer is None else scorer,
                   tracker=app_config.tracker, motion=app_config.motion,
                   brakelight=app_config.brakelight, risk=risk,
                   classes=getattr(app_config, "detector", None))

    def reset(self) -> None:
        self.tracker.reset()
        self.motion.reset()
        self.brakelights.reset()
        self.lamp_scale.reset()
        self.scorer.reset()
        self._t_last = None
        self._roles.clear()

    def summary_line(self) -> str:
        """One line of run totals for ``vcas run``'s summary: "" when nothing was dropped."""
        st = self.stats
        if not st["dropped_detections"]:
            return ""
        out = (f"perception: {st['dropped_detections']} of {st['detections']} detections "
               "dropped")
        if st["outside_detections"]:
            out += (f" ({st['outside_detections']} outside the camera tiles: detections for "
                    "another camera layout or tile size?)")
        return out

    # -- helpers ---------------------------------------------------------------------------
    def _layout(self, frame: StitchedFrame | None):
        """-> (rig in tile pixels, [(x_off, y_off, w, h)] per camera, tile_ok) or a reason."""
        n = len(self.rig.cameras)
        if frame is None:
            x = 0
            tiles = []
            for c in self.rig.cameras:
                tiles.append((x, 0, c.width_px, c.height_px))
                x += c.width_px
            return self.rig, tiles, {i: True for i in range(n)}
        if len(frame.tiles) != n:
            return (f"calibration has {n} cameras but the frame has {len(frame.tiles)} tiles")
        by_id = {t.camera_id: t for t in frame.tiles}
        if set(by_id) != set(range(n)):
            return (f"frame tile camera ids {sorted(by_id)} do not match the calibration's 0..{n - 1}")
        tiles = [(by_id[i].x_offset_px, by_id[i].y_offset_px, by_id[i].width_px, by_id[i].height_px)
                 for i in range(n)]
        try:
            rig = _rig_for(self.rig, [(w, h) for _, _, w, h in tiles], self._rigs)
        except ValueError as exc:
            return f"calibration does not fit the frame tiles: {exc}"
        return rig, tiles, {i: by_id[i].ok for i in range(n)}

    def _corridor(self, rig: RigCalibration) -> EgoCorridor:
        key = tuple((c.width_px, c.height_px) for c in rig.cameras)
        got = self._corridors.get(key)
        if got is None:
            got = self._corridors[key] = EgoCorridor(rig, self.scorer.config)
        return got

    def _clean(self, dets: Detections, tiles) -> tuple[Detections, int, int]:
        """-> (clean detections, dropped, of those outside the image)."""
        n = len(dets)
        if n == 0:
            return dets, 0, 0
        xyxy = dets.xyxy.copy()
        cam = dets.camera_id.copy()
        offs = np.array(tiles, dtype=float)  # (C, 4): x_off, y_off, w, h
        unknown = cam == -1
        outside = np.zeros(n, bool)
        if unknown.any():
            cx = (xyxy[unknown, 0] + xyxy[unknown, 2]) / 2
            inside = (cx[:, None] >= offs[None, :, 0]) & (cx[:, None] < offs[None, :, 0] + offs[None, :, 2])
            cam[unknown] = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
            outside[unknown] = ~inside.any(axis=1)
        ok = (cam >= 0) & (cam < len(tiles))
        had_area = (xyxy[:, 2] - xyxy[:, 0] >= 1.0) & (xyxy[:, 3] - xyxy[:, 1] >= 1.0)
        c = np.where(ok, cam, 0)
        x0, y0 = offs[c, 0], offs[c, 1]
        xyxy[:, 0] = np.clip(xyxy[:, 0], x0, x0 + offs[c, 2])
        xyxy[:, 2] = np.clip(xyxy[:, 2], x0, x0 + offs[c, 2])
        xyxy[:, 1] = np.clip(xyxy[:, 1], y0, y0 + offs[c, 3])
        xyxy[:, 3] = np.clip(xyxy[:, 3], y0, y0 + offs[c, 3])
        area = (xyxy[:, 2] - xyxy[:, 0] >= 1.0) & (xyxy[:, 3] - xyxy[:, 1] >= 1.0)
        outside |= ok & had_area & ~area  # a real box with nothing of it inside its tile
        ok &= area
        out = Detections(xyxy[ok], dets.score[ok], dets.class_id[ok], dets.class_name[ok], cam[ok],
                         dets.timestamp_s, dets.frame_index, dets.role[ok])
        return out, int(n - ok.sum()), int(outside.sum())

    def _role(self, name: str) -> str:
        """A class name's role: as its detector stated it, else from the class map."""
        got = self._roles.get(name)
        if got is None:
            got = self._fallback_roles.get(name)
            if got is None:
                got = self._fallback_roles[name] = role_of_label(name, self.classes)
        return got

    def _note_roles(self, dets: Detections) -> None:
        if len(dets):
            for name, role in zip(dets.class_name.tolist(), dets.role.tolist()):
                if role:
                    self._roles[str(name)] = role

    def _warn_outside(self, outside: int, n: int, k: int, tiles) -> None:
        first = self.stats["outside_detections"] == 0
        self.stats["outside_detections"] += outside
        if first:
            w, h = int(tiles[0][2]), int(tiles[0][3])
            log.warning("perception: %d of %d detection(s) of frame %d lie outside the %d "
                        "camera tile(s) of %dx%d px and are dropped; detections for another "
                        "camera layout or tile size? (later ones are counted, not repeated)",
                        outside, n, k, len(tiles), w, h)

    def _invalid(self, t: float, k: int, why: str) -> PerceptionResult:
        ts = t if math.isfinite(t) else (self._t_last if self._t_last is not None else 0.0)
        return PerceptionResult(Tracks((), ts, k), {},
                                RiskAssessment.invalid(ts, k, self.scorer.name, why))

    def _ego_speed(self) -> float | None:
        """The source's ego speed; a source that fails counts as unknown (risk without it)."""
        src = self.ego_speed_source
        if src is None:
            return None
        try:
            return src()
        except Exception:  # noqa: BLE001 - never lose a frame to the speed source
            return None

    # -- one frame -------------------------------------------------------------------------
    def update(self, dets: Detections, timestamp_s: float, frame: StitchedFrame | None = None
               ) -> PerceptionResult:
        """One frame with detections (steps 1-7 of the module docstring)."""
        return self._step(dets, timestamp_s, frame)

    def predict(self, timestamp_s: float, frame: StitchedFrame | None = None) -> PerceptionResult:
        """A frame without a detector run (the paper's Jetson setting detects on alternate
        frames): tracks are carried forward by their Kalman prediction without counting as
        missed, motion filters predict, brake lights and risk are evaluated on the predicted
        boxes (and on this frame's image, when given)."""
        return self._step(None, timestamp_s, frame)

    def _step(self, dets: Detections | None, timestamp_s: float, frame: StitchedFrame | None
              ) -> PerceptionResult:
        predict_only = dets is None
        if predict_only:
            dets = Detections.empty(0.0, int(getattr(frame, "frame_index", 0)))
        try:
            t = float(timestamp_s)
        except (TypeError, ValueError):
            t = math.nan
        k = int(getattr(dets, "frame_index", 0))
        if not isinstance(dets, Detections):
            return self._invalid(t, k, f"detections must be vcas.types.Detections, got {type(dets).__name__}")
        if not math.isfinite(t):
            return self._invalid(t, k, "timestamp is not finite")
        if self._t_last is not None and t <= self._t_last:
            return self._invalid(t, k, f"timestamp {t:.6f} s does not advance (last {self._t_last:.6f} s)")
        layout = self._layout(frame if isinstance(frame, StitchedFrame) else None)
        if isinstance(layout, str):
            return self._invalid(t, k, layout)
        rig, tiles, tile_ok = layout
        self._t_last = t

        # 2. garbage out, brake-light boxes aside
        n_in = len(dets)
        dets, dropped, outside = self._clean(dets, tiles)
        self.stats["frames"] += 1
        self.stats["detections"] += n_in
        self.stats["dropped_detections"] += dropped
        if outside:
            self._warn_outside(outside, n_in, k, tiles)
        self._note_roles(dets)
        is_lamp = np.array([str(c) in self._lamp_classes or r in ("brake_on", "brake_off")
                            for c, r in zip(dets.class_name.tolist(), dets.role.tolist())], bool) \
            if len(dets) else np.zeros(0, bool)
        lamps = dets[is_lamp] if is_lamp.any() else None
        objects = dets[~is_lamp] if is_lamp.any() else dets

        # 3. tracking
        t0 = time.perf_counter()
        if predict_only:
            tracks = self.tracker.predict(t, frame_index=k)
        else:
            tracks = self.tracker.update(objects, frame, timestamp_s=t, assume_clean=True)
        t1 = time.perf_counter()
        tl = tracks.tracks
        n = len(tl)
        # one pass over the tracks: ids, camera, time since update, confirmed
        meta = np.array([(tr.track_id, tr.camera_id, tr.time_since_update, tr.confirmed)
                         for tr in tl], dtype=np.int64).reshape(-1, 4)
        ids, cams, tsu = meta[:, 0], meta[:, 1], meta[:, 2]
        confirmed = meta[:, 3].astype(bool)
        measured = (tsu == 0) & (not predict_only)
        # boxes: the Kalman box for corridor and brake lights; motion measures the detection
        # matched this frame (the last history entry), so its filters see independent noise
        boxes = np.array([(*tr.xyxy, *(tr.history[-1][1:] if tr.history else tr.xyxy))
                          for tr in tl], dtype=float).reshape(-1, 8)
        xyxy = boxes[:, :4]
        meas_xyxy = np.where(measured[:, None], boxes[:, 4:], xyxy)
        names = np.array([tr.class_name for tr in tl], dtype=object)
        roles = [self._role(str(nm)) for nm in names.tolist()]
        vehicle = np.array([r == "vehicle" for r in roles], bool)
        offs = np.array(tiles, dtype=float)
        cc = np.clip(cams, 0, len(tiles) - 1)
        shift = np.stack([offs[cc, 0], offs[cc, 1], offs[cc, 0], offs[cc, 1]], axis=1)
        tile_xyxy = xyxy - shift

        # 4. motion, 5. corridor
        m = self.motion.update(t, k, ids, cams, meas_xyxy - shift, measured, names,
                               [(w, h) for _, _, w, h in tiles], rig)
        overlap = self._corridor(rig).overlap(cams, tile_xyxy)
        in_corr = overlap >= self.scorer.config.corridor_min_overlap
        t2 = time.perf_counter()

        # 6. brake lights (a vehicle's), most relevant first
        idx = np.flatnonzero(confirmed)
        vidx = np.flatnonzero(confirmed & vehicle)
        rng = np.where(np.isfinite(m.range_m[vidx]), m.range_m[vidx], np.inf)
        order = vidx[np.lexsort((rng, ~in_corr[vidx]))]
        self.brakelights.forget_except(ids[vidx].tolist())
        lights = self.brakelights.update(ids[order].tolist(), xyxy[order], cams[order],
                                         frame.image if isinstance(frame, StitchedFrame) else None,
                                         lamps, tile_ok, n_priority=int(in_corr[vidx].sum()),
                                         timestamp_s=t, tiles=tiles)
        lamp_rates = self._lamp_rates(ids[vidx].tolist(), t) if self.brakelights.separations \
            else {}
        t3 = time.perf_counter()

        # 7. risk. TrackInfo per confirmed track; the NaN -> None conversion is done per field
        # over all tracks at once (this runs for every track of every frame)
        info: dict[int, TrackInfo] = {}
        if len(idx):
            cols = {name: _nan_to_none(getattr(m, name)[idx]) for name in _INFO_FIELDS}
            tids = ids[idx].tolist()
            tcams = cams[idx].tolist()
            inc = in_corr[idx].tolist()
            ovl = overlap[idx].tolist()
            tsu_l = tsu[idx].tolist()
            for j, tid in enumerate(tids):
                bl = lights.get(tid)
                if tid in lamp_rates:  # the lamp pair fused in (vcas.lamp_scale)
                    self._fuse_lamps(cols, j, tid, t, lamp_rates[tid])
                info[tid] = TrackInfo(
                    track_id=tid, camera_id=tcams[j], in_corridor=inc[j],
                    brake_light=bl.state if bl else "unknown",
                    brake_light_score=bl.score if bl else 0.0,
                    indicator=bl.indicator if bl else "none", corridor_overlap=ovl[j],
                    time_since_update=tsu_l[j], role=roles[idx[j]],
                    **{name: col[j] for name, col in cols.items()})
        risk = self.scorer.assess(info, t, k, ego_speed_mps=self._ego_speed())
        t4 = time.perf_counter()
        self.last_timings_ms = {"track": (t1 - t0) * 1e3, "motion": (t2 - t1) * 1e3,
                                "brakelight": (t3 - t2) * 1e3, "risk": (t4 - t3) * 1e3}
        if dropped or not all(tile_ok.values()):
            risk.details["dropped_detections"] = dropped
            risk.details["cameras_ok"] = tuple(tile_ok[i] for i in range(len(tiles)))
        return PerceptionResult(tracks, info, risk, dropped, lamps)

    def _fuse_lamps(self, cols: dict, j: int, tid: int, t: float, rate) -> None:
        rho, sd = fuse_rates(cols["rate_per_s"][j], cols["rate_std_per_s"][j], *rate)
        cols["rate_per_s"][j], cols["rate_std_per_s"][j] = rho, sd
        cols["ttc_s"][j] = 1.0 / rho if rho > 0 else None
        acc = self.lamp_scale.accel(tid, t, cols["range_m"][j])
        if acc is not None and acc[1] <= self.configs["brakelight"].lamp_accel_max_std_mps2:
            a, sa = fuse_rates(cols["closing_accel_mps2"][j], cols["closing_accel_std_mps2"][j],
                               *acc)
            cols["closing_accel_mps2"][j], cols["closing_accel_std_mps2"][j] = a, sa

    def _lamp_rates(self, vehicle_ids: list, t: float) -> dict[int, tuple[float, float]]:
        """The separations the brake-light stage measured this frame (by night, or always:
        ``[brakelight] lamp_rate``) -> the lamp scale; track id -> (rho, sigma) for the vehicles
        whose pair gives a rate."""
        ls = self.lamp_scale
        ls.forget_except(vehicle_ids)
        for tid, sep in self.brakelights.separations.items():
            ls.observe(tid, t, sep)
        out = {}
        for tid in self.brakelights.separations:
            r = ls.rate(tid, t)
            if r is not None:
                out[tid] = r
        return out


def _rig_for(rig: RigCalibration, sizes_wh, cache: dict | None = None) -> RigCalibration:
    """The rig with each camera rescaled to its tile size (ValueError on an aspect change)."""
    key = tuple(sizes_wh)
    if cache is not None and key in cache:
        return cache[key]
    cams = []
    changed = False
    for cam, (w, h) in zip(rig.cameras, sizes_wh):
        if (cam.width_px, cam.height_px) == (w, h):
            cams.append(cam)
        else:
            cams.append(cam.scaled(int(w), int(h)))
            changed = True
    out = RigCalibration(tuple(cams)) if changed else rig
    if cache is not None:
        cache[key] = out
    return out
