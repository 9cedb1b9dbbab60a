"""vcas.detect.yolox: the letterbox, the grid decoder against hand-made output tensors with known
boxes, class-aware NMS, the COCO class map, tile and far-field mapping into the stitched frame
(through a tiny constant ONNX model, so every box is known), and the one-line errors for files
that are not YOLOX models. The real model on the real clip is tests/test_yolox_dashcam.py."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vcas.detect import DetectorConfig, make_detector, parse_spec
from vcas.detect.yolox import (COCO_CLASSES, YoloxDetector, class_aware_nms, decode_yolox,
                               far_field_region, letterbox, yolox_grid)
from vcas.errors import UserError
from vcas.ingest import stitch

ort = pytest.importorskip("onnxruntime")


def anchor_index(size_px: int, stride: int, gx: int, gy: int) -> int:
    """Row of grid cell (gx, gy) of level ``stride`` in the [A, 85] output."""
    base = 0
    for s in (8, 16, 32):
        n = size_px // s
        if s == stride:
            return base + gy * n + gx
        base += n * n
    raise ValueError(stride)


def put_box(out, size_px, stride, cx, cy, w, h, cls, obj, cls_score):
    """Write the raw row that decodes to box (cx, cy, w, h) in model-input pixels."""
    gx, gy = int(cx // stride), int(cy // stride)
    row = out[anchor_index(size_px, stride, gx, gy)]
    row[0], row[1] = cx / stride - gx, cy / stride - gy
    row[2], row[3] = math.log(w / stride), math.log(h / stride)
    row[4] = obj
    row[5 + cls] = cls_score


# -- grid, letterbox ---------------------------------------------------------------------------
def test_grid_has_the_documented_anchor_layout():
    gxy, stride = yolox_grid(416)
    assert len(gxy) == 52 * 52 + 26 * 26 + 13 * 13 == 3549
    assert stride[0, 0] == 8 and stride[52 * 52, 0] == 16 and stride[-1, 0] == 32
    # row-major per level: x runs fastest
    assert tuple(gxy[1]) == (1, 0) and tuple(gxy[52]) == (0, 1)
    assert tuple(gxy[52 * 52]) == (0, 0) and tuple(gxy[-1]) == (12, 12)


def test_letterbox_is_top_left_on_114_keeping_aspect_and_bgr():
    img = np.zeros((360, 640, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 10, 20, 30  # B, G, R
    x, r = letterbox(img, 416)
    assert r == pytest.approx(416 / 640)
    assert x.shape == (3, 416, 416) and x.dtype == np.float32
    nh = round(360 * r)  # 234
    assert (x[0, :nh] == 10).all() and (x[1, :nh] == 20).all() and (x[2, :nh] == 30).all()
    assert (x[:, nh:] == 114).all()  # padding below, none to the right
    # raw 0..255, no normalisation; a tall image pads on the right instead
    tall, r2 = letterbox(np.full((800, 200, 3), 255, np.uint8), 416)
    assert r2 == pytest.approx(416 / 800)
    nw = round(200 * r2)
    assert (tall[:, :, :nw] == 255).all() and (tall[:, :, nw:] == 114).all()


def test_letterbox_reuses_the_buffer_and_keeps_geometry():
    buf = np.zeros((3, 64, 64), np.float32)
    img = np.zeros((32, 64, 3), np.uint8)
    img[8:16, 16:32] = 200  # a bright block: where does it land?
    out, r = letterbox(img, 64, buf)
    assert out is buf and r == 1.0
    ys, xs = np.nonzero(out[0] == 200)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (8, 15, 16, 31)


# -- decoder -----------------------------------------------------------------------------------
def test_decoder_recovers_hand_made_boxes_on_every_level():
    out = np.zeros((3549, 85), np.float32)
    put_box(out, 416, 8, 84.0, 44.0, 32.0, 16.0, cls=2, obj=0.9, cls_score=0.9)  # car, stride 8
    put_box(out, 416, 16, 200.0, 120.0, 64.0, 48.0, cls=0, obj=0.8, cls_score=0.75)  # person
    put_box(out, 416, 32, 300.0, 300.0, 128.0, 96.0, cls=7, obj=0.7, cls_score=0.9)  # truck
    put_box(out, 416, 8, 20.0, 20.0, 8.0, 8.0, cls=2, obj=0.5, cls_score=0.5)  # 0.25: below
    r = 0.5  # the image was letterboxed at half size: boxes / r
    sc, lb, bx = decode_yolox(out, r, yolox_grid(416), score_threshold=0.3)
    assert lb.tolist() == [2, 7, 0]  # by descending score: 0.81, 0.63, 0.6
    np.testing.assert_allclose(sc, [0.81, 0.63, 0.6], atol=1e-6)
    np.testing.assert_allclose(bx[0], np.array([68, 36, 100, 52]) / r, atol=1e-3)
    np.testing.assert_allclose(bx[1], np.array([236, 252, 364, 348]) / r, atol=1e-3)
    np.testing.assert_allclose(bx[2], np.array([168, 96, 232, 144]) / r, atol=1e-3)
    # the batch axis is accepted too
    sc3, _, _ = decode_yolox(out[None], r, yolox_grid(416), 0.3)
    np.testing.assert_array_equal(sc3, sc)


def test_decoder_score_is_objectness_times_the_best_class():
    out = np.zeros((84, 85), np.float32)
    put_box(out, 64, 8, 20.0, 20.0, 8.0, 8.0, cls=5, obj=0.6, cls_score=0.5)
    out[anchor_index(64, 8, 2, 2), 5 + 9] = 0.8  # a second class on the same anchor wins
    sc, lb, _ = decode_yolox(out, 1.0, yolox_grid(64), 0.1)
    assert lb.tolist() == [9] and sc[0] == pytest.approx(0.48)


def test_decoder_nms_is_per_class():
    out = np.zeros((3549, 85), np.float32)
    put_box(out, 416, 8, 100.0, 100.0, 40.0, 40.0, cls=2, obj=1.0, cls_score=0.9)
    put_box(out, 416, 8, 112.0, 100.0, 40.0, 40.0, cls=2, obj=1.0, cls_score=0.8)  # IoU 0.54
    put_box(out, 416, 8, 124.0, 100.0, 40.0, 40.0, cls=7, obj=1.0, cls_score=0.7)  # a truck
    sc, lb, bx = decode_yolox(out, 1.0, yolox_grid(416), 0.3)
    assert lb.tolist() == [2, 7]
    assert bx[0][0] == pytest.approx(80.0)  # the better car box survives


def test_decoder_drops_non_finite_rows_and_respects_max_detections():
    out = np.zeros((3549, 85), np.float32)
    for i in range(6):
        put_box(out, 416, 32, 16.0 + 64 * i, 200.0, 20.0, 20.0, cls=2, obj=1.0,
                cls_score=0.9 - 0.01 * i)
    out[anchor_index(416, 8, 5, 5), 4:6] = np.nan
    sc, lb, bx = decode_yolox(out, 1.0, yolox_grid(416), 0.3, max_detections=4)
    assert len(sc) == 4 and np.isfinite(bx).all()
    np.testing.assert_allclose(sc, [0.9, 0.89, 0.88, 0.87], atol=1e-6)


def test_class_aware_nms_iou_boundary():
    a = [0.0, 0.0, 10.0, 10.0]
    # IoU of a with [0, 0, 10, h] is h/10 for h <= 10
    for h, kept in ((4.5, 2), (4.4, 2), (4.6, 1), (10.0, 1)):
        xyxy = np.array([a, [0.0, 0.0, 10.0, h]])
        keep = class_aware_nms(xyxy, np.array([0.9, 0.8]), np.array([2, 2]), 0.45)
        assert len(keep) == kept, h
    keep = class_aware_nms(np.array([a, a]), np.array([0.9, 0.8]), np.array([2, 3]))
    assert sorted(keep.tolist()) == [0, 1]  # identical boxes, other class: both stay
    assert class_aware_nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int)).size == 0


def test_far_field_region_geometry():
    # 640x360 tile, 416 input: 416 wide, the whole height, centred
    assert far_field_region(640, 360, 416, 0.5) == (112, 0, 416, 360)
    # 1280x720: a 416 square around the horizon row, clipped into the tile
    assert far_field_region(1280, 720, 416, 0.5) == (432, 152, 416, 416)
    assert far_field_region(1280, 720, 416, 0.0) == (432, 0, 416, 416)
    assert far_field_region(1280, 720, 416, 1.0) == (432, 304, 416, 416)
    assert far_field_region(400, 300, 416, 0.5) is None  # the tile fits: nothing gained


# -- a tiny constant YOLOX-shaped model: every box known -----------------------------------------
SIZE = 64  # 8x8 + 4x4 + 2x2 = 84 anchors


def constant_model(path, out_rows: np.ndarray, *, input_shape=(1, 3, SIZE, SIZE),
                   out_shape=None, name_in="images", name_out="output"):
    """An ONNX graph whose output is ``out_rows`` (+ 0 x the input): YOLOX's layout."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    out_rows = np.asarray(out_rows, np.float32)[None]
    const = numpy_helper.from_array(out_rows, "rows")
    zero = numpy_helper.from_array(np.array(0.0, np.float32), "zero")
    nodes = [helper.make_node("ReduceMean", [name_in], ["m"], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["rows", "z"], [name_out])]
    graph = helper.make_graph(
        nodes, "const_yolox",
        [helper.make_tensor_value_info(name_in, TensorProto.FLOAT, list(input_shape))],
        [helper.make_tensor_value_info(name_out, TensorProto.FLOAT,
                                       list(out_shape or out_rows.shape))],
        initializer=[const, zero])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def rows_with(*boxes, n_cls=80):
    out = np.zeros((84, 5 + n_cls), np.float32)
    for b in boxes:
        put_box(out, SIZE, *b)
    return out


def frame3(tile_wh=(160, 90), blank=()):
    imgs = [None if i in blank else np.full((tile_wh[1], tile_wh[0], 3), 90, np.uint8)
            for i in range(3)]
    return stitch(imgs, tile_wh, timestamp_s=1.5, frame_index=7)


def test_tiles_are_one_input_each_and_boxes_land_in_their_camera(tmp_path):
    # a car at model pixels (16..24, 16..24): tile 160x90 -> r = 0.4 -> (40..60, 40..60)
    m = constant_model(tmp_path / "c.onnx", rows_with((8, 20.0, 20.0, 8.0, 8.0, 2, 1.0, 0.9)))
    det = make_detector(f"yolox:{m}", DetectorConfig(score_threshold=0.5))
    assert isinstance(det, YoloxDetector) and det.size_px == SIZE
    assert det.providers[-1] == "CPUExecutionProvider"
    d = det.detect(frame3())
    assert len(d) == 3 and d.camera_id.tolist() == [0, 1, 2]
    for cam in range(3):
        np.testing.assert_allclose(d.xyxy[cam], [40 + 160 * cam, 40, 60 + 160 * cam, 60],
                                   atol=1e-3)
    assert d.class_name.tolist() == ["car"] * 3 and d.role.tolist() == ["vehicle"] * 3
    assert d.timestamp_s == 1.5 and d.frame_index == 7
    assert set(det.last_timings_ms) == {"preprocess", "detect", "postprocess"}
    # a blank tile (dropped camera) is not run at all
    d = det.detect(frame3(blank=(1,)))
    assert d.camera_id.tolist() == [0, 2]


def test_boxes_are_clipped_to_their_tile(tmp_path):
    # a box reaching past the tile's right edge at model x 52..68 -> tile 130..170 -> 130..160
    m = constant_model(tmp_path / "c.onnx", rows_with((16, 60.0, 20.0, 16.0, 8.0, 2, 1.0, 0.9)))
    d = make_detector(f"yolox:{m}").detect(frame3())
    assert d.xyxy[0, 2] == pytest.approx(160.0) and d.xyxy[1, 0] == pytest.approx(160 + 130.0)
    assert (d.xyxy[:, 2] <= np.array([160, 320, 480])).all()


def test_stitched_mode_is_one_input_assigned_to_cameras(tmp_path):
    # stitched 480x90 -> r = 64/480; a box at model x 30..34 -> 225..255 (centre camera 1)
    m = constant_model(tmp_path / "c.onnx", rows_with((8, 32.0, 8.0, 4.0, 4.0, 2, 1.0, 0.9)))
    d = make_detector(f"yolox:{m}", DetectorConfig(input_mode="stitched")).detect(frame3())
    assert len(d) == 1 and d.camera_id.tolist() == [1]
    np.testing.assert_allclose(d.xyxy[0], [225, 45, 255, 75], atol=1e-3)


def test_far_field_adds_distant_boxes_and_suppresses_duplicates(tmp_path):
    # tile 160x90, input 64: full tile r = 0.4; far field = the 64x64 crop at (48, 13), r = 1.
    # A (model 16..24) -> full tile (40..60, 40..60), far field (64..72, 29..37).
    # B (model 25.6..28.8, 11.6..14.8) -> full tile (64..72, 29..37): the same object as A's
    # far-field box -> one box; far field B -> (73.6..76.8, 24.6..27.8): only the far field sees it.
    rows = rows_with((8, 20.0, 20.0, 8.0, 8.0, 2, 1.0, 0.9),
                     (8, 27.2, 13.2, 3.2, 3.2, 2, 1.0, 0.8))
    m = constant_model(tmp_path / "c.onnx", rows)
    near = make_detector(f"yolox:{m}").detect(frame3())
    assert len(near) == 6  # A and B in each of 3 tiles
    det = make_detector(f"yolox:{m}", DetectorConfig(far_field=True))
    assert "far field" in det.describe()
    assert [r[5] for r in det.regions(frame3())] == [False, True] * 3
    d = det.detect(frame3())
    cam0 = d.xyxy[d.camera_id == 0]
    got = sorted(tuple(round(float(v), 1) for v in b) for b in cam0)
    assert got == [(40.0, 40.0, 60.0, 60.0), (64.0, 29.0, 72.0, 37.0), (73.6, 24.6, 76.8, 27.8)]
    # the merged duplicate keeps the higher score (A's 0.9 from the far field)
    dup = [i for i, b in enumerate(cam0) if abs(b[0] - 64.0) < 1e-3]
    assert d.score[d.camera_id == 0][dup[0]] == pytest.approx(0.9)
    assert len(d) == 9 and (d.camera_id.tolist().count(2) == 3)


def test_far_field_drops_boxes_cut_by_the_crop_edge(tmp_path):
    # a box touching the far-field crop's left edge (model x 0..8) inside the tile is a cut-off
    # object: dropped from the far field, kept from the full tile (0..20 at r = 0.4)
    rows = rows_with((8, 4.0, 20.0, 8.0, 8.0, 2, 1.0, 0.9))
    m = constant_model(tmp_path / "c.onnx", rows)
    d = make_detector(f"yolox:{m}", DetectorConfig(far_field=True)).detect(frame3())
    cam0 = d.xyxy[d.camera_id == 0]
    assert len(cam0) == 1
    np.testing.assert_allclose(cam0[0], [0, 40, 20, 60], atol=1e-3)


# -- class map ---------------------------------------------------------------------------------
def test_coco_roles():
    m_roles = dict(zip(COCO_CLASSES, make_roles()))
    assert {k for k, v in m_roles.items() if v == "vehicle"} == {"car", "truck", "bus",
                                                                 "motorcycle"}
    assert {k for k, v in m_roles.items() if v == "pedestrian"} == {"person", "bicycle"}
    assert {v for k, v in m_roles.items()
            if k not in ("car", "truck", "bus", "motorcycle", "person", "bicycle")} == {""}
    other = dict(zip(COCO_CLASSES, make_roles(DetectorConfig(keep_other_classes=True))))
    assert other["traffic light"] == "other" and other["stop sign"] == "other"
    # a list the user sets replaces the default for its role
    mine = dict(zip(COCO_CLASSES, make_roles(DetectorConfig(vehicle_classes=("car",)))))
    assert mine["car"] == "vehicle" and mine["truck"] == "" and mine["bicycle"] == "pedestrian"


_ROLE_MODEL = {}


def make_roles(cfg=DetectorConfig()):
    import tempfile
    from pathlib import Path

    if "path" not in _ROLE_MODEL:
        d = Path(tempfile.mkdtemp(prefix="vcas-yolox-"))
        _ROLE_MODEL["path"] = constant_model(d / "c.onnx", rows_with())
    return make_detector(f"yolox:{_ROLE_MODEL['path']}", cfg).class_roles


def test_roles_reach_the_detections_and_unmapped_classes_are_dropped(tmp_path):
    rows = rows_with((8, 20.0, 20.0, 8.0, 8.0, 1, 1.0, 0.9),  # bicycle
                     (16, 40.0, 40.0, 16.0, 16.0, 9, 1.0, 0.9))  # traffic light
    m = constant_model(tmp_path / "c.onnx", rows)
    d = make_detector(f"yolox:{m}").detect(frame3())
    assert d.class_name.tolist() == ["bicycle"] * 3 and d.role.tolist() == ["pedestrian"] * 3
    d = make_detector(f"yolox:{m}", DetectorConfig(keep_other_classes=True)).detect(frame3())
    assert sorted(set(zip(d.class_name.tolist(), d.role.tolist()))) == [
        ("bicycle", "pedestrian"), ("traffic light", "other")]


def test_other_class_counts_need_class_names(tmp_path):
    m = constant_model(tmp_path / "c.onnx", rows_with((8, 20.0, 20.0, 8.0, 8.0, 1, 1.0, 0.9),
                                                      n_cls=2))
    with pytest.raises(UserError, match="predicts 2 classes, not the 80 of COCO"):
        make_detector(f"yolox:{m}")
    with pytest.raises(UserError, match="class_names has 3"):
        make_detector(f"yolox:{m}", DetectorConfig(class_names=("a", "b", "c")))
    d = make_detector(f"yolox:{m}", DetectorConfig(class_names=("person", "car"))).detect(frame3())
    assert d.class_name.tolist() == ["car"] * 3 and d.role.tolist() == ["vehicle"] * 3


# -- bad files ---------------------------------------------------------------------------------
def one_line(exc_info) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg
    return msg


def test_missing_file_directory_and_junk_are_one_line(tmp_path):
    with pytest.raises(UserError, match="does not exist") as e:
        make_detector(f"yolox:{tmp_path / 'nope.onnx'}")
    one_line(e)
    with pytest.raises(UserError, match="is a directory") as e:
        make_detector(f"yolox:{tmp_path}")
    one_line(e)
    (tmp_path / "junk.onnx").write_bytes(b"not a model at all")
    with pytest.raises(UserError, match="cannot load .* as ONNX.*expects a YOLOX model") as e:
        make_detector(f"yolox:{tmp_path / 'junk.onnx'}")
    assert "[1, 3, S, S]" in one_line(e)
    with pytest.raises(UserError, match="needs a path"):
        make_detector("yolox:")
    assert parse_spec("yolox:m.onnx") == ("yolox", "m.onnx")


@pytest.mark.parametrize("kw", [
    dict(out_shape=(1, 100, 85), rows=np.zeros((100, 85))),  # wrong anchor count
    dict(input_shape=(1, 3, 64, 48)),  # not square
    dict(input_shape=(1, 3, 60, 60), rows=np.zeros((75, 85))),  # not a multiple of 32
    dict(input_shape=(1, 1, 64, 64)),  # not 3 channels
    dict(rows=np.zeros((84, 5))),  # no class scores
])
def test_models_of_another_layout_name_the_expected_one(tmp_path, kw):
    rows = kw.pop("rows", rows_with())
    m = constant_model(tmp_path / "x.onnx", rows, **kw)
    with pytest.raises(UserError, match="not a YOLOX model") as e:
        make_detector(f"yolox:{m}")
    msg = one_line(e)
    assert "expects input [1, 3, S, S]" in msg and "5 + classes" in msg


def test_an_rtdetr_style_model_is_refused(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    # RT-DETR's interface: pixel_values -> logits (B, Q, C) + pred_boxes (B, Q, 4)
    nodes = [helper.make_node("ReduceMean", ["pixel_values"], ["m"], keepdims=0, axes=[2, 3]),
             helper.make_node("Unsqueeze", ["m", "ax"], ["logits"]),
             helper.make_node("Identity", ["logits"], ["pred_boxes"])]
    g = helper.make_graph(nodes, "detr", [helper.make_tensor_value_info(
        "pixel_values", TensorProto.FLOAT, ["batch", 3, 64, 64])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["batch", 1, 3]),
         helper.make_tensor_value_info("pred_boxes", TensorProto.FLOAT, ["batch", 1, 3])],
        initializer=[onnx.numpy_helper.from_array(np.array([1], np.int64), "ax")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(tmp_path / "detr.onnx"))
    with pytest.raises(UserError, match="not a YOLOX model") as e:
        make_detector(f"yolox:{tmp_path / 'detr.onnx'}")
    assert "pixel_values" in one_line(e)


def test_input_size_must_fit_the_model(tmp_path):
    m = constant_model(tmp_path / "c.onnx", rows_with())
    with pytest.raises(UserError, match="fixed 64x64 input"):
        make_detector(f"yolox:{m}", DetectorConfig(input_size_px=416))


def test_cpu_provider_and_explicit_providers(tmp_path):
    m = constant_model(tmp_path / "c.onnx", rows_with())
    det = make_detector(f"yolox:{m}", DetectorConfig(device="cpu"))
    assert det.providers == ["CPUExecutionProvider"] and det.device == "cpu"
    with pytest.raises(UserError, match="not available"):
        make_detector(f"yolox:{m}", DetectorConfig(onnx_providers=("NoSuchExecutionProvider",)))


def test_doctor_knows_the_yolox_spec(tmp_path):
    from vcas.cli.doctor import check_model

    r = check_model(DetectorConfig(spec=f"yolox:{tmp_path / 'missing.onnx'}"))
    assert r.status == "FAIL" and "yolox file" in r.detail and "not found" in r.detail
    m = constant_model(tmp_path / "c.onnx", rows_with())
    r = check_model(DetectorConfig(spec=f"yolox:{m}"))
    assert r.status == "OK" and r.detail.startswith("yolox ")


def test_far_field_part_of_a_near_object_is_dropped(tmp_path):
    # tile 160x90, full tile r = 0.4, far field the 64x64 crop at (48, 13), r = 1.
    # A, a big car at model 8..40: full tile (20..100, 20..90 clipped); in the far field
    # (56..88, 21..53), inside the full-tile box: a part of it, dropped.
    # B, model (20..30, 20..40): far field (68..78, 33..53), inside A: a fragment, dropped.
    # C, a distant car at model (50..54, 4..8): far field (98..102, 17..21), outside A: kept.
    rows = rows_with((16, 24.0, 24.0, 32.0, 32.0, 2, 1.0, 0.9),
                     (8, 25.0, 30.0, 10.0, 20.0, 2, 1.0, 0.7),
                     (8, 52.0, 6.0, 4.0, 4.0, 2, 1.0, 0.6))
    m = constant_model(tmp_path / "c.onnx", rows)
    d = make_detector(f"yolox:{m}", DetectorConfig(far_field=True)).detect(frame3())
    got = sorted(tuple(round(float(v), 1) for v in b) for b in d.xyxy[d.camera_id == 0])
    # full tile: A, B (50..75, 50..90) and C (125..135, 10..20); far field: only C
    assert got == [(20.0, 20.0, 100.0, 90.0), (50.0, 50.0, 75.0, 90.0),
                   (98.0, 17.0, 102.0, 21.0), (125.0, 10.0, 135.0, 20.0)]


def test_a_dynamic_input_size_needs_input_size_px(tmp_path):
    m = constant_model(tmp_path / "d.onnx", rows_with(), input_shape=(1, 3, "h", "w"),
                       out_shape=(1, "a", 85))
    with pytest.raises(UserError, match="dynamic input size.*input_size_px"):
        make_detector(f"yolox:{m}")
    det = make_detector(f"yolox:{m}", DetectorConfig(input_size_px=64))
    assert det.size_px == 64 and len(det.detect(frame3())) == 0


def test_a_dynamic_batch_runs_the_tiles_as_one_batch(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    rows = rows_with((8, 20.0, 20.0, 8.0, 8.0, 2, 1.0, 0.9))[None].astype(np.float32)
    nodes = [helper.make_node("ReduceMean", ["images"], ["m"], keepdims=1, axes=[1, 2, 3]),
             helper.make_node("Squeeze", ["m", "ax"], ["m3"]),  # (B, 1, 1)
             helper.make_node("Mul", ["m3", "zero"], ["z"]),
             helper.make_node("Add", ["rows", "z"], ["output"])]  # (B, 84, 85)
    g = helper.make_graph(nodes, "dyn", [helper.make_tensor_value_info(
        "images", TensorProto.FLOAT, ["batch", 3, SIZE, SIZE])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, ["batch", 84, 85])],
        initializer=[numpy_helper.from_array(rows, "rows"),
                     numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
                     numpy_helper.from_array(np.array([3], np.int64), "ax")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(tmp_path / "dyn.onnx"))
    det = make_detector(f"yolox:{tmp_path / 'dyn.onnx'}")
    assert det.fixed_batch is None
    calls = []
    run = det.session.run
    det.session = type("S", (), {"run": lambda self, o, f: calls.append(len(f["images"]))
                                 or run(o, f)})()
    d = det.detect(frame3())
    assert calls == [3]  # one call for the three tiles
    np.testing.assert_allclose(d.xyxy[:, 0], [40, 200, 360], atol=1e-3)
