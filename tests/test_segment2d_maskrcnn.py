"""The learned segmenter: RGB-D feature-fusion Mask R-CNN, its training, checkpoints and CLI.

Models here are small (ResNet-18 trunks, narrow heads) and start from scratch (``weights=None``:
nothing is downloaded). One model is trained once for the module on two 96x96 images of two red
discs each and must then find every disc (mask IoU >= 0.5): a network that does not learn, a
broken target encoding or a wrong input layout fails it. Needs torch and torchvision (the
``train`` extra); skipped without them.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")

from pomona.cli.main import main  # noqa: E402
from pomona.errors import InputError  # noqa: E402
from pomona.io.rgbd import write_color_png, write_depth_png, write_intrinsics  # noqa: E402
from pomona.segment2d import make_segmenter  # noqa: E402
from pomona.segment2d.maskrcnn import (  # noqa: E402
    MaskRCNNConfig,
    MaskRCNNSegmenter,
    build_model,
    depth_jet,
    load_checkpoint,
    model_input,
)
from pomona.segment2d.train import (  # noqa: E402
    TrainConfig,
    load_samples,
    train_maskrcnn,
)

TINY = MaskRCNNConfig(
    backbone="resnet18",
    fpn_channels=32,
    mask_head_channels=32,
    box_head_features=128,
    anchor_sizes=(8, 16, 32, 64, 128),
)
SIDE = 96


def _write_sequence(root: Path, n: int = 2, seed: int = 0) -> list[tuple]:
    """A pomona sequence folder of ``n`` SIDE x SIDE frames, two red discs (1.0 m) on a noisy
    green background (1.5 m) each; returns (colour, depth, [disc masks]) per frame."""
    from pomona.camera import CameraIntrinsics

    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics(fx=100.0, fy=100.0, cx=SIDE / 2, cy=SIDE / 2, width=SIDE, height=SIDE)
    root.mkdir(parents=True, exist_ok=True)
    write_intrinsics(root, cam, depth_scale=1000.0)
    out = []
    yy, xx = np.mgrid[:SIDE, :SIDE]
    for k in range(n):
        img = np.zeros((SIDE, SIDE, 3), np.uint8)
        img[..., 0] = rng.integers(0, 60, (SIDE, SIDE))
        img[..., 1] = rng.integers(60, 140, (SIDE, SIDE))
        depth = np.full((SIDE, SIDE), 1.5, np.float32)
        ids = np.zeros((SIDE, SIDE), np.uint16)
        for j, (cx, cy, r) in enumerate([(28 + 8 * k, 30, 13), (66, 62 - 6 * k, 16)], start=1):
            disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
            img[disc] = (200, 30, 30)
            depth[disc] = 1.0
            ids[disc] = j
        name = f"frame_{k:05d}"
        write_color_png(root / "color" / f"{name}.png", img)
        write_depth_png(root / "depth" / f"{name}.png", depth)
        (root / "instances").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "instances" / f"{name}.png"), ids)
        out.append((img, depth, [ids == 1, ids == 2]))
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("mrcnn")
    frames = _write_sequence(root / "seq")
    cfg = TrainConfig(
        iterations=60, batch=2, crop=SIDE, lr=0.01, warmup=10, checkpoint_every=30, threads=2
    )
    path = train_maskrcnn(
        load_samples([root / "seq"]), root / "model", model_config=TINY, config=cfg
    )
    return root, path, frames


def test_depth_jet_maps_the_range_and_blacks_out_missing_depth():
    d = np.array([[0.3, 3.0, 1.65, 0.0], [np.nan, 10.0, 0.1, 2.0]])
    jet = depth_jet(d, d.shape, (0.3, 3.0))
    assert jet.shape == (2, 4, 3) and jet.dtype == np.uint8
    near, far = jet[0, 0], jet[0, 1]
    assert near[2] > 100 and near[0] < 50  # blue end
    assert far[0] > 100 and far[2] < 50  # red end
    assert (jet[0, 3] == 0).all() and (jet[1, 0] == 0).all()  # missing: black
    assert (jet[1, 1] == far).all() and (jet[1, 2] == near).all()  # clipped to the range
    assert (depth_jet(None, (3, 5), (0.3, 3.0)) == 0).all()
    with pytest.raises(InputError, match="differ"):
        depth_jet(np.ones((3, 4)), (3, 5), (0.3, 3.0))


def test_config_is_checked():
    with pytest.raises(InputError, match="backbone"):
        MaskRCNNConfig(backbone="vgg")
    with pytest.raises(InputError, match="depth_range_m"):
        MaskRCNNConfig(depth_range_m=(2.0, 1.0))
    with pytest.raises(InputError, match="unknown"):
        MaskRCNNConfig.from_dict({"backbone": "resnet18", "wings": 2})
    with pytest.raises(InputError, match="crop"):
        TrainConfig(crop=10)


def test_model_input_layout_and_untrained_forward():
    color = np.zeros((40, 56, 3), np.uint8)
    color[..., 0] = 255
    x = model_input(color, np.full((40, 56), 1.0), TINY)
    assert tuple(x.shape) == (6, 40, 56) and x.dtype == torch.float32
    assert float(x[0].min()) == 1.0 and float(x[1].max()) == 0.0  # RGB in [0, 1], first
    rgb_only = MaskRCNNConfig(backbone="resnet18", use_depth=False, fpn_channels=32)
    assert tuple(model_input(color, None, rgb_only).shape) == (3, 40, 56)
    model = build_model(TINY).eval()
    with torch.inference_mode():
        out = model([x])[0]
    assert set(out) >= {"boxes", "scores", "masks", "labels"}


def test_trained_model_finds_every_disc(trained):
    _root, path, frames = trained
    seg = make_segmenter("maskrcnn", weights=str(path))
    assert isinstance(seg, MaskRCNNSegmenter)
    for img, depth, discs in frames:
        found = seg.segment(img, depth)
        assert found, "nothing found"
        assert [f.score for f in found] == sorted((f.score for f in found), reverse=True)
        for disc in discs:
            iou = max((f.mask & disc).sum() / (f.mask | disc).sum() for f in found)
            assert iou >= 0.5, iou
        # Every detection lies on a disc, not on the leaves.
        on_disc = [(f.mask & (discs[0] | discs[1])).sum() / f.mask.sum() for f in found]
        assert min(on_disc) > 0.5


def test_combined_segmenter_keeps_one_instance_per_disc(trained):
    _root, path, frames = trained
    seg = make_segmenter("color+maskrcnn", weights=str(path), seed=0)
    for img, depth, discs in frames:
        found = seg.segment(img, depth)
        for disc in discs:
            same = [f for f in found if (f.mask & disc).sum() >= 0.5 * (f.mask | disc).sum()]
            assert len(same) == 1  # found once, by colour or by the network, not twice
    with pytest.raises(InputError, match="iou"):
        make_segmenter("color+maskrcnn", weights=str(path), iou=0.0)


def test_resumed_training_ends_where_an_uninterrupted_one_does(trained, tmp_path):
    root, _path, _frames = trained
    samples = load_samples([root / "seq"])
    cfg = TrainConfig(iterations=4, batch=1, crop=64, warmup=2, checkpoint_every=2, threads=1)
    straight = train_maskrcnn(samples, tmp_path / "a", model_config=TINY, config=cfg)
    first = TrainConfig(**{**cfg.__dict__, "iterations": 2})
    train_maskrcnn(samples, tmp_path / "b", model_config=TINY, config=first)
    resumed = train_maskrcnn(samples, tmp_path / "b", config=cfg, resume=True)
    a, b = load_checkpoint(straight)[2], load_checkpoint(resumed)[2]
    assert a["iteration"] == b["iteration"] == 4
    for k, v in a["model"].items():
        torch.testing.assert_close(v, b["model"][k], rtol=1e-5, atol=1e-6, msg=k)


def test_bad_weights_and_data_are_clear_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        MaskRCNNSegmenter(tmp_path / "none.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(InputError, match="not a pomona"):
        load_checkpoint(foreign)
    (tmp_path / "seq" / "color").mkdir(parents=True)
    with pytest.raises(InputError, match="instances"):
        load_samples([tmp_path / "seq"])
    with pytest.raises(InputError, match="not a sequence folder or a COCO"):
        load_samples([tmp_path / "missing"])


def test_coco_file_as_training_data(tmp_path):
    from pomona.io.coco import CocoImage, coco_document, write_coco

    frames = _write_sequence(tmp_path / "seq", n=1)
    img, _depth, discs = frames[0]
    (tmp_path / "coco" / "images").mkdir(parents=True)
    write_color_png(tmp_path / "coco" / "images" / "a.png", img)
    doc = coco_document(
        [CocoImage(1, "a.png", SIDE, SIDE)],
        [(1, "apple", d, {}) for d in discs],
        segmentation="polygon",
    )
    write_coco(tmp_path / "coco" / "instances.json", doc)
    (s,) = load_samples([tmp_path / "coco" / "instances.json"])
    color, depth, masks = s.load()
    assert color.shape == (SIDE, SIDE, 3) and depth is None and len(masks) == 2
    for m, d in zip(masks, discs, strict=True):
        assert (m & d).sum() / (m | d).sum() > 0.9


def test_box_only_coco_labels_train_on_the_ellipse_in_each_box(tmp_path, caplog):
    frames = _write_sequence(tmp_path / "seq", n=1)
    img, _depth, discs = frames[0]
    write_color_png(tmp_path / "coco" / "a.png", img)
    anns = []
    for k, d in enumerate(discs, start=1):
        vv, uu = np.nonzero(d)
        box = [float(uu.min()), float(vv.min()), float(np.ptp(uu) + 1), float(np.ptp(vv) + 1)]
        anns.append({"id": k, "image_id": 1, "category_id": 1, "bbox": box, "segmentation": []})
    anns.append(
        {"id": 9, "image_id": 1, "category_id": 1, "bbox": [0, 0, 0, 0], "segmentation": []}
    )
    doc = {
        "images": [{"id": 1, "file_name": "a.png", "width": SIDE, "height": SIDE}],
        "annotations": anns,
        "categories": [{"id": 1, "name": "apple"}],
    }
    (tmp_path / "coco" / "instances.json").write_text(json.dumps(doc))
    with caplog.at_level("WARNING"):
        (s,) = load_samples([tmp_path / "coco" / "instances.json"])
    assert "2 annotations have a box but no mask" in caplog.text
    assert "annotation 9 has neither a mask nor a box" in caplog.text
    _color, _d, masks = s.load()
    assert len(masks) == 2  # the empty one is left out, not a target of no pixels
    for m, d in zip(masks, discs, strict=True):
        assert (m & d).sum() / (m | d).sum() > 0.9  # a disc's box holds the disc


def test_cli_train_then_rgbd_with_the_model(trained, tmp_path, capsys):
    root, path, _frames = trained
    out = tmp_path / "m"
    argv = ["train", root / "seq", "--out", out, "--iterations", "2", "--batch", "1",
            "--crop", "64", "--backbone", "resnet18", "--quiet", "--threads", "1",
            "--small-heads"]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    assert "model in" in capsys.readouterr().out
    _model, config, ckpt = load_checkpoint(out / "model.pt")
    assert ckpt["iteration"] == 2
    assert (config.fpn_channels, config.mask_head_channels, config.box_head_features) == (
        128,
        128,
        512,
    )
    run = tmp_path / "run"
    argv = ["rgbd", root / "seq", "--out", run, "--quiet", "--segmenter", "maskrcnn",
            "--weights", path]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    doc = json.loads((run / "fruits.json").read_text())
    assert doc["options"]["segmenter"] == "maskrcnn" and doc["failed_frames"] == []
    rc = main(["rgbd", str(root / "seq"), "--out", str(run), "--segmenter", "maskrcnn"])
    assert rc == 2 and "--weights" in capsys.readouterr().err
    # A detection score above any the model gives: no instances, so no fruits.
    strict = tmp_path / "strict"
    argv = ["rgbd", root / "seq", "--out", strict, "--quiet", "--segmenter", "maskrcnn",
            "--weights", path, "--min-score", "1.0"]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    doc = json.loads((strict / "fruits.json").read_text())
    assert doc["fruits"] == [] and doc["options"]["segmenter_options"]["score_threshold"] == 1.0
    rc = main(["rgbd", str(root / "seq"), "--out", str(strict), "--min-score", "0.7"])
    assert rc == 2 and "--min-score" in capsys.readouterr().err


def test_onnx_export_runs_without_torch_and_finds_the_same(trained, tmp_path, capsys):
    """`pomona export` then the .onnx on onnxruntime: the torch segmenter's instances, to the
    pixel; then the road with it."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from pomona.segment2d.maskrcnn_onnx import OnnxMaskRCNNSegmenter

    root, path, frames = trained
    onnx_path = tmp_path / "model.onnx"
    argv = ["export", str(path), "--out", str(onnx_path), "--size", f"{SIDE}x{SIDE}"]
    assert main(argv) == 0 and "exported" in capsys.readouterr().out
    by_torch = make_segmenter("maskrcnn", weights=str(path), threads=1)
    by_onnx = make_segmenter("maskrcnn", weights=str(onnx_path), threads=1)
    assert isinstance(by_onnx, OnnxMaskRCNNSegmenter)
    # A sequence makes a segmenter per frame: the session is made once.
    assert make_segmenter("maskrcnn", weights=str(onnx_path), threads=1).session is by_onnx.session
    for img, depth, _discs in frames:
        a, b = by_torch.segment(img, depth), by_onnx.segment(img, depth)
        assert len(a) == len(b) >= 2
        for x, y in zip(a, b, strict=True):
            assert abs(x.score - y.score) < 1e-4
            assert (x.mask != y.mask).sum() <= 2  # float rounding at the 0.5 cut, if anything
    combined = make_segmenter("color+maskrcnn", weights=str(onnx_path), seed=0)
    assert len(combined.segment(*frames[0][:2])) >= 2
    run = tmp_path / "run"
    argv = ["rgbd", str(root / "seq"), "--out", str(run), "--quiet", "--segmenter", "maskrcnn",
            "--weights", str(onnx_path)]  # fmt: skip
    assert main(argv) == 0
    assert json.loads((run / "fruits.json").read_text())["failed_frames"] == []
    # An export is for one image size.
    with pytest.raises(InputError, match=f"exported for {SIDE}x{SIDE}.*--size 64x48"):
        by_onnx.segment(np.zeros((48, 64, 3), np.uint8))


def test_bad_onnx_exports_are_clear_errors(trained, tmp_path, capsys):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    from pomona.segment2d.maskrcnn_onnx import OnnxMaskRCNNSegmenter, export_onnx

    _root, path, _frames = trained
    with pytest.raises(InputError, match="not found"):
        OnnxMaskRCNNSegmenter(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a readable ONNX"):
        make_segmenter("maskrcnn", weights=str(junk))
    # A valid ONNX graph that pomona did not export.
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    foreign = tmp_path / "foreign.onnx"
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    onnx.save(model, str(foreign))
    with pytest.raises(InputError, match="not a pomona"):
        OnnxMaskRCNNSegmenter(foreign)
    with pytest.raises(InputError, match="outside"):
        export_onnx(path, tmp_path / "m.onnx", height=8, width=8)
    assert main(["export", str(path), "--out", str(tmp_path / "m.onnx"), "--size", "96"]) == 2
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
    assert main(["export", str(path), "--out", str(tmp_path / "m.pt"), "--size", "96x96"]) == 2
    assert ".onnx" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()
