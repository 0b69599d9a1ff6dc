"""A synthetic handheld phone video of one tree, with truth: the input of the video road.

The phone is walked along an arc about the canopy centre (:class:`HandheldPath`): the arc of
``arc_deg`` at ``radius_m`` on the robot's side of the row (``-y``) is covered at a steady pace over
the video, the height rising and falling gently (by ``height_swing_m``, once every
``height_period_m`` walked), the aim always near the canopy. At the defaults (90 degrees at 1.5 m
in 10 s, 0.24 m/s) the camera moves 8 mm and turns 0.3 degrees between frames at 30 fps:
consecutive frames are largely redundant, as in a real video, and keyframe selection has to thin
them out. On top of the walk the hand adds:

- a low-frequency wobble (sums of three sinusoids near ``wobble_hz`` per axis) of the eye position
  and of the aim point, each axis with an RMS of ``wobble_m / sqrt(2)`` (like one sinusoid of
  amplitude ``wobble_m``), and of the roll about the optical axis (RMS ``roll_deg / sqrt(2)``);
- a high-frequency angular shake (sinusoids near ``shake_hz``, RMS ``shake_deg / sqrt(2)`` per
  camera axis);
- at each motion-blurred frame, a twitch: a there-and-back rotation about a random axis in the
  image plane, ``A * psi((t - t_j) / tau)`` with ``psi(x) = x exp((1 - x^2) / 2)`` and
  ``tau = 1 / fps``, whose angular speed at the frame's time is ``jerk_deg_s`` (its largest
  excursion, one frame before and after, is ``jerk_deg_s * tau / sqrt(e)``).

Motion blur: about ``blur_share`` of the frames (never two adjacent ones) are blurred; the others
are taken as sharp. A blurred frame is rendered at its mid-exposure time ``t``; its image motion
over the exposure is the median, over a grid of pixels, of the displacement of the pixel's scene
point (from the rendered depth; sky at 1 km) between the camera poses at ``t - exposure_s / 2`` and
``t + exposure_s / 2``. The frame's linear radiance is convolved with a line kernel of that length
and direction (one kernel for the whole frame: the twitch is a rotation, whose image motion is
nearly uniform), before the sensor's noise is added. Truth (instance masks, boxes, visible
fractions, the pose) is that of the mid-exposure render.

Fruits: the scene generator's clusters of touching fruits (``contact_pairs``), about
``plain_share`` of them with a plain, untextured skin (:func:`pomona.synth.texture.
plain_fruit_albedo`); ArUco ``DICT_4X4_50`` boards of ``marker_size_m`` stand in front of the
canopy; with ``ball_diameter_m`` a matte reference ball (:mod:`pomona.synth.ball`) hangs in front
of them (it is no fruit: the instance maps and the fruits' truth leave it out).

Layout written by :func:`write_video_dataset` (``DIR``)::

    video.mp4                  the frames, 'mp4v' (MPEG-4 part 2) at fps
    frames/frame_NNNNN.png     uint8 RGB, every frame (NNNNN the frame index; see save_frames)
    instances/frame_NNNNN.png  uint16 visible fruit ids (0 = not a fruit), the truth masks
    intrinsics.json            Open3D PinholeCameraIntrinsic layout
    truth.json                 {"format": "pomona-synth-video", "version": 1, "seed", "fps",
                                "seconds", "n_frames", "video", "lighting", "intrinsics",
                                "spec": the VideoSpec's fields,
                                "walk": {"radius_m", "arc_deg", "speed_mps"},
                                "visible_min_fraction", "visible_min_pixels",
                                "frames": [{"index", "name", "time_s", "image" (or null when
                                            frames are not saved), "instances",
                                            "world_from_cam": 4x4 rows (metres), "blurred",
                                            "blur_px": [dx, dy] over the exposure (or null),
                                            "fruits": [{"id", "bbox_xyxy", "visible_pixels",
                                                        "visible_fraction", "occlusion"}]}],
                                "markers": [{"id", "dictionary", "size_m", "corners_world"}],
                                "ball": {"center_world", "diameter_m", "diameter_mm", "color"}
                                        or null (no reference ball; not a fruit),
                                "contact_pairs": [[i, j], ...],
                                "fruits": [{"id", "kind", "shape", "cultivar", "center_world",
                                            "origin_world", "world_from_fruit", "diameter_m",
                                            "diameter_mm", "textured", "frames_visible"}]}

A fruit's ``frames_visible`` lists the frame names where its visible fraction is at least
:data:`VISIBLE_MIN_FRACTION` and at least :data:`VISIBLE_MIN_PIXELS` pixels of it show. Marker
corners are ordered as ``cv2.aruco`` reports them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pomona._rng import RngLike, as_rng
from pomona.camera import CameraIntrinsics
from pomona.errors import InputError
from pomona.io.atomic import atomic_path, write_bytes_atomic, write_json_atomic
from pomona.io.rgbd import write_color_png
from pomona.synth.ball import BALL_ALBEDO, ReferenceBall, draw_ball, place_ball
from pomona.synth.render import Lighting, RenderOutput, get_lighting, render
from pomona.synth.scene import Scene, SceneConfig, look_at, make_scene
from pomona.synth.sensors import simulate_color
from pomona.synth.texture import APPLE_CULTIVARS
from pomona.synth.truth import frame_truth
from pomona.synth.views import PHONE_SENSOR, marker_rows, phone_intrinsics

log = logging.getLogger(__name__)

VISIBLE_MIN_FRACTION = 0.1
VISIBLE_MIN_PIXELS = 20
_SKY_DISTANCE_M = 1000.0
_N_SINES = 3


Progress = Callable[[int, int, str], None]


@dataclass(frozen=True)
class VideoSpec:
    """What :func:`write_video_dataset` generates (see the module docstring for the model).

    Attributes:
        seconds: length of the video, s.
        fps: frames per second; the video has ``round(seconds * fps)`` frames.
        seed: seed of everything (scene, skins, path, blur, noise).
        resolution: (width, height) pixels, both even (the mp4v encoder drops an odd row).
        hfov_deg: horizontal field of view, degrees.
        radius_m: distance of the walk from the canopy centre (horizontal), metres.
        arc_deg: arc walked about the tree over the video, degrees.
        height_swing_m: the eye's height rises and falls by this much, metres,
        height_period_m: once every this distance walked, metres.
        wobble_m: low-frequency hand wobble of the eye and of the aim point, metres.
        wobble_hz: typical frequency of the wobble and the roll, Hz.
        roll_deg: low-frequency roll about the optical axis, degrees.
        shake_deg: high-frequency angular shake, degrees.
        shake_hz: typical frequency of the shake, Hz.
        blur_share: share of frames motion-blurred, in [0, 0.5] (blurred frames never adjacent).
        exposure_s: exposure time of a blurred frame, s (at most one frame interval).
        jerk_deg_s: angular speed of the hand's twitch at a blurred frame, degrees per second.
        n_fruits, n_leaves: the tree.
        n_markers: ArUco ``DICT_4X4_50`` boards in front of the canopy (ids 0..n-1).
        marker_size_m: edge of each marker's black square, metres.
        plain_share: share of fruits with a plain (untextured) skin, in [0, 1].
        ball_diameter_m: a reference ball of this diameter (metres) in front of the canopy
            (:func:`pomona.synth.ball.place_ball`); None: no ball.
        ball_color: its colour (:data:`pomona.synth.ball.BALL_ALBEDO`).
        cultivars: apple colour classes the fruits are drawn from (red, green, yellow, bicolor).
        lighting: lighting preset name (:data:`pomona.synth.render.LIGHTING_PRESETS`).
        save_frames: write ``frames/*.png`` too (the video and the instance maps always).
    """

    seconds: float = 10.0
    fps: float = 30.0
    seed: int = 0
    resolution: tuple[int, int] = (960, 540)
    hfov_deg: float = 66.0
    radius_m: float = 1.5
    arc_deg: float = 90.0
    height_swing_m: float = 0.15
    height_period_m: float = 2.5
    wobble_m: float = 0.02
    wobble_hz: float = 0.4
    roll_deg: float = 2.0
    shake_deg: float = 0.05
    shake_hz: float = 8.0
    blur_share: float = 0.1
    exposure_s: float = 1 / 60
    jerk_deg_s: float = 30.0
    n_fruits: int = 30
    n_leaves: int = 600
    n_markers: int = 4
    marker_size_m: float = 0.1
    plain_share: float = 0.2
    ball_diameter_m: float | None = None
    ball_color: str = "magenta"
    cultivars: tuple[str, ...] = APPLE_CULTIVARS
    lighting: str = "cloudy"
    save_frames: bool = True

    def __post_init__(self) -> None:
        _check_timing(self)
        _check_camera(self)
        _check_hand(self)
        _check_scene(self)

    @property
    def n_frames(self) -> int:
        return round(self.seconds * self.fps)

    @property
    def speed_mps(self) -> float:
        """Walking speed along the arc, metres per second."""
        duration = (self.n_frames - 1) / self.fps
        return self.radius_m * math.radians(self.arc_deg) / duration


def _in(name: str, value, lo, hi, unit: str = "") -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
        raise InputError(f"video spec: {name} must be within [{lo}, {hi}]{unit}, got {value!r}")


def _check_timing(s: VideoSpec) -> None:
    _in("seconds", s.seconds, 0.01, 3600, " s")
    _in("fps", s.fps, 1, 240, " frames per second")
    if s.n_frames < 2:
        raise InputError(
            f"video spec: {s.seconds} s at {s.fps} fps is {s.n_frames} frame(s); a video needs "
            "at least 2: give more seconds or a higher fps"
        )


def _check_camera(s: VideoSpec) -> None:
    res = tuple(s.resolution)
    if len(res) != 2 or not all(isinstance(v, (int, np.integer)) for v in res):
        raise InputError(f"video spec: resolution must be (width, height) ints, got {res!r}")
    w, h = res
    if not (16 <= w <= 8192 and 16 <= h <= 8192) or w % 2 or h % 2:
        raise InputError(
            f"video spec: resolution must be even width and height within 16-8192 pixels (the "
            f"mp4v encoder drops an odd row or column), got {w}x{h}"
        )
    _in("hfov_deg", s.hfov_deg, 20, 120, " degrees")
    _in("radius_m", s.radius_m, 0.5, 5.0, " m")
    _in("arc_deg", s.arc_deg, 0.0, 170, " degrees")
    if s.arc_deg <= 0:
        raise InputError("video spec: arc_deg must be positive (the walk must go somewhere)")
    if s.speed_mps > 1.5:
        raise InputError(
            f"video spec: an arc of {s.arc_deg:g} degrees at {s.radius_m:g} m in "
            f"{s.n_frames} frames at {s.fps:g} fps is a walk at {s.speed_mps:.2f} m/s, faster "
            "than anyone films a tree (at most 1.5 m/s): give more seconds or a smaller arc"
        )


def _check_hand(s: VideoSpec) -> None:
    _in("height_swing_m", s.height_swing_m, 0, 1.0, " m")
    _in("height_period_m", s.height_period_m, 0.1, 100, " m")
    _in("wobble_m", s.wobble_m, 0, 0.2, " m")
    _in("wobble_hz", s.wobble_hz, 0.01, 5, " Hz")
    _in("roll_deg", s.roll_deg, 0, 30, " degrees")
    _in("shake_deg", s.shake_deg, 0, 5, " degrees")
    _in("shake_hz", s.shake_hz, 0.5, 60, " Hz")
    _in("blur_share", s.blur_share, 0, 0.5)
    _in("exposure_s", s.exposure_s, 1e-5, 1 / s.fps, " s (at most one frame interval)")
    _in("jerk_deg_s", s.jerk_deg_s, 0, 1000, " degrees per second")


def _check_scene(s: VideoSpec) -> None:
    _in("plain_share", s.plain_share, 0, 1)
    _in("marker_size_m", s.marker_size_m, 0.02, 1.0, " m")
    if s.ball_diameter_m is not None:
        _in("ball_diameter_m", s.ball_diameter_m, 0.01, 1.0, " m")
    if s.ball_color not in BALL_ALBEDO:
        raise InputError(f"video spec: ball_color must be one of {list(BALL_ALBEDO)}")
    get_lighting(s.lighting)
    SceneConfig(
        n_fruits=s.n_fruits, n_leaves=s.n_leaves, n_markers=s.n_markers, cultivars=s.cultivars
    )


# --- the walk ----------------------------------------------------------------------------------
def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``v`` (axis times angle, radians)."""
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * (kx @ kx)


@dataclass(frozen=True, eq=False)
class Sines:
    """Sums of sinusoids, one sum per row: ``x_r(t) = sum_k amp * sin(2 pi freq_rk t + phase_rk)``.

    Attributes:
        amp: amplitude of each term (unit of the output).
        freq: (R, K) Hz. phase: (R, K) radians.
    """

    amp: float
    freq: np.ndarray
    phase: np.ndarray

    @classmethod
    def draw(cls, rng: np.random.Generator, rows: int, rms: float, hz: float) -> Sines:
        """``rows`` sums of :data:`_N_SINES` terms near ``hz`` (0.6-1.6 times), each of RMS
        ``rms``."""
        freq = hz * rng.uniform(0.6, 1.6, (rows, _N_SINES))
        phase = rng.uniform(0, 2 * math.pi, (rows, _N_SINES))
        return cls(rms * math.sqrt(2.0 / _N_SINES), freq, phase)

    def __call__(self, t: float) -> np.ndarray:
        return self.amp * np.sin(2 * math.pi * self.freq * t + self.phase).sum(axis=1)


@dataclass(frozen=True, eq=False)
class HandheldPath:
    """A phone walked along an arc about a tree by hand: ``world_from_cam(t)`` at any time.

    Attributes:
        center: (3,) canopy centre (world, metres); the eye circles it at ``radius_m``.
        radius_m, arc_rad: the arc (centred on the ``-y`` side of the row).
        duration_s: time to walk the arc (the last frame's time).
        height_swing_m, height_period_m: the eye height's swing, once every period walked.
        eye, aim: position wobbles (3 rows, metres). turn: roll and shake (3 rows, radians,
            camera axes x, y, z; roll on z).
        jerk_times: (J,) s, times of the twitches; jerk_axes: (J, 3) unit camera-frame axes.
        jerk_amp_rad: largest excursion of a twitch; jerk_tau_s: its time scale.
    """

    center: np.ndarray
    radius_m: float
    arc_rad: float
    duration_s: float
    height_swing_m: float
    height_period_m: float
    eye: Sines
    aim: Sines
    roll: Sines
    shake: Sines
    jerk_times: np.ndarray
    jerk_axes: np.ndarray
    jerk_amp_rad: float
    jerk_tau_s: float

    def turn(self, t: float) -> np.ndarray:
        """(3,) the hand's rotation vector in the camera frame at ``t`` (radians)."""
        v = self.shake(t)
        v[2] += self.roll(t)[0]
        if len(self.jerk_times):
            x = (t - self.jerk_times) / self.jerk_tau_s
            near = np.abs(x) < 6
            psi = x[near] * np.exp((1 - x[near] ** 2) / 2)
            v = v + self.jerk_amp_rad * (psi[:, None] * self.jerk_axes[near]).sum(axis=0)
        return v

    def world_from_cam(self, t: float) -> np.ndarray:
        """(4, 4) the camera's pose at time ``t`` (s), OpenCV camera frame, metres."""
        s = t / self.duration_s
        a = -math.pi / 2 + self.arc_rad * (s - 0.5)
        c = self.center
        walked = self.radius_m * self.arc_rad * s
        h = -0.1 + self.height_swing_m * math.sin(2 * math.pi * walked / self.height_period_m)
        eye = c + np.array([self.radius_m * math.cos(a), self.radius_m * math.sin(a), h])
        target = c + np.array([0.0, 0.0, -0.1]) + self.aim(t)
        m = look_at(eye + self.eye(t), target)
        m[:3, :3] = m[:3, :3] @ _rotvec_matrix(self.turn(t))
        return m


def handheld_path(
    scene: Scene, spec: VideoSpec, jerk_times_s: np.ndarray, rng: RngLike = None
) -> HandheldPath:
    """Draw the hand's wobble, roll, shake and twitch axes for ``spec``'s walk about ``scene``'s
    canopy, with twitches at ``jerk_times_s`` (the blurred frames' times)."""
    rng = as_rng(rng)
    jt = np.asarray(jerk_times_s, float).reshape(-1)
    r2 = math.sqrt(0.5)
    eye = Sines.draw(rng, 3, spec.wobble_m * r2, spec.wobble_hz)
    aim = Sines.draw(rng, 3, spec.wobble_m * r2, spec.wobble_hz)
    roll = Sines.draw(rng, 1, math.radians(spec.roll_deg) * r2, spec.wobble_hz)
    shake = Sines.draw(rng, 3, math.radians(spec.shake_deg) * r2, spec.shake_hz)
    beta = rng.uniform(0, 2 * math.pi, len(jt))
    axes = np.stack([np.cos(beta), np.sin(beta), np.zeros(len(jt))], axis=1)
    tau = 1.0 / spec.fps
    return HandheldPath(
        center=scene.canopy_center,
        radius_m=spec.radius_m,
        arc_rad=math.radians(spec.arc_deg),
        duration_s=(spec.n_frames - 1) / spec.fps,
        height_swing_m=spec.height_swing_m,
        height_period_m=spec.height_period_m,
        eye=eye,
        aim=aim,
        roll=roll,
        shake=shake,
        jerk_times=jt,
        jerk_axes=axes,
        jerk_amp_rad=math.radians(spec.jerk_deg_s) * tau / math.sqrt(math.e),
        jerk_tau_s=tau,
    )


def blurred_frames(n: int, share: float, rng: RngLike = None) -> np.ndarray:
    """Sorted indices of ``round(share * n)`` frames out of ``n``, no two adjacent, drawn
    uniformly among such sets."""
    k = min(round(share * n), (n + 1) // 2)
    if k == 0:
        return np.zeros(0, np.int64)
    picks = np.sort(as_rng(rng).choice(n - k + 1, k, replace=False))
    return picks + np.arange(k)


# --- motion blur -------------------------------------------------------------------------------
def image_motion(
    intr: CameraIntrinsics,
    depth: np.ndarray,
    world_from_cam: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    step: int = 8,
) -> np.ndarray:
    """(2,) median pixel displacement (du, dv) of the scene seen at ``world_from_cam`` (its depth
    (H, W) metres, 0 for sky) between the camera poses ``start`` and ``end`` (4x4)."""
    v, u = np.mgrid[0 : intr.height : step, 0 : intr.width : step]
    u, v = u.ravel().astype(float), v.ravel().astype(float)
    z = depth[v.astype(int), u.astype(int)].astype(float)
    z = np.where(z > 0, z, _SKY_DISTANCE_M)
    pc = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], axis=1)
    pw = pc @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    uv = []
    for pose in (start, end):
        q = (pw - pose[:3, 3]) @ pose[:3, :3]
        uv.append(np.stack([intr.fx * q[:, 0] / q[:, 2], intr.fy * q[:, 1] / q[:, 2]], axis=1))
    return np.median(uv[1] - uv[0], axis=0)


def line_kernel(motion_px: np.ndarray) -> np.ndarray:
    """(k, k) float32 kernel, summing to 1: a line of the displacement ``motion_px`` (du, dv)
    centred on the kernel's middle, drawn with bilinear weights."""
    du, dv = (float(x) for x in motion_px)
    half = math.ceil(max(abs(du), abs(dv)) / 2) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1))
    n = max(1, math.ceil(4 * math.hypot(du, dv)))
    s = (np.arange(n) + 0.5) / n - 0.5
    x, y = half + s * du, half + s * dv
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    np.add.at(k, (y0, x0), (1 - fx) * (1 - fy))
    np.add.at(k, (y0, x0 + 1), fx * (1 - fy))
    np.add.at(k, (y0 + 1, x0), (1 - fx) * fy)
    np.add.at(k, (y0 + 1, x0 + 1), fx * fy)
    return (k / k.sum()).astype(np.float32)


def motion_blur(image: np.ndarray, motion_px: np.ndarray) -> np.ndarray:
    """(H, W, C) float image convolved with the :func:`line_kernel` of ``motion_px``."""
    import cv2

    return cv2.filter2D(
        np.asarray(image, np.float32), -1, line_kernel(motion_px), borderType=cv2.BORDER_REFLECT
    )


# --- writing -----------------------------------------------------------------------------------
def make_video_scene(spec: VideoSpec, scene_seed: int, skin_seed: int) -> Scene:
    """The scene of ``spec`` (drawn from ``scene_seed``) with ``round(plain_share * n_fruits)``
    fruits, drawn from ``skin_seed``, given plain skins."""
    scene = make_scene(
        SceneConfig(
            n_fruits=spec.n_fruits,
            n_leaves=spec.n_leaves,
            n_markers=spec.n_markers,
            marker_size_m=spec.marker_size_m,
            cultivars=tuple(spec.cultivars),
        ),
        seed=scene_seed,
    )
    n = len(scene.fruits)
    plain = set(as_rng(skin_seed).choice(n, round(spec.plain_share * n), replace=False).tolist())
    fruits = tuple(
        dataclasses.replace(f, textured=k not in plain) for k, f in enumerate(scene.fruits)
    )
    return dataclasses.replace(scene, fruits=fruits)


def _render_frame(
    scene: Scene,
    intr: CameraIntrinsics,
    path: HandheldPath,
    t: float,
    blur_exposure_s: float | None,
    light: Lighting,
    noise: np.random.Generator,
    ball: ReferenceBall | None = None,
) -> tuple[RenderOutput, np.ndarray, np.ndarray | None]:
    """The render at ``t`` (with the reference ball drawn in, when given), the sensor's colour
    (motion-blurred over ``blur_exposure_s`` when given) and the blur's displacement (du, dv)
    pixels (or ``None``)."""
    pose = path.world_from_cam(t)
    r = render(scene, intr, pose, light)
    if ball is not None:
        r = draw_ball(r, ball, light)
    motion = None
    shown = r
    if blur_exposure_s is not None:
        half = blur_exposure_s / 2
        start, end = path.world_from_cam(t - half), path.world_from_cam(t + half)
        motion = image_motion(intr, r.depth, pose, start, end)
        shown = dataclasses.replace(r, radiance=motion_blur(r.radiance, motion))
    color = simulate_color(shown, PHONE_SENSOR, noise, exposure=light.exposure)
    return r, color, motion


def _open_writer(path: Path, fps: float, intr: CameraIntrinsics):
    import cv2

    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (intr.width, intr.height)
    )
    if not writer.isOpened():
        raise InputError(
            f"could not open an 'mp4v' video writer for {path}: this OpenCV build has no MPEG-4 "
            "encoder (install opencv-python-headless from PyPI, which has one)"
        )
    return writer


def _check_video(path: Path, n: int) -> None:
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        got = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else -1
    finally:
        cap.release()
    if got != n:
        raise InputError(f"the video {path} reads back with {got} frames, not the {n} written")


def _frame_record(i: int, name: str, t: float, spec: VideoSpec, pose, motion, truth) -> dict:
    return {
        "index": i,
        "name": name,
        "time_s": t,
        "image": f"frames/{name}.png" if spec.save_frames else None,
        "instances": f"instances/{name}.png",
        "world_from_cam": pose.tolist(),
        "blurred": motion is not None,
        "blur_px": None if motion is None else [float(x) for x in motion],
        "fruits": [
            {
                "id": f.id,
                "bbox_xyxy": list(f.bbox_xyxy) if f.bbox_xyxy else None,
                "visible_pixels": f.visible_pixels,
                "visible_fraction": f.visible_fraction,
                "occlusion": f.occlusion,
            }
            for f in truth.fruits
        ],
    }


def _render_all(
    out: Path, spec: VideoSpec, scene: Scene, path: HandheldPath, blurred, noise, progress, ball
) -> list[dict]:
    """Render, write and check the video, the frames and the instance maps; the frame records."""
    import cv2

    intr = phone_intrinsics(*spec.resolution, spec.hfov_deg)
    light = get_lighting(spec.lighting)
    blurred = set(int(i) for i in blurred)
    n = spec.n_frames
    frames = []
    with atomic_path(out / "video.mp4") as tmp:
        writer = _open_writer(tmp, spec.fps, intr)
        try:
            for i in range(n):
                name = f"frame_{i:05d}"
                t = i / spec.fps
                exposure = spec.exposure_s if i in blurred else None
                r, color, motion = _render_frame(scene, intr, path, t, exposure, light, noise, ball)
                writer.write(np.ascontiguousarray(color[:, :, ::-1]))
                if spec.save_frames:
                    write_color_png(out / "frames" / f"{name}.png", color)
                _, buf = cv2.imencode(".png", r.instance_ids.astype(np.uint16))
                write_bytes_atomic(out / "instances" / f"{name}.png", buf.tobytes())
                truth = frame_truth(scene, r)
                frames.append(_frame_record(i, name, t, spec, r.world_from_cam, motion, truth))
                if progress is not None:
                    progress(i + 1, n, name)
        finally:
            writer.release()
        _check_video(tmp, n)
    return frames


def write_video_dataset(
    out_dir: str | Path, spec: VideoSpec, progress: Progress | None = None
) -> dict:
    """Render and write a handheld video of one tree with its truth (see the module docstring
    for the layout); ``progress(done, total, frame_name)`` after each frame. Returns truth.json.
    """
    from pomona.synth.dataset import scene_truth_json

    out = Path(out_dir)
    rng = as_rng(spec.seed)
    scene_seed, skin_seed, path_seed, blur_seed, noise_seed = (
        int(v) for v in rng.integers(0, 2**31 - 1, 5)
    )
    scene = make_video_scene(spec, scene_seed, skin_seed)
    blurred = blurred_frames(spec.n_frames, spec.blur_share, blur_seed)
    path = handheld_path(scene, spec, blurred / spec.fps, path_seed)
    ball = None
    if spec.ball_diameter_m is not None:
        ball = place_ball(scene, spec.ball_diameter_m, spec.ball_color)
    frames = _render_all(out, spec, scene, path, blurred, as_rng(noise_seed), progress, ball)
    intr = phone_intrinsics(*spec.resolution, spec.hfov_deg)
    write_json_atomic(out / "intrinsics.json", intr.to_open3d_dict())
    seen: dict[int, list[str]] = {f.id: [] for f in scene.fruits}
    for fr in frames:
        for f in fr["fruits"]:
            if (
                f["visible_fraction"] >= VISIBLE_MIN_FRACTION
                and f["visible_pixels"] >= VISIBLE_MIN_PIXELS
            ):
                seen[f["id"]].append(fr["name"])
    st = scene_truth_json(scene)
    for row, f in zip(st["fruits"], scene.fruits, strict=True):
        row["textured"] = f.textured
        row["frames_visible"] = seen[f.id]
    spec_doc = dataclasses.asdict(spec)
    spec_doc["resolution"] = list(spec.resolution)
    spec_doc["cultivars"] = list(spec.cultivars)
    doc = {
        "format": "pomona-synth-video",
        "version": 1,
        "seed": spec.seed,
        "fps": spec.fps,
        "seconds": spec.seconds,
        "n_frames": spec.n_frames,
        "video": "video.mp4",
        "lighting": get_lighting(spec.lighting).name,
        "intrinsics": intr.to_open3d_dict(),
        "spec": spec_doc,
        "walk": {"radius_m": spec.radius_m, "arc_deg": spec.arc_deg, "speed_mps": spec.speed_mps},
        "visible_min_fraction": VISIBLE_MIN_FRACTION,
        "visible_min_pixels": VISIBLE_MIN_PIXELS,
        "frames": frames,
        "markers": marker_rows(scene),
        "ball": None if ball is None else ball.to_json(),
        "contact_pairs": st["contact_pairs"],
        "fruits": st["fruits"],
    }
    write_json_atomic(out / "truth.json", doc)
    log.info("wrote %d frames (%d blurred) to %s", len(frames), len(blurred), out)
    return doc
