"""The outline's aspect test at any orientation (``SizingConfig.aspect_any_angle``,
:func:`pomona.rgbd.outline.implausible_aspect`): a flat fruit lying on its side is taller than
wide in the image, and still a fruit."""

import dataclasses

import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.rgbd.outline import implausible_aspect
from pomona.rgbd.silhouette import fit_silhouette
from pomona.rgbd.sizing import measure_fruit_rgbd
from pomona.rgbd.sizing_config import SizingConfig, field_sizing

CAM = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)


def _lying_flat_fruit(center=(0.02, -0.01, 0.8), a=0.04, h=0.028, wall=2.5):
    """Exact z-buffer of an oblate spheroid (equatorial radius ``a``, half-height ``h``) whose
    stem lies along the camera's x axis, before a wall: (mask, depth)."""
    rays = CAM.pixel_rays()
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    s = np.array([a / h, 1.0, 1.0])  # squash x: the spheroid becomes a sphere of radius a
    ds, cs = d * s, np.asarray(center, float) * s
    qa = (ds * ds).sum(-1)
    b = ds @ cs
    disc = b**2 - qa * (cs @ cs - a * a)
    hit = disc > 0
    z = (b - np.sqrt(np.where(hit, disc, 0.0))) / qa * d[..., 2]
    return hit, np.where(hit, z, wall)


def test_the_ratio_of_the_axes_is_tested_whatever_the_stem_direction():
    mask, depth = _lying_flat_fruit()
    sil = fit_silhouette(mask, CAM, depth)
    any_angle = SizingConfig(aspect_any_angle=True)
    for ratio, stem_up, any_side in (
        (0.8, False, False),
        (1.1, False, False),
        (1.4, True, False),  # a flat fruit on its side: 1 / 0.71
        (1.5, True, False),
        (0.68, False, False),  # a flat fruit upright: the same ratio stem-up admits
        (1.6, True, True),  # more elongated than any fruit the prior admits
        (0.6, True, True),
    ):
        s = dataclasses.replace(sil, tan_axes=np.array([0.04, 0.04 * ratio]))
        assert implausible_aspect(s, SizingConfig()) == stem_up, ratio
        assert implausible_aspect(s, any_angle) == any_side, ratio


def test_the_field_profile_sizes_a_flat_fruit_on_its_side_by_its_outline():
    mask, depth = _lying_flat_fruit()
    cfg = field_sizing()
    assert cfg.aspect_any_angle and not SizingConfig().aspect_any_angle
    est = measure_fruit_rgbd(mask, depth, CAM, config=cfg, rng=0)
    assert est.method.startswith("silhouette")
    # Its largest width less a tenth of its excess over the smallest: 80 - 0.1 * 24 mm.
    assert abs(est.diameter - 0.0776) < 0.0015
    # The stem-up test takes the outline, 1.43 times taller than wide, for none.
    stem_up = dataclasses.replace(cfg, aspect_any_angle=False)
    est = measure_fruit_rgbd(mask, depth, CAM, config=stem_up, rng=0)
    assert est.method.startswith("sphere")
