"""The currency types passed between perception stages.

Every type is a frozen, slotted dataclass that checks its invariants on construction and carries
``timestamp_s`` (seconds, the capture clock of the frame it came from). Stages take and return
these, so any stage can be replaced, replayed from a file or simulated:

    StitchedFrame -> Detections -> Tracks -> RiskAssessment   (-> actuation.BrakeCommand)

Frozen includes the arrays: the arrays a type holds are read-only (``flags.writeable`` False),
so a validated object stays valid (``dets.xyxy[0, 0] = nan`` raises ``ValueError``).
:class:`Detections` keeps read-only *copies* of what it is given (small arrays; the caller's
arrays are never changed or frozen); :class:`StitchedFrame` keeps a read-only *view* of its
image (copying a frame per stage would cost), so whoever builds one must not keep writing to the
array it passed in (``vcas.ingest.stitch`` builds a fresh canvas per frame). To draw on a frame,
copy its image first.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "CameraTile",
    "DETECTION_ROLES",
    "Detections",
    "INDICATORS",
    "RiskAssessment",
    "RiskReason",
    "StitchedFrame",
    "Track",
    "Tracks",
]


@dataclass(frozen=True, slots=True)
class CameraTile:
    """Where one camera's resized image sits inside the stitched frame."""

    camera_id: int
    name: str  # "left" | "center" | "right" | user label
    source: str  # what was opened: device index, file, URL, pipeline
    x_offset_px: int
    y_offset_px: int
    width_px: int
    height_px: int
    ok: bool = True  # False: dropped or frozen; the tile holds a blank image

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError("tile size must be positive")
        if self.x_offset_px < 0 or self.y_offset_px < 0:
            raise ValueError("tile offset must be >= 0")

    def contains_x(self, x_px: float) -> bool:
        return self.x_offset_px <= x_px < self.x_offset_px + self.width_px


@dataclass(frozen=True, slots=True)
class StitchedFrame:
    """Left/centre/right camera images resized to one size and concatenated side by side.
    ``image`` is a read-only view of the array given (see the module docstring)."""

    image: np.ndarray  # H x W x 3, uint8, BGR
    tiles: tuple[CameraTile, ...]
    timestamp_s: float
    frame_index: int = 0
    capture_timestamps_s: tuple[float, ...] = ()  # per tile, aligned with ``tiles``; NaN = none

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray):
            raise ValueError("stitched image must be an HxWx3 uint8 array, got "
                             f"{type(img).__name__}")
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"stitched image must be HxWx3 uint8, got {img.shape} {img.dtype}")
        object.__setattr__(self, "image", _read_only_view(img))  # see the module docstring
        if not self.tiles:
            raise ValueError("a stitched frame needs at least one tile")
        h, w = img.shape[:2]
        for t in self.tiles:
            if t.x_offset_px + t.width_px > w or t.y_offset_px + t.height_px > h:
                raise ValueError(f"tile {t.name} lies outside the {w}x{h} frame")
        ids = [t.camera_id for t in self.tiles]
        if len(set(ids)) != len(ids):
            raise ValueError(f"tile camera ids must be unique, got {ids}")
        # overlapping tiles would make "which camera is this box from" ambiguous
        spans = sorted((t.x_offset_px, t.x_offset_px + t.width_px, t.y_offset_px,
                        t.y_offset_px + t.height_px, t.name) for t in self.tiles)
        for i, a in enumerate(spans):
            for b in spans[i + 1:]:
                if b[0] >= a[1]:
                    break
                if b[2] < a[3] and a[2] < b[3]:
                    raise ValueError(f"tiles {a[4]} and {b[4]} overlap")
        if not math.isfinite(self.timestamp_s):
            raise ValueError("timestamp_s must be finite")
        if self.capture_timestamps_s and len(self.capture_timestamps_s) != len(self.tiles):
            raise ValueError(f"{len(self.capture_timestamps_s)} capture timestamps for "
                             f"{len(self.tiles)} tiles (NaN marks a tile without a frame)")

    @property
    def camera_id(self) -> int:
        return -1  # a stitched frame mixes cameras; tiles say which is where

    def tile_of_x(self, x_px: float) -> CameraTile | None:
        for t in self.tiles:
            if t.contains_x(x_px):
                return t
        return None

    def tile(self, camera_id: int) -> CameraTile:
        for t in self.tiles:
            if t.camera_id == camera_id:
                return t
        raise KeyError(camera_id)


def _as_array(values, dtype, shape_tail=()) -> np.ndarray:
    """A read-only copy of ``values`` as ``dtype`` (never the caller's array itself)."""
    arr = np.array(values, dtype=dtype, copy=True)
    if arr.size == 0:
        arr = arr.reshape((0, *shape_tail))
    arr.flags.writeable = False
    return arr


def _read_only_view(arr: np.ndarray) -> np.ndarray:
    if not arr.flags.writeable:
        return arr
    view = arr.view()
    view.flags.writeable = False
    return view


#: ``Detections.role`` values: the class map's roles (vcas.detect.ROLES), "other" (a label outside
#: the map kept by ``keep_other_classes``) and "" (not stated: whoever builds the Detections did
#: not say; the back end then takes the role from the class name)
DETECTION_ROLES = ("vehicle", "pedestrian", "brake_on", "brake_off", "other", "")

#: a track's blinking turn indicator (vcas.brakelight): ``BrakeLightState.indicator``,
#: ``TrackInfo.indicator``
INDICATORS = ("none", "left", "right", "hazard")


@dataclass(frozen=True, slots=True)
class Detections:
    """N boxes in one frame. Boxes are ``xyxy`` pixels in the coordinates of the frame they were
    detected in (the stitched frame when ``camera_id`` says which tile each box came from).

    ``dets[dets.score > 0.5]`` returns the filtered Detections. ``role`` is what each box is to
    the rest of the system (see :data:`DETECTION_ROLES`): :meth:`vcas.detect.Detector.detect`
    sets it from the class map; omitted, every role is "" (not stated). Only the roles in
    ``[risk] target_roles`` (vehicle, pedestrian) can become a collision target (vcas.risk).

    The arrays are read-only copies (see the module docstring).
    """

    xyxy: np.ndarray  # (N, 4) float64, x1 <= x2, y1 <= y2, all finite
    score: np.ndarray  # (N,) float64 in [0, 1]
    class_id: np.ndarray  # (N,) int64
    class_name: np.ndarray  # (N,) object (str)
    camera_id: np.ndarray  # (N,) int64, -1 = unknown
    timestamp_s: float = 0.0
    frame_index: int = 0
    role: np.ndarray | None = None  # (N,) object (str), see DETECTION_ROLES; None = all ""

    def __post_init__(self) -> None:
        xyxy = _as_array(self.xyxy, np.float64, (4,))
        n = len(xyxy)
        object.__setattr__(self, "xyxy", xyxy)
        object.__setattr__(self, "score", _as_array(self.score, np.float64))
        object.__setattr__(self, "class_id", _as_array(self.class_id, np.int64))
        names = np.array(self.class_name, dtype=object, copy=True).reshape(-1)
        names.flags.writeable = False
        object.__setattr__(self, "class_name", names)
        object.__setattr__(self, "camera_id", _as_array(self.camera_id, np.int64))
        if self.role is None:
            role = np.full(n if xyxy.ndim == 2 else 0, "", dtype=object)
        else:
            role = np.array(self.role, dtype=object, copy=True).reshape(-1)
        role.flags.writeable = False
        object.__setattr__(self, "role", role)
        if xyxy.ndim != 2 or xyxy.shape[1] != 4:
            raise ValueError(f"xyxy must have shape (N, 4), got {xyxy.shape}")
        for name in ("score", "class_id", "class_name", "camera_id", "role"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {n} boxes")
        if n and not set(role.tolist()) <= set(DETECTION_ROLES):
            bad = sorted(set(map(str, role.tolist())) - set(DETECTION_ROLES))
            raise ValueError(f"role must be one of {', '.join(map(repr, DETECTION_ROLES))}, "
                             f"got {', '.join(map(repr, bad))}")
        if n and not np.isfinite(xyxy).all():
            raise ValueError("boxes must be finite (use Detections.sanitized to drop bad rows)")
        if n and ((xyxy[:, 2] < xyxy[:, 0]).any() or (xyxy[:, 3] < xyxy[:, 1]).any()):
            raise ValueError("boxes must satisfy x1 <= x2 and y1 <= y2")
        if n and (~np.isfinite(self.score) | (self.score < 0) | (self.score > 1)).any():
            raise ValueError("scores must lie in [0, 1]")
        if not math.isfinite(self.timestamp_s):
            raise ValueError("timestamp_s must be finite")

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def empty(cls, timestamp_s: float = 0.0, frame_index: int = 0) -> "Detections":
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, object),
                   np.zeros(0, np.int64), timestamp_s, frame_index)

    @classmethod
    def sanitized(cls, xyxy, score, class_id, class_name, camera_id, timestamp_s=0.0,
                  frame_index=0, frame_size_wh: tuple[int, int] | None = None,
                  role=None) -> "Detections":
        """Build from untrusted arrays: drop rows with NaN/inf, inverted or zero-area boxes or bad
        scores, and clip boxes to the frame when its size is given. Never raises on garbage rows."""
        xyxy = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
        score = np.asarray(score, dtype=np.float64).reshape(-1)
        n = len(xyxy)
        class_id = np.asarray(class_id, dtype=np.int64).reshape(-1)
        class_name = np.asarray(class_name, dtype=object).reshape(-1)
        camera_id = np.asarray(camera_id, dtype=np.int64).reshape(-1)
        role = np.full(n, "", dtype=object) if role is None else \
            np.asarray(role, dtype=object).reshape(-1)
        if not (len(score) == len(class_id) == len(class_name) == len(camera_id) == len(role)
                == n):
            raise ValueError("detection arrays have different lengths")
        keep = np.isfinite(xyxy).all(axis=1) & np.isfinite(score) & (score >= 0) & (score <= 1)
        if frame_size_wh is not None:
            w, h = frame_size_wh
            xyxy = xyxy.copy()
            xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, w)
            xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, h)
        with np.errstate(invalid="ignore"):
            keep &= (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
        return cls(xyxy[keep], score[keep], class_id[keep], class_name[keep], camera_id[keep],
                   timestamp_s, frame_index, role[keep])

    # -- access ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.xyxy)

    def __getitem__(self, index) -> "Detections":
        if isinstance(index, slice):
            idx = index
        else:
            idx = np.asarray(index)
            if idx.dtype != bool and idx.ndim == 0:
                idx = idx.reshape(1)
        return Detections(self.xyxy[idx], self.score[idx], self.class_id[idx],
                          self.class_name[idx], self.camera_id[idx], self.timestamp_s,
                          self.frame_index, self.role[idx])

    @property
    def width(self) -> np.ndarray:
        return self.xyxy[:, 2] - self.xyxy[:, 0]

    @property
    def height(self) -> np.ndarray:
        return self.xyxy[:, 3] - self.xyxy[:, 1]

    @property
    def center(self) -> np.ndarray:
        return np.stack([(self.xyxy[:, 0] + self.xyxy[:, 2]) / 2,
                         (self.xyxy[:, 1] + self.xyxy[:, 3]) / 2], axis=1).reshape(-1, 2)

    @staticmethod
    def concat(parts: "list[Detections]", timestamp_s: float, frame_index: int = 0) -> "Detections":
        if not parts:
            return Detections.empty(timestamp_s, frame_index)
        return Detections(np.concatenate([p.xyxy for p in parts]).reshape(-1, 4),
                          np.concatenate([p.score for p in parts]),
                          np.concatenate([p.class_id for p in parts]),
                          np.concatenate([p.class_name for p in parts]),
                          np.concatenate([p.camera_id for p in parts]), timestamp_s, frame_index,
                          np.concatenate([p.role for p in parts]))

    def with_roles(self, role) -> "Detections":
        """The same boxes with ``role`` (one per box, or one for all) set."""
        r = np.asarray(role, dtype=object)
        if r.ndim == 0:
            r = np.full(len(self), r.item(), dtype=object)
        return Detections(self.xyxy, self.score, self.class_id, self.class_name, self.camera_id,
                          self.timestamp_s, self.frame_index, r)


@dataclass(frozen=True, slots=True)
class Track:
    """One tracked object. ``history`` holds (timestamp_s, x1, y1, x2, y2) of its updates, oldest
    first, in the same pixel coordinates as ``xyxy``."""

    track_id: int
    xyxy: tuple[float, float, float, float]
    camera_id: int
    class_name: str
    score: float
    age_frames: int  # frames since the track was born
    hits: int  # frames with a matched detection
    time_since_update: int  # frames since the last matched detection (0 = matched now)
    confirmed: bool
    velocity_px_s: tuple[float, float] = (0.0, 0.0)  # box centre velocity from the Kalman state
    history: tuple[tuple[float, float, float, float, float], ...] = ()

    def __post_init__(self) -> None:
        x1, y1, x2, y2 = self.xyxy
        if not all(math.isfinite(v) for v in self.xyxy) or x2 < x1 or y2 < y1:
            raise ValueError(f"track {self.track_id}: invalid box {self.xyxy}")
        if self.age_frames < 0 or self.hits < 0 or self.time_since_update < 0:
            raise ValueError("age, hits and time_since_update must be >= 0")

    @property
    def center(self) -> tuple[float, float]:
        x1, y1, x2, y2 = self.xyxy
        return ((x1 + x2) / 2, (y1 + y2) / 2)


@dataclass(frozen=True, slots=True)
class Tracks:
    """The tracker's output for one frame."""

    tracks: tuple[Track, ...]
    timestamp_s: float
    frame_index: int = 0

    def __post_init__(self) -> None:
        ids = [t.track_id for t in self.tracks]
        if len(ids) != len(set(ids)):
            raise ValueError("track ids must be unique within a frame")

    def __len__(self) -> int:
        return len(self.tracks)

    def __iter__(self):
        return iter(self.tracks)

    def confirmed(self) -> "Tracks":
        return Tracks(tuple(t for t in self.tracks if t.confirmed), self.timestamp_s,
                      self.frame_index)

    def by_id(self, track_id: int) -> Track | None:
        for t in self.tracks:
            if t.track_id == track_id:
                return t
        return None


class RiskReason(enum.IntEnum):
    """Why a confidence is high. Names and values equal the DBC's ``REASON`` value table."""

    NONE = 0
    TTC = 1
    CLOSING_ACCEL = 2
    ACCEL_TREND = 3  # the paper's relative-acceleration trend
    BRAKE_LIGHT_NEAR = 4


@dataclass(frozen=True, slots=True)
class RiskAssessment:
    """One collision confidence per frame.

    An assessment with ``valid=False`` must never lead to braking; its confidence is forced to 0.
    """

    confidence: float  # 0..1
    ttc_s: float | None  # time to collision of the target, None = no target / not closing
    target_track_id: int | None
    reason: RiskReason
    valid: bool
    timestamp_s: float
    frame_index: int = 0
    scorer: str = ""
    details: dict = field(default_factory=dict, compare=False)  # free-form, for overlays/logs
    # forward collision warning: its own output with its own timing (vcas.risk, step 9)
    warning: bool = False

    def __post_init__(self) -> None:
        if not math.isfinite(self.timestamp_s):
            raise ValueError("timestamp_s must be finite")
        if not (isinstance(self.confidence, (int, float)) and math.isfinite(self.confidence)
                and 0.0 <= self.confidence <= 1.0):
            raise ValueError(f"confidence must lie in [0, 1], got {self.confidence!r}")
        if self.ttc_s is not None and not (math.isfinite(self.ttc_s) and self.ttc_s >= 0):
            raise ValueError(f"ttc_s must be None or a finite value >= 0, got {self.ttc_s!r}")
        if not self.valid and self.confidence != 0.0:
            raise ValueError("an invalid assessment must carry confidence 0")
        if not isinstance(self.warning, (bool, np.bool_)):
            raise ValueError(f"warning must be a bool, got {self.warning!r}")
        object.__setattr__(self, "warning", bool(self.warning) and bool(self.valid))
        object.__setattr__(self, "reason", RiskReason(self.reason))

    @classmethod
    def invalid(cls, timestamp_s: float, frame_index: int = 0, scorer: str = "",
                why: str = "") -> "RiskAssessment":
        return cls(0.0, None, None, RiskReason.NONE, False, timestamp_s, frame_index, scorer,
                   {"why": why} if why else {})
