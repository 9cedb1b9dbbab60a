"""[detector] role_nms_iou: one box per object and role, whatever class names the model gave."""
from __future__ import annotations

import numpy as np
import pytest

from vcas.detect import Detector, DetectorConfig, role_nms
from vcas.types import Detections


def _dets(rows):
    """rows: (x1, y1, x2, y2, score, class_id, camera, role)."""
    a = np.array([r[:4] for r in rows], float)
    return Detections(a, np.array([r[4] for r in rows]), np.array([r[5] for r in rows], np.int64),
                      np.array(["c"] * len(rows), dtype=object),
                      np.array([r[6] for r in rows], np.int64), 0.0, 0,
                      np.array([r[7] for r in rows], dtype=object))


def test_car_truck_and_bus_on_one_car_are_one_box():
    d = _dets([(0, 0, 100, 100, 0.6, 2, 1, "vehicle"), (0, 0, 100, 95, 0.8, 7, 1, "vehicle"),
               (2, 0, 100, 100, 0.5, 5, 1, "vehicle")])
    assert list(role_nms(d, 0.7)) == [1]


def test_other_roles_cameras_and_small_overlaps_stay():
    d = _dets([(0, 0, 100, 100, 0.9, 2, 1, "vehicle"),
               (0, 0, 100, 100, 0.5, 0, 1, "pedestrian"),  # another role
               (0, 0, 100, 100, 0.5, 2, 0, "vehicle"),  # another camera
               (0, 0, 100, 60, 0.7, 7, 1, "vehicle")])  # IoU 0.6 < 0.7: another object
    assert list(role_nms(d, 0.7)) == [0, 1, 2, 3]


def test_the_threshold_is_inclusive():
    d = _dets([(0, 0, 100, 100, 0.9, 2, 1, "vehicle"), (0, 0, 100, 70, 0.5, 7, 1, "vehicle")])
    assert list(role_nms(d, 0.7)) == [0]  # IoU exactly 0.7
    assert list(role_nms(d, 0.71)) == [0, 1]


class _Fixed(Detector):
    name = "fixed"

    def __init__(self, dets, config):
        super().__init__(config)
        self.class_names = ("car", "truck")
        self.class_roles = ("vehicle", "vehicle")
        self._d = dets

    def _detect(self, frame):
        return self._d


@pytest.mark.parametrize("iou,kept", [(0.0, 2), (0.7, 1)])
def test_detect_applies_it_only_when_set(iou, kept):
    d = Detections(np.array([(0, 0, 100, 100), (0, 0, 100, 90)], float), np.array([0.9, 0.8]),
                   np.array([0, 1], np.int64), np.array(["car", "truck"], dtype=object),
                   np.array([0, 0], np.int64), 0.0, 0)
    det = _Fixed(d, DetectorConfig(score_threshold=0.1, role_nms_iou=iou))
    out = det.detect(_frame())
    assert len(out) == kept and out.score.max() == 0.9


def _frame():
    from vcas.ingest import stitch

    return stitch([np.zeros((36, 64, 3), np.uint8)], (64, 36), 0.0, 0)


def test_the_setting_is_checked():
    with pytest.raises(ValueError, match="role_nms_iou"):
        DetectorConfig(role_nms_iou=1.5)
