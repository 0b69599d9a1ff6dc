"""The video road's outline snapped onto the keyframe's colour edge (pomona.video.edges).

Truth: a sphere of 80 mm rendered (16 samples a pixel, then blurred and noisy) into six
calibrated views at 0.9-1.1 m (about 55 px across); its masks are the pixels whose centres see
it, eroded or dilated by one pixel as a segmenter's are. Measured: without the snap a 1-px mask
error is 4.2-4.3 mm of diameter; with it the fit comes within 0.3-0.4 mm (the true mask: 0.01 mm
unsnapped, 0.36 mm snapped: the L*a*b* half-way crossing of a blurred edge lies a little outside
the half-coverage one).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.video.associate import FruitTrack, View, outline_observations
from pomona.video.crops import ColorPatches, CropInstance
from pomona.video.edges import EdgeSnapConfig, crack_normals, snap_outline
from pomona.video.outline import (
    OutlineConfig,
    OutlineObservation,
    fit_outline_sphere,
    mask_outline,
)

CENTER = np.array([0.02, -0.01, 0.0])
RADIUS = 0.04
INTR = CameraIntrinsics(fx=600.0, fy=600.0, cx=79.5, cy=59.5, width=160, height=120)
FRUIT, BACKGROUND = np.array([175.0, 35.0, 45.0]), np.array([70.0, 125.0, 55.0])


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return np.concatenate([R, (-R @ eye)[:, None]], axis=1)


def _sees(cfw: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Whether the rays through pixel positions (u, v) meet the sphere."""
    c = cfw[:, :3] @ CENTER + cfw[:, 3]
    d = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1)
    cos = (d @ c) / (np.linalg.norm(d, axis=-1) * np.linalg.norm(c))
    return cos > np.sqrt(1 - (RADIUS / np.linalg.norm(c)) ** 2)


def _view(k: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cam_from_world, true mask (H, W) bool, colour (H, W, 3) uint8) of view ``k``."""
    a = np.deg2rad(-40 + 16 * k)
    dist = 0.9 + 0.04 * k
    eye = np.array([dist * np.sin(a), 0.05 * np.cos(3 * a), -dist * np.cos(a)])
    cfw = _look_at(eye, CENTER + np.array([0.01, 0.005, 0.0]))
    h, w, ss = INTR.height, INTR.width, 4
    vs, us = np.mgrid[0 : h * ss, 0 : w * ss]
    cover = _sees(cfw, (us + 0.5) / ss - 0.5, (vs + 0.5) / ss - 0.5)
    cover = cover.reshape(h, ss, w, ss).mean(axis=(1, 3))[..., None]
    img = cv2.GaussianBlur(cover * FRUIT + (1 - cover) * BACKGROUND, (0, 0), 0.8)
    img = np.clip(img + rng.normal(0.0, 2.0, img.shape), 0, 255).astype(np.uint8)
    vv, uu = np.mgrid[0:h, 0:w]
    return cfw, _sees(cfw, uu.astype(float), vv.astype(float)), img


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(3)
    return [_view(k, rng) for k in range(6)]


def _grow(mask: np.ndarray, px: int) -> np.ndarray:
    op = cv2.dilate if px > 0 else cv2.erode
    return op(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=abs(px)) > 0


def _diameter_error_mm(views, grow: int, snap: bool) -> float:
    obs = [
        OutlineObservation(cfw, INTR, mask=_grow(m, grow), color=img if snap else None)
        for cfw, m, img in views
    ]
    cfg = OutlineConfig(model="sphere", sphere_bias=1.0, sphere_std=0.001)
    fit = fit_outline_sphere(obs, cfg)
    return 1e3 * (fit.diameter - 2 * RADIUS)


@pytest.mark.parametrize("grow", [-1, 1])
def test_a_mask_a_pixel_off_is_sized_right_once_snapped(views, grow):
    raw = _diameter_error_mm(views, grow, snap=False)
    snapped = _diameter_error_mm(views, grow, snap=True)
    # a pixel all round (the 3x3 square: 1-1.4 px) is about 4 mm at 600 px focal and 0.9-1.1 m
    assert 2.5 < abs(raw) < 4.5 and np.sign(raw) == grow
    assert abs(snapped) < 0.5


def test_the_true_mask_stays_right_when_snapped(views):
    assert abs(_diameter_error_mm(views, 0, snap=False)) < 0.6
    assert abs(_diameter_error_mm(views, 0, snap=True)) < 0.5


def test_the_normals_point_out_of_the_mask(views):
    _, m, _ = views[0]
    pts = mask_outline(m)
    n = crack_normals(m, pts)
    centre = np.argwhere(m).mean(axis=0)[::-1]
    radial = (pts - centre) / np.linalg.norm(pts - centre, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.percentile(np.sum(n * radial, axis=1), 5) > 0.93


def test_cracks_near_an_occluder_or_the_border_are_not_moved(views):
    _, m, img = views[2]
    # the mask a pixel short all round; a nearer fruit right of the fruit's right limb (2.5 px
    # beyond the mask's edge), the image's border at its left limb (1 px beyond it)
    cols = np.flatnonzero(m.any(axis=0))
    left = cols[0]
    occ = np.zeros_like(m)
    occ[:, cols[-1] + 2 :] = True
    mask, occ, img = _grow(m, -1)[:, left:], occ[:, left:], img[:, left:]
    right = cols[-1] - left
    pts = mask_outline(mask, occ)
    out, moved = snap_outline(pts, mask, img, occ)
    assert np.array_equal(out[~moved], pts[~moved])
    n = crack_normals(mask, pts)
    near_occ = (pts[:, 0] > right - 1) & (n[:, 0] > 0.5)
    near_border = (pts[:, 0] < 1) & (n[:, 0] < -0.5)
    assert near_occ.sum() > 5 and near_border.sum() > 5
    assert not moved[near_occ | near_border].any()
    # the free ones (their search clear of both) moved out by what the erosion took: the 3x3
    # square's reach along the normal, |n_u| + |n_v| pixels
    reach = EdgeSnapConfig().reach_px
    free = (pts[:, 0] < right - reach) & (pts[:, 0] > reach + 2)
    assert free.sum() > 20 and moved[free].mean() > 0.9
    step = np.sum((out - pts)[free] * n[free], axis=1)
    assert abs(np.median(step - np.abs(n[free]).sum(axis=1))) < 0.25
    # without the occluder the right limb moves
    _, moved2 = snap_outline(pts, mask, img)
    assert moved2[near_occ].mean() > 0.9


def test_colour_kept_round_the_instances_gives_the_snapped_fit(views):
    vlist, members = [], []
    for k, (cfw, m, _) in enumerate(views):
        inst = CropInstance.from_mask(_grow(m, -1), 1.0)
        vlist.append(View(f"frame_{k:05d}", cfw, INTR, (inst,)))
        members.append((k, 0))
    track = FruitTrack(members=tuple(members), center=CENTER, radius=RADIUS)
    pad = EdgeSnapConfig().reach_px
    colors = {
        v.name: ColorPatches.around(img, v.instances, pad)
        for v, (_, _, img) in zip(vlist, views, strict=True)
    }
    obs = outline_observations(track, vlist, colors=colors)
    full = [OutlineObservation(cfw, INTR, mask=_grow(m, -1), color=img) for cfw, m, img in views]
    cfg = OutlineConfig(model="sphere", sphere_bias=1.0, sphere_std=0.001)
    a, b = fit_outline_sphere(obs, cfg), fit_outline_sphere(full, cfg)
    assert abs(a.diameter - b.diameter) < 1e-9
    # the patches hold the boxes and the pad, not the frame
    kept = sum(c.nbytes for c in colors.values())
    assert kept < 0.4 * sum(img.nbytes for _, _, img in views)


def test_clear_errors(views):
    _, m, img = views[0]
    pts = mask_outline(m)
    with pytest.raises(InputError, match="color must be"):
        snap_outline(pts, m, img[:-1])
    with pytest.raises(InputError, match="uint8"):
        snap_outline(pts, m, img.astype(float))
    with pytest.raises(InputError, match="mask must be"):
        snap_outline(pts, m.astype(np.uint8), img)
    with pytest.raises(InputError, match="blocked"):
        snap_outline(pts, m, img, np.zeros((3, 3), bool))
    with pytest.raises(InputError, match="points"):
        snap_outline(pts[:, :1], m, img)
    with pytest.raises(InputError, match="search_px"):
        EdgeSnapConfig(search_px=0.0)
    with pytest.raises(InputError, match="smooth_px"):
        EdgeSnapConfig(smooth_px=0.0)
    with pytest.raises(InputError, match="min_contrast"):
        EdgeSnapConfig(min_contrast=-1.0)
    with pytest.raises(InputError, match="ColorPatches"):
        ColorPatches.around(img.astype(np.float32), [], 3)
    bad = [OutlineObservation(c, INTR, mask=mm, color=im[:, :-2]) for c, mm, im in views]
    with pytest.raises(InputError, match="observation 0: color must be"):
        fit_outline_sphere(bad)


@pytest.mark.parametrize(
    "flags, snap, on_segmenter, on_masks",
    [([], None, True, False), (["--snap-edges", "off"], False, False, False),
     (["--snap-edges", "on"], True, True, True)],
)  # fmt: skip
def test_snap_edges_flag(flags, snap, on_segmenter, on_masks):
    from dataclasses import replace

    from pomona.cli.main import build_parser
    from pomona.cli.video import config_from_args
    from pomona.pipelines.video import snapping

    args = build_parser().parse_args(["video", "v.mp4", "--out", "o", *flags])
    cfg = config_from_args(args)
    assert cfg.snap_edges is snap
    assert snapping(cfg) is on_segmenter
    assert snapping(replace(cfg, masks_dir="maps")) is on_masks
