"""A reference ball of known diameter in a synthetic scene, drawn over a render.

The ball is a matte sphere of one colour (:data:`BALL_ALBEDO`), placed just in front of the
canopy beside the marker boards (:func:`place_ball`). :func:`draw_ball` ray-casts it over a
:class:`~pomona.synth.render.RenderOutput` before the sensor model: each pixel's share of the ball
from 4x4 sub-pixel rays (anti-aliased, in linear light), the ball drawn where it is nearer than
the render's surface, shaded like the render's surfaces (sky and sun on a Lambertian sphere; it
casts no shadow), and the fruits it hides taken out of the instance ids (it is no fruit).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pomona.errors import InputError
from pomona.synth.render import Lighting, RenderOutput
from pomona.synth.scene import Scene

#: Linear RGB albedo of the ball by colour name (sRGB hue close to :data:`pomona.video.ball.
#: BALL_HUES_DEG`'s).
BALL_ALBEDO: dict[str, tuple[float, float, float]] = {
    "magenta": (0.55, 0.02, 0.5),
    "purple": (0.3, 0.02, 0.55),
    "blue": (0.02, 0.12, 0.6),
}
_SUB = 4  # sub-pixel rays per pixel side


@dataclass(frozen=True, eq=False)
class ReferenceBall:
    """A matte ball.

    Attributes:
        center_world: (3,) metres.
        diameter_m: metres.
        color: a name of :data:`BALL_ALBEDO`.
    """

    center_world: np.ndarray
    diameter_m: float
    color: str = "magenta"

    def __post_init__(self) -> None:
        if self.color not in BALL_ALBEDO:
            raise InputError(f"unknown ball colour {self.color!r}; use one of {list(BALL_ALBEDO)}")
        if not 0.01 <= self.diameter_m <= 1.0:
            raise InputError(f"ball diameter must be within 10-1000 mm, got {self.diameter_m} m")

    def to_json(self) -> dict:
        return {
            "center_world": [float(v) for v in self.center_world],
            "diameter_m": float(self.diameter_m),
            "diameter_mm": 1000.0 * float(self.diameter_m),
            "color": self.color,
        }


def place_ball(scene: Scene, diameter_m: float, color: str = "magenta") -> ReferenceBall:
    """The ball in front of the canopy (on the ``-y`` side the camera walks on), 8 cm nearer
    than the marker boards' row (:func:`pomona.synth.scene.make_scene` stands them 12 cm in
    front of the canopy), below its centre."""
    c = np.asarray(scene.canopy_center, float)
    rad = np.asarray(scene.config.canopy_radii, float)
    center = c + np.array([0.0, -rad[1] - 0.2 - diameter_m / 2, -0.35 * rad[2]])
    return ReferenceBall(center, float(diameter_m), color)


def draw_ball(r: RenderOutput, ball: ReferenceBall, light: Lighting) -> RenderOutput:
    """``r`` with the ball drawn in (radiance, depth, instance ids, albedo); unchanged where the
    ball is not in view."""
    intr, wfc = r.intrinsics, r.world_from_cam
    R, o = wfc[:3, :3], wfc[:3, 3]
    c_cam = (ball.center_world - o) @ R
    rad = ball.diameter_m / 2
    if c_cam[2] <= rad:
        return r
    box = _box(intr, c_cam, rad)
    if box is None:
        return r
    u0, v0, u1, v1 = box
    vv, uu = np.mgrid[v0:v1, u0:u1]
    offs = (np.arange(_SUB) + 0.5) / _SUB - 0.5
    grid = (len(offs), len(offs))
    su = (uu[..., None, None] + np.broadcast_to(offs[None, :], grid)).reshape(-1)
    sv = (vv[..., None, None] + np.broadcast_to(offs[:, None], grid)).reshape(-1)
    d = np.stack([(su - intr.cx) / intr.fx, (sv - intr.cy) / intr.fy, np.ones(len(su))], axis=1)
    # |t d - c|^2 = rad^2 -> t^2 (d.d) - 2 t (d.c) + c.c - rad^2 = 0 (t: depth, d_z = 1)
    a, b = np.einsum("ij,ij->i", d, d), d @ c_cam
    disc = b * b - a * (c_cam @ c_cam - rad * rad)
    hit = disc > 0
    t = np.where(hit, (b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    bg = r.depth[sv.round().astype(int).clip(v0, v1 - 1), su.round().astype(int).clip(u0, u1 - 1)]
    front = hit & ((bg <= 0) | (t < bg))
    p = t[front, None] * d[front]
    n_cam = (p - c_cam) / rad
    n_world = n_cam @ R.T
    albedo = np.asarray(BALL_ALBEDO[ball.color])
    irr = light.irradiance(n_world)
    sub_rad = np.zeros((len(su), 3))
    sub_rad[front] = albedo * irr[:, None]
    shape = (v1 - v0, u1 - u0, _SUB * _SUB)
    share = front.reshape(shape).mean(axis=2)
    ball_rad = (
        sub_rad.reshape(*shape, 3).sum(axis=2) / np.maximum(share * _SUB * _SUB, 1)[..., None]
    )
    depth_px = np.where(front, t, 0).reshape(shape).sum(axis=2) / np.maximum(
        front.reshape(shape).sum(axis=2), 1
    )
    return _composite(r, (v0, v1, u0, u1), share, ball_rad, depth_px, albedo)


def _box(intr, c_cam: np.ndarray, rad: float):
    """Pixel box (u0, v0, u1, v1), end exclusive, of the ball's projection; None off-image."""
    s = np.sqrt(max(c_cam @ c_cam - rad * rad, 1e-12))
    half = rad / s * np.linalg.norm(c_cam) / c_cam[2] * 1.3 + 1e-3
    u = intr.fx * c_cam[0] / c_cam[2] + intr.cx
    v = intr.fy * c_cam[1] / c_cam[2] + intr.cy
    ru, rv = intr.fx * half * 1.5 + 2, intr.fy * half * 1.5 + 2
    u0, u1 = int(max(0, np.floor(u - ru))), int(min(intr.width, np.ceil(u + ru) + 1))
    v0, v1 = int(max(0, np.floor(v - rv))), int(min(intr.height, np.ceil(v + rv) + 1))
    return None if u1 <= u0 or v1 <= v0 else (u0, v0, u1, v1)


def _composite(r: RenderOutput, box, share, ball_rad, depth_px, albedo) -> RenderOutput:
    v0, v1, u0, u1 = box
    radiance = r.radiance.copy()
    sl = (slice(v0, v1), slice(u0, u1))
    a = share[..., None].astype(np.float32)
    radiance[sl] = (1 - a) * radiance[sl] + a * ball_rad.astype(np.float32)
    ball_px = share >= 0.5
    depth = r.depth.copy()
    depth[sl] = np.where(ball_px, depth_px, depth[sl])
    ids = r.instance_ids.copy()
    ids[sl] = np.where(ball_px, 0, ids[sl])
    alb = r.albedo.copy()
    alb[sl] = np.where(ball_px[..., None], albedo.astype(np.float32), alb[sl])
    return dataclasses.replace(r, radiance=radiance, depth=depth, instance_ids=ids, albedo=alb)
