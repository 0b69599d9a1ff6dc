"""The learned 3D stage (pomona.pointnet): inputs, training, export, the road's hook, errors.

One tiny synthetic sequence (two frames, eight fruits) and one narrow model trained on it for a
few seconds (module fixture): a handful of clusters overfitted.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.pointnet.config import PointNetConfig
from pomona.pointnet.data import AugmentConfig, Cluster, CutConfig, augment, load_frames
from pomona.pointnet.inputs import FrameImages, chunks, make_batch, to_camera, to_normalised

torch = pytest.importorskip("torch")

TINY = PointNetConfig(variant="improved", n_points=128, width=16, crop_px=16)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset

    root = tmp_path_factory.mktemp("pn") / "seq"
    spec = RGBDDatasetSpec(frames=2, seed=3, n_fruits=8, n_leaves=150, species="pomegranate")
    write_rgbd_dataset(root, spec)
    return root


@pytest.fixture(scope="module")
def trained(sequence, tmp_path_factory):
    """(model path, loss history) of a short run on the sequence's clusters."""
    from pomona.pointnet.train import TrainConfig, train

    frames = load_frames([sequence])
    history = []
    cfg = TrainConfig(
        iterations=100, batch=8, lr=3e-3, checkpoint_every=50, val_fraction=0.0, threads=1
    )
    out = tmp_path_factory.mktemp("model")
    path = train(
        frames,
        out,
        model_config=TINY,
        config=cfg,
        progress=lambda d, n, losses: history.append(dict(losses)),
    )
    return path, history


def test_inputs_are_the_clusters_centre_view_centred_and_read_back():
    rng = np.random.default_rng(0)
    from pomona.camera import PRESETS

    cam = PRESETS["kinect_v2_depth"]
    pts = rng.normal([0.3, -0.2, 1.2], 0.02, (300, 3))
    rows = [chunks(len(pts), 128, rng)]
    batch = make_batch([pts], [FrameImages(None, None, cam)], TINY, rows)
    assert batch.points.shape == (3, 128, 3) and batch.image.shape == (3, 4, 16, 16)
    # Every point is covered, the median sits at the origin, the median ray along +z.
    assert set(np.concatenate(rows[0]).tolist()) == set(range(300))
    med = np.median(pts, axis=0)
    assert np.allclose(batch.rotation[0] @ (med / np.linalg.norm(med)), [0, 0, 1], atol=1e-9)
    assert np.abs(np.median(batch.points[0], axis=0)).max() < 0.3  # a sample of 128 of 300
    # Normalised and back: the same camera-frame points.
    probe = pts[:3]
    assert np.allclose(to_camera(batch, to_normalised(batch, probe, TINY), TINY), probe, atol=1e-6)


def test_augmentation_rotates_about_the_vertical_and_moves_the_truth_along():
    rng = np.random.default_rng(1)
    pts = rng.normal([0.0, 0.0, 1.0], 0.03, (200, 3))
    truth = np.array([0.01, 0.0, 1.02])
    c = Cluster(pts, np.ones(200, bool), truth, 0.08, None, 1, "easy", "f")
    a = augment(c, AugmentConfig(shift=0.0, jitter=0.0), rng)
    mid = np.median(pts, axis=0)
    assert np.allclose(a.points[:, 1], pts[:, 1])  # vertical kept
    assert np.allclose(np.linalg.norm(a.points - mid, axis=1), np.linalg.norm(pts - mid, axis=1))
    assert np.isclose(np.linalg.norm(a.center - mid), np.linalg.norm(truth - mid))
    assert not np.allclose(a.points, pts)


@pytest.mark.slow
def test_clusters_are_cut_with_true_labels(sequence):
    from pomona.pointnet.data import cut_clusters

    frames = load_frames([sequence])
    assert len(frames) == 2 and frames[0].truth
    rng = np.random.default_rng(0)
    classic = cut_clusters(frames[0], "classic", CutConfig(dilate_px=(4, 4)), rng)
    improved = cut_clusters(frames[0], "improved", CutConfig(dilate_px=(4, 4)), rng)
    assert classic and improved
    # A mask grown 4 px spills onto what lies behind: the classic frustums hold non-fruit points
    # the split removes.
    share = np.mean([c.labels.mean() for c in classic])
    assert 0.3 < share < 0.98
    boxed = [c for c in classic if c.center is not None]
    assert boxed and all(0.03 < c.diameter < 0.16 for c in boxed)


@pytest.mark.slow
def test_training_overfits_a_handful_of_clusters(trained):
    path, history = trained
    assert path.name == "pointnet.pt" and path.is_file()
    first, last = history[0]["loss"], history[-1]["loss"]
    assert last < 0.5 * first
    # The best constant probability (the share s of fruit points) scores the entropy H(s) in
    # binary cross-entropy: the network tells points apart beyond that.
    s = history[-1]["share"]
    entropy = -(s * np.log(s) + (1 - s) * np.log(1 - s))
    assert history[-1]["seg"] < 0.9 * entropy
    # The box centre is learnt to about a centimetre (the fruits' radii are 4-6 cm).
    assert max(history[-1]["center_rms_m"]) < 0.012


def test_resumed_training_ends_where_an_uninterrupted_one_does(sequence, tmp_path):
    from pomona.pointnet.train import TrainConfig, load_checkpoint, train

    frames = load_frames([sequence])
    tiny = PointNetConfig(variant="classic", n_points=64, width=8, crop_px=8)
    cfg = dict(batch=4, checkpoint_every=3, threads=1, val_fraction=0.0)
    a = train(frames, tmp_path / "a", model_config=tiny, config=TrainConfig(iterations=6, **cfg))
    train(frames, tmp_path / "b", model_config=tiny, config=TrainConfig(iterations=3, **cfg))
    b = train(frames, tmp_path / "b", config=TrainConfig(iterations=6, **cfg), resume=True)
    wa, wb = load_checkpoint(a)[2]["model"], load_checkpoint(b)[2]["model"]
    assert all(torch.allclose(wa[k], wb[k]) for k in wa)
    # A classic model's export takes no image (the export drops unused inputs); it runs.
    pytest.importorskip("onnxruntime")
    from pomona.pointnet.export import export_onnx
    from pomona.pointnet.runtime import open_model

    model = open_model(export_onnx(a, tmp_path / "classic.onnx"))
    pts = np.random.default_rng(0).normal([0, 0, 1.0], 0.03, (100, 3))
    (out,) = model.segment(
        [pts], [FrameImages(None, None, frames[0].images.intrinsics)], rng=np.random.default_rng(0)
    )
    assert out.prob.shape == (100,) and np.all((out.prob >= 0) & (out.prob <= 1))


def test_export_agrees_with_torch_and_runs_without_it(trained, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from pomona.pointnet.export import export_onnx
    from pomona.pointnet.runtime import open_model

    path, _ = trained
    onnx_path = export_onnx(path, tmp_path / "pointnet.onnx")
    by_torch, by_onnx = open_model(path), open_model(onnx_path)
    assert by_onnx.config == by_torch.config == TINY
    rng = np.random.default_rng(2)
    feeds = {
        "points": rng.normal(0, 1, (5, 128, 3)).astype(np.float32),
        "uv": rng.uniform(-1, 1, (5, 128, 2)).astype(np.float32),
        "image": rng.uniform(-0.5, 0.5, (5, 4, 16, 16)).astype(np.float32),
        "range": np.full((5, 1), 1.1, np.float32),
    }
    for a, b in zip(by_torch.run(feeds), by_onnx.run(feeds), strict=True):
        assert np.allclose(a, b, atol=2e-5)
    # The inference path imports no torch.
    code = (
        "import sys, numpy as np; from pomona.pointnet.runtime import open_model; "
        "import pomona.pointnet.stage; "
        f"m = open_model({str(onnx_path)!r}); "
        "assert 'torch' not in sys.modules, 'torch imported'; print(m.config.n_points)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "128"


def test_bad_model_files_are_clear_errors(trained, tmp_path):
    pytest.importorskip("onnxruntime")
    from pomona.pointnet.export import export_onnx
    from pomona.pointnet.runtime import open_model

    path, _ = trained
    with pytest.raises(InputError, match="not found"):
        open_model(tmp_path / "none.onnx")
    for suffix in (".onnx", ".pt"):
        bad = tmp_path / f"corrupt{suffix}"
        bad.write_bytes(b"\x00not a model" * 10)
        with pytest.raises(InputError, match="not a readable"):
            open_model(bad)
    maskrcnn = tmp_path / "model.pt"
    torch.save({"format": "pomona-maskrcnn", "config": {}}, maskrcnn)
    with pytest.raises(InputError, match="Mask R-CNN checkpoint, not a PointNet"):
        open_model(maskrcnn)
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    from pomona.segment2d.maskrcnn_onnx import ONNX_FORMAT as MASKRCNN_FORMAT

    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    proto.ir_version = 8
    helper.set_model_props(proto, {"pomona.format": MASKRCNN_FORMAT})
    onnx.save(proto, str(tmp_path / "maskrcnn.onnx"))
    with pytest.raises(InputError, match="a Mask R-CNN export, not a PointNet"):
        open_model(tmp_path / "maskrcnn.onnx")
    with pytest.raises(InputError, match=r"\.onnx or \.pt"):
        (tmp_path / "m.bin").write_bytes(b"x")
        open_model(tmp_path / "m.bin")
    with pytest.raises(InputError, match="trained for 128 points per cluster, not 256"):
        export_onnx(path, tmp_path / "x.onnx", n_points=256)
    model = open_model(path)
    feeds = {
        "points": np.zeros((1, 256, 3), np.float32),
        "uv": np.zeros((1, 256, 2), np.float32),
        "image": np.zeros((1, 4, 16, 16), np.float32),
        "range": np.ones((1, 1), np.float32),
    }
    with pytest.raises(InputError, match="trained for 128 points per cluster, given 256"):
        model.run(feeds)


def test_foreign_onnx_file_is_a_clear_error(tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper

    from pomona.pointnet.runtime import open_model

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    p = tmp_path / "other.onnx"
    onnx.save(model, str(p))
    with pytest.raises(InputError, match="not a PointNet export"):
        open_model(p)


def test_fused_centre_weighs_by_uncertainty():
    from pomona.pointnet.stage import fused_center

    c, s = fused_center([0, 0, 1.0], [0.001, 0.001, 0.004], [0.01, 0, 1.01], [0.01, 0.01, 0.004])
    assert np.isclose(c[0], 0.01 / 101) and np.isclose(c[2], 1.005)
    assert np.isclose(s[2], 0.004 / np.sqrt(2)) and s[0] < 0.001


@pytest.mark.slow
def test_rgbd_cli_with_the_exported_pointnet(trained, sequence, tmp_path, capsys, monkeypatch):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import torch

    from pomona.cli.main import main

    path, _ = trained
    onnx_path = tmp_path / "pointnet.onnx"
    loads, load = [], torch.load
    monkeypatch.setattr(torch, "load", lambda *a, **k: loads.append(a[0]) or load(*a, **k))
    assert main(["export", str(path), "--out", str(onnx_path)]) == 0
    assert loads == [path]  # the checkpoint read once
    monkeypatch.undo()
    out = tmp_path / "run"
    rc = main(["rgbd", str(sequence), "--out", str(out), "--pointnet", str(onnx_path),
               "--no-track", "--quiet"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "fruits.json").read_text())
    fruits = doc["fruits"] if isinstance(doc, dict) else doc
    assert fruits and any("+box" in f["method"] for f in fruits)
    rc = main(["rgbd", str(sequence), "--out", str(tmp_path / "r2"),
               "--pointnet", str(tmp_path / "missing.onnx"), "--quiet"])  # fmt: skip
    assert rc == 2 and "not found" in capsys.readouterr().err


def test_cli_train_pointnet(sequence, tmp_path, capsys):
    from pomona.cli.main import main

    out = tmp_path / "m"
    argv = ["train", "pointnet", str(sequence), "--out", str(out), "--points", "64",
            "--batch", "2", "--iterations", "1", "--threads", "1", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    assert (out / "pointnet.pt").is_file() and "pointnet.pt" in capsys.readouterr().out
    assert main(["train", "pointnet", "--out", str(out)]) == 2
    assert "give the training data" in capsys.readouterr().err


def test_capped_rows_label_the_rest_by_their_nearest_point(trained, sequence):
    from pomona.pointnet.runtime import open_model

    model = open_model(trained[0])
    frame = load_frames([sequence])[0].images
    pts = np.random.default_rng(3).normal([0.05, 0.0, 1.1], 0.03, (400, 3))
    full = model.segment([pts], [frame], np.random.default_rng(0))[0]
    capped = model.segment([pts], [frame], np.random.default_rng(0), max_rows=1)[0]
    assert full.prob.shape == capped.prob.shape == (400,)
    # One 128-point input: at most 128 distinct probabilities, each point's its nearest input's.
    assert len(np.unique(capped.prob)) <= 128 < len(np.unique(full.prob))
    assert np.isfinite(capped.center).all() and np.linalg.norm(capped.center - full.center) < 0.02
