import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.cli.main import main
from pomona.errors import InputError
from pomona.io.coco import (
    decode_rle,
    ellipse_in_box,
    encode_rle,
    mask_to_polygons,
    mask_to_rle_counts,
    polygons_to_mask,
    read_coco,
    rle_counts_to_string,
    rle_string_to_counts,
)
from pomona.io.rgbd import (
    read_rgbd_frame,
    read_rgbd_sequence,
    write_intrinsics,
    write_rgbd_frame,
)

INTR = CameraIntrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)


def _frame(rng, z=1.2):
    color = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = np.round(rng.uniform(z - 0.2, z + 0.2, (48, 64)) * 1000) / 1000
    depth[:5, :5] = 0
    return color, depth


def _seq(tmp_path, n=3):
    rng = np.random.default_rng(0)
    for i in range(n):
        write_rgbd_frame(tmp_path, f"f{i}", *_frame(rng))
    write_intrinsics(tmp_path, INTR, 1000.0)
    return tmp_path


def test_roundtrip_and_lazy_sequence(tmp_path):
    rng = np.random.default_rng(0)
    color, depth = _frame(rng)
    root = _seq(tmp_path)
    seq = read_rgbd_sequence(root)
    assert seq.names == ["f0", "f1", "f2"] and seq.depth_scale == 1000.0 and seq.intrinsics == INTR
    fr = seq.load("f0")
    np.testing.assert_array_equal(fr.color, color)
    np.testing.assert_allclose(fr.depth_m, depth, atol=1e-6)
    assert fr.depth_m.dtype == np.float32 and fr.depth_m[0, 0] == 0
    # A corrupt frame fails alone; the others still load.
    (root / "color" / "f1.png").write_bytes(b"\x89PNG broken")
    (root / "depth" / "f3.png").write_bytes((root / "depth" / "f0.png").read_bytes())  # no colour
    loaded, errors = [], []
    for ref in read_rgbd_sequence(root):
        try:
            loaded.append(ref.load().name)
        except InputError as exc:
            errors.append(str(exc))
    assert loaded == ["f0", "f2"]
    assert "f1.png" in errors[0] and "no colour image" in errors[1]


def test_tiff_and_npy_depth(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    rng = np.random.default_rng(1)
    color, depth = _frame(rng)
    cv2.imwrite(str(tmp_path / "c.png"), color[:, :, ::-1])
    tifffile.imwrite(tmp_path / "d.tif", np.round(depth * 1000).astype(np.uint16))
    np.save(tmp_path / "d.npy", depth.astype(np.float32))
    a = read_rgbd_frame(tmp_path / "c.png", tmp_path / "d.tif", INTR)
    b = read_rgbd_frame(tmp_path / "c.png", tmp_path / "d.npy", INTR, depth_scale=1.0)
    np.testing.assert_allclose(a.depth_m, depth, atol=1e-6)
    np.testing.assert_allclose(b.depth_m, depth, atol=1e-6)


def test_reader_errors(tmp_path):
    root = _seq(tmp_path / "s", n=1)
    c, d = root / "color" / "f0.png", root / "depth" / "f0.png"
    with pytest.raises(InputError, match="not a directory"):
        read_rgbd_sequence(tmp_path / "nope")
    (tmp_path / "empty" / "color").mkdir(parents=True)
    with pytest.raises(InputError, match="'depth/'"):
        read_rgbd_sequence(tmp_path / "empty")
    (tmp_path / "empty" / "depth").mkdir()
    with pytest.raises(InputError, match=r"intrinsics\.json"):
        read_rgbd_sequence(tmp_path / "empty")
    with pytest.raises(InputError, match="does not exist"):
        read_rgbd_frame(c, root / "depth" / "x.png", INTR)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"garbage")
    with pytest.raises(InputError, match="not readable"):
        read_rgbd_frame(c, bad, INTR)
    with pytest.raises(InputError, match="registered"):
        cv2.imwrite(str(tmp_path / "small.png"), np.ones((10, 10), np.uint16) * 1000)
        read_rgbd_frame(c, tmp_path / "small.png", INTR)
    with pytest.raises(InputError, match="intrinsics are for"):
        read_rgbd_frame(c, d, CameraIntrinsics(640, 480, 500, 500, 320, 240))
    cv2.imwrite(str(tmp_path / "zero.png"), np.zeros((48, 64), np.uint16))
    with pytest.raises(InputError, match="no valid pixel"):
        read_rgbd_frame(c, tmp_path / "zero.png", INTR)
    cv2.imwrite(str(tmp_path / "d8.png"), np.full((48, 64), 100, np.uint8))
    with pytest.raises(InputError, match="8-bit"):
        read_rgbd_frame(c, tmp_path / "d8.png", INTR)
    with pytest.raises(InputError, match="Check depth_scale"):
        read_rgbd_frame(c, d, INTR, depth_scale=1.0)  # 1200 m away
    with pytest.raises(InputError, match="Check depth_scale"):
        read_rgbd_frame(c, d, INTR, depth_scale=1e5)  # 1.2 cm away
    (root / "intrinsics.json").write_text("{not json")
    with pytest.raises(InputError, match="cannot read intrinsics"):
        read_rgbd_sequence(root)


def test_rle_counts_scan_only_the_box_yet_equal_the_plain_runs():
    """Counts from the mask's bounding box equal the plain run lengths of the column-major
    pixels, for blobs anywhere (touching the borders, as tall as the mask, at its last pixel),
    scattered pixels, and empty and full masks."""
    import itertools

    def plain(m):
        runs = [len(list(g)) for _, g in itertools.groupby(m.ravel(order="F"))]
        return [0, *runs] if m.size and m.ravel(order="F")[0] else runs or [0]

    rng = np.random.default_rng(7)
    for _ in range(3000):
        h, w = (int(v) for v in rng.integers(1, 10, 2))
        m = np.zeros((h, w), bool)
        kind = rng.integers(0, 4)
        if kind == 0:
            m = rng.random((h, w)) < rng.random()
        elif kind == 1:
            y, x = rng.integers(0, h), rng.integers(0, w)
            m[y : y + rng.integers(1, 5), x : x + rng.integers(1, 5)] = True
        elif kind == 2:
            m[:, rng.integers(0, w) :] = True
        assert mask_to_rle_counts(m) == plain(m), m.astype(int)


def test_rle_roundtrip_and_polygons():
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = rng.random((int(rng.integers(1, 40)), int(rng.integers(1, 40)))) < rng.random()
        rle = encode_rle(m)
        np.testing.assert_array_equal(decode_rle(rle), m)
        counts = mask_to_rle_counts(m)
        assert rle_string_to_counts(rle_counts_to_string(counts)) == counts
        np.testing.assert_array_equal(decode_rle({"size": list(m.shape), "counts": counts}), m)
    m = np.zeros((3, 4), bool)
    m[0, 0] = m[2, 1] = True
    assert mask_to_rle_counts(m) == [0, 1, 4, 1, 6]  # column-major, zeros first
    with pytest.raises(InputError):
        decode_rle({"size": [3, 4], "counts": [1, 2]})
    yy, xx = np.mgrid[:60, :80]
    disk = (xx - 40) ** 2 + (yy - 30) ** 2 < 20**2
    back = polygons_to_mask(mask_to_polygons(disk), 60, 80)
    assert (back & disk).sum() / (back | disk).sum() > 0.95


def test_ellipse_in_box_fills_the_box_as_a_round_fruit_would():
    m = ellipse_in_box([10.0, 20.0, 30.0, 40.0], 100, 120)
    vv, uu = np.nonzero(m)
    # The box it spans is the given one (pixel-edge coordinates), its area the ellipse's.
    assert (uu.min(), uu.max() + 1, vv.min(), vv.max() + 1) == (10, 40, 20, 60)
    assert abs(m.sum() - np.pi * 15 * 20) < 0.02 * np.pi * 15 * 20
    assert not m[20, 10] and not m[59, 39] and m[40, 25]  # corners out, centre in
    # Cut by the image's edge; degenerate and outside boxes give no pixels or one.
    edge = ellipse_in_box([-15.0, -15.0, 30.0, 30.0], 50, 50)
    assert edge.any() and not edge[20:, :].any() and not edge[:, 20:].any()
    assert not ellipse_in_box([5.0, 5.0, 0.0, 4.0], 20, 20).any()
    assert not ellipse_in_box([30.0, 30.0, 4.0, 4.0], 20, 20).any()
    assert ellipse_in_box([5.2, 5.2, 0.3, 0.3], 20, 20).sum() == 1


def _tree_hash(root: Path) -> dict:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_cli_synth_rgbd_end_to_end_and_deterministic(tmp_path):
    args = [
        "synth",
        "rgbd",
        "--frames",
        "2",
        "--sensor",
        "kinect_v2",
        "--seed",
        "9",
        "--fruits",
        "10",
        "--leaves",
        "150",
        "--resolution",
        "256x212",
        "--distance",
        "1.0",
        "1.5",
    ]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    ha, hb = _tree_hash(tmp_path / "a"), _tree_hash(tmp_path / "b")
    assert ha.keys() == hb.keys() and all(ha[k] == hb[k] for k in ha)
    root = tmp_path / "a"
    intr = json.loads((root / "intrinsics.json").read_text())
    assert (
        intr["width"] == 256
        and intr["depth_scale"] == 1000.0
        and len(intr["intrinsic_matrix"]) == 9
    )
    seq = read_rgbd_sequence(root)
    frames = [ref.load() for ref in seq]
    assert len(frames) == 2 and frames[0].depth_m.shape == (212, 256)
    truth = json.loads((root / "truth.json").read_text())
    assert truth["seed"] == 9 and truth["sensor"] == "kinect_v2"
    assert [f["distance_m"] for f in truth["frames"]] == [1.0, 1.5]
    images, anns = read_coco(root / "annotations.json")
    assert {im.file_name for im in images} == {"color/frame_00000.png", "color/frame_00001.png"}
    ids0 = cv2.imread(str(root / "instances" / "frame_00000.png"), cv2.IMREAD_UNCHANGED)
    f0 = {t["id"]: t for t in truth["frames"][0]["fruits"]}
    a0 = [a for a in anns if a.image_id == 1]
    assert len(a0) == sum(1 for t in f0.values() if t["visible_pixels"])
    for a in a0:
        t = f0[a.attributes["fruit_id"]]
        np.testing.assert_array_equal(a.mask, ids0 == t["id"])
        np.testing.assert_array_equal(decode_rle(t["mask_rle"]), a.mask)
        x0, y0, x1, y1 = t["bbox_xyxy"]
        assert a.bbox_xywh == (x0, y0, x1 - x0, y1 - y0)
        assert a.area == t["visible_pixels"] and a.category == t["kind"]
    assert main(["synth", "rgbd", "--frames", "0", "--out", str(tmp_path / "c")]) == 2
