"""Ray casting of a :class:`~pomona.synth.scene.Scene` in vectorised numpy: colour, depth, ids.

How it works:

- Every object gets a bounding sphere; its projection gives a pixel box, and only the pixels of
  that box are intersected with the object (all objects of a kind at once, as one flat candidate
  list).
- Intersections are analytic for leaves (pointed elliptical discs), branches (capsules), ArUco
  boards, the ground and the background row. A fruit is star-shaped (``|q| = r(q/|q|)`` in its
  frame): the ray is sampled at 24 points across the fruit's bounding sphere, the first sign change
  of ``g(t) = |q(t)| - r(q(t)/|q(t)|)`` brackets the entry point, and Illinois false-position steps
  refine it to about 1e-7 m, so a rendered depth lies on the true surface to well under 0.01 mm.
- A z-buffer (a sort of all candidate hits by pixel and distance) picks the nearest hit.
- Shading, in linear light: ``albedo * (ambient * sky_visibility + sun * max(0, n.s) * lit)``. Cast
  shadows come from a shadow map: the scene is ray cast once more with parallel rays from the sun
  (about 5 mm texels) and a point is lit when nothing lies nearer the sun (2x2 percentage-closer
  filtering, 1.5 cm bias). Sky visibility darkens points deep inside the canopy ellipsoid (a cheap
  stand-in for ambient occlusion).

Outputs (:class:`RenderOutput`): sRGB colour (uint8), linear radiance, depth along the camera ``z``
axis in metres (0 where a ray hits only sky), the instance id map (0 background, fruit ids >= 1),
the camera-frame normals and the albedo (the sensor models need both), and each fruit's full
(unoccluded) mask, cropped to its box, from which visible fractions follow.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.synth import texture
from pomona.synth.scene import Scene

# Surface codes in RenderOutput.surface.
SKY, GROUND, HEDGE, BRANCH, LEAF, FRUIT, MARKER = 0, 1, 2, 3, 4, 5, 6
SURFACE_NAMES = ("sky", "ground", "hedge", "branch", "leaf", "fruit", "marker")

_HEDGE_TOP = 3.2  # height of the background row, metres
_N_MARCH = 24
_N_REFINE = 14


@dataclass(frozen=True)
class Lighting:
    """Light on the scene (linear units; 1.0 sun on a white surface facing it is full scale).

    Attributes:
        name: preset name.
        sun_azimuth, sun_elevation: direction towards the sun, radians (azimuth from world ``+x``
            towards ``+y``).
        sun: sun irradiance.
        ambient: sky irradiance (diffuse).
        exposure: multiplier applied before the sRGB curve (over 1 clips highlights).
        shadows: cast shadows from the sun.
        sky_color: linear RGB of the sky seen directly.
    """

    name: str
    sun_azimuth: float
    sun_elevation: float
    sun: float
    ambient: float
    exposure: float = 1.0
    shadows: bool = True
    sky_color: tuple[float, float, float] = (0.55, 0.7, 0.95)

    @property
    def sun_dir(self) -> np.ndarray:
        ce = math.cos(self.sun_elevation)
        return np.array(
            [
                ce * math.cos(self.sun_azimuth),
                ce * math.sin(self.sun_azimuth),
                math.sin(self.sun_elevation),
            ]
        )

    def irradiance(self, normal: np.ndarray, sky_vis=1.0, lit=1.0) -> np.ndarray:
        """Irradiance on Lambertian surfaces: ``ambient * sky_vis * (0.75 + 0.25 n_z) + sun *
        max(0, n.s) * lit``.

        Args:
            normal: (N, 3) unit world normals.
            sky_vis: (N,) or scalar share of the sky seen (a stand-in for ambient occlusion).
            lit: (N,) or scalar share of the sun reaching the surface (cast shadows).

        Returns:
            (N,) irradiance, linear units.
        """
        hemi = 0.75 + 0.25 * normal[:, 2]
        ndl = np.clip(normal @ self.sun_dir, 0, None)
        return self.ambient * sky_vis * hemi + self.sun * ndl * lit


LIGHTING_PRESETS: dict[str, Lighting] = {
    # Overcast: soft light from the whole sky, faint sun, no hard shadows.
    "cloudy": Lighting("cloudy", -2.0, 0.9, 0.25, 1.15, 1.2, False, (0.75, 0.78, 0.82)),
    # Clear day, sun behind-left of the robot: strong directional light, hard shadows.
    "sunny": Lighting("sunny", -2.3, 0.75, 1.6, 0.45, 1.0, True, (0.45, 0.62, 0.95)),
    # The same sun with the exposure set for the shadows: highlights clip.
    "overexposed": Lighting("overexposed", -2.3, 0.75, 1.6, 0.45, 2.6, True, (0.45, 0.62, 0.95)),
}


def get_lighting(name_or_lighting: str | Lighting) -> Lighting:
    if isinstance(name_or_lighting, Lighting):
        return name_or_lighting
    try:
        return LIGHTING_PRESETS[name_or_lighting]
    except KeyError:
        raise InputError(
            f"unknown lighting '{name_or_lighting}'; choose one of {', '.join(LIGHTING_PRESETS)}"
        ) from None


@dataclass(frozen=True, eq=False)
class CropMask:
    """A boolean mask stored inside its box: ``mask`` covers rows ``y0:y0+h``, columns
    ``x0:x0+w``."""

    x0: int
    y0: int
    mask: np.ndarray

    @property
    def area(self) -> int:
        return int(self.mask.sum())

    def to_full(self, height: int, width: int) -> np.ndarray:
        out = np.zeros((height, width), bool)
        h, w = self.mask.shape
        out[self.y0 : self.y0 + h, self.x0 : self.x0 + w] = self.mask
        return out


@dataclass(frozen=True, eq=False)
class RenderOutput:
    """One rendered view.

    Attributes:
        color: (H, W, 3) uint8 sRGB.
        radiance: (H, W, 3) float32 linear radiance before exposure.
        depth: (H, W) float32 metres along the camera z axis, perfect; 0 where only sky.
        instance_ids: (H, W) int32, 0 background, fruit ids >= 1.
        surface: (H, W) uint8 surface code (SKY, GROUND, HEDGE, BRANCH, LEAF, FRUIT, MARKER).
        normals_cam: (H, W, 3) float32 unit normals in the camera frame (facing the camera).
        albedo: (H, W, 3) float32 linear reflectance.
        full_masks: fruit id -> unoccluded in-image mask of that fruit (fruits that project into
            view).
        intrinsics: the camera.
        world_from_cam: (4, 4).
        timings: seconds per stage.
    """

    color: np.ndarray
    radiance: np.ndarray
    depth: np.ndarray
    instance_ids: np.ndarray
    surface: np.ndarray
    normals_cam: np.ndarray
    albedo: np.ndarray
    full_masks: dict[int, CropMask]
    intrinsics: CameraIntrinsics
    world_from_cam: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


# --- ray sets ----------------------------------------------------------------------------------
class _PerspectiveRays:
    """Rays of a pinhole camera, in the world frame; ``t`` along a ray with camera ``z = 1`` is
    depth."""

    def __init__(self, intr: CameraIntrinsics, world_from_cam: np.ndarray):
        self.w, self.h = intr.width, intr.height
        self.intr = intr
        self.R = world_from_cam[:3, :3]
        self.o = world_from_cam[:3, 3]

    def boxes(self, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(N, 4) int pixel boxes (u0, v0, u1, v1) exclusive-end of spheres, clipped; empty ones
        have u1 <= u0."""
        pc = (centers - self.o) @ self.R  # camera frame
        x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
        out = np.zeros((len(pc), 4), np.int64)
        it = self.intr
        for k, (a, f, c, size) in enumerate(((x, it.fx, it.cx, self.w), (y, it.fy, it.cy, self.h))):
            d = np.hypot(a, z)
            ok = (d > radii * 1.0001) & (z > 0)
            alpha = np.arcsin(np.clip(radii / np.maximum(d, 1e-12), 0, 1))
            theta = np.arctan2(a, z)
            lo_ang, hi_ang = theta - alpha, theta + alpha
            okang = ok & (lo_ang > -np.pi / 2 + 1e-3) & (hi_ang < np.pi / 2 - 1e-3)
            lo = np.where(okang, f * np.tan(np.clip(lo_ang, -1.5, 1.5)) + c, -1)
            hi = np.where(okang, f * np.tan(np.clip(hi_ang, -1.5, 1.5)) + c, size)
            # Camera inside the sphere, or the sphere behind: all or nothing.
            behind = (z + radii) <= 0
            lo = np.where(behind, size, lo)
            hi = np.where(behind, -1, hi)
            out[:, k] = np.clip(np.floor(lo) - 1, 0, size)
            out[:, k + 2] = np.clip(np.ceil(hi) + 2, 0, size)
        return out

    def rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        it = self.intr
        dc = np.stack([(u - it.cx) / it.fx, (v - it.cy) / it.fy, np.ones(len(u))], axis=1)
        return np.broadcast_to(self.o, dc.shape), dc @ self.R.T


class _OrthoRays:
    """Parallel rays along ``direction`` from a plane grid (for the sun's shadow map)."""

    def __init__(self, direction: np.ndarray, centers: np.ndarray, radii: np.ndarray, texel: float):
        d = direction / np.linalg.norm(direction)
        a = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
        ex = np.cross(d, a)
        ex /= np.linalg.norm(ex)
        ey = np.cross(d, ex)
        self.d, self.ex, self.ey = d, ex, ey
        pu, pv, pt = centers @ ex, centers @ ey, centers @ d
        u0, v0 = (pu - radii).min(), (pv - radii).min()
        u1, v1 = (pu + radii).max(), (pv + radii).max()
        self.texel = max(texel, (u1 - u0) / 1024, (v1 - v0) / 1024)
        self.w = math.ceil((u1 - u0) / self.texel) + 1
        self.h = math.ceil((v1 - v0) / self.texel) + 1
        self.o0 = ex * u0 + ey * v0 + d * ((pt - radii).min() - 0.5)

    def to_grid(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = p - self.o0
        return q @ self.ex / self.texel, q @ self.ey / self.texel, q @ self.d

    def boxes(self, centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
        u, v, _ = self.to_grid(centers)
        r = radii / self.texel
        out = np.stack(
            [np.floor(u - r) - 1, np.floor(v - r) - 1, np.ceil(u + r) + 2, np.ceil(v + r) + 2], 1
        )
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, self.w)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, self.h)
        return out.astype(np.int64)

    def rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        o = self.o0 + np.outer(u * self.texel, self.ex) + np.outer(v * self.texel, self.ey)
        return o, np.broadcast_to(self.d, o.shape)


def _candidates(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flatten pixel boxes into (object index, u, v) per candidate pixel."""
    w = np.maximum(boxes[:, 2] - boxes[:, 0], 0)
    h = np.maximum(boxes[:, 3] - boxes[:, 1], 0)
    n = w * h
    total = int(n.sum())
    if total == 0:
        e = np.zeros(0, np.int64)
        return e, e, e
    obj = np.repeat(np.arange(len(boxes)), n)
    start = np.cumsum(n) - n
    k = np.arange(total) - start[obj]
    u = boxes[obj, 0] + k % w[obj]
    v = boxes[obj, 1] + k // w[obj]
    return obj, u, v


# --- intersections (world frame) ---------------------------------------------------------------
def _hit_leaves(scene: Scene, rays, tnear: float):
    lv = scene.leaves
    if len(lv) == 0:
        return None
    obj, u, v = _candidates(rays.boxes(lv.centers, lv.half_length * 1.02))
    o, d = rays.rays(u.astype(float), v.astype(float))
    n = lv.normals[obj]
    den = np.einsum("ij,ij->i", n, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("ij,ij->i", n, lv.centers[obj] - o) / den
    ok = np.isfinite(t) & (t > tnear)
    p = o + t[:, None] * d
    rel = p - lv.centers[obj]
    x = np.einsum("ij,ij->i", rel, lv.midribs[obj]) / lv.half_length[obj]
    side = np.cross(n, lv.midribs[obj])
    y = np.einsum("ij,ij->i", rel, side) / lv.half_width[obj]
    # A pointed leaf: |y| <= (1 - x^2)^0.8, slightly broader towards the base (x < 0).
    prof = np.clip(1 - x * x, 0, None) ** 0.8 * (1 - 0.15 * x)
    ok &= (np.abs(x) <= 1) & (np.abs(y) <= prof)
    return obj[ok], u[ok], v[ok], t[ok], {"x": x[ok], "y": y[ok]}


def _hit_capsules(p0, p1, rad, rays, tnear: float):
    if len(p0) == 0:
        return None
    mid = (p0 + p1) / 2
    half = np.linalg.norm(p1 - p0, axis=1) / 2
    obj, u, v = _candidates(rays.boxes(mid, half + rad))
    o, d = rays.rays(u.astype(float), v.astype(float))
    a0, a1, r = p0[obj], p1[obj], rad[obj]
    ax = a1 - a0
    L = np.linalg.norm(ax, axis=1)
    ax = ax / L[:, None]
    m = o - a0
    dd = np.einsum("ij,ij->i", d, d)
    da = np.einsum("ij,ij->i", d, ax)
    ma = np.einsum("ij,ij->i", m, ax)
    md = np.einsum("ij,ij->i", m, d)
    mm = np.einsum("ij,ij->i", m, m)
    A = dd - da * da
    B = md - ma * da
    C = mm - ma * ma - r * r
    disc = B * B - A * C
    t_best = np.full(len(u), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (-B - np.sqrt(disc)) / A
    s = ma + tc * da
    okc = (disc >= 0) & (A > 1e-14) & (s >= 0) & (s <= L) & (tc > tnear)
    t_best = np.where(okc, tc, t_best)
    for cen in (a0, a1):
        mc = o - cen
        b = np.einsum("ij,ij->i", mc, d)
        c = np.einsum("ij,ij->i", mc, mc) - r * r
        dsc = b * b - dd * c
        with np.errstate(invalid="ignore"):
            ts = (-b - np.sqrt(dsc)) / dd
        oks = (dsc >= 0) & (ts > tnear)
        t_best = np.where(oks & (ts < t_best), ts, t_best)
    ok = np.isfinite(t_best)
    return obj[ok], u[ok], v[ok], t_best[ok], {}


def _hit_markers(scene: Scene, rays, tnear: float):
    mk = scene.markers
    if not mk:
        return None
    c = np.array([m.center_world for m in mk])
    half = np.array([m.size_m * (0.5 + m.margin) for m in mk])
    obj, u, v = _candidates(rays.boxes(c, half * math.sqrt(2) * 1.01))
    o, d = rays.rays(u.astype(float), v.astype(float))
    R = np.array([m.world_from_marker for m in mk])[obj]
    nrm = R[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("ij,ij->i", nrm, c[obj] - o) / np.einsum("ij,ij->i", nrm, d)
    p = o + t[:, None] * d
    rel = p - c[obj]
    mx = np.einsum("ij,ij->i", rel, R[:, :, 0])
    my = np.einsum("ij,ij->i", rel, R[:, :, 1])
    ok = np.isfinite(t) & (t > tnear) & (np.abs(mx) <= half[obj]) & (np.abs(my) <= half[obj])
    return obj[ok], u[ok], v[ok], t[ok], {"mx": mx[ok], "my": my[ok]}


def _fruit_g(shape, q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q, axis=-1)
    nn = np.maximum(n, 1e-12)
    theta = np.arccos(np.clip(q[..., 2] / nn, -1.0, 1.0))
    phi = np.arctan2(q[..., 1], q[..., 0])
    return n - shape.radius_at(theta, phi)


def _hit_fruits(scene: Scene, rays, tnear: float):
    """Per fruit, the entry point of each ray into its star-shaped surface."""
    fruits = scene.fruits
    if not fruits:
        return None
    centers = np.array([f.center_world for f in fruits])
    rb = np.array([f.bounding_radius for f in fruits])
    boxes = rays.boxes(centers, rb)
    objs, us, vs, ts = [], [], [], []
    for i, f in enumerate(fruits):
        b = boxes[i]
        if b[2] <= b[0] or b[3] <= b[1]:
            continue
        uu, vv = np.meshgrid(np.arange(b[0], b[2]), np.arange(b[1], b[3]))
        u, v = uu.ravel(), vv.ravel()
        o, d = rays.rays(u.astype(float), v.astype(float))
        R = f.world_from_fruit
        of = (o - f.center_world) @ R
        df = d @ R
        a = np.einsum("ij,ij->i", df, df)
        bb = np.einsum("ij,ij->i", of, df)
        c = np.einsum("ij,ij->i", of, of) - rb[i] ** 2
        disc = bb * bb - a * c
        sel = disc > 0
        if not sel.any():
            continue
        u, v, of, df, a, bb, disc = u[sel], v[sel], of[sel], df[sel], a[sel], bb[sel], disc[sel]
        sq = np.sqrt(disc)
        t0 = np.maximum((-bb - sq) / a, tnear)
        t1 = (-bb + sq) / a
        keep = t1 > t0
        u, v, of, df, t0, t1 = u[keep], v[keep], of[keep], df[keep], t0[keep], t1[keep]
        if len(u) == 0:
            continue
        s = np.linspace(0.0, 1.0, _N_MARCH)
        tt = t0[:, None] + (t1 - t0)[:, None] * s[None]
        g = _fruit_g(f.shape, of[:, None, :] + tt[..., None] * df[:, None, :])
        neg = g < 0
        has = neg.any(axis=1) & ~neg[:, 0]
        if not has.any():
            continue
        k = np.argmax(neg, axis=1)[has]
        rows = np.nonzero(has)[0]
        ta, tb = tt[rows, k - 1], tt[rows, k]
        ga, gb = g[rows, k - 1], g[rows, k]
        ofr, dfr = of[rows], df[rows]
        side = np.zeros(len(rows))
        for _ in range(_N_REFINE):  # Illinois false position
            tm = tb - gb * (tb - ta) / (gb - ga)
            gm = _fruit_g(f.shape, ofr + tm[:, None] * dfr)
            pos = gm > 0
            # Root in [tm, tb] when gm > 0 (ga > 0 > gb), else in [ta, tm].
            ta = np.where(pos, tm, ta)
            ga_new = np.where(pos, gm, ga)
            tb = np.where(pos, tb, tm)
            gb_new = np.where(pos, gb, gm)
            # Halve the stale end's value when the same end stays twice.
            gb_new = np.where(pos & (side > 0), gb_new * 0.5, gb_new)
            ga_new = np.where(~pos & (side < 0), ga_new * 0.5, ga_new)
            side = np.where(pos, 1.0, -1.0)
            ga, gb = ga_new, gb_new
        t_hit = np.where(np.abs(ga) < np.abs(gb), ta, tb)
        objs.append(np.full(len(rows), i))
        us.append(u[rows])
        vs.append(v[rows])
        ts.append(t_hit)
    if not objs:
        return None
    return np.concatenate(objs), np.concatenate(us), np.concatenate(vs), np.concatenate(ts), {}


def _zbuffer(w: int, h: int, t_bg: np.ndarray, hits: dict):
    """Nearest hit per pixel. Returns t (H*W,), kind (H*W,), index (H*W,), and per kind the
    positions in its hit arrays of the winning hits."""
    npx = w * h
    pix_l, t_l, kind_l, pos_l = [], [], [], []
    for kind, hit in hits.items():
        if hit is None or len(hit[0]) == 0:
            continue
        _, u, v, t, _ = hit
        pix_l.append(v * w + u)
        t_l.append(t)
        kind_l.append(np.full(len(t), kind, np.int16))
        pos_l.append(np.arange(len(t)))
    t_map = t_bg.copy()
    kind_map = np.full(npx, -1, np.int16)
    pos_map = np.full(npx, -1, np.int64)
    if pix_l:
        pix = np.concatenate(pix_l)
        t = np.concatenate(t_l)
        kind = np.concatenate(kind_l)
        pos = np.concatenate(pos_l)
        order = np.lexsort((t, pix))
        pix_s = pix[order]
        first = np.ones(len(pix_s), bool)
        first[1:] = pix_s[1:] != pix_s[:-1]
        win = order[first]
        pw = pix[win]
        better = t[win] < t_map[pw]
        win, pw = win[better], pw[better]
        t_map[pw] = t[win]
        kind_map[pw] = kind[win]
        pos_map[pw] = pos[win]
    return t_map, kind_map, pos_map


def _background(rays, w: int, h: int, scene: Scene):
    u = np.tile(np.arange(w, dtype=float), h)
    v = np.repeat(np.arange(h, dtype=float), w)
    o, d = rays.rays(u, v)
    t = np.full(w * h, np.inf)
    kind = np.full(w * h, SKY, np.int16)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -o[:, 2] / d[:, 2]
    okg = np.isfinite(tg) & (tg > 0)
    t = np.where(okg, tg, t)
    kind = np.where(okg, GROUND, kind)
    hy = scene.config.hedge_y
    if hy is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            th = (hy - o[:, 1]) / d[:, 1]
        zh = o[:, 2] + th * d[:, 2]
        okh = np.isfinite(th) & (th > 0) & (th < t) & (zh < _HEDGE_TOP)
        t = np.where(okh, th, t)
        kind = np.where(okh, HEDGE, kind)
    return t, kind, o, d


def _cast(scene: Scene, rays, tnear: float, with_markers: bool = True) -> dict:
    hits = {
        LEAF: _hit_leaves(scene, rays, tnear),
        BRANCH: _hit_capsules(
            scene.branches.p0, scene.branches.p1, scene.branches.radius, rays, tnear
        ),
        FRUIT: _hit_fruits(scene, rays, tnear),
    }
    if with_markers:
        hits[MARKER] = _hit_markers(scene, rays, tnear)
    return hits


def _scene_spheres(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    c = [scene.leaves.centers, (scene.branches.p0 + scene.branches.p1) / 2]
    r = [
        scene.leaves.half_length,
        np.linalg.norm(scene.branches.p1 - scene.branches.p0, axis=1) / 2 + scene.branches.radius,
    ]
    if scene.fruits:
        c.append(np.array([f.center_world for f in scene.fruits]))
        r.append(np.array([f.bounding_radius for f in scene.fruits]))
    if scene.markers:
        c.append(np.array([m.center_world for m in scene.markers]))
        r.append(np.array([m.size_m for m in scene.markers]))
    return np.concatenate(c), np.concatenate(r)


class _ShadowMap:
    def __init__(self, scene: Scene, sun_dir: np.ndarray, texel: float = 0.005):
        c, r = _scene_spheres(scene)
        self.rays = _OrthoRays(-sun_dir, c, r, texel)
        t_bg = np.full(self.rays.w * self.rays.h, np.inf)
        hits = _cast(scene, self.rays, 0.0)
        t_map, _, _ = _zbuffer(self.rays.w, self.rays.h, t_bg, hits)
        self.t = t_map.reshape(self.rays.h, self.rays.w)

    def lit(self, p: np.ndarray, bias: float = 0.015) -> np.ndarray:
        u, v, t = self.rays.to_grid(p)
        # Texel centres at integer grid coordinates: bilinear weights of the four nearest.
        u0 = np.floor(u).astype(np.int64)
        v0 = np.floor(v).astype(np.int64)
        fu, fv = u - u0, v - v0
        out = np.zeros(len(p))
        for du, dv, wgt in (
            (0, 0, (1 - fu) * (1 - fv)),
            (1, 0, fu * (1 - fv)),
            (0, 1, (1 - fu) * fv),
            (1, 1, fu * fv),
        ):
            uu, vv = u0 + du, v0 + dv
            inside = (uu >= 0) & (uu < self.rays.w) & (vv >= 0) & (vv < self.rays.h)
            occ = np.full(len(p), np.inf)
            occ[inside] = self.t[vv[inside], uu[inside]]
            out += wgt * (t <= occ + bias)
        return out


def _fruit_normals(f, pf: np.ndarray, h: float = 1e-4) -> np.ndarray:
    g = np.zeros_like(pf)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        g[:, k] = _fruit_g(f.shape, pf + e) - _fruit_g(f.shape, pf - e)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


_MARKER_BITS: dict[tuple[str, int], np.ndarray] = {}


def _marker_bits(dictionary: str, marker_id: int) -> np.ndarray:
    key = (dictionary, marker_id)
    if key not in _MARKER_BITS:
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        side = d.markerSize + 2
        img = cv2.aruco.generateImageMarker(d, marker_id, side, borderBits=1)
        _MARKER_BITS[key] = img > 127
    return _MARKER_BITS[key]


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> uint8 sRGB (clipping out-of-range values)."""
    x = np.clip(linear, 0.0, 1.0)
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(s * 255.0).astype(np.uint8)


def render(
    scene: Scene,
    intrinsics: CameraIntrinsics,
    world_from_cam: np.ndarray,
    lighting: str | Lighting = "cloudy",
    *,
    near: float = 0.05,
) -> RenderOutput:
    """Ray cast ``scene`` from a camera.

    Args:
        scene: the scene.
        intrinsics: pinhole camera (image size and focal lengths).
        world_from_cam: (4, 4) camera pose, OpenCV camera frame.
        lighting: a preset name (see :data:`LIGHTING_PRESETS`) or a :class:`Lighting`.
        near: nothing nearer the camera than this (metres along z) is drawn.

    Returns:
        :class:`RenderOutput` (perfect depth, ids, colour and per-fruit full masks).
    """
    wfc = np.asarray(world_from_cam, dtype=float)
    if wfc.shape != (4, 4) or not np.all(np.isfinite(wfc)):
        raise InputError(
            f"render: world_from_cam must be a finite 4x4 matrix, got shape {wfc.shape}"
        )
    Rw = wfc[:3, :3]
    if not np.allclose(Rw.T @ Rw, np.eye(3), atol=1e-6) or np.linalg.det(Rw) < 0:
        raise InputError("render: world_from_cam's rotation is not a proper rotation")
    light = get_lighting(lighting)
    timings: dict[str, float] = {}
    tic = time.perf_counter()
    w, h = intrinsics.width, intrinsics.height
    rays = _PerspectiveRays(intrinsics, wfc)
    t_bg, kind_bg, o_all, d_all = _background(rays, w, h, scene)
    timings["background"] = time.perf_counter() - tic

    tic = time.perf_counter()
    hits = {LEAF: _hit_leaves(scene, rays, near)}
    timings["leaves"] = time.perf_counter() - tic
    tic = time.perf_counter()
    b = scene.branches
    hits[BRANCH] = _hit_capsules(b.p0, b.p1, b.radius, rays, near)
    hits[MARKER] = _hit_markers(scene, rays, near)
    timings["branches+markers"] = time.perf_counter() - tic
    tic = time.perf_counter()
    hits[FRUIT] = _hit_fruits(scene, rays, near)
    timings["fruits"] = time.perf_counter() - tic

    tic = time.perf_counter()
    t_map, kind_map, pos_map = _zbuffer(w, h, t_bg, hits)
    fg = kind_map >= 0
    surface = np.where(fg, kind_map, kind_bg).astype(np.uint8)
    surface[~np.isfinite(t_map)] = SKY
    depth = np.where(np.isfinite(t_map), t_map, 0.0)
    ids = np.zeros(w * h, np.int32)
    full_masks: dict[int, CropMask] = {}
    fh = hits[FRUIT]
    if fh is not None:
        fobj, fu, fv, _, _ = fh
        sel = surface == FRUIT
        ids[sel] = np.array([f.id for f in scene.fruits], np.int32)[fobj[pos_map[sel]]]
        for i, f in enumerate(scene.fruits):
            m = fobj == i
            if not m.any():
                continue
            uu, vv = fu[m], fv[m]
            x0, y0 = int(uu.min()), int(vv.min())
            crop = np.zeros((int(vv.max()) - y0 + 1, int(uu.max()) - x0 + 1), bool)
            crop[vv - y0, uu - x0] = True
            full_masks[f.id] = CropMask(x0, y0, crop)
    timings["zbuffer"] = time.perf_counter() - tic

    # --- shading ---
    tic = time.perf_counter()
    npx = w * h
    p = o_all + np.where(np.isfinite(t_map), t_map, 0.0)[:, None] * d_all
    normal = np.zeros((npx, 3))
    albedo = np.zeros((npx, 3))
    sel = surface == GROUND
    normal[sel] = (0, 0, 1)
    albedo[sel] = texture.ground_albedo(p[sel])
    sel = surface == HEDGE
    normal[sel] = (0, -1, 0)
    albedo[sel] = texture.hedge_albedo(p[sel])
    sel = np.nonzero(surface == LEAF)[0]
    if len(sel):
        obj, _, _, _, ex = hits[LEAF]
        k = pos_map[sel]
        li = obj[k]
        normal[sel] = scene.leaves.normals[li]
        albedo[sel] = texture.leaf_albedo(
            ex["x"][k], ex["y"][k], scene.leaves.tints[li], scene.leaves.seeds[li]
        )
    sel = np.nonzero(surface == BRANCH)[0]
    if len(sel):
        obj = hits[BRANCH][0][pos_map[sel]]
        a0, a1 = b.p0[obj], b.p1[obj]
        ax = a1 - a0
        s = np.clip(np.einsum("ij,ij->i", p[sel] - a0, ax) / np.einsum("ij,ij->i", ax, ax), 0, 1)
        nn = p[sel] - (a0 + s[:, None] * ax)
        normal[sel] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
        albedo[sel] = texture.bark_albedo(p[sel])
    sel = np.nonzero(surface == MARKER)[0]
    if len(sel):
        obj, _, _, _, ex = hits[MARKER]
        k = pos_map[sel]
        mi = obj[k]
        for j, mk in enumerate(scene.markers):
            m = mi == j
            if not m.any():
                continue
            bits = _marker_bits(mk.dictionary, mk.id)
            n_cells = bits.shape[0]
            cell = mk.size_m / n_cells
            cx = np.floor((ex["mx"][k][m] + mk.size_m / 2) / cell).astype(int)
            cy = np.floor((ex["my"][k][m] + mk.size_m / 2) / cell).astype(int)
            inside = (cx >= 0) & (cx < n_cells) & (cy >= 0) & (cy < n_cells)
            white = np.ones(len(cx), bool)
            white[inside] = bits[cy[inside], cx[inside]]
            idx = sel[m]
            albedo[idx] = np.where(white[:, None], 0.8, 0.03)
            normal[idx] = -mk.world_from_marker[:, 2]
    sel = np.nonzero(surface == FRUIT)[0]
    if len(sel):
        fobj = hits[FRUIT][0][pos_map[sel]]
        for i in np.unique(fobj):
            f = scene.fruits[i]
            idx = sel[fobj == i]
            pf = f.to_fruit(p[idx])
            normal[idx] = _fruit_normals(f, pf) @ f.world_from_fruit.T
            if f.textured:
                albedo[idx] = texture.fruit_albedo(pf, f.diameter_m / 2, f.cultivar, f.texture_seed)
            else:
                albedo[idx] = texture.plain_fruit_albedo(len(idx), f.cultivar)
    # Normals face the camera.
    flip = np.einsum("ij,ij->i", normal, d_all) > 0
    normal[flip] *= -1
    timings["materials"] = time.perf_counter() - tic

    tic = time.perf_counter()
    s_dir = light.sun_dir
    lit = np.ones(npx)
    solid = surface != SKY
    if light.shadows and light.sun > 0:
        smap = _ShadowMap(scene, s_dir)
        lit[solid] = smap.lit(p[solid])
    timings["shadows"] = time.perf_counter() - tic
    tic = time.perf_counter()
    rel = (p - scene.canopy_center) / scene.canopy_radii
    rho = np.linalg.norm(rel, axis=1)
    sky_vis = np.where(
        np.isin(surface, (LEAF, FRUIT, BRANCH)), np.clip(0.35 + 0.65 * rho**2, 0.35, 1), 1
    )
    rad = albedo * light.irradiance(normal, sky_vis, lit)[:, None]
    # Leaves pass some light through: a lit leaf seen from its shadow side glows a little.
    leafs = surface == LEAF
    rad[leafs] += (
        albedo[leafs]
        * (0.25 * light.sun * np.clip(-(normal[leafs] @ s_dir), 0, None) * lit[leafs])[:, None]
    )
    sky = surface == SKY
    rad[sky] = (
        np.asarray(light.sky_color)
        * (1.0 - 0.3 * np.clip(d_all[sky, 2] / np.linalg.norm(d_all[sky], axis=1), 0, 1))[:, None]
    )
    radiance = rad.reshape(h, w, 3).astype(np.float32)
    color = srgb_encode(radiance * light.exposure)
    normals_cam = (normal @ Rw).reshape(h, w, 3).astype(np.float32)
    timings["shading"] = time.perf_counter() - tic
    return RenderOutput(
        color=color,
        radiance=radiance,
        depth=depth.reshape(h, w).astype(np.float32),
        instance_ids=ids.reshape(h, w),
        surface=surface.reshape(h, w),
        normals_cam=normals_cam,
        albedo=albedo.reshape(h, w, 3).astype(np.float32),
        full_masks=full_masks,
        intrinsics=intrinsics,
        world_from_cam=wfc,
        timings=timings,
    )
