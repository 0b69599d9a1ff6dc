"""The field-robust outline: the two-sided colour-edge search, the largest width of an oblate fruit
at any orientation, and masks with a leaf bit or a cut shaded side."""

import math

import cv2
import numpy as np
import pytest

from pomona.rgbd.edge_search import search_edges
from pomona.rgbd.edges import CONTOUR_BIAS_PX, free_edges_with_normals, snap_to_edges
from pomona.rgbd.silhouette import fit_silhouette
from spheres import CAM


def _disc_image(center, radius, size=200, fruit=(190, 40, 35), leaves=(45, 115, 40)):
    """(H, W, 3) uint8: an anti-aliased disc on foliage colour, blurred by 0.6 px as the
    simulator's optics."""
    ss = 8
    yy, xx = np.mgrid[: size * ss, : size * ss] / ss
    cover = ((xx - center[0]) ** 2 + (yy - center[1]) ** 2 < radius**2).astype(np.float32)
    cover = cv2.resize(cover, (size, size), interpolation=cv2.INTER_AREA)[..., None]
    img = np.float32(leaves) * (1 - cover) + np.float32(fruit) * cover
    return cv2.GaussianBlur(img, (0, 0), 0.6).astype(np.uint8)


def _radius_after(snap, mask, img, center):
    cnt, _free, nrm = free_edges_with_normals(
        mask, None, f_px=1000.0, occupied=None, probe_px=(2, 3, 4)
    )
    pts = cnt.astype(float)
    q = pts + snap(pts, nrm, img)[:, None] * nrm
    return float(np.mean(np.hypot(q[:, 0] - center[0], q[:, 1] - center[1])))


@pytest.mark.parametrize("shift", [-3.0, -1.5, 0.0, 1.5, 3.0])
def test_search_finds_the_colour_edge_of_a_mask_off_either_way(shift):
    c, r = (100.3, 99.6), 40.3
    img = _disc_image(c, r)
    yy, xx = np.mgrid[:200, :200]
    mask = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < (r + shift) ** 2

    def search(p, n, i):
        off = search_edges(p, n, i, search_px=4.0)
        return np.where(np.isnan(off), CONTOUR_BIAS_PX, off)

    found = _radius_after(search, mask, img, c)
    assert abs(found - r) < 0.15
    # The outward-only snap cannot pull in a mask grown over the background.
    outward = _radius_after(snap_to_edges, mask, img, c)
    if shift >= 1.5:
        assert outward - r > shift - 0.6


def test_search_leaves_a_cut_across_the_fruit_alone():
    # The mask's edge is a chord across the fruit itself: no colour step there.
    c, r = (100.0, 100.0), 40.0
    img = _disc_image(c, r)
    yy, xx = np.mgrid[:200, :200]
    mask = ((xx - c[0]) ** 2 + (yy - c[1]) ** 2 < r**2) & (xx < 120)
    cnt, _free, nrm = free_edges_with_normals(
        mask, None, f_px=1000.0, occupied=None, probe_px=(2, 3, 4)
    )
    # (Its ends, within the search of the limb, may go to the limb.)
    on_chord = (np.abs(cnt[:, 0] - 119) < 0.5) & (np.abs(cnt[:, 1] - c[1]) < 25)
    off = search_edges(cnt.astype(float), nrm, img, search_px=4.0)
    assert on_chord.sum() > 30
    assert np.all(np.isnan(off[on_chord]))


def _tilted_spheroid(a, c, tilt, dist, cam=CAM):
    """(ids, depth): an oblate spheroid (equatorial half-axis ``a``, polar ``c``) at ``dist`` on
    the optical axis of ``cam``, its stem axis tilted by ``tilt`` radians from image up
    towards image right (the camera then sees the stem across the image)."""
    rays = cam.pixel_rays()
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    ax = np.array([math.sin(tilt), -math.cos(tilt), 0.0])  # stem axis
    cen = np.array([0.0, 0.0, dist])
    # Quadric: points p with |p_perp|^2 / a^2 + (p . ax)^2 / c^2 = 1, p = t d - cen.
    q = np.eye(3) / a**2 + np.outer(ax, ax) * (1 / c**2 - 1 / a**2)
    qa = np.einsum("...i,ij,...j->...", d, q, d)
    qb = -2 * np.einsum("...i,ij,j->...", d, q, cen)
    qc = cen @ q @ cen - 1
    disc = qb**2 - 4 * qa * qc
    hit = disc > 0
    t = (-qb - np.sqrt(np.where(hit, disc, 0))) / (2 * qa)
    depth = np.where(hit, t * d[..., 2], 2.5)
    return hit.astype(int), depth


@pytest.mark.parametrize("tilt", [0.0, 0.8, math.pi / 2])
def test_an_oblate_fruit_is_sized_to_its_equator_at_any_tilt(tilt):
    from pomona.rgbd.outline import outline_reading
    from pomona.rgbd.sizing_config import SizingConfig

    a, c, dist = 0.04, 0.031, 1.0  # 80 mm wide, aspect 0.78 (shape "B")
    ids, depth = _tilted_spheroid(a, c, tilt, dist)
    mask = ids == 1
    cfg = SizingConfig(largest_width=True)
    sil = fit_silhouette(mask, CAM, depth, config=cfg.silhouette)
    got = outline_reading(sil, mask, depth, CAM, cfg)
    # A pixel is 2.7 mm here; the equator within a third of one.
    assert abs(got.diameter - 2 * a) < 0.0012
    if tilt > 1.0:
        # Across the expected stem direction (image up) the outline shows the polar axis.
        old = outline_reading(sil, mask, depth, CAM, SizingConfig())
        assert 2 * a - old.diameter > 0.008


@pytest.mark.parametrize(
    "kind, degradation",
    [
        ("leaf bit", dict(edge_px=(0.0, 0.0), leaf_bit_prob=1.0, shaded_prob=0.0)),
        ("shaded side cut", dict(edge_px=(0.0, 0.0), leaf_bit_prob=0.0, shaded_prob=1.0)),
        ("all (edges 1-3 px off)", {}),
    ],
)
def test_a_field_mask_is_sized_to_the_fruit_rim(kind, degradation):
    from pomona.camera import CameraIntrinsics
    from pomona.synth.realism import MaskDegradation, degrade_mask

    cam = CameraIntrinsics(320, 320, 1000.0, 1000.0, 159.5, 159.5)
    ids, depth = _tilted_spheroid(0.04, 0.031, 0.8, 1.0, cam=cam)  # 80 px wide, aspect 0.78
    fruit = ids == 1
    color = np.zeros((*ids.shape, 3), np.uint8)
    color[:] = (40, 110, 40)
    color[fruit] = (170, 30, 30)
    color = cv2.GaussianBlur(color, (0, 0), 0.6)
    true_px = 0.04 / math.sqrt(1 - 0.04**2) * cam.fx
    settings = MaskDegradation(**degradation)
    err, plain = [], []
    for seed in range(8):
        mask = degrade_mask(fruit, seed, settings, color)
        for rim, out in ((1.5, err), (0.0, plain)):
            sil = fit_silhouette(mask, cam, depth, color=color, snap_search_px=4.0, rim_tol_px=rim)
            out.append(max(sil.tan_axes) * cam.fx - true_px)
    assert np.max(np.abs(err)) < 0.4, kind  # pixels of half-width (a pixel is 1 mm here)
    if kind == "leaf bit":
        # Without the rim's consensus the bulge widens the outline.
        assert np.max(plain) > 1.5


def test_field_sizing_reads_a_tilted_flat_fruit_near_its_equator():
    from pomona.rgbd.outline import outline_reading
    from pomona.rgbd.sizing_config import SizingConfig, field_sizing

    cfg = field_sizing()
    assert cfg.largest_width and cfg.silhouette.snap_search_px > 0 and cfg.silhouette.rim_tol_px > 0
    assert field_sizing(SizingConfig(core_fraction=0.5)).core_fraction == 0.5
    a, c = 0.04, 0.031
    ids, depth = _tilted_spheroid(a, c, math.pi / 2, 1.0)
    mask = ids == 1
    sil = fit_silhouette(mask, CAM, depth, config=cfg.silhouette)
    got = outline_reading(sil, mask, depth, CAM, cfg).diameter
    # The major axis less a tenth of its excess over the minor (the hedge for tall fruit).
    expect = 2 * a - cfg.minor_weight * 2 * (a - c)
    assert abs(got - expect) < 0.0012
    assert abs(got - 2 * a) < 0.003


@pytest.mark.parametrize(
    "kind, options, match",
    [
        ("silhouette", {"snap_search_px": -1.0}, "snap_search_px"),
        ("silhouette", {"rim_tol_px": float("nan")}, "rim_tol_px"),
        ("silhouette", {"rim_min_free_fraction": 1.5}, "rim_min_free_fraction"),
        ("sizing", {"minor_weight": -0.1}, "minor_weight"),
    ],
)
def test_bad_field_options_are_refused(kind, options, match):
    from pomona.errors import InputError
    from pomona.rgbd.cone import SilhouetteConfig
    from pomona.rgbd.sizing_config import SizingConfig

    with pytest.raises(InputError, match=match):
        (SilhouetteConfig if kind == "silhouette" else SizingConfig)(**options)
