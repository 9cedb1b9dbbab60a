"""vcas.detect: the class map, the RT-DETR backends (torch and ONNX Runtime), replay and none.

No weights can be downloaded here: a tiny randomly initialised RT-DETR is built from a config,
saved with ``save_pretrained`` and loaded through ``make_detector("rtdetr:DIR")`` exactly like a
real checkpoint. A random model detects nothing meaningful, so these tests check shapes, types,
coordinate ranges, camera mapping and agreement with transformers' own pre/post-processing and
between the two backends, never what is detected.
"""
from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from vcas.config import AppConfig, build
from vcas.detect import (DetectorConfig, NoDetector, make_detector, normalize_label, parse_spec,
                         resolve_class_roles)
from vcas.detect.common import PreprocessConfig, decode_queries, preprocess_images
from vcas.detect.replay import ReplayDetector, ReplayWriter
from vcas.errors import ConfigError, UserError
from vcas.ingest import stitch
from vcas.types import Detections

LABELS = ("car", "truck", "bus", "motorcycle", "person", "Brake ON", "Brake OFF", "traffic light")
# Model input 64 px (RT-DETR takes any multiple of 32; small keeps these tests fast). It has
# 8x8 + 4x4 + 2x2 = 84 anchor positions, and with 84 queries the encoder's top-k keeps every one
# of them: torch and ONNX Runtime then decode the same query set, so a difference between them
# is a real export/numerics difference, not a different pick among the near-equal scores of a
# random model (which the two break differently).
SIZE, QUERIES = 64, 84

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    from vcas.detect.rtdetr import make_random_checkpoint

    return make_random_checkpoint(tmp_path_factory.mktemp("rtdetr") / "tiny", LABELS,
                                  input_size_px=SIZE, num_queries=QUERIES, seed=0)


@pytest.fixture(scope="session")
def tiny_onnx(tiny_ckpt, tmp_path_factory):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from vcas.detect.onnx import export_onnx

    return export_onnx(tiny_ckpt, tmp_path_factory.mktemp("onnx") / "tiny.onnx")


@pytest.fixture(scope="session")
def rtdetr(tiny_ckpt):
    return make_detector(f"rtdetr:{tiny_ckpt}", DetectorConfig(score_threshold=0.0, device="cpu"))


def scene(seed=0, blank=()):
    rng = np.random.default_rng(seed)
    imgs = []
    for i in range(3):
        img = np.full((720, 1280, 3), 90, np.uint8)
        for _ in range(6):  # a few bright rectangles: something to look at
            x, y = rng.integers(0, 1100), rng.integers(300, 650)
            img[y:y + 60, x:x + 150] = rng.integers(0, 256, 3)
        imgs.append(None if i in blank else img)
    return stitch(imgs, (640, 360), timestamp_s=4.2, frame_index=105)


# -- class map --------------------------------------------------------------------------------
COCO_PART = ["person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck",
             "boat", "traffic light", "dog"]


def test_default_class_map_on_coco_labels():
    roles = resolve_class_roles(COCO_PART)
    got = dict(zip(COCO_PART, roles))
    assert got["car"] == got["truck"] == got["bus"] == got["motorcycle"] == "vehicle"
    assert got["bicycle"] == got["train"] == "vehicle"
    assert got["person"] == "pedestrian"
    assert got["airplane"] == got["dog"] == got["traffic light"] == ""


def test_brake_light_labels_are_normalised():
    assert normalize_label("Brake ON") == "brake_on" and normalize_label(" brake-off ") == \
        "brake_off"
    assert resolve_class_roles(["Brake OFF", "Brake ON"]) == ("brake_off", "brake_on")


def test_explicit_class_lists_replace_the_defaults():
    cfg = DetectorConfig(vehicle_classes=("car",), pedestrian_classes=())
    roles = dict(zip(COCO_PART, resolve_class_roles(COCO_PART, cfg)))
    assert roles["car"] == "vehicle" and roles["truck"] == "" and roles["person"] == ""
    cfg = DetectorConfig(vehicle_classes=("car", "truck"), keep_other_classes=True)
    roles = dict(zip(COCO_PART, resolve_class_roles(COCO_PART, cfg)))
    assert roles["truck"] == "vehicle" and roles["dog"] == "other" and roles["person"] == \
        "pedestrian"


def test_class_map_naming_a_missing_class_lists_the_model_labels():
    with pytest.raises(UserError) as e:
        resolve_class_roles(COCO_PART, DetectorConfig(brake_on_classes=("brake_on",)))
    msg = str(e.value)
    assert "brake_on_classes names 'brake_on'" in msg and "\n" not in msg
    assert "person, bicycle, car" in msg


def test_class_map_conflicts_and_nothing_mapped_are_errors():
    with pytest.raises(UserError, match="both"):
        resolve_class_roles(["car"], DetectorConfig(vehicle_classes=("car",),
                                                    pedestrian_classes=("car",)))
    with pytest.raises(UserError, match="none of the model's labels"):
        resolve_class_roles(["LABEL_0", "LABEL_1"])


def test_detector_config_from_toml_table():
    cfg = build(DetectorConfig, {"spec": "onnx:m.onnx", "vehicle_classes": ["car", "van"],
                                 "input_mode": "stitched", "detect_every_n_frames": 2},
                where="detector", source="x.toml")
    assert cfg.vehicle_classes == ("car", "van") and cfg.pedestrian_classes is None
    assert cfg.input_mode == "stitched" and cfg.detect_every_n_frames == 2
    with pytest.raises(ConfigError, match=r"\[detector\] unknown key 'score_treshold'.*score_threshold"):
        build(DetectorConfig, {"score_treshold": 0.3}, where="detector", source="x.toml")
    with pytest.raises(ConfigError, match="input_mode"):
        build(DetectorConfig, {"input_mode": "mosaic"}, where="detector", source="x.toml")
    with pytest.raises(ConfigError, match="detect_every_n_frames"):
        build(DetectorConfig, {"detect_every_n_frames": 0}, where="detector", source="x.toml")
    assert AppConfig().detector == DetectorConfig()  # every field defaulted


# -- spec parsing / none ----------------------------------------------------------------------
def test_parse_spec(tmp_path):
    assert parse_spec("rtdetr:/models/x") == ("rtdetr", "/models/x")
    assert parse_spec("none") == ("none", "")
    assert parse_spec("model.onnx") == ("onnx", "model.onnx")
    assert parse_spec("dets.jsonl") == ("replay", "dets.jsonl")
    assert parse_spec(str(tmp_path)) == ("rtdetr", str(tmp_path))
    for bad in ("yolo:x", "", "nothing-here"):
        with pytest.raises(UserError):
            parse_spec(bad)
    with pytest.raises(UserError, match="needs a path"):
        make_detector("onnx:")
    with pytest.raises(UserError, match="no argument"):
        make_detector("none:x")


def test_none_detector_detects_nothing_with_stamps():
    d = make_detector("none")
    assert isinstance(d, NoDetector)
    out = d.detect(scene())
    assert len(out) == 0 and (out.timestamp_s, out.frame_index) == (4.2, 105)
    assert "detect" in d.last_timings_ms


# -- pre/post-processing against transformers -------------------------------------------------
def test_preprocessing_matches_rtdetr_image_processor():
    import transformers

    proc_cls = getattr(transformers, "RTDetrImageProcessorPil", transformers.RTDetrImageProcessor)
    proc = proc_cls()  # RT-DETR defaults: 640x640, rescale 1/255, no normalisation
    f = scene(3)
    pre = PreprocessConfig()
    for crop, tol in ((f.image[:, 640:1280], 0.001), (f.image, 0.004)):  # tile, stitched
        ours = preprocess_images([crop], pre)
        ref = proc(images=np.ascontiguousarray(crop[:, :, ::-1]), return_tensors="np")
        ref = np.asarray(ref["pixel_values"])
        assert ours.shape == ref.shape == (1, 3, 640, 640) and ours.dtype == np.float32
        assert np.abs(ours - ref).mean() < tol
    norm = PreprocessConfig(do_normalize=True)
    ours = preprocess_images([f.image[:, :640]], norm)
    ref = proc(images=np.ascontiguousarray(f.image[:, :640, ::-1]), do_normalize=True,
               return_tensors="np")["pixel_values"]
    assert np.abs(ours - np.asarray(ref)).mean() < 0.005


def test_decode_matches_post_process_object_detection():
    import transformers

    proc = getattr(transformers, "RTDetrImageProcessorPil", transformers.RTDetrImageProcessor)()
    g = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 30, 5, generator=g) * 3
    boxes = torch.rand(2, 30, 4, generator=g) * 0.5 + 0.1
    sizes = [(360, 640), (360, 1920)]  # (h, w) as transformers wants them

    class Out:
        pass

    o = Out()
    o.logits, o.pred_boxes = logits, boxes
    ref = proc.post_process_object_detection(o, threshold=0.0, target_sizes=sizes)
    ours = decode_queries(logits.numpy(), boxes.numpy(), [(w, h) for h, w in sizes])
    for (scores, labels, xyxy), r in zip(ours, ref):
        np.testing.assert_allclose(scores, r["scores"].numpy(), rtol=1e-5)
        np.testing.assert_array_equal(labels, r["labels"].numpy())
        np.testing.assert_allclose(xyxy, r["boxes"].numpy(), rtol=1e-5, atol=1e-3)
    capped = decode_queries(logits.numpy(), boxes.numpy(), [(640, 360)] * 2, max_detections=7)
    assert all(len(s) == 7 and (np.diff(s) <= 0).all() for s, _, _ in capped)


# -- RT-DETR through make_detector ------------------------------------------------------------
def test_rtdetr_loads_like_a_real_checkpoint(rtdetr, tiny_ckpt):
    assert type(rtdetr.model).__name__ == "RTDetrForObjectDetection"
    assert rtdetr.class_names == LABELS
    assert rtdetr.class_roles == ("vehicle",) * 4 + ("pedestrian", "brake_on", "brake_off", "")
    assert rtdetr.device == "cpu" and not rtdetr.half
    assert (rtdetr.pre.width_px, rtdetr.pre.height_px) == (SIZE, SIZE)
    assert "rt_detr" in rtdetr.describe()
    assert sorted(p.name for p in tiny_ckpt.iterdir()) == [
        "config.json", "model.safetensors", "preprocessor_config.json"]


def test_rtdetr_tiles_mode_output_contract(rtdetr):
    f = scene(1, blank=(2,))
    out = rtdetr.detect(f)
    assert isinstance(out, Detections)
    assert (out.timestamp_s, out.frame_index) == (4.2, 105)
    assert out.xyxy.dtype == np.float64 and out.camera_id.dtype == np.int64
    assert set(out.camera_id) <= {0, 1}  # the blank right tile is not fed to the model
    assert len(out) > 0  # threshold 0: the random model's top queries come through
    for cam in (0, 1):
        sub = out[out.camera_id == cam]
        assert len(sub) <= rtdetr.config.max_detections_per_image
        assert (sub.xyxy[:, 0::2] >= cam * 640).all() and (sub.xyxy[:, 0::2] <= cam * 640 + 640).all()
    assert (out.xyxy[:, 1::2] >= 0).all() and (out.xyxy[:, 1::2] <= 360).all()
    assert (out.xyxy[:, 2:] > out.xyxy[:, :2]).all()
    # only mapped classes survive ("traffic light" has no role), names agree with ids, and the
    # brake-light classes come out under the names vcas.brakelight expects
    assert "traffic light" not in set(out.class_name)
    canonical = {"Brake ON": "brake_on", "Brake OFF": "brake_off"}
    assert all(canonical.get(LABELS[i], LABELS[i]) == n
               for i, n in zip(out.class_id, out.class_name))
    assert set(out.class_name) <= {"car", "truck", "bus", "motorcycle", "person", "brake_on",
                                   "brake_off"}
    tm = rtdetr.last_timings_ms
    assert set(tm) == {"preprocess", "detect", "postprocess"} and all(v >= 0 for v in tm.values())


def test_rtdetr_agrees_with_the_transformers_way(tiny_ckpt, monkeypatch):
    """detect() == RTDetrImageProcessor + model + post_process_object_detection on the same
    pixels: the whole chain after the resize (batching, decoding, threshold, tile offset, class
    filter). The resize itself is compared with the processor's in the preprocessing test."""
    import transformers

    import vcas.detect.common as common

    proc = getattr(transformers, "RTDetrImageProcessorPil",
                   transformers.RTDetrImageProcessor).from_pretrained(str(tiny_ckpt))
    img = scene(2).image[:, 640:1280].copy()
    f = stitch([None, img, None], (640, 360), 1.0, 3)  # only the centre tile reaches the model
    px = proc(images=img[:, :, ::-1].copy(), return_tensors="pt")["pixel_values"]
    det = make_detector(f"rtdetr:{tiny_ckpt}", DetectorConfig(score_threshold=0.3, device="cpu"))
    with torch.inference_mode():
        o = det.model(pixel_values=px)
    ref = proc.post_process_object_detection(o, threshold=0.3, target_sizes=[(360, 640)])[0]
    keep = np.array([LABELS[i] != "traffic light" for i in ref["labels"].numpy()], bool)
    monkeypatch.setattr(common, "preprocess_images", lambda crops, pre, out=None: px.numpy())
    ours = det.detect(f)
    assert len(ours) == keep.sum() > 0 and set(ours.camera_id) == {1}
    np.testing.assert_allclose(ours.score, ref["scores"].numpy()[keep], rtol=1e-5)
    np.testing.assert_array_equal(ours.class_id, ref["labels"].numpy()[keep])
    ref_boxes = ref["boxes"].numpy()[keep].clip(0, [640, 360, 640, 360]) + [640, 0, 640, 0]
    np.testing.assert_allclose(ours.xyxy, ref_boxes, atol=1e-3)


def test_rtdetr_stitched_mode_maps_boxes_to_cameras(tiny_ckpt):
    det = make_detector(f"rtdetr:{tiny_ckpt}", DetectorConfig(score_threshold=0.0, device="cpu",
                                                              input_mode="stitched"))
    f = scene(4)
    out = det.detect(f)
    assert len(out) > 0
    cx = (out.xyxy[:, 0] + out.xyxy[:, 2]) / 2
    np.testing.assert_array_equal(out.camera_id, (cx // 640).astype(int))
    for cam in range(3):  # clipped to the camera the centre is in
        sub = out.xyxy[out.camera_id == cam]
        assert (sub[:, 0] >= cam * 640).all() and (sub[:, 2] <= cam * 640 + 640).all()


def test_rtdetr_v2_is_chosen_from_the_config(tmp_path):
    from vcas.detect.rtdetr import make_random_checkpoint

    d = make_random_checkpoint(tmp_path / "v2", ("car", "person"), model_type="rt_detr_v2",
                               input_size_px=96)
    det = make_detector(f"rtdetr:{d}", DetectorConfig(score_threshold=0.0, device="cpu"))
    assert type(det.model).__name__ == "RTDetrV2ForObjectDetection"
    out = det.detect(scene(5))
    assert set(out.camera_id) <= {0, 1, 2} and set(out.class_name) <= {"car", "person"}


def test_rtdetr_checkpoint_errors_are_one_line(tmp_path, tiny_ckpt):
    def err(spec, cfg=DetectorConfig(device="cpu")):
        with pytest.raises(UserError) as e:
            make_detector(spec, cfg)
        assert "\n" not in str(e.value)
        return str(e.value)

    assert "does not exist" in err(f"rtdetr:{tmp_path / 'nope'}")
    (tmp_path / "f.bin").write_bytes(b"x")
    assert "is a file" in err(f"rtdetr:{tmp_path / 'f.bin'}")
    (tmp_path / "empty").mkdir()
    assert "has no config.json" in err(f"rtdetr:{tmp_path / 'empty'}")
    (tmp_path / "detr").mkdir()
    (tmp_path / "detr" / "config.json").write_text(json.dumps({"model_type": "detr"}))
    assert "'detr' model" in err(f"rtdetr:{tmp_path / 'detr'}")
    (tmp_path / "noweights").mkdir()
    shutil.copy(tiny_ckpt / "config.json", tmp_path / "noweights" / "config.json")
    assert "no weights" in err(f"rtdetr:{tmp_path / 'noweights'}")
    (tmp_path / "badjson").mkdir()
    (tmp_path / "badjson" / "config.json").write_text("{not json")
    assert "not valid JSON" in err(f"rtdetr:{tmp_path / 'badjson'}")
    msg = err(f"rtdetr:{tiny_ckpt}", DetectorConfig(device="cpu", vehicle_classes=("van",)))
    assert "'van'" in msg and "car, truck, bus" in msg
    if not torch.cuda.is_available():
        assert "no CUDA" in err(f"rtdetr:{tiny_ckpt}", DetectorConfig(device="cuda"))


# -- ONNX Runtime -----------------------------------------------------------------------------
def _as_rows(logits, boxes):
    return np.concatenate([logits, boxes], axis=-1)


def assert_same_query_set(a, b, atol):
    """Every query of one backend has a twin in the other (queries are a set: on near-equal
    scores top-k may order them differently)."""
    for x, y in ((a, b), (b, a)):
        d = np.abs(x[:, :, None, :] - y[:, None, :, :]).max(-1).min(-1)
        assert d.max() < atol, d.max()


def test_onnx_and_torch_agree_on_raw_outputs(tiny_ckpt, tiny_onnx):
    cfg = DetectorConfig(score_threshold=0.0, device="cpu", max_detections_per_image=40)
    torch_det = make_detector(f"rtdetr:{tiny_ckpt}", cfg)
    onnx_det = make_detector(f"onnx:{tiny_onnx}", cfg)
    assert onnx_det.providers[-1] == "CPUExecutionProvider"
    assert onnx_det.class_names == LABELS  # labels travel in the ONNX metadata
    assert onnx_det.pre == torch_det.pre  # and so does the preprocessing
    f = scene(6)
    crops = [f.image[:, i * 640:(i + 1) * 640] for i in range(3)]
    for batch in (crops[:1], crops):  # dynamic batch: 1 and 3 tiles
        x = preprocess_images(batch, torch_det.pre)
        lt, bt = torch_det.forward_raw(x)
        lo, bo = onnx_det.forward_raw(x)
        assert lo.shape == lt.shape == (len(batch), QUERIES, len(LABELS))
        assert bo.shape == bt.shape == (len(batch), QUERIES, 4)
        assert ((bo >= 0) & (bo <= 1)).all()  # normalised cx, cy, w, h
        assert_same_query_set(_as_rows(lt, bt), _as_rows(lo, bo), atol=1e-3)
    dt, do = torch_det.detect(f), onnx_det.detect(f)
    assert len(dt) == len(do) > 0
    np.testing.assert_allclose(np.sort(dt.score), np.sort(do.score), atol=1e-4)
    for cam in range(3):
        assert (dt.camera_id == cam).sum() == (do.camera_id == cam).sum()


def test_onnx_without_metadata_needs_class_names(tiny_onnx, tmp_path):
    import onnx

    m = onnx.load(str(tiny_onnx))
    del m.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(m, str(bare))
    with pytest.raises(UserError, match="carries no class labels"):
        make_detector(f"onnx:{bare}")
    with pytest.raises(UserError, match="predicts 8 classes but 2 labels"):
        make_detector(f"onnx:{bare}", DetectorConfig(class_names=("car", "bus")))
    det = make_detector(f"onnx:{bare}", DetectorConfig(class_names=LABELS, score_threshold=0.0))
    assert det.pre.width_px == SIZE  # the graph's fixed input size
    assert len(det.detect(scene(7))) > 0
    with pytest.raises(UserError, match="does not exist"):
        make_detector(f"onnx:{tmp_path / 'missing.onnx'}")
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(UserError, match="cannot load ONNX model"):
        make_detector(f"onnx:{tmp_path / 'junk.onnx'}")


def test_onnx_provider_choice():
    from vcas.detect.onnx import choose_providers

    allp = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert choose_providers(allp[::-1]) == allp  # preference order, not the build's order
    assert choose_providers(["CPUExecutionProvider", "AzureExecutionProvider"]) == \
        ["CPUExecutionProvider"]
    assert choose_providers(allp, device="cpu") == ["CPUExecutionProvider"]
    assert choose_providers(allp, ("CUDAExecutionProvider",)) == ["CUDAExecutionProvider"]
    with pytest.raises(UserError, match="not available"):
        choose_providers(["CPUExecutionProvider"], ("TensorrtExecutionProvider",))
    with pytest.raises(UserError, match="no CUDA or TensorRT"):
        choose_providers(["CPUExecutionProvider"], device="cuda")


# -- replay -----------------------------------------------------------------------------------
def test_replay_round_trip_with_the_writer(tmp_path):
    f = scene()
    d0 = Detections([[10, 20, 110, 90], [700, 30, 760, 80]], [0.9, 0.55], [0, 4],
                    ["car", "person"], [0, 1], 0.0, 0)
    d2 = Detections([[1300, 10, 1400, 100]], [0.7], [1], ["truck"], [2], 0.08, 2)
    path = tmp_path / "dets.jsonl"
    with ReplayWriter(path) as w:
        w.write(d0)
        w.write(d2)
    det = make_detector(f"replay:{path}", DetectorConfig(score_threshold=0.5))
    assert isinstance(det, ReplayDetector) and det.class_names == ("car", "person", "truck")
    f0 = stitch([None] * 3, (640, 360), 0.0, 0)
    out = det.detect(f0)
    np.testing.assert_allclose(out.xyxy, d0.xyxy)
    assert list(out.class_name) == ["car", "person"] and list(out.camera_id) == [0, 1]
    assert list(out.class_id) == [0, 4]
    f1 = stitch([None] * 3, (640, 360), 0.04, 1)
    assert len(det.detect(f1)) == 0 and det.missing_frames == 1
    f2 = stitch([None] * 3, (640, 360), 7.5, 2)
    out2 = det.detect(f2)
    assert list(out2.class_name) == ["truck"] and out2.timestamp_s == 7.5  # the frame's time
    assert len(make_detector(f"replay:{path}", DetectorConfig(score_threshold=0.8))
               .detect(f0)) == 1  # the threshold applies to replays too
    del f


def test_replay_assigns_missing_or_impossible_camera_ids(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_text("# hand-made\n\n" + json.dumps({
        "frame_index": 0, "boxes": [[700, 0, 760, 50], [10, 0, 20, 5]], "scores": [0.9, 0.9],
        "class_names": ["car", "car"]}) + "\n" + json.dumps({
            "frame_index": 1, "boxes": [[1300, 0, 1310, 5]], "scores": [0.9],
            "class_names": ["bus"], "camera_ids": [7]}) + "\n")
    det = make_detector(f"replay:{p}")
    f = stitch([None] * 3, (640, 360), 0.0, 0)
    assert sorted(det.detect(f).camera_id) == [0, 1]
    f1 = stitch([None] * 3, (640, 360), 0.0, 1)
    assert list(det.detect(f1).camera_id) == [2]


@pytest.mark.parametrize("line, match", [
    ("{not json", "not valid JSON"),
    ('{"boxes": [], "scores": [], "class_names": []}', "missing 'frame_index'"),
    ('{"frame_index": -1, "boxes": [], "scores": [], "class_names": []}', "frame_index"),
    ('{"frame_index": 0, "boxes": [[0,0,1,1]], "scores": [], "class_names": ["car"]}',
     "'scores' must be a list with one entry per box"),
    ('{"frame_index": 0, "boxes": [[5,0,1,1]], "scores": [0.5], "class_names": ["car"]}',
     "x1 <= x2"),
    ('{"frame_index": 0, "boxes": [[0,0,1,1]], "scores": [1.5], "class_names": ["car"]}',
     r"\[0, 1\]"),
    ('{"frame_index": 0, "boxes": [[0,0,1]], "scores": [0.5], "class_names": ["car"]}',
     "reshape"),
    ('{"frame_index": 0, "boxes": [], "scores": [], "class_names": [], "timestamp_s": "x"}',
     "timestamp_s"),
    ('[1, 2]', "JSON object"),
])
def test_replay_schema_errors_name_file_and_line(tmp_path, line, match):
    p = tmp_path / "bad.jsonl"
    p.write_text('{"frame_index": 0, "boxes": [], "scores": [], "class_names": []}\n' + line + "\n")
    with pytest.raises(UserError, match=match) as e:
        make_detector(f"replay:{p}")
    assert f"{p}:2:" in str(e.value)


def test_replay_duplicate_frame_and_missing_file(tmp_path):
    p = tmp_path / "dup.jsonl"
    rec = '{"frame_index": 3, "boxes": [], "scores": [], "class_names": []}\n'
    p.write_text(rec * 2)
    with pytest.raises(UserError, match="frame_index 3 appears twice"):
        make_detector(f"replay:{p}")
    with pytest.raises(UserError, match="does not exist"):
        make_detector(f"replay:{tmp_path / 'none.jsonl'}")


# -- the class map applies to every backend (replay included) --------------------------------
def _replay_file(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def _rec(k, names, ids=None):
    n = len(names)
    r = {"frame_index": k, "boxes": [[100 + 50 * i, 100, 140 + 50 * i, 140] for i in range(n)],
         "scores": [0.9] * n, "class_names": list(names), "camera_ids": [0] * n}
    if ids is not None:
        r["class_ids"] = list(ids)
    return r


def test_replay_applies_the_class_map_like_a_model(tmp_path, caplog):
    """A box labelled "traffic light" must not reach tracking and risk from a replay either
    (it reached confidence 1.0 with both scorers before)."""
    p = _replay_file(tmp_path / "r.jsonl", [
        _rec(0, ["car", "traffic light", "Brake ON", "person"], ids=[2, 9, 0, 0])])
    f = stitch([None] * 3, (640, 360), 0.0, 0)
    det = make_detector(f"replay:{p}")
    assert det.class_roles == ("vehicle", "", "brake_on", "pedestrian")
    out = det.detect(f)
    assert list(out.class_name) == ["car", "brake_on", "person"]  # brake lights: canonical
    assert list(out.role) == ["vehicle", "brake_on", "pedestrian"]
    assert list(out.class_id) == [2, 0, 0]  # a recording's own class ids are kept
    kept = make_detector(f"replay:{p}", DetectorConfig(keep_other_classes=True)).detect(f)
    assert list(kept.class_name) == ["car", "traffic light", "brake_on", "person"]
    assert list(kept.role) == ["vehicle", "other", "brake_on", "pedestrian"]
    # an explicit list replaces the default for its role, as for a model
    only_bus = make_detector(f"replay:{p}", DetectorConfig(vehicle_classes=("traffic light",)))
    assert list(only_bus.detect(f).role) == ["vehicle", "brake_on", "pedestrian"]
    assert list(only_bus.detect(f).class_name) == ["traffic light", "brake_on", "person"]
    # a label named in the config that the recording never holds: one warning line, not silent
    with caplog.at_level(logging.WARNING, logger="vcas.detect"):
        vans = make_detector(f"replay:{p}", DetectorConfig(vehicle_classes=("car", "van")))
    assert [r.getMessage() for r in caplog.records if "'van'" in r.getMessage()] == [
        f"detector: vehicle_classes names 'van' but the replay '{p}' has no such class; its "
        "labels are: car, traffic light, Brake ON, person"]
    assert list(vans.detect(f).class_name) == ["car", "brake_on", "person"]


def test_replay_class_map_errors_are_one_line(tmp_path):
    cars = _replay_file(tmp_path / "cars.jsonl", [_rec(0, ["car"]), _rec(1, ["car"])])
    with pytest.raises(UserError) as e:  # was silently ignored: every box played as a vehicle
        make_detector(f"replay:{cars}", DetectorConfig(vehicle_classes=("van",)))
    assert "vehicle_classes names 'van'" in str(e.value) and "\n" not in str(e.value)
    lights = _replay_file(tmp_path / "tl.jsonl", [_rec(0, ["traffic light"])])
    with pytest.raises(UserError, match=r"none of the labels of the replay .* \(traffic light\)"):
        make_detector(f"replay:{lights}")
    det = make_detector(f"replay:{lights}", DetectorConfig(keep_other_classes=True))
    assert list(det.detect(stitch([None], (640, 360), 0.0, 0)).role) == ["other"]
    empty = _replay_file(tmp_path / "empty.jsonl", [_rec(0, [])])
    assert len(make_detector(f"replay:{empty}").detect(stitch([None], (640, 360), 0.0, 0))) == 0


def test_replay_in_another_layout_warns_once_and_counts(tmp_path, caplog):
    """Recorded against three cameras, played against one: every box lies outside the frame."""
    p = _replay_file(tmp_path / "r3.jsonl", [
        {"frame_index": k, "boxes": [[1300, 100, 1400, 180]], "scores": [0.9],
         "class_names": ["car"], "camera_ids": [2]} for k in range(3)])
    det = make_detector(f"replay:{p}")
    with caplog.at_level(logging.WARNING, logger="vcas.detect"):
        outs = [det.detect(stitch([None], (640, 360), k / 25, k)) for k in range(3)]
    assert all(len(o) == 0 for o in outs)
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "1 of 1 box(es) of frame 0 lie outside the 640x360 frame" in msgs[0]
    assert "more cameras or another tile size" in msgs[0]
    assert det.outside_boxes == 3 and "3 boxes outside the frame dropped" in det.describe()
    # played against the layout it was recorded in: nothing is dropped
    det3 = make_detector(f"replay:{p}")
    assert len(det3.detect(stitch([None] * 3, (640, 360), 0.0, 0))) == 1
    assert det3.outside_boxes == 0


def test_model_detections_carry_their_roles(rtdetr):
    out = rtdetr.detect(scene(2))
    assert len(out) > 0
    assert "traffic light" not in set(out.class_name)  # no role: dropped by the class map
    expect = {"car": "vehicle", "truck": "vehicle", "bus": "vehicle", "motorcycle": "vehicle",
              "person": "pedestrian", "brake_on": "brake_on", "brake_off": "brake_off"}
    assert [expect[n] for n in out.class_name] == list(out.role)


def test_rtdetr_damaged_weights_are_one_line_naming_the_directory(tmp_path, tiny_ckpt):
    """A truncated model.safetensors raised safetensors' SafetensorError as a traceback."""
    weights = (tiny_ckpt / "model.safetensors").read_bytes()
    for name, data in (("half", weights[: len(weights) // 2]), ("header", weights[:100]),
                       ("zero", b"")):
        d = tmp_path / name
        shutil.copytree(tiny_ckpt, d)
        (d / "model.safetensors").write_bytes(data)
        with pytest.raises(UserError) as e:
            make_detector(f"rtdetr:{d}", DetectorConfig(device="cpu"))
        msg = str(e.value)
        assert "\n" not in msg and f"cannot load checkpoint '{d}'" in msg, msg
    bad_cfg = tmp_path / "badcfg"
    shutil.copytree(tiny_ckpt, bad_cfg)
    cfg = json.loads((bad_cfg / "config.json").read_text())
    cfg["d_model"] = "wide"
    (bad_cfg / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError, match=f"cannot load checkpoint '{bad_cfg}'") as e:
        make_detector(f"rtdetr:{bad_cfg}", DetectorConfig(device="cpu"))
    assert "\n" not in str(e.value)
