"""The camera's focal length from ArUco markers seen in several keyframes, when nothing else
gives the intrinsics (no ``--intrinsics``, no EXIF).

Each marker is a square of one known shape (its side cancels: the focal length is a ratio), and
the markers stand still while the camera moves, so the keyframes and the markers form a small
bundle adjustment (:func:`calibrate_from_markers`):

1. a first focal length from each detection as its own planar view (OpenCV's
   ``calibrateCamera``, principal point at the image centre, square pixels, no distortion; one
   4-corner square constrains the focal only weakly, a few percent over a video);
2. each detection's pose (``solvePnP``, IPPE for squares), the markers placed in the frame of the
   most-seen marker and the keyframes in it through the keyframe-marker graph (each keyframe's
   pose the candidate that reprojects all its markers best);
3. least squares (Levenberg-Marquardt; detections far off set aside and solved again) over the
   focal length, every keyframe's pose and every other marker's pose on all corners'
   reprojection errors: the markers' rigidity across keyframes fixes the focal as the scene's
   points do in SfM.

The focal's standard uncertainty is the Gauss-Newton one at the solution (residual RMS as the
corner noise). The result is the SfM's starting camera (:mod:`pomona.pipelines.video`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import cv2
import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError
from pomona.video.frames import CameraGuess, read_rgb
from pomona.video.scale import MarkerDetection, ScaleConfig, detect_markers
from pomona.video.sfm import SfmConfig

log = logging.getLogger(__name__)

# A marker's corners (unit side) in cv2.aruco's order, in the frame SOLVEPNP_IPPE_SQUARE takes.
_SQUARE = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]], np.float64)


@dataclass(frozen=True)
class MarkerCalibrationConfig:
    """Settings of :func:`calibrate_from_markers`.

    Attributes:
        min_keyframes: keyframes with a marker needed.
        min_detections: marker detections needed over them.
        loss_px, outlier_k: a detection whose corners' RMS reprojection error exceeds both
            this (pixels) and ``outlier_k`` times the RMS over all is set aside and the bundle
            solved again (a marker half hidden, a corner caught on a leaf).
        max_rms_px: a solution whose corners' RMS reprojection error exceeds this is no
            calibration.
        max_relative_std: nor one whose focal's relative standard uncertainty exceeds this.
        refine_in_sfm: let the SfM's bundle adjustment refine the focal length (and a radial
            distortion) from the markers' value; False: the SfM keeps it fixed (a pinhole).
        focal_guess: the first focal length's starting value (step 1), times the image's longer
            side (0.9: a phone's main camera, about 60 degrees across).
        focal_range: (min, max) first focal length believed, times the longer side; outside it
            the bundle starts from ``focal_guess`` instead.
    """

    min_keyframes: int = 4
    min_detections: int = 8
    loss_px: float = 1.0
    outlier_k: float = 3.0
    max_rms_px: float = 1.5
    max_relative_std: float = 0.03
    refine_in_sfm: bool = False
    focal_guess: float = 0.9
    focal_range: tuple[float, float] = (0.2, 10.0)

    def __post_init__(self) -> None:
        if self.min_keyframes < 2 or self.min_detections < 3:
            raise InputError("marker calibration needs min_keyframes >= 2, min_detections >= 3")
        if not (self.loss_px > 0 and self.max_rms_px > 0 and self.max_relative_std > 0):
            raise InputError("marker calibration: loss_px, max_rms_px, max_relative_std > 0")
        lo, hi = self.focal_range
        if not 0 < lo < self.focal_guess < hi:
            raise InputError(
                "marker calibration needs 0 < focal_range[0] < focal_guess < focal_range[1], "
                f"got {self.focal_guess} and {self.focal_range}"
            )


@dataclass(frozen=True, eq=False)
class MarkerCalibration:
    """The camera found from the markers.

    Attributes:
        intrinsics: pinhole camera, ``fx = fy = focal_px``, principal point at the image centre.
        focal_px: focal length, pixels. focal_std_px: its standard uncertainty, pixels.
        first_focal_px: the per-detection (step 1) estimate, pixels.
        rms_px: RMS corner reprojection error at the solution, pixels.
        n_keyframes, n_markers, n_detections: what it rests on.
    """

    intrinsics: CameraIntrinsics
    focal_px: float
    focal_std_px: float
    first_focal_px: float
    rms_px: float
    n_keyframes: int
    n_markers: int
    n_detections: int

    def to_json(self) -> dict:
        return {
            "focal_px": self.focal_px,
            "focal_std_px": self.focal_std_px,
            "first_focal_px": self.first_focal_px,
            "rms_px": self.rms_px,
            "n_keyframes": self.n_keyframes,
            "n_markers": self.n_markers,
            "n_detections": self.n_detections,
        }


def _first_focal(dets: list[tuple[str, MarkerDetection]], size, f0: float) -> float:
    w, h = size
    K = np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1]])
    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS
        | cv2.CALIB_FIX_PRINCIPAL_POINT
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_FIX_K1
        | cv2.CALIB_FIX_K2
        | cv2.CALIB_FIX_K3
    )
    obj = [_SQUARE.astype(np.float32)] * len(dets)
    img = [d.corners.astype(np.float32) for _, d in dets]
    _, K, *_ = cv2.calibrateCamera(obj, img, (w, h), K, np.zeros(5), flags=flags)
    return float(K[0, 0])


def _pnp(corners: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(4, 4) cam_from_marker of one square (unit side)."""
    ok, rv, tv = cv2.solvePnP(_SQUARE, corners, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise FitError("marker calibration: a marker's pose could not be found")
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rv)[0]
    T[:3, 3] = tv.ravel()
    return T


def _project(K: np.ndarray, cam_from_marker: np.ndarray) -> np.ndarray:
    X = _SQUARE @ cam_from_marker[:3, :3].T + cam_from_marker[:3, 3]
    uv = X @ K.T
    return uv[:, :2] / uv[:, 2:3]


def _initial_graph(dets, K):
    """World (the most-seen marker's frame) poses: {marker: world_from_marker},
    {keyframe: world_from_cam} through the keyframe-marker graph."""
    pose = {(n, d.id): _pnp(d.corners, K) for n, d in dets}
    ids = [d.id for _, d in dets]
    ref = max(set(ids), key=ids.count)
    markers = {ref: np.eye(4)}
    cams: dict[str, np.ndarray] = {}
    by_frame: dict[str, list[MarkerDetection]] = {}
    for n, d in dets:
        by_frame.setdefault(n, []).append(d)
    changed = True
    while changed:
        changed = False
        for n, ds in by_frame.items():
            if n in cams:
                continue
            cands = [markers[d.id] @ np.linalg.inv(pose[(n, d.id)]) for d in ds if d.id in markers]
            if cands:
                cams[n] = min(cands, key=lambda T: _frame_error(T, ds, markers, K))
                changed = True
        for n, d in dets:
            if d.id not in markers and n in cams:
                markers[d.id] = cams[n] @ pose[(n, d.id)]
                changed = True
    return ref, markers, cams


def _frame_error(world_from_cam, ds, markers, K) -> float:
    cfw = np.linalg.inv(world_from_cam)
    errs = [
        np.linalg.norm(_project(K, cfw @ markers[d.id]) - d.corners, axis=1).mean()
        for d in ds
        if d.id in markers
    ]
    return float(np.mean(errs))


def _to_vec(T: np.ndarray) -> np.ndarray:
    return np.concatenate([cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]])


def calibrate_from_markers(
    detections: Mapping[str, tuple[MarkerDetection, ...]],
    size: tuple[int, int],
    config: MarkerCalibrationConfig = MarkerCalibrationConfig(),
) -> MarkerCalibration:
    """The focal length of images of ``size`` (width, height) from their markers (``detections``
    per image name; corners in pixels, pixel centres at integers).

    Raises:
        FitError: too few keyframes or detections, or a solution that does not hold (corner
            RMS or focal uncertainty beyond the settings).
    """

    dets = [(n, d) for n, ds in detections.items() for d in ds]
    frames = {n for n, _ in dets}
    if len(frames) < config.min_keyframes or len(dets) < config.min_detections:
        raise FitError(
            f"marker calibration: markers in {len(frames)} keyframe(s), {len(dets)} "
            f"detection(s); {config.min_keyframes} keyframes and {config.min_detections} "
            "detections needed"
        )
    w, h = size
    side = max(w, h)
    f1 = _first_focal(dets, size, config.focal_guess * side)
    lo, hi = config.focal_range
    if not (lo * side < f1 < hi * side):
        f1 = config.focal_guess * side
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    K1 = np.array([[f1, 0, cx], [0, f1, cy], [0, 0, 1]])
    ref, markers, cams = _initial_graph(dets, K1)
    dets = [(n, d) for n, d in dets if n in cams and d.id in markers]
    sol, dets, cam_names, mk_ids = _bundle(dets, ref, markers, cams, f1, (cx, cy))
    per = np.sqrt(np.mean(sol.fun.reshape(-1, 8) ** 2, axis=1))
    bad = per > max(config.outlier_k * float(np.sqrt(np.mean(per**2))), config.loss_px)
    if bad.any():
        log.info("marker calibration: %d of %d detections set aside", bad.sum(), len(dets))
        dets = [dd for dd, b in zip(dets, bad, strict=True) if not b]
        sol, dets, cam_names, mk_ids = _bundle(dets, ref, markers, cams, f1, (cx, cy))
    return _result(sol, dets, cam_names, mk_ids, size, f1, config)


def _bundle(dets, ref, markers, cams, f1, pp):
    """Least squares over (log focal, each keyframe's cam_from_world, each marker's
    world_from_marker but the reference's) on the corners' reprojection errors."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    cams = {n: T for n, T in cams.items() if any(n == m for m, _ in dets)}
    markers = {i: T for i, T in markers.items() if i == ref or any(d.id == i for _, d in dets)}
    cam_names = sorted(cams)
    mk_ids = sorted(i for i in markers if i != ref)
    ci = {n: k for k, n in enumerate(cam_names)}
    mi = {i: k for k, i in enumerate(mk_ids)}
    x0 = np.concatenate(
        [[math.log(f1)]]
        + [_to_vec(np.linalg.inv(cams[n])) for n in cam_names]
        + [_to_vec(markers[i]) for i in mk_ids]
    )
    n_cam = len(cam_names)
    cam_k = np.array([ci[n] for n, _ in dets])
    mk_k = np.array([-1 if d.id == ref else mi[d.id] for _, d in dets])
    corners = np.array([d.corners for _, d in dets])

    def residuals(x):
        f = math.exp(x[0])
        cams_v = x[1 : 1 + 6 * n_cam].reshape(-1, 6)
        mks_v = np.concatenate([x[1 + 6 * n_cam :].reshape(-1, 6), np.zeros((1, 6))])
        Rc = Rotation.from_rotvec(cams_v[cam_k, :3]).as_matrix()
        Rm = Rotation.from_rotvec(mks_v[mk_k, :3]).as_matrix()
        Xw = np.einsum("dij,kj->dki", Rm, _SQUARE) + mks_v[mk_k, None, 3:]
        Xc = np.einsum("dij,dkj->dki", Rc, Xw) + cams_v[cam_k, None, 3:]
        uv = f * Xc[..., :2] / Xc[..., 2:3] + np.asarray(pp)
        return (uv - corners).ravel()

    sol = least_squares(residuals, x0, method="lm", max_nfev=200 * len(x0))
    return sol, dets, cam_names, mk_ids


def _result(sol, dets, cam_names, mk_ids, size, f1, config) -> MarkerCalibration:
    r = sol.fun
    rms = float(np.sqrt(np.mean(r**2)))
    f = math.exp(sol.x[0])
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    try:
        cov = np.linalg.pinv(J.T @ J) * rms**2
        std = f * math.sqrt(max(cov[0, 0], 0.0))
    except np.linalg.LinAlgError:
        std = float("inf")
    if rms > config.max_rms_px or not std <= config.max_relative_std * f:
        raise FitError(
            f"marker calibration does not hold: corner RMS {rms:.2f} px, focal {f:.1f} +- "
            f"{std:.1f} px (limits {config.max_rms_px} px, {100 * config.max_relative_std:g} %)"
        )
    w, h = size
    intr = CameraIntrinsics(w, h, f, f, (w - 1) / 2.0, (h - 1) / 2.0)
    return MarkerCalibration(
        intrinsics=intr,
        focal_px=f,
        focal_std_px=std,
        first_focal_px=f1,
        rms_px=rms,
        n_keyframes=len(cam_names),
        n_markers=len(mk_ids) + 1,
        n_detections=len(dets),
    )


def camera_from_markers(keyframes, guess: CameraGuess, scale: ScaleConfig, cal, sfm: SfmConfig):
    """The camera for the SfM when nothing gave intrinsics (``guess.intrinsics`` None): the
    markers' focal length (:func:`calibrate_from_markers` on the ``keyframes``' images; ``cal``
    its settings, None: off), the SfM's settings to match (``cal.refine_in_sfm``: a radial
    camera refined from it; else a fixed pinhole), and the marker detections per image file
    (None when none were looked for). Unchanged ``guess`` and ``sfm`` when the markers do not
    calibrate the camera (the SfM then calibrates it itself; the reason logged)."""
    if guess.intrinsics is not None or cal is None:
        return guess, sfm, None
    dets, size = {}, None
    for f in keyframes.files:
        image = read_rgb(keyframes.image_dir / f)
        size = (image.shape[1], image.shape[0])
        dets[f] = detect_markers(image, scale.dictionary, scale.detection)
    try:
        c = calibrate_from_markers({f: d for f, d in dets.items() if d}, size, cal)
    except FitError as exc:
        log.info("no focal length from the markers (%s); SfM self-calibrates", exc)
        return guess, sfm, dets
    note = (
        f"fx = fy = {c.focal_px:.1f} +- {c.focal_std_px:.1f} px from {c.n_markers} ArUco "
        f"markers in {c.n_keyframes} keyframes (corner RMS {c.rms_px:.2f} px)"
    )
    if cal.refine_in_sfm:
        sfm = replace(sfm, refine_focal_length=True, camera_model="SIMPLE_RADIAL")
        note += ", refined by the SfM"
    log.info("camera: %s", note)
    return CameraGuess(c.intrinsics, "markers", note), sfm, dets
