"""Image orientation of the video road: pycolmap structure from motion on the CPU.

SIFT features, sequential (video) or exhaustive (short image set) matching, incremental mapping
with one camera shared by every image. Nothing is downloaded: learned features (ALIKED aborts the
process on CPU wheels) and loop detection (it fetches a vocabulary tree) stay off.

Pixel convention: pomona's (pixel centres at integer coordinates). COLMAP puts the centre of the
top-left pixel at (0.5, 0.5); the conversion happens here, both ways, so a :class:`Reconstruction`
speaks pomona's convention only.

Distortion: COLMAP's PINHOLE, SIMPLE_RADIAL, RADIAL and OPENCV models are OpenCV's pinhole model
with distortion coefficients ``(k1, k2, p1, p2, k3)`` on the normalised image coordinates;
:attr:`Reconstruction.dist_coeffs` holds them in OpenCV's order (zeros where the model has none),
so ``cv2.projectPoints`` / ``cv2.undistortPoints`` with :attr:`CameraIntrinsics.K` apply as is.

Layout of ``work_dir`` written by :func:`reconstruct`::

    database.db        COLMAP database (features and matches)
    masks/NAME.png     feature masks (only when ``masks`` are given)
    sparse/K/          COLMAP models (K = 0, 1, ... when the images split into several)
    model/             the chosen model in pomona's format (:meth:`Reconstruction.save`)
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2  # before pycolmap: the other order aborts the process in cv2.imwrite
import numpy as np

from pomona.camera import CameraIntrinsics
from pomona.errors import FitError, InputError, require
from pomona.io.atomic import atomic_path, write_json_atomic

log = logging.getLogger(__name__)

ProgressFn = Callable[[int, int, str], None]

_MATCHERS = ("auto", "sequential", "exhaustive")
_MODELS = ("auto", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
# Where each model's distortion parameters go among OpenCV's (k1, k2, p1, p2, k3).
_DIST_SLOTS = {"PINHOLE": (), "SIMPLE_RADIAL": (0,), "RADIAL": (0, 1), "OPENCV": (0, 1, 2, 3)}
_MODEL_FORMAT = "pomona-sfm-model"


@dataclass(frozen=True)
class SfmConfig:
    """Settings of :func:`reconstruct`.

    Attributes:
        matcher: "sequential" pairs each image with the next ``overlap`` ones (a video; COLMAP
            orders the images by name), "exhaustive" every pair (a short unordered image set),
            "auto" exhaustive up to ``exhaustive_max_images`` images, sequential above.
        exhaustive_max_images: the "auto" matcher's limit for exhaustive matching.
        overlap: images ahead each image is matched with (sequential matching).
        quadratic_overlap: also match images 2, 4, 8, ... ahead (sequential matching).
        max_features: SIFT features kept per image at most.
        max_image_size: longest image side, px, features are extracted at (larger images are
            downscaled for extraction; keypoints come back in full-size pixels). 1024: on 120
            keyframes at 1920x1080 the SfM took 2.2x less CPU than at 2000 (full size; 3,100
            features per image instead of 8,100) with the camera centres 0.29 mm RMS from the
            truth after a similarity (0.20 mm at full size) and the markers' scale within
            0.03 % (``benchmarks/DECISIONS.md``); images up to 1024 px (640x360 video) are
            extracted as they are.
        peak_threshold: SIFT's contrast threshold of a feature (lower: more features on
            low-contrast foliage; COLMAP's default 0.0067).
        max_ratio: Lowe's ratio test of a match (best / second-best descriptor distance).
        camera_model: "auto" (PINHOLE when intrinsics are given, SIMPLE_RADIAL when the camera
            calibrates itself), or one of PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV. One camera is
            shared by every image.
        refine_focal_length: with given intrinsics, let bundle adjustment refine the focal length
            (and the distortion of a model with any); without intrinsics both are always refined.
        threads: CPU threads (-1: all).
        deterministic: matching and the incremental mapper on one thread, so that the same
            images and settings give the same model bit for bit (feature extraction stays on
            ``threads`` threads: with the images numbered in name order it repeats). On
            several threads the mapper's choice of the initial image pair depends on which
            thread finishes first, Ceres adds the threads' sums in the order they finish
            (COLMAP's 50,000 residuals and up), and pycolmap 4.2.1's CPU matcher now and then
            returns other matches for a few image pairs (at 1920x1080: 69 instead of 1,416
            between neighbouring frames; the cause inside the wheel not traced): the poses
            and points differ from run to run, and the fruits with them. Cost on 120
            keyframes at 1920x1080, 2 cores: about the same CPU time (210 s against 190-200 s
            at load 2-6); in wall time matching about 20 s and mapping 10-30 s longer.
            False: both on ``threads`` threads, not repeatable.
        min_registered_images: a model with fewer registered images is a failure.
        min_matches: verified matches an image pair needs to be used by the mapper.
        seed: random seed of COLMAP's RANSAC and mapper.
        colmap_log: let COLMAP log its INFO lines to stderr (off: warnings and errors only).
    """

    matcher: str = "auto"
    exhaustive_max_images: int = 40
    overlap: int = 10
    quadratic_overlap: bool = True
    max_features: int = 8192
    max_image_size: int = 1024
    peak_threshold: float = 0.0067
    max_ratio: float = 0.8
    camera_model: str = "auto"
    refine_focal_length: bool = False
    threads: int = -1
    deterministic: bool = True
    min_registered_images: int = 3
    min_matches: int = 15
    seed: int = 0
    colmap_log: bool = False

    def __post_init__(self) -> None:
        if self.matcher not in _MATCHERS:
            raise InputError(f"sfm: matcher must be one of {_MATCHERS}, got {self.matcher!r}")
        if self.camera_model not in _MODELS:
            raise InputError(
                f"sfm: camera_model must be one of {_MODELS}, got {self.camera_model!r}"
            )
        if self.overlap < 1 or self.exhaustive_max_images < 2:
            raise InputError("sfm: overlap must be >= 1 and exhaustive_max_images >= 2")
        if self.max_features < 100 or self.max_image_size < 200:
            raise InputError("sfm: max_features must be >= 100 and max_image_size >= 200 px")
        if self.min_registered_images < 2 or self.min_matches < 5:
            raise InputError("sfm: min_registered_images must be >= 2 and min_matches >= 5")
        if not 0 < self.peak_threshold < 0.1 or not 0.5 <= self.max_ratio <= 1.0:
            raise InputError("sfm: peak_threshold must be in (0, 0.1), max_ratio in [0.5, 1]")
        if self.threads == 0 or self.threads < -1:
            raise InputError(f"sfm: threads must be -1 (all) or positive, got {self.threads}")


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """A sparse model: poses of the registered images, their shared camera and 3D points.

    Lengths are in model units (SfM has no scale; :mod:`pomona.video.scale` finds metres).

    Attributes:
        input_names: every image given, in input order.
        names: the registered images, in input order.
        cam_from_world: per registered name a (3, 4) float64 ``[R | t]``, ``x_cam = R @ x + t``.
        intrinsics: the shared camera after refinement (pomona's pixel convention).
        camera_model: COLMAP model name (PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV).
        dist_coeffs: (5,) float64 OpenCV distortion ``(k1, k2, p1, p2, k3)``.
        points: (N, 3) float64 3D points, model units.
        point_error: (N,) float64 mean reprojection error of each point, px.
        colors: (N, 3) uint8 RGB of each point.
        observations: per registered name an (M, 2) float64 array of pixels that see points.
        point_index: per registered name the (M,) int64 index into ``points`` of each observation.
    """

    input_names: tuple[str, ...]
    names: tuple[str, ...]
    cam_from_world: dict[str, np.ndarray]
    intrinsics: CameraIntrinsics
    camera_model: str
    dist_coeffs: np.ndarray
    points: np.ndarray
    point_error: np.ndarray
    colors: np.ndarray
    observations: dict[str, np.ndarray]
    point_index: dict[str, np.ndarray]

    @property
    def n_input(self) -> int:
        return len(self.input_names)

    @property
    def n_registered(self) -> int:
        return len(self.names)

    def _pose(self, name: str) -> np.ndarray:
        try:
            return self.cam_from_world[name]
        except KeyError:
            raise InputError(
                f"image {name!r} is not registered in this reconstruction "
                f"({self.n_registered} of {self.n_input} images are)"
            ) from None

    def center(self, name: str) -> np.ndarray:
        """(3,) camera centre of image ``name`` in model coordinates."""
        P = self._pose(name)
        return -P[:, :3].T @ P[:, 3]

    def centers(self) -> np.ndarray:
        """(n_registered, 3) camera centres in the order of :attr:`names`."""
        return np.array([self.center(n) for n in self.names]).reshape(-1, 3)

    def project(self, name: str, X: np.ndarray) -> np.ndarray:
        """(K, 2) pixels of (K, 3) model points in image ``name``, with the model's distortion;
        NaN for points not in front of the camera."""
        P = self._pose(name)
        X = np.asarray(X, dtype=float).reshape(-1, 3)
        xc = X @ P[:, :3].T + P[:, 3]
        z = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = xc[:, :2] / z[:, None]
        uv = self.distort(xn)
        uv[~(z > 0)] = np.nan
        return uv

    def distort(self, xn: np.ndarray) -> np.ndarray:
        """(K, 2) pixels of (K, 2) normalised image coordinates ``(x/z, y/z)``."""
        k1, k2, p1, p2, k3 = self.dist_coeffs
        x, y = xn[:, 0], xn[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        c = self.intrinsics
        return np.stack([c.fx * xd + c.cx, c.fy * yd + c.cy], axis=1)

    def undistort(self, uv: np.ndarray, iterations: int = 20) -> np.ndarray:
        """(K, 2) normalised image coordinates ``(x/z, y/z)`` of (K, 2) pixels: the inverse of
        :meth:`distort` by fixed-point iteration (OpenCV's), exact to ~1e-12 for a phone's
        distortion."""
        c = self.intrinsics
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xd = np.stack([(uv[:, 0] - c.cx) / c.fx, (uv[:, 1] - c.cy) / c.fy], axis=1)
        k1, k2, p1, p2, k3 = self.dist_coeffs
        if not np.any(self.dist_coeffs):
            return xd
        xn = xd.copy()
        for _ in range(iterations):
            x, y = xn[:, 0], xn[:, 1]
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            xn = np.stack([(xd[:, 0] - dx) / radial, (xd[:, 1] - dy) / radial], axis=1)
        return xn

    def save(self, directory: str | Path) -> None:
        """Write ``model.json`` and ``model.npz`` into ``directory`` (atomically each); read back
        with :func:`load_reconstruction`, without pycolmap."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        counts = [len(self.point_index[n]) for n in self.names]
        arrays = {
            "cam_from_world": np.array([self.cam_from_world[n] for n in self.names]).reshape(
                -1, 3, 4
            ),
            "points": self.points,
            "point_error": self.point_error,
            "colors": self.colors,
            "observations": _concat([self.observations[n] for n in self.names], (0, 2)),
            "point_index": _concat([self.point_index[n] for n in self.names], (0,), np.int64),
            "counts": np.asarray(counts, dtype=np.int64),
        }
        with atomic_path(d / "model.npz") as tmp, tmp.open("wb") as f:
            np.savez(f, **arrays)
        meta = {
            "format": _MODEL_FORMAT,
            "version": 1,
            "input_names": list(self.input_names),
            "names": list(self.names),
            "intrinsics": self.intrinsics.to_open3d_dict(),
            "camera_model": self.camera_model,
            "dist_coeffs": [float(v) for v in self.dist_coeffs],
        }
        write_json_atomic(d / "model.json", meta)


def _concat(parts: list[np.ndarray], empty_shape: tuple, dtype=np.float64) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty_shape, dtype)


def load_reconstruction(directory: str | Path) -> Reconstruction:
    """The model :meth:`Reconstruction.save` wrote into ``directory``.

    Raises:
        InputError: the files are missing, unreadable or not such a model.
    """
    d = Path(directory)
    try:
        meta = json.loads((d / "model.json").read_text())
        with np.load(d / "model.npz") as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read an SfM model from {d}: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != _MODEL_FORMAT:
        raise InputError(f"{d / 'model.json'} is not a pomona SfM model")
    names = tuple(meta["names"])
    splits = np.cumsum(a["counts"])[:-1]
    obs = np.split(a["observations"], splits) if names else []
    idx = np.split(a["point_index"], splits) if names else []
    return Reconstruction(
        input_names=tuple(meta["input_names"]),
        names=names,
        cam_from_world={n: a["cam_from_world"][i] for i, n in enumerate(names)},
        intrinsics=CameraIntrinsics.from_open3d_dict(meta["intrinsics"]),
        camera_model=meta["camera_model"],
        dist_coeffs=np.asarray(meta["dist_coeffs"], dtype=float),
        points=a["points"],
        point_error=a["point_error"],
        colors=a["colors"],
        observations=dict(zip(names, obs, strict=True)),
        point_index=dict(zip(names, idx, strict=True)),
    )


# --- running COLMAP ----------------------------------------------------------------------------
def reconstruct(
    image_dir: str | Path,
    names: Sequence[str],
    work_dir: str | Path,
    intrinsics: CameraIntrinsics | None = None,
    config: SfmConfig = SfmConfig(),
    masks: Mapping[str, np.ndarray] | None = None,
    progress: ProgressFn | None = None,
) -> Reconstruction:
    """Orient the images ``names`` (files in ``image_dir``, in capture order) with pycolmap.

    Args:
        image_dir: folder holding the images.
        names: image file names relative to ``image_dir``, in capture order (sequential
            matching pairs them in name order: name video frames so that it is the same).
        work_dir: folder for COLMAP's database and models (emptied of earlier ones) and the chosen
            model (``work_dir/model``, see :func:`load_reconstruction`).
        intrinsics: the camera, when known (its size must be the images'); None: SfM calibrates
            a shared camera itself.
        config: settings.
        masks: per image name an (H, W) bool array, True where features must NOT be extracted
            (moving things, sky, a watermark). Images without one use all pixels. Fruit need not
            be masked out: their features help the fruit association later.
        progress: called as ``progress(done, 3, stage)`` after "features", "matching",
            "mapping".

    Returns:
        The model with the most registered images.

    Raises:
        InputError: too few images, missing files, duplicate names, intrinsics or masks of
            another size.
        FitError: fewer than ``config.min_registered_images`` images registered; the message
            says how many of how many and the likely cause (few features, few matches).
    """
    pycolmap = require("pycolmap", "video")
    image_dir, work = Path(image_dir), Path(work_dir)
    names = _check_inputs(image_dir, names, intrinsics, config, masks)
    _clear_work_dir(work)
    db = work / "database.db"
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if config.colmap_log else 1
    try:
        pycolmap.set_random_seed(config.seed)
        _extract(pycolmap, db, image_dir, names, work, intrinsics, config, masks)
        if progress:
            progress(1, 3, "features")
        _match(pycolmap, db, names, config)
        if progress:
            progress(2, 3, "matching")
        models = _map(pycolmap, db, image_dir, names, work, intrinsics, config)
        if progress:
            progress(3, 3, "mapping")
        best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
        n_reg = best.num_reg_images() if best is not None else 0
        if n_reg < config.min_registered_images:
            raise FitError(
                f"SfM failed: {n_reg} of {len(names)} images registered (at least "
                f"{config.min_registered_images} needed); {_diagnose(pycolmap, db, names)}"
            )
        rec = _from_colmap(best, names)
    finally:
        pycolmap.logging.minloglevel = level
    if rec.n_registered < rec.n_input:
        missing = [n for n in names if n not in rec.cam_from_world]
        log.warning(
            "SfM registered %d of %d images; not registered: %s%s",
            rec.n_registered,
            rec.n_input,
            ", ".join(missing[:5]),
            " ..." if len(missing) > 5 else "",
        )
    rec.save(work / "model")
    return rec


def _check_inputs(image_dir, names, intrinsics, config, masks) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    if len(names) < max(2, config.min_registered_images):
        raise InputError(
            f"SfM needs at least {max(2, config.min_registered_images)} images, got {len(names)}"
        )
    if len(set(names)) != len(names):
        raise InputError("SfM: image names must be unique")
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise InputError(
            f"SfM: {len(missing)} of {len(names)} images not found in {image_dir}: "
            + ", ".join(missing[:5])
        )
    first = cv2.imread(str(image_dir / names[0]), cv2.IMREAD_UNCHANGED)
    if first is None:
        raise InputError(f"SfM: cannot read image {image_dir / names[0]}")
    if intrinsics is not None:
        intrinsics.check_image(first.shape, f"image {names[0]}")
    for name, m in (masks or {}).items():
        if name not in names:
            raise InputError(f"SfM: mask given for {name!r}, which is not among the images")
        if np.shape(m) != first.shape[:2]:
            raise InputError(
                f"SfM: mask of {name!r} is {np.shape(m)}, the images are {first.shape[:2]}"
            )
    return names


def _clear_work_dir(work: Path) -> None:
    work.mkdir(parents=True, exist_ok=True)
    for p in ("database.db", "database.db-shm", "database.db-wal"):
        (work / p).unlink(missing_ok=True)
    for p in ("sparse", "masks", "model"):
        shutil.rmtree(work / p, ignore_errors=True)


def _camera_model(intrinsics: CameraIntrinsics | None, config: SfmConfig) -> str:
    if config.camera_model != "auto":
        return config.camera_model
    return "PINHOLE" if intrinsics is not None else "SIMPLE_RADIAL"


def _colmap_params(model: str, c: CameraIntrinsics) -> str:
    cx, cy = c.cx + 0.5, c.cy + 0.5  # COLMAP: pixel centres at +0.5
    n_dist = len(_DIST_SLOTS[model])
    if model == "PINHOLE":
        vals = [c.fx, c.fy, cx, cy]
    elif model == "OPENCV":
        vals = [c.fx, c.fy, cx, cy] + [0.0] * n_dist
    else:
        vals = [0.5 * (c.fx + c.fy), cx, cy] + [0.0] * n_dist
    return ",".join(f"{v:.10g}" for v in vals)


def _write_masks(work: Path, names, masks, shape) -> Path:
    root = work / "masks"
    for n in names:
        m = masks.get(n)
        keep = np.full(shape, 255, np.uint8) if m is None else np.where(m, 0, 255).astype(np.uint8)
        path = root / f"{n}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), keep):
            raise InputError(f"SfM: cannot write the feature mask {path}")
    return root


def _extract(pycolmap, db, image_dir, names, work, intrinsics, config, masks) -> None:
    reader = pycolmap.ImageReaderOptions()
    model = _camera_model(intrinsics, config)
    reader.camera_model = model
    if intrinsics is not None:
        reader.camera_params = _colmap_params(model, intrinsics)
    if masks:
        shape = cv2.imread(str(image_dir / names[0]), cv2.IMREAD_GRAYSCALE).shape
        reader.mask_path = str(_write_masks(work, names, masks, shape))
    ext = pycolmap.FeatureExtractionOptions()
    ext.type = pycolmap.FeatureExtractorType.SIFT
    ext.num_threads = config.threads
    ext.use_gpu = False
    ext.max_image_size = config.max_image_size
    ext.sift.max_num_features = config.max_features
    ext.sift.peak_threshold = config.peak_threshold
    # The extractor writes a new image into the database when its features are done, so the
    # ids would follow the threads' finishing order; imported first, they follow the names.
    pycolmap.Database.open(str(db)).close()
    pycolmap.import_images(
        db,
        image_dir,
        camera_mode=pycolmap.CameraMode.SINGLE,
        image_names=list(names),
        options=reader,
    )
    pycolmap.extract_features(
        db,
        image_dir,
        image_names=list(names),
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=ext,
        device=pycolmap.Device.cpu,
    )


def _match(pycolmap, db, names: tuple[str, ...], config: SfmConfig) -> None:
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = 1 if config.deterministic else config.threads
    opts.use_gpu = False
    opts.sift.max_ratio = config.max_ratio
    verify = pycolmap.TwoViewGeometryOptions()
    verify.min_num_inliers = config.min_matches
    verify.ransac.random_seed = config.seed
    exhaustive = config.matcher == "exhaustive" or (
        config.matcher == "auto" and len(names) <= config.exhaustive_max_images
    )
    if not exhaustive and list(names) != sorted(names):
        log.warning("sequential matching pairs images in name order, which is not the order given")
    if exhaustive:
        pycolmap.match_exhaustive(
            db, matching_options=opts, verification_options=verify, device=pycolmap.Device.cpu
        )
        return
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = config.overlap
    pairing.quadratic_overlap = config.quadratic_overlap
    pairing.loop_detection = False  # it would download a vocabulary tree
    pycolmap.match_sequential(
        db,
        matching_options=opts,
        pairing_options=pairing,
        verification_options=verify,
        device=pycolmap.Device.cpu,
    )


def _map(pycolmap, db, image_dir, names, work, intrinsics, config) -> dict:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 1 if config.deterministic else config.threads
    opts.random_seed = config.seed
    opts.min_num_matches = config.min_matches
    opts.min_model_size = config.min_registered_images
    opts.image_names = list(names)
    calibrate = intrinsics is None or config.refine_focal_length
    opts.ba_refine_focal_length = calibrate
    opts.ba_refine_extra_params = calibrate
    opts.ba_refine_principal_point = False
    opts.mapper.abs_pose_refine_focal_length = calibrate
    opts.mapper.abs_pose_refine_extra_params = calibrate
    out = work / "sparse"
    out.mkdir(parents=True, exist_ok=True)
    return pycolmap.incremental_mapping(db, image_dir, out, options=opts)


def _from_colmap(rec, names: tuple[str, ...]) -> Reconstruction:
    """pomona's :class:`Reconstruction` of a pycolmap one (pixels shifted by -0.5)."""
    (cam,) = rec.cameras.values()
    model = cam.model_name
    if model not in _DIST_SLOTS:
        raise FitError(f"SfM: camera model {model} is not supported (use {tuple(_DIST_SLOTS)})")
    p = np.asarray(cam.params, dtype=float)
    if model in ("PINHOLE", "OPENCV"):
        fx, fy, cx, cy, extra = p[0], p[1], p[2], p[3], p[4:]
    else:
        fx = fy = p[0]
        cx, cy, extra = p[1], p[2], p[3:]
    dist = np.zeros(5)
    dist[list(_DIST_SLOTS[model])] = extra
    intr = CameraIntrinsics(int(cam.width), int(cam.height), fx, fy, cx - 0.5, cy - 0.5)
    ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    index_of = {int(i): k for k, i in enumerate(ids)}
    pts = [rec.points3D[int(i)] for i in ids]
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    reg = tuple(n for n in names if n in by_name)
    poses, obs, pidx = {}, {}, {}
    for n in reg:
        im = by_name[n]
        poses[n] = np.asarray(im.cam_from_world().matrix(), dtype=float)
        seen = [q for q in im.points2D if q.has_point3D()]
        obs[n] = np.array([q.xy for q in seen], dtype=float).reshape(-1, 2) - 0.5
        pidx[n] = np.array([index_of[q.point3D_id] for q in seen], dtype=np.int64)
    return Reconstruction(
        input_names=names,
        names=reg,
        cam_from_world=poses,
        intrinsics=intr,
        camera_model=model,
        dist_coeffs=dist,
        points=np.array([q.xyz for q in pts], dtype=float).reshape(-1, 3),
        point_error=np.array([q.error for q in pts], dtype=float),
        colors=np.array([q.color for q in pts], dtype=np.uint8).reshape(-1, 3),
        observations=obs,
        point_index=pidx,
    )


def _diagnose(pycolmap, db_path: Path, names: tuple[str, ...]) -> str:
    """Why a reconstruction failed, from the features and verified matches in the database."""
    db = pycolmap.Database.open(str(db_path))
    try:
        n_kp = np.array([db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()])
        _, geoms = db.read_two_view_geometries()
        inliers = np.array([len(g.inlier_matches) for g in geoms], dtype=int)
    finally:
        db.close()
    n = len(names)
    kp_med = int(np.median(n_kp)) if n_kp.size else 0
    good = inliers[inliers > 0]
    facts = (
        f"features per image: median {kp_med}, fewest {int(n_kp.min()) if n_kp.size else 0}; "
        f"{good.size} verified image pairs"
        + (f" (median {int(np.median(good))} inlier matches)" if good.size else "")
    )
    if kp_med < 200:
        cause = "few features: the images are textureless, dark or blurred"
    elif good.size < max(1, n // 2) or (good.size and np.median(good) < 50):
        cause = (
            "few matches: the images do not overlap enough or do not show one static scene; "
            "take overlapping images of the same scene (a video walked slowly past the tree)"
        )
    else:
        cause = (
            "the mapper found no image pair with enough baseline to start from, or lost "
            "track: move the camera sideways more between images"
        )
    return f"{facts}; likely cause: {cause}"
