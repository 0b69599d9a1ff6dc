"""Two touching fruits merged into one mask in every keyframe, told apart from all their outlines
at once (:mod:`pomona.video.pairs`), and a fruit cut by a leaf left whole."""

import numpy as np
import pytest

from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError
from pomona.video.associate import FruitTrack, View, outline_observations
from pomona.video.crops import CropInstance
from pomona.video.outline import OutlineConfig, OutlineObservation, fit_outline_sphere
from pomona.video.pairs import PairConfig, fit_outline_pair, split_pairs

K = CameraIntrinsics(width=240, height=180, fx=300.0, fy=300.0, cx=119.5, cy=89.5)
# Two apples side by side, touching (74 and 68 mm), 0.8 m from cameras on a 70-degree arc.
R1, R2 = 0.037, 0.034
PAIR = [(np.array([-R1, 0.0, 0.0]), R1), (np.array([R2, 0.004, 0.008]), R2)]
# The outline fit's settings for a segmenter's masks (a bleed cut), spheres sized as spheres.
OUTLINE = OutlineConfig(bleed_px=3.0)
SPHERE = OutlineConfig(model="sphere", sphere_bias=1.0, bleed_px=3.0)


def _look_at(eye: np.ndarray) -> np.ndarray:
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return np.hstack([R, (-R @ eye)[:, None]])


def _cameras(n: int = 10) -> list[np.ndarray]:
    a = np.radians(np.linspace(-35.0, 35.0, n))
    eyes = np.stack([0.8 * np.sin(a), -0.8 * np.cos(a), 0.05 * np.sin(3 * a)], axis=1)
    return [_look_at(e) for e in eyes]


def _render(cfw: np.ndarray, spheres) -> np.ndarray:
    """(H, W) bool: the pixels whose ray meets one of the spheres."""
    yy, xx = np.mgrid[: K.height, : K.width]
    d = np.stack([(xx - K.cx) / K.fx, (yy - K.cy) / K.fy, np.ones(xx.shape)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    out = np.zeros(xx.shape, bool)
    for c, r in spheres:
        pc = cfw[:, :3] @ c + cfw[:, 3]
        dist = np.linalg.norm(pc)
        out |= d @ (pc / dist) >= np.cos(np.arcsin(r / dist))
    return out


def _leaf_cut(cfw: np.ndarray) -> np.ndarray:
    """One apple with a leaf's band across its middle in every view."""
    m = _render(cfw, PAIR[:1])
    vv, uu = np.nonzero(m)
    yy, xx = np.mgrid[: K.height, : K.width]
    leaf = np.abs(0.6 * (xx - uu.mean()) + 0.8 * (yy - vv.mean()) - 4.0) < 5.0
    return m & ~leaf


def test_two_touching_fruits_merged_in_every_view_are_two():
    cams = _cameras()
    views = []
    for k, cfw in enumerate(cams):
        merged = _render(cfw, PAIR)
        assert (merged ^ _render(cfw, PAIR[:1])).sum() > 100  # both seen, one mask
        views.append(View(f"v{k}", cfw, K, (CropInstance.from_mask(merged, 0.9),)))
    track = FruitTrack(tuple((k, 0) for k in range(len(cams))), np.zeros(3), 0.07)
    cut, splits = split_pairs(views, [track], [track], OUTLINE, PairConfig())
    assert len(splits) == 1 and splits[0].pair.accepted and splits[0].pair.gain > 100
    # The pair decides the cut; each fruit is sized again from its own piece's outlines (the
    # other piece, nearer the camera or not, set aside as its occluder where it is in front).
    p, tracks = splits[0].pair, splits[0].fruits
    assert all(len(v.instances) == 2 for v in cut)
    assert [len(t.members) for t in tracks] == [len(cams), len(cams)]
    fits = [fit_outline_sphere(outline_observations(t, cut, tracks), SPHERE) for t in tracks]
    found = sorted(fits, key=lambda f: f.center[0])
    for fit, (c, r) in zip(found, PAIR, strict=True):
        assert abs(fit.diameter - 2 * r) < 1.5e-3, (fit.diameter, 2 * r)
        assert np.linalg.norm(fit.center - c) < 2e-3
    # The pair fit itself: each sphere within 1.5 mm of a true fruit's centre and size.
    for j in np.argsort(p.centers[:, 0]):
        c, r = PAIR[int(p.centers[j, 0] > 0)]
        assert np.linalg.norm(p.centers[j] - c) < 1.5e-3
        assert abs(p.radii[j] - r) < 0.75e-3
    # One sphere cannot: its fit on the merged masks is no fruit (too uncertain, or sized off).
    one = fit_outline_sphere([OutlineObservation(c, K, mask=_render(c, PAIR)) for c in cams])
    assert one.diameter_std > 0.25 * one.diameter or abs(one.diameter - 2 * R1) > 5e-3


def test_a_split_tracks_fragment_goes_to_the_fruit_it_lies_on():
    """A piece of the second fruit cut off its merged mask (a leaf's stalk across it) in one
    view, the track's fragment there: it joins that fruit's track, not the other's nor none."""
    cams = _cameras()
    views = []
    yy, xx = np.mgrid[: K.height, : K.width]
    for k, cfw in enumerate(cams):
        merged = _render(cfw, PAIR)
        if k != 5:
            views.append(View(f"v{k}", cfw, K, (CropInstance.from_mask(merged, 0.9),)))
            continue
        frag = merged & ((xx - 136) ** 2 + (yy - 87) ** 2 <= 16)  # fruit 2's disc: (132, 87)
        parts = (CropInstance.from_mask(m, 0.9) for m in (merged & ~frag, frag))
        views.append(View(f"v{k}", cfw, K, tuple(parts)))
    track = FruitTrack(tuple((k, 0) for k in range(len(cams))), np.zeros(3), 0.07, ((5, 1),))
    _, splits = split_pairs(views, [track], [track], OUTLINE, PairConfig())
    assert len(splits) == 1
    second = int(np.argmax(splits[0].pair.centers[:, 0]))
    fruits = splits[0].fruits
    assert fruits[second].fragments == ((5, 1),) and fruits[1 - second].fragments == ()


def test_a_fruit_cut_by_a_leaf_is_not_split():
    cams = _cameras()
    for masks in ([_leaf_cut(c) for c in cams], [_render(c, PAIR[:1]) for c in cams]):
        obs = [OutlineObservation(c, K, mask=m) for c, m in zip(cams, masks, strict=True)]
        p = fit_outline_pair(obs, OUTLINE)
        assert not p.accepted and p.reason, p
        assert p.gain < PairConfig().min_gain  # a second sphere explains nothing more
        assert abs(p.single[3] - R1) < 1e-3  # the one sphere is the fruit
    # Nor is a track cut whose pair is not accepted.
    views = [
        View(f"v{k}", c, K, (CropInstance.from_mask(_leaf_cut(c), 0.9),))
        for k, c in enumerate(cams)
    ]
    track = FruitTrack(tuple((k, 0) for k in range(len(cams))), PAIR[0][0], R1)
    cut, splits = split_pairs(views, [track], [track], OUTLINE)
    assert not splits and all(len(v.instances) == 1 for v in cut)


def test_clear_errors():
    with pytest.raises(InputError, match="PairConfig"):
        PairConfig(min_sep=1.5, max_sep=1.2)
    with pytest.raises(InputError, match="PairConfig"):
        PairConfig(min_views=0)
    with pytest.raises(InputError, match="size_sigma > 0"):
        PairConfig(size_sigma=0.0)
    cam = _cameras(1)[0]
    obs = [OutlineObservation(cam, K, mask=_render(cam, PAIR))]
    with pytest.raises(FitError, match="view"):
        fit_outline_pair(obs, OUTLINE)
    with pytest.raises(InputError, match="typical diameter must be positive"):
        fit_outline_pair(obs, OUTLINE, diameter=0.0)
    with pytest.raises(InputError, match="typical diameter must be positive"):
        split_pairs([], [], [], OUTLINE, diameter=float("nan"))
