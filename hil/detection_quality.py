"""Detection quality against the HIL's ground truth: what a detector reading pixels found.

Where this sits: :class:`hil.nodes.Perception` feeds every frame a detector read (``render``:
the oracle, ``camera``: the real detector) into a :class:`DetectionQuality`, together with the
target's exact tile boxes at capture time (:func:`hil.sensors.truth_boxes`) and its range; the
run's ``report.json`` carries :meth:`DetectionQuality.report` as ``detection_quality``, and the
sweep summary pools the runs (:func:`pool`).

Definitions, per range bin of the target's ground-truth range (:data:`RANGE_BINS_M`, metres;
frames beyond the last bin are counted under ``beyond``):

* a **truth** is the target's box in one camera tile that sees it;
* a detection **matches** a truth when it is a vehicle (role ``vehicle``, or any box from a
  detector that states no roles), in the same tile, and IoU >= 0.5 (:data:`IOU_MATCH`);
* **recall** = truths with at least one match / truths;
* **precision** = vehicle detections that match a truth / all vehicle detections made while the
  target was in that bin (a second box on the target, e.g. the same car also reported as
  "truck", matches too; such extra boxes are counted under ``duplicates``);
* **mean IoU** = the mean, over matched truths, of the best match's IoU;
* **first detected range** = the target's range in the first frame in which it was matched.

A bin with no truth has recall ``None``; with no detection, precision ``None``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vcas.track_kalman import iou_matrix

__all__ = ["IOU_MATCH", "RANGE_BINS_M", "DetectionQuality", "bin_name", "iou", "pool"]

IOU_MATCH = 0.5
RANGE_BINS_M = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, 80.0))


def bin_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}m"


def _bin_of(range_m: float) -> str:
    for lo, hi in RANGE_BINS_M:
        if lo <= range_m < hi:
            return bin_name(lo, hi)
    return "beyond"


def iou(a, b) -> float:
    """IoU of two boxes (x1, y1, x2, y2): the tracker's :func:`vcas.track_kalman.iou_matrix`."""
    return float(iou_matrix(a, b)[0, 0])


@dataclass
class _Bin:
    truths: int = 0
    matched: int = 0
    detections: int = 0
    correct: int = 0
    duplicates: int = 0
    iou_sum: float = 0.0

    def add(self, other: "_Bin") -> None:
        for k in ("truths", "matched", "detections", "correct", "duplicates", "iou_sum"):
            setattr(self, k, getattr(self, k) + getattr(other, k))

    def report(self) -> dict:
        return {"truths": self.truths, "matched": self.matched, "detections": self.detections,
                "correct": self.correct, "duplicates": self.duplicates,
                "recall": round(self.matched / self.truths, 4) if self.truths else None,
                "precision": round(self.correct / self.detections, 4) if self.detections else None,
                "mean_iou": round(self.iou_sum / self.matched, 4) if self.matched else None,
                "iou_sum": round(self.iou_sum, 6)}


_NAMES = [bin_name(lo, hi) for lo, hi in RANGE_BINS_M] + ["beyond"]


@dataclass
class DetectionQuality:
    """Accumulates frames; ``tile_width_px`` maps stitched x back to tile pixels."""

    tile_width_px: int
    bins: dict = field(default_factory=lambda: {n: _Bin() for n in _NAMES})
    frames: int = 0
    first_detected_range_m: float | None = None
    first_detected_t_s: float | None = None

    def add(self, truths, dets, range_m: float, t_s: float | None = None) -> None:
        """One frame: ``truths`` (:class:`hil.sensors.Truth`, tile pixels), ``dets``
        (:class:`vcas.types.Detections`, stitched pixels), the target's range."""
        self.frames += 1
        b = self.bins[_bin_of(range_m)]
        n = len(dets)
        if n:
            veh = np.ones(n, bool) if dets.role is None else \
                np.array([r in ("vehicle", "") for r in dets.role], bool)
            boxes = dets.xyxy[veh]
            cams = dets.camera_id[veh]
        else:
            boxes, cams = np.zeros((0, 4)), np.zeros(0, np.int64)
        w = self.tile_width_px
        tile = boxes - np.stack([cams * w, np.zeros_like(cams), cams * w,
                                 np.zeros_like(cams)], axis=1) if len(boxes) else boxes
        correct = np.zeros(len(boxes), bool)
        hit = False
        matched = 0
        ious = iou_matrix(tile, [tr.xyxy for tr in truths]) if truths else None
        for i, tr in enumerate(truths):
            b.truths += 1
            best = 0.0
            for j in range(len(boxes)):
                if int(cams[j]) != tr.camera_id:
                    continue
                u = float(ious[j, i])
                if u >= IOU_MATCH:
                    if correct[j]:
                        continue
                    correct[j] = True
                    best = max(best, u)
            if best >= IOU_MATCH:
                b.matched += 1
                b.iou_sum += best
                matched += 1
                hit = True
        b.detections += len(boxes)
        b.correct += int(correct.sum())
        b.duplicates += int(correct.sum()) - matched
        if hit and self.first_detected_range_m is None:
            self.first_detected_range_m = round(float(range_m), 2)
            self.first_detected_t_s = None if t_s is None else round(float(t_s), 4)

    def report(self) -> dict:
        return {"iou_match": IOU_MATCH, "frames": self.frames,
                "first_detected_range_m": self.first_detected_range_m,
                "first_detected_t_s": self.first_detected_t_s,
                "bins": {n: b.report() for n, b in self.bins.items()}}


def pool(reports: list[dict]) -> dict | None:
    """Several runs' ``detection_quality`` pooled per bin (counts summed, rates recomputed)."""
    reports = [r for r in reports if r]
    if not reports:
        return None
    acc = {n: _Bin() for n in _NAMES}
    for r in reports:
        for n, d in r["bins"].items():
            acc[n].add(_Bin(d["truths"], d["matched"], d["detections"], d["correct"],
                            d["duplicates"], d["iou_sum"]))
    first = [r["first_detected_range_m"] for r in reports
             if r.get("first_detected_range_m") is not None]
    return {"iou_match": IOU_MATCH, "runs": len(reports),
            "frames": sum(r["frames"] for r in reports),
            "first_detected_range_m_min": min(first) if first else None,
            "first_detected_range_m_median": float(np.median(first)) if first else None,
            "runs_never_detected": sum(1 for r in reports
                                       if r.get("first_detected_range_m") is None),
            "bins": {n: b.report() for n, b in acc.items()}}


# -- the sweep's side-by-side table --------------------------------------------------------------
def _cell(v, fmt="{:.2f}") -> str:
    return "-" if v is None else fmt.format(v)


def beside_table(objects_rows: list[dict], camera_rows: list[dict]) -> tuple[list[dict], str]:
    """The outcomes of the same runs with the objects and the camera sensor, one row per run
    (in the camera sweep's order): rows (dicts) and the Markdown table."""
    by_run = {r["run"]: r for r in objects_rows}
    rows = []
    for c in camera_rows:
        o = by_run.get(c["run"], {})
        rows.append({"run": c["run"], "family": c.get("family"),
                     **{f"{k}_{tag}": r.get(k) for tag, r in (("objects", o), ("camera", c))
                        for k in ("outcome", "impact_speed_kmh", "first_brake_ttc_s",
                                  "false_activation", "false_warning")},
                     "first_detected_range_m": c.get("first_detected_range_m")})
    head = ("| run | objects: outcome | impact km/h | first brake TTC s | false act. | "
            "false warn. | camera: outcome | impact km/h | first brake TTC s | false act. | "
            "false warn. | first detected at m |")
    lines = [head, "|" + "---|" * 12]

    def yes_no(v) -> str:
        return "-" if v is None else ("yes" if v else "no")

    for r in rows:
        cells = [r["run"]]
        for tag in ("objects", "camera"):
            cells += [str(r[f"outcome_{tag}"] or "-"), _cell(r[f"impact_speed_kmh_{tag}"], "{:.1f}"),
                      _cell(r[f"first_brake_ttc_s_{tag}"]), yes_no(r[f"false_activation_{tag}"]),
                      yes_no(r[f"false_warning_{tag}"])]
        cells.append(_cell(r["first_detected_range_m"], "{:.1f}"))
        lines.append("| " + " | ".join(cells) + " |")
    return rows, "\n".join(lines)
