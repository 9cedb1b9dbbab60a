"""The driver display: boxes, classes, track ids, speed, TTC and a warning banner drawn on the
stitched frame (the paper's in-cabin screen), and the video file it is written to.

    StitchedFrame + Detections + Tracks/info + RiskAssessment --draw_overlay--> BGR image
    --VideoSink--> annotated.mp4

Pure drawing: :func:`draw_overlay` never changes its inputs and returns a new image. Headless:
nothing here opens a window (opencv-python-headless); ``vcas run --out`` writes the video.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from vcas.errors import UserError
from vcas.types import Detections, RiskAssessment, StitchedFrame, Tracks

__all__ = ["BANNER_BRAKE_CONFIDENCE", "VideoSink", "banner_for", "draw_overlay"]

#: the paper's decision threshold: above it the display says BRAKE
BANNER_BRAKE_CONFIDENCE = 0.6
#: below the brake threshold but this high: a warning
BANNER_WARN_CONFIDENCE = 0.3

_FONT = cv2.FONT_HERSHEY_SIMPLEX
# BGR colours by role; a track gets a stable colour of its own
_ROLE_COLOURS = {"vehicle": (255, 170, 0), "pedestrian": (0, 215, 255),
                 "brake_on": (0, 0, 255), "brake_off": (160, 160, 160)}
_RED, _AMBER, _WHITE, _BLACK = (0, 0, 230), (0, 160, 255), (255, 255, 255), (0, 0, 0)
#: a track's blinking indicator (TrackInfo.indicator) on its label
_INDICATOR_LABELS = {"left": "<< INDICATOR", "right": "INDICATOR >>", "hazard": "HAZARD"}


def _track_colour(track_id: int) -> tuple[int, int, int]:
    # golden-ratio hue steps: neighbouring ids get clearly different colours
    hue = int((track_id * 0.618033988749895 % 1.0) * 179)
    hsv = np.uint8([[[hue, 200, 255]]])
    b, g, r = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def _label(img: np.ndarray, text: str, x: int, y: int, colour, scale: float = 0.45) -> None:
    """Text on a filled box above (x, y), kept inside the image."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    h, w = img.shape[:2]
    x = int(min(max(x, 0), max(w - tw - 4, 0)))
    top = y - th - base - 4
    if top < 0:  # no room above the box: draw inside it
        top = y
    top = int(min(max(top, 0), max(h - th - base - 4, 0)))
    cv2.rectangle(img, (x, top), (x + tw + 4, top + th + base + 4), colour, -1)
    lum = 0.114 * colour[0] + 0.587 * colour[1] + 0.299 * colour[2]
    cv2.putText(img, text, (x + 2, top + th + 2), _FONT, scale, _BLACK if lum > 140 else _WHITE,
                1, cv2.LINE_AA)


def _fmt(value: Any, fmt: str, unit: str) -> str | None:
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(v):
        return None
    return f"{v:{fmt}}{unit}"


def banner_for(risk: RiskAssessment | None) -> tuple[str, tuple[int, int, int]] | None:
    """The banner a risk assessment calls for: BRAKE above the paper's 60 %, FORWARD COLLISION
    WARNING while the assessment's ``warning`` is on, a warning above 30 %, nothing otherwise (and nothing for an invalid assessment, which never brakes)."""
    if risk is None:
        return None
    if not risk.valid:
        why = risk.details.get("why", "") if isinstance(risk.details, dict) else ""
        return (f"PERCEPTION INVALID{': ' + why if why else ''}", _AMBER)
    ttc = f"  TTC {risk.ttc_s:.1f} s" if risk.ttc_s is not None else ""
    pct = f"{risk.confidence * 100:.0f} %"
    if risk.confidence > BANNER_BRAKE_CONFIDENCE:
        return (f"BRAKE - COLLISION RISK {pct}{ttc}", _RED)
    if risk.warning:
        # the forward collision warning (vcas.risk, step 9): its own output and timing
        return (f"FORWARD COLLISION WARNING{ttc}", _AMBER)
    if risk.confidence > BANNER_WARN_CONFIDENCE:
        return (f"WARNING - collision risk {pct}{ttc}", _AMBER)
    return None


def draw_overlay(frame: StitchedFrame, detections: Detections | None = None,
                 tracks: Tracks | None = None, info: Mapping[int, Any] | None = None,
                 risk: RiskAssessment | None = None, banner: str | None = None,
                 roles: Mapping[str, str] | None = None, status: str | None = None) -> np.ndarray:
    """Draw the driver display on a copy of the stitched image and return it.

    * tiles: camera name, "NO SIGNAL" on a blank (``ok=False``) tile, seams between tiles;
    * detections (thin boxes, class and score) when there are no tracks for them;
    * tracks: ``#id class``, and from ``info[track_id]`` (any object with optional attributes
      ``speed_kmh``, ``ttc_s``, ``range_m``, ``brake_light``, ``indicator``) speed, range, TTC,
      a lit brake light and a blinking indicator; the risk's target track is drawn thick in red;
    * the banner: ``banner`` if given, else :func:`banner_for` the risk;
    * ``status``: a small line at the bottom left (frame, fps).
    """
    img = frame.image.copy()
    h, w = img.shape[:2]
    roles = roles or {}
    for t in frame.tiles:
        x0 = t.x_offset_px
        if x0 > 0:
            cv2.line(img, (x0, 0), (x0, h - 1), (80, 80, 80), 1)
        _label(img, t.name, x0 + 4, 22, (60, 60, 60), 0.45)
        if not t.ok:
            msg = "NO SIGNAL"
            (tw, th), _ = cv2.getTextSize(msg, _FONT, 1.0, 2)
            cv2.putText(img, msg, (x0 + (t.width_px - tw) // 2, t.y_offset_px + t.height_px // 2),
                        _FONT, 1.0, _AMBER, 2, cv2.LINE_AA)
    target = risk.target_track_id if risk is not None and risk.valid else None
    if detections is not None and len(detections) and not (tracks and len(tracks)):
        for box, name, score in zip(detections.xyxy, detections.class_name, detections.score):
            x1, y1, x2, y2 = (int(round(v)) for v in box)
            colour = _ROLE_COLOURS.get(roles.get(str(name), ""), (200, 200, 200))
            cv2.rectangle(img, (x1, y1), (x2, y2), colour, 1)
            _label(img, f"{name} {score:.2f}", x1, y1, colour, 0.4)
    if tracks is not None:
        for tr in tracks:
            x1, y1, x2, y2 = (int(round(v)) for v in tr.xyxy)
            is_target = tr.track_id == target
            colour = _RED if is_target else _track_colour(tr.track_id)
            thick = 3 if is_target else (2 if tr.confirmed else 1)
            cv2.rectangle(img, (x1, y1), (x2, y2), colour, thick)
            parts = [f"#{tr.track_id} {tr.class_name}"]
            ti = info.get(tr.track_id) if info else None
            if ti is not None:
                for attr, fmt, unit in (("speed_kmh", ".0f", " km/h"), ("range_m", ".0f", " m"),
                                        ("ttc_s", ".1f", " s TTC")):
                    s = _fmt(getattr(ti, attr, None), fmt, unit)
                    if s:
                        parts.append(s)
                if getattr(ti, "brake_light", None) == "on":
                    parts.append("BRAKE LIGHT")
                ind = _INDICATOR_LABELS.get(getattr(ti, "indicator", "none"))
                if ind:
                    parts.append(ind)
            _label(img, "  ".join(parts), x1, y1, colour, 0.42)
    chosen = (banner, _RED) if banner else banner_for(risk)
    if chosen:
        text, colour = chosen
        bar_h = max(28, h // 10)
        cv2.rectangle(img, (0, 0), (w - 1, bar_h), colour, -1)
        scale = bar_h / 40
        (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 2)
        cv2.putText(img, text, (max((w - tw) // 2, 4), (bar_h + th) // 2), _FONT, scale, _WHITE,
                    2, cv2.LINE_AA)
    if status:
        cv2.putText(img, status, (6, h - 8), _FONT, 0.45, _BLACK, 3, cv2.LINE_AA)
        cv2.putText(img, status, (6, h - 8), _FONT, 0.45, _WHITE, 1, cv2.LINE_AA)
    return img


class VideoSink:
    """Write BGR frames of one size to a video file (mp4v FourCC for .mp4/.mov, MJPG for .avi).

    avc1/H.264 is not available in opencv-python-headless; re-encode with ffmpeg if needed.
    Every written frame is counted; a frame of the wrong size is an error, not a silent drop.
    """

    def __init__(self, path: str | Path, fps_hz: float, size_wh: tuple[int, int],
                 fourcc: str | None = None) -> None:
        self.path = Path(path)
        if self.path.parent and not self.path.parent.exists():
            raise UserError(f"cannot write video '{self.path}': directory "
                            f"'{self.path.parent}' does not exist")
        if self.path.is_dir():
            raise UserError(f"cannot write video '{self.path}': is a directory")
        if not (math.isfinite(fps_hz) and fps_hz > 0):
            raise ValueError("fps_hz must be > 0")
        suffix = self.path.suffix.lower()
        if fourcc is None:
            fourcc = {".avi": "MJPG", ".mp4": "mp4v", ".mov": "mp4v", ".m4v": "mp4v",
                      ".mkv": "mp4v"}.get(suffix)
            if fourcc is None:
                raise UserError(f"cannot write video '{self.path}': use an .mp4, .mov, .mkv or "
                                ".avi file name")
        self.size_wh = (int(size_wh[0]), int(size_wh[1]))
        self.fps_hz = float(fps_hz)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*fourcc),
                                       self.fps_hz, self.size_wh)
        if not self._writer.isOpened():
            raise UserError(f"cannot write video '{self.path}' with FourCC {fourcc} "
                            f"({self.size_wh[0]}x{self.size_wh[1]} at {fps_hz:g} fps)")
        self.frames = 0

    def write(self, image: np.ndarray) -> None:
        if self._writer is None:
            raise RuntimeError("video sink closed")
        if image.shape[1::-1] != self.size_wh or image.dtype != np.uint8:
            raise ValueError(f"frame {image.shape} {image.dtype} does not match the video's "
                             f"{self.size_wh[0]}x{self.size_wh[1]} uint8")
        self._writer.write(image)
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None

    def __enter__(self) -> "VideoSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
