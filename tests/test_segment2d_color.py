"""Colour segmenter on synthetic images: fruit discs on a noisy leafy background (+ depth)."""

from __future__ import annotations

import numpy as np
import pytest

from pomona.errors import InputError
from pomona.eval.detection import mask_iou, match_detections
from pomona.segment2d import (
    ColorSegmenter,
    ColorSegmenterConfig,
    Instance,
    Segmenter,
    available_segmenters,
    make_segmenter,
)

RED = (200, 30, 35)
YELLOW = (235, 215, 40)
H, W = 240, 320


def leafy_background(rng: np.random.Generator, h: int = H, w: int = W) -> np.ndarray:
    """(h, w, 3) uint8: noisy green with darker and lighter leaf ellipses and a brown branch."""
    import cv2

    img = np.empty((h, w, 3), np.float64)
    img[:] = (60, 120, 45)
    for _ in range(40):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(6, 18)), int(rng.integers(3, 8)))
        shade = rng.uniform(0.6, 1.4)
        col = tuple(float(v) for v in np.clip(np.array([70, 140, 50]) * shade, 0, 255))
        cv2.ellipse(img, c, axes, float(rng.uniform(0, 180)), 0, 360, col, -1)
    cv2.line(img, (0, h - 30), (w, h - 60), (110, 80, 60), 6)
    img += rng.normal(0, 8, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def disc(center: tuple[float, float], r: float, h: int = H, w: int = W) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx - center[0]) ** 2 + (yy - center[1]) ** 2 <= r * r


def paint(img: np.ndarray, mask: np.ndarray, rgb, rng: np.random.Generator) -> None:
    """Paint a shaded fruit (lighter top-left) into ``img`` in place."""
    ys, xs = np.nonzero(mask)
    cy, cx = ys.mean(), xs.mean()
    r = np.sqrt(mask.sum() / np.pi)
    shade = 1.0 - 0.25 * ((ys - cy + xs - cx) / (2 * r))
    col = np.array(rgb, float)[None, :] * shade[:, None] + rng.normal(0, 6, (ys.size, 3))
    img[ys, xs] = np.clip(col, 0, 255).astype(np.uint8)


def scene(fruits, rgb=RED, seed=0):
    """Image with fruits painted back to front; returns (img, visible masks front-first order)."""
    rng = np.random.default_rng(seed)
    img = leafy_background(rng)
    visible = []
    occupied = np.zeros((H, W), bool)
    # fruits are given front first; visible region = disc minus those in front
    for c, r in fruits:
        m = disc(c, r) & ~occupied
        visible.append(m)
        occupied |= disc(c, r)
    for (_c, _r), m in reversed(list(zip(fruits, visible, strict=True))):
        paint(img, m, rgb, rng)
    return img, visible


def best_ious(instances: list[Instance], truths: list[np.ndarray]) -> np.ndarray:
    iou = mask_iou([i.mask for i in instances], truths)
    return iou.max(axis=0)


def test_seed_reaches_factories_that_take_rng(monkeypatch):
    from pomona.segment2d import base

    class Fixed:
        def segment(self, color, depth_m=None):
            return []

    monkeypatch.setitem(base._REGISTRY, "fixed-test", lambda: Fixed())
    assert isinstance(make_segmenter("fixed-test", seed=3), Fixed)  # no rng: seed ignored
    img = np.random.default_rng(0).integers(0, 255, (40, 50, 3), dtype=np.uint8)
    draws = [make_segmenter("color", seed=s)._rng.integers(1 << 30) for s in (1, 1, 2)]
    assert draws[0] == draws[1] != draws[2]
    explicit = make_segmenter("color", seed=1, rng=5)._rng.integers(1 << 30)
    assert explicit == make_segmenter("color", rng=5)._rng.integers(1 << 30)  # rng= wins
    one, two = (make_segmenter("color", seed=1).segment(img) for _ in range(2))
    assert len(one) == len(two) and all(
        np.array_equal(a.mask, b.mask) for a, b in zip(one, two, strict=True)
    )


def test_protocol_and_registry():
    seg = make_segmenter("color", fruit_color="red")
    assert isinstance(seg, Segmenter)
    assert "color" in available_segmenters()
    assert seg.config.fruit_color == "red"
    with pytest.raises(InputError, match="unknown segmenter"):
        make_segmenter("nope")
    with pytest.raises(InputError, match="unknown options"):
        make_segmenter("color", not_an_option=3)
    with pytest.raises(InputError, match="fruit_color"):
        ColorSegmenterConfig(fruit_color="blue")
    for name in ("min_score", "min_score_depth", "min_compactness", "min_compactness_depth"):
        with pytest.raises(InputError, match=name):
            ColorSegmenterConfig(**{name: 1.5})


def test_separate_red_discs_found_with_accurate_masks():
    fruits = [((60, 60), 22), ((200, 70), 18), ((120, 170), 25), ((260, 180), 20)]
    img, truths = scene(fruits)
    inst = ColorSegmenter(rng=1).segment(img)
    assert len(inst) == 4
    assert np.all(best_ious(inst, truths) >= 0.8)
    for i in inst:
        assert i.mask.shape == (H, W) and i.mask.dtype == bool
        assert 0.0 <= i.score <= 1.0 and i.label == "apple"
        ys, xs = np.nonzero(i.mask)
        np.testing.assert_allclose(i.box_xyxy, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    scores = [i.score for i in inst]
    assert scores == sorted(scores, reverse=True)


@pytest.mark.parametrize("fruit_color", ["yellow", "auto"])
def test_yellow_discs(fruit_color):
    fruits = [((80, 80), 24), ((230, 150), 22)]
    img, truths = scene(fruits, rgb=YELLOW, seed=3)
    inst = ColorSegmenter(fruit_color=fruit_color, rng=0).segment(img)
    assert len(inst) == 2
    assert np.all(best_ious(inst, truths) >= 0.8)


def test_no_fruit_no_instances():
    img = leafy_background(np.random.default_rng(5))
    assert ColorSegmenter(rng=0).segment(img) == []
    # A red-only setting finds nothing in yellow fruit either.
    img_y, _ = scene([((100, 100), 25)], rgb=YELLOW, seed=2)
    assert ColorSegmenter(fruit_color="red", rng=0).segment(img_y) == []


def test_touching_pair_split_by_shape():
    # Two discs of radius 24 whose centres are 44 px apart: one colour blob with a neck.
    fruits = [((120, 120), 24), ((164, 120), 24)]
    img, truths = scene(fruits, seed=4)
    inst = ColorSegmenter(rng=0).segment(img)
    assert len(inst) == 2
    assert np.all(best_ious(inst, truths) >= 0.8)
    # Without the split, the pair stays one instance (so the split did the work).
    merged = ColorSegmenter(rng=0, split_touching=False).segment(img)
    assert len(merged) == 1


def test_bridge_pieces_do_not_chain_two_fruits_together():
    """Two fruits joined by a red bridge (a branch, or a third fruit's sliver) with small bumps
    on it: the watershed's small bridge pieces merge into a neighbour, but must not chain both
    fruits into one instance (which then fails compactness and is lost altogether)."""
    img, _ = scene([((60, 120), 20), ((250, 120), 20)], seed=7)
    rng = np.random.default_rng(7)
    bridge = np.zeros((H, W), bool)
    bridge[114:127, 60:251] = True
    for x in (110, 155, 200):
        bridge |= disc((x, 120), 10)
    paint(img, bridge & ~disc((60, 120), 20) & ~disc((250, 120), 20), RED, rng)
    inst = ColorSegmenter(rng=0).segment(img)
    owners = [[k for k, i in enumerate(inst) if i.mask[120, x]] for x in (60, 250)]
    assert all(len(o) == 1 for o in owners), owners
    assert owners[0] != owners[1]


def sphere_depth(fruits, depths, f_px=500.0, background=2.5):
    """(H, W) depth in metres: background plane and spheres (front-first, as in scene())."""
    z = np.full((H, W), background)
    yy, xx = np.mgrid[0:H, 0:W]
    for (c, r), zc in reversed(list(zip(fruits, depths, strict=True))):
        rad_m = r * zc / f_px
        d2 = ((xx - c[0]) ** 2 + (yy - c[1]) ** 2) * (zc / f_px) ** 2
        inside = d2 <= rad_m**2
        z = np.where(inside, zc - np.sqrt(np.clip(rad_m**2 - d2, 0, None)), z)
    return z


def test_overlapping_pair_split_by_depth_where_colour_merges():
    # Centres 26 px apart with radius 24: no neck, colour and shape see one fruit.
    fruits = [((130, 120), 24), ((156, 124), 24)]
    img, truths = scene(fruits, seed=6)
    seg = ColorSegmenter(rng=0)
    assert len(seg.segment(img)) == 1
    depth = sphere_depth(fruits, [0.80, 0.95])
    inst = seg.segment(img, depth)
    assert len(inst) == 2
    assert np.all(best_ious(inst, truths) >= 0.8)


def test_depth_with_holes_and_same_depth_does_not_oversplit():
    fruits = [((80, 80), 24), ((220, 150), 22)]
    img, truths = scene(fruits, seed=7)
    depth = sphere_depth(fruits, [0.9, 1.1])
    depth[::7, ::5] = 0.0  # unknown depth
    depth[100:110, :] = np.nan
    inst = ColorSegmenter(rng=0).segment(img, depth)
    assert len(inst) == 2
    assert np.all(best_ious(inst, truths) >= 0.8)


def test_deterministic_given_seed():
    img, _ = scene([((60, 60), 22), ((200, 150), 25)], seed=8)
    a = ColorSegmenter(rng=11).segment(img)
    b = ColorSegmenter(rng=11).segment(img)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.mask, y.mask) and x.score == pytest.approx(y.score)


def test_min_area_scales_with_image():
    # The same small fruit (radius 6 px) survives in a small image but not in a 4x larger one.
    rng = np.random.default_rng(9)
    small = leafy_background(rng, 120, 160)
    paint(small, disc((80, 60), 6, 120, 160), RED, rng)
    big = leafy_background(rng, 480, 640)
    paint(big, disc((320, 240), 6, 480, 640), RED, rng)
    seg = ColorSegmenter(rng=0)
    assert len(seg.segment(small)) == 1
    assert seg.segment(big) == []


@pytest.mark.parametrize(
    ("color", "depth", "match"),
    [
        (np.zeros((50, 60), np.uint8), None, r"\(H, W, 3\)"),
        (np.zeros((50, 60, 4), np.uint8), None, r"\(H, W, 3\)"),
        (np.zeros((50, 60, 3), np.float32), None, "uint8"),
        (np.zeros((50, 60, 3), np.uint8), np.ones((50, 61)), "register"),
        (np.zeros((50, 60, 3), np.uint8), -np.ones((50, 60)), "negative"),
        (np.zeros((50, 60, 3), np.uint8), np.full((50, 60), 1500.0), "metres"),
        (np.zeros((50, 60, 3), np.uint8), np.full((50, 60), np.inf), "infinite"),
    ],
)
def test_bad_input(color, depth, match):
    with pytest.raises(InputError, match=match):
        ColorSegmenter().segment(color, depth)


def test_instance_validation():
    m = np.zeros((10, 10), bool)
    m[2:5, 3:7] = True
    inst = Instance.from_mask(m, 0.5)
    np.testing.assert_array_equal(inst.box_xyxy, [3, 2, 7, 5])
    assert inst.area == 12
    with pytest.raises(InputError, match="score"):
        Instance(m, np.array([3, 2, 7, 5]), 1.5)
    with pytest.raises(InputError, match="bool"):
        Instance(m.astype(np.uint8), np.array([3, 2, 7, 5]), 0.5)
    with pytest.raises(InputError, match="empty"):
        Instance.from_mask(np.zeros((4, 4), bool), 0.5)


def test_auto_finds_red_and_yellow_fruit_in_one_image():
    # The default colour takes every fruit-coloured cluster: red and yellow fruit together.
    rng = np.random.default_rng(12)
    img = leafy_background(rng)
    truths = [disc((70, 70), 22), disc((220, 150), 24)]
    paint(img, truths[0], RED, rng)
    paint(img, truths[1], YELLOW, rng)
    inst = ColorSegmenter(rng=0).segment(img)
    assert len(inst) == 2
    assert np.all(best_ious(inst, truths) >= 0.8)
    # The old rule ("red_or_yellow") takes the red cluster only.
    old = ColorSegmenter(fruit_color="red_or_yellow", rng=0).segment(img)
    assert len(old) == 1


def synthetic_rgbd_frame(cultivar: str, seed: int):
    """A small rendered RGB-D frame (256 x 212, Kinect v2 model): color, depth_m, truth masks."""
    from pomona.synth.render import render
    from pomona.synth.scene import SceneConfig, make_scene, rgbd_camera_poses
    from pomona.synth.sensors import get_sensor, simulate
    from pomona.synth.truth import frame_truth

    rng = np.random.default_rng(seed)
    cfg = (
        SceneConfig(n_fruits=14, n_leaves=250, species="pomegranate")
        if cultivar == "pomegranate"
        else SceneConfig(n_fruits=14, n_leaves=250, cultivars=(cultivar,))
    )
    scene = make_scene(cfg, rng=rng)
    (pose,) = rgbd_camera_poses(scene, 1, (1.0,), rng=rng)
    sensor = get_sensor("kinect_v2")
    r = render(scene, sensor.output_intrinsics((256, 212)), pose, "cloudy")
    sf = simulate(r, sensor, rng, exposure=1.2)
    truth = frame_truth(scene, r)
    keep = [t for t in truth.fruits if t.visible_pixels >= 30 and t.visible_fraction >= 0.1]
    return sf.color, sf.depth_m.astype(np.float64), [r.instance_ids == t.id for t in keep]


@pytest.mark.parametrize(("cultivar", "seed"), [("red", 3), ("yellow", 4), ("pomegranate", 5)])
def test_recall_precision_on_rendered_rgbd_frame(cultivar, seed):
    color, depth, truths = synthetic_rgbd_frame(cultivar, seed)
    assert len(truths) >= 5
    inst = ColorSegmenter(rng=0).segment(color, depth)
    m = match_detections(mask_iou([i.mask for i in inst], truths), [i.score for i in inst], 0.5)
    tp = int(m.tp.sum())
    recall, precision = tp / len(truths), tp / max(len(inst), 1)
    # Measured (defaults, seed 0): red R 0.71 P 0.77, yellow R 0.69 P 0.90, pomegranate R 0.64
    # P 0.82. Floors with a margin; the synthetic benchmark is the real yardstick.
    assert recall >= 0.55, f"{cultivar}: recall {recall:.2f} ({tp} of {len(truths)})"
    assert precision >= 0.65, f"{cultivar}: precision {precision:.2f} ({tp} of {len(inst)})"


def test_touching_red_spheres_at_same_depth_are_two_instances():
    # Two spheres touching side by side at the same depth: no depth jump where they touch.
    fruits = [((130, 120), 26), ((182, 120), 26)]
    img, truths = scene(fruits, seed=9)
    depth = sphere_depth(fruits, [0.9, 0.9])
    inst = ColorSegmenter(rng=0).segment(img, depth)
    assert len(inst) == 2
    assert np.all(best_ious(inst, truths) >= 0.8)
