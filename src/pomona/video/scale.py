"""Metric scale and the world frame of the video road, from ArUco markers of a known side.

Each marker's corners are detected in the keyframes (:func:`detect_markers`), triangulated from the
SfM poses, and every marker's four sides and two diagonals (over sqrt 2) measured in model units:
scale = known side / measured side, robust over the markers (outliers by the median absolute
deviation), with its standard uncertainty from their spread (:func:`marker_scale`).

World frame (when a marker is triangulated): the marker of the lowest id among those used, as it
is printed (``cv2.aruco`` corner order 0 top-left, 1 top-right, 2 bottom-right, 3 bottom-left):

* origin: the centre of its black square;
* ``x``: along its top edge, from corner 0 to corner 1 (to the right of the printed image);
* ``y``: along its left edge, from corner 0 to corner 3 (down the printed image: towards the
  ground for a marker hung upright);
* ``z = x cross y``: into the board, away from the printed face (right-handed; a camera facing
  the marker squarely has the same axes, like OpenCV's camera frame).

This is the frame of :class:`pomona.synth.scene.Marker` (``world_from_marker``). A reference ball
(:mod:`pomona.video.ball`) gives a scale too (``source="ball"``: the world frame then the model's,
scaled to metres); with markers the two are combined by inverse variance
(:func:`combine_scales`, ``source="markers+ball"``, the markers' world frame), with a warning
when they disagree beyond their uncertainties. With neither the results stay in model units and
:class:`ScaleResult` says so (``source="none"``, a warning): never silently wrong millimetres.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from pomona.errors import InputError
from pomona.stats import robust_sigma, robust_sigma_about
from pomona.video.sfm import Reconstruction

log = logging.getLogger(__name__)

_SQRT2 = math.sqrt(2.0)
# The six lengths measured on a marker: 4 sides (factor 1) and 2 diagonals (factor 1/sqrt 2).
_LENGTHS = ((0, 1, 1.0), (1, 2, 1.0), (2, 3, 1.0), (3, 0, 1.0), (0, 2, _SQRT2), (1, 3, _SQRT2))


# --- detection ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class MarkerDetectionConfig:
    """How marker corners are located (:func:`detect_markers`).

    Attributes:
        refine: "lines" fits a line to each edge of the black square (sub-pixel edge points along
            its middle part) and takes the corners where the lines meet; "subpix" is OpenCV's
            corner refinement; "none" the detector's corners.
        linearize_srgb: locate edges on sRGB-decoded (linear) intensities: blur happens in linear
            light, so an edge in the gamma-encoded image sits towards its dark side (about
            0.3 px here).
        edge_span: the middle fraction of each side whose edge points are fitted.
        edge_halfwidth_px: half the length of the intensity profile across the edge, px (at most
            a twelfth of the side is used on small markers).
        outlier_sigma: edge points farther from the line than this many robust sigmas are
            dropped (a leaf across an edge).
    """

    refine: str = "lines"
    linearize_srgb: bool = True
    edge_span: float = 0.76
    edge_halfwidth_px: float = 3.0
    outlier_sigma: float = 3.0

    def __post_init__(self) -> None:
        if self.refine not in ("lines", "subpix", "none"):
            raise InputError(f"marker refine must be lines, subpix or none, got {self.refine!r}")
        if not 0.1 <= self.edge_span <= 0.95 or not 1.0 <= self.edge_halfwidth_px <= 10.0:
            raise InputError("marker edge_span must be in [0.1, 0.95], halfwidth in [1, 10] px")


@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """One marker found in one image.

    Attributes:
        id: the marker's id in its dictionary.
        corners: (4, 2) float64 pixels (pixel centres at integers) in ``cv2.aruco`` order:
            top-left, top-right, bottom-right, bottom-left of the printed marker.
        edge_rms_px: RMS distance of the edge points from the fitted lines (refine "lines"),
            NaN otherwise.
    """

    id: int
    corners: np.ndarray
    edge_rms_px: float = float("nan")


def _dictionary(name: str):
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise InputError(
            f"unknown ArUco dictionary {name!r}; use one of OpenCV's, e.g. DICT_4X4_50, "
            "DICT_5X5_100, DICT_6X6_250, DICT_APRILTAG_36h11"
        )
    return cv2.aruco.getPredefinedDictionary(code)


def detect_markers(
    image: np.ndarray,
    dictionary: str = "DICT_4X4_50",
    settings: MarkerDetectionConfig = MarkerDetectionConfig(),
) -> tuple[MarkerDetection, ...]:
    """The ArUco markers of ``dictionary`` in an (H, W, 3) uint8 RGB (or (H, W) grey) image,
    sorted by id. An id found twice in one image is ambiguous and dropped."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise InputError(f"detect_markers needs an (H, W, 3) uint8 RGB image, got {img.shape}")
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    params = cv2.aruco.DetectorParameters()
    if settings.refine == "subpix":
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 100
    detector = cv2.aruco.ArucoDetector(_dictionary(dictionary), params)
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return ()
    ids = ids.ravel().astype(int)
    unique, counts = np.unique(ids, return_counts=True)
    once = set(unique[counts == 1].tolist())
    intensity = srgb_to_linear(gray) if settings.linearize_srgb else gray.astype(np.float32)
    out = []
    for c, i in zip(corners, ids, strict=True):
        if i not in once:
            continue
        c = c.reshape(4, 2).astype(np.float64)
        rms = float("nan")
        if settings.refine == "lines":
            c, rms = _refine_by_lines(intensity, c, settings)
        out.append(MarkerDetection(int(i), c, rms))
    return tuple(sorted(out, key=lambda d: d.id))


def srgb_to_linear(values: np.ndarray) -> np.ndarray:
    """float32 linear light in [0, 1] of 8-bit sRGB-encoded ``values`` (any shape, 0-255)."""
    x = values.astype(np.float32) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _edge_points(img: np.ndarray, a: np.ndarray, b: np.ndarray, s: MarkerDetectionConfig):
    """Sub-pixel points of the edge between corners ``a`` and ``b``: the centroid of the
    intensity gradient along short profiles across it."""
    d = b - a
    length = float(np.linalg.norm(d))
    d = d / length
    n = np.array([-d[1], d[0]])
    half = min(s.edge_halfwidth_px, max(length / 12.0, 1.0))
    lo = 0.5 - s.edge_span / 2
    ts = np.linspace(lo, 1.0 - lo, max(8, int(length * s.edge_span)))
    offs = np.arange(-half, half + 1e-9, 0.5)
    base = a + ts[:, None] * length * d
    P = (base[:, None, :] + offs[None, :, None] * n).astype(np.float32)
    prof = cv2.remap(img, P[..., 0], P[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    grad = np.abs(np.diff(prof.astype(np.float64), axis=1))
    mid = 0.5 * (offs[1:] + offs[:-1])
    w = grad.sum(axis=1)
    ok = w > 1e-9
    shift = (grad * mid).sum(axis=1) / np.where(ok, w, 1.0)
    return (base + shift[:, None] * n)[ok]


def _fit_line(pts: np.ndarray, outlier_sigma: float):
    """Total-least-squares line ``n . x = c`` through ``pts`` with robust point rejection;
    returns (n, c, rms) or None."""
    keep = np.ones(len(pts), bool)
    for _ in range(3):
        if keep.sum() < 4:
            return None
        m = pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[keep] - m)
        nrm = np.array([-vt[0, 1], vt[0, 0]])
        r = (pts - m) @ nrm
        sigma = robust_sigma_about(r[keep], 0.0) + 0.02
        new = np.abs(r) <= outlier_sigma * sigma
        if np.array_equal(new, keep):
            break
        keep = new
    return nrm, float(nrm @ m), float(np.sqrt(np.mean(r[keep] ** 2)))


def _refine_by_lines(img: np.ndarray, c: np.ndarray, s: MarkerDetectionConfig):
    lines = []
    for k in range(4):
        fit = _fit_line(_edge_points(img, c[k], c[(k + 1) % 4], s), s.outlier_sigma)
        if fit is None:
            return c, float("nan")
        lines.append(fit)
    out = np.empty((4, 2))
    for k in range(4):
        (n1, d1, _), (n2, d2, _) = lines[k - 1], lines[k]
        A = np.array([n1, n2])
        if abs(np.linalg.det(A)) < 1e-6:
            return c, float("nan")
        out[k] = np.linalg.solve(A, np.array([d1, d2]))
    if np.max(np.linalg.norm(out - c, axis=1)) > 3.0:  # the lines went astray: keep the detector's
        return c, float("nan")
    return out, float(np.sqrt(np.mean([f[2] ** 2 for f in lines])))


# --- scale -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaleConfig:
    """Settings of :func:`marker_scale`.

    Attributes:
        marker_side_m: side of each marker's black square, metres (OpenCV's marker length);
            None: no markers, no metric scale.
        dictionary: OpenCV ArUco dictionary of the markers.
        min_views: registered views a corner must be detected in to be triangulated.
        min_angle_deg: the widest angle between two of a corner's rays must reach this, or the
            corner is too poorly triangulated to use.
        max_reproj_px: views whose reprojection error of a triangulated corner exceeds this are
            dropped and the corner triangulated again.
        outlier_mad: markers whose scale lies farther than this many robust sigmas
            (:func:`pomona.stats.robust_sigma`) from the median are outliers.
        detection: how corners are located (:func:`detect_markers`).
    """

    marker_side_m: float | None = None
    dictionary: str = "DICT_4X4_50"
    min_views: int = 2
    min_angle_deg: float = 2.0
    max_reproj_px: float = 2.0
    outlier_mad: float = 3.5
    detection: MarkerDetectionConfig = field(default_factory=MarkerDetectionConfig)

    def __post_init__(self) -> None:
        s = self.marker_side_m
        if s is not None and not (math.isfinite(s) and 0.005 <= s <= 2.0):
            raise InputError(f"marker side must be within 5-2000 mm, got {s} m")
        if self.min_views < 2:
            raise InputError(
                f"a corner needs at least 2 views to triangulate, got {self.min_views}"
            )
        if self.max_reproj_px <= 0 or self.outlier_mad <= 0 or self.min_angle_deg < 0:
            raise InputError("max_reproj_px and outlier_mad must be > 0, min_angle_deg >= 0")
        _dictionary(self.dictionary)  # an unknown name fails here, before any work


@dataclass(frozen=True, eq=False)
class ScaleResult:
    """How the metric scale and the world frame were found.

    Attributes:
        source: "markers", "ball", "markers+ball" (the two combined by inverse variance), or
            "none" (no scale: results stay in model units).
        metres_per_unit: metres per model unit; None without a scale.
        std: its standard uncertainty, metres per unit (spread over the markers / sqrt(n)).
        relative_std: ``std / metres_per_unit``.
        markers_used: ids of the markers the scale comes from.
        markers_rejected: ids of markers dropped as outliers.
        marker_scales: per marker id used or rejected, its own metres per unit.
        n_lengths: sides and diagonals measured over the markers used.
        frame_marker: id of the marker that defines the world frame.
        world_from_model: (4, 4) float64 similarity ``x_world = s R x_model + t`` (metres),
            None without a scale.
        corners_model: per marker id used, its (4, 3) triangulated corners in model units (NaN
            rows for corners not triangulated).
        warning: why there is no scale, or what makes it doubtful; None when all is well.
        components: per source combined (``"markers"``, ``"ball"``) its own ``(metres per unit,
            std)``; empty for a single source.
        ball: the reference ball's record (``scale.json``'s ``ball``: its given diameter, model
            diameter and std, the keyframes it was fitted in), None without one.
        ball_sphere: (centre (3,), diameter) of the fitted ball in model units, None without.
        intrinsics_source: where the camera's intrinsics came from ("file", "exif", "markers",
            "self-calibrated"), None when not told.
        intrinsics_note: how (one line), None when not told.
    """

    source: str
    metres_per_unit: float | None = None
    std: float | None = None
    relative_std: float | None = None
    markers_used: tuple[int, ...] = ()
    markers_rejected: tuple[int, ...] = ()
    marker_scales: dict[int, float] = field(default_factory=dict)
    n_lengths: int = 0
    frame_marker: int | None = None
    world_from_model: np.ndarray | None = None
    corners_model: dict[int, np.ndarray] = field(default_factory=dict)
    warning: str | None = None
    components: dict[str, tuple[float, float]] = field(default_factory=dict)
    ball: dict | None = None
    ball_sphere: tuple[np.ndarray, float] | None = None
    intrinsics_source: str | None = None
    intrinsics_note: str | None = None

    def to_json(self) -> dict:
        """The ``OUT/scale.json`` record."""
        w = self.world_from_model
        return {
            "source": self.source,
            "units": "m" if self.metres_per_unit is not None else "model",
            "metres_per_unit": _finite(self.metres_per_unit),
            "std": _finite(self.std),
            "relative_std": _finite(self.relative_std),
            "markers_used": list(self.markers_used),
            "markers_rejected": list(self.markers_rejected),
            "marker_scales": {str(k): v for k, v in sorted(self.marker_scales.items())},
            "n_lengths": self.n_lengths,
            "frame_marker": self.frame_marker,
            "world_from_model": w.tolist() if w is not None else None,
            "warning": self.warning,
            "method": self.source,
            "components": {
                k: {"metres_per_unit": _finite(v), "std": _finite(e)}
                for k, (v, e) in sorted(self.components.items())
            },
            "ball": self.ball,
            "intrinsics_source": self.intrinsics_source,
            "intrinsics_note": self.intrinsics_note,
        }


def _finite(v: float | None) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


_MODEL_UNITS = "; results are in model units, not metres"
_NOT_ASKED = "no marker size given"


def _no_scale(why: str, level: int = logging.WARNING) -> ScaleResult:
    log.log(level, "no metric scale from markers: %s", why)
    return ScaleResult(source="none", warning=why + _MODEL_UNITS)


def marker_scale(
    rec: Reconstruction,
    detections: Mapping[str, tuple[MarkerDetection, ...]],
    config: ScaleConfig,
) -> ScaleResult:
    """Metric scale and world frame of ``rec`` from the markers detected in its images.

    Args:
        rec: the SfM model.
        detections: per image name its markers (:func:`detect_markers`); images that are not
            registered in ``rec`` are ignored.
        config: the markers' side and the rules.

    Returns:
        The scale (``source="markers"``), or ``source="none"`` with a ``warning`` when no marker
        side was given or no marker could be triangulated.
    """
    if config.marker_side_m is None:  # not asked for: a ball may give the scale
        return _no_scale(_NOT_ASKED, logging.INFO)
    corners = _triangulate_markers(rec, detections, config)
    lengths = {i: _marker_lengths(c) for i, c in corners.items()}
    lengths = {i: v for i, v in lengths.items() if v.size}
    if not lengths:
        n_seen = len({d.id for ds in detections.values() for d in ds})
        return _no_scale(
            f"{n_seen} marker(s) detected, none with two corners seen in >= {config.min_views} "
            f"registered views at >= {config.min_angle_deg:g} deg apart"
        )
    per = {i: config.marker_side_m / float(np.mean(v)) for i, v in lengths.items()}
    ids = np.array(sorted(per))
    vals = np.array([per[i] for i in ids])
    med = float(np.median(vals))
    sigma = float(robust_sigma(vals))
    inl = np.abs(vals - med) <= config.outlier_mad * max(sigma, 1e-4 * med)
    used, s = ids[inl], vals[inl]
    scale = float(np.mean(s))
    warning = None
    if len(s) >= 2:
        std = float(np.std(s, ddof=1) / math.sqrt(len(s)))
    else:
        v = lengths[int(used[0])] * scale / config.marker_side_m
        std = float(scale * np.std(v, ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")
        warning = "one marker only: the uncertainty comes from its own sides, not from markers"
    frame_id, world_from_model = _world_frame(corners, used, scale)
    if frame_id is None:
        warning = "no marker with all 4 corners triangulated: the world frame is the model's"
    return ScaleResult(
        source="markers",
        metres_per_unit=scale,
        std=std,
        relative_std=std / scale,
        markers_used=tuple(int(i) for i in used),
        markers_rejected=tuple(int(i) for i in ids[~inl]),
        marker_scales={int(i): float(v) for i, v in zip(ids, vals, strict=True)},
        n_lengths=int(sum(lengths[int(i)].size for i in used)),
        frame_marker=frame_id,
        world_from_model=world_from_model,
        corners_model={int(i): corners[int(i)] for i in used},
        warning=warning,
    )


def _marker_lengths(c: np.ndarray) -> np.ndarray:
    """The marker's side as measured by each of its sides and diagonals/sqrt 2 whose two
    corners are triangulated (model units)."""
    out = [np.linalg.norm(c[a] - c[b]) / f for a, b, f in _LENGTHS]
    return np.array([v for v in out if np.isfinite(v)])


def _world_frame(corners: dict[int, np.ndarray], used: np.ndarray, scale: float):
    """(frame marker id, world_from_model 4x4) from the lowest-id used marker with all four
    corners; (None, pure scale) when there is none."""
    for i in sorted(int(v) for v in used):
        c = corners[i]
        if not np.all(np.isfinite(c)):
            continue
        x = (c[1] - c[0]) + (c[2] - c[3])
        y = (c[3] - c[0]) + (c[2] - c[1])
        x /= np.linalg.norm(x)
        y -= (y @ x) * x
        y /= np.linalg.norm(y)
        R = np.stack([x, y, np.cross(x, y)])  # rows: world axes in model coordinates
        T = np.eye(4)
        T[:3, :3] = scale * R
        T[:3, 3] = -scale * R @ c.mean(axis=0)
        return i, T
    T = np.eye(4)
    T[:3, :3] *= scale
    return None, T


def _triangulate_markers(rec, detections, config) -> dict[int, np.ndarray]:
    """Per marker id its (4, 3) corners in model units (NaN rows where not triangulated)."""
    views: dict[int, list[tuple[str, np.ndarray]]] = {}
    for name, dets in detections.items():
        if name not in rec.cam_from_world:
            continue
        for d in dets:
            views.setdefault(d.id, []).append((name, rec.undistort(d.corners)))
    f = 0.5 * (rec.intrinsics.fx + rec.intrinsics.fy)
    out = {}
    for mid, vs in views.items():
        if len(vs) < config.min_views:
            continue
        Ps = np.array([rec.cam_from_world[n] for n, _ in vs])
        c = np.full((4, 3), np.nan)
        for k in range(4):
            xn = np.array([x[k] for _, x in vs])
            c[k] = _triangulate_robust(Ps, xn, f, config)
        out[mid] = c
    return out


def _triangulate_robust(Ps, xn, focal_px, config) -> np.ndarray:
    keep = np.ones(len(Ps), bool)
    for _ in range(2):
        if keep.sum() < config.min_views or _max_ray_angle_deg(Ps[keep], xn[keep]) < (
            config.min_angle_deg
        ):
            return np.full(3, np.nan)
        X = triangulate_point(Ps[keep], xn[keep])
        err = focal_px * _reproj_norm(Ps, xn, X)
        new = keep & (err <= config.max_reproj_px)
        if np.array_equal(new, keep):
            return X
        keep = new
    return np.full(3, np.nan)


def _max_ray_angle_deg(Ps: np.ndarray, xn: np.ndarray) -> float:
    """Widest angle between two of the rays (world directions) of normalised points ``xn``."""
    rays = np.concatenate([xn, np.ones((len(xn), 1))], axis=1)
    d = np.einsum("vji,vj->vi", Ps[:, :, :3], rays)  # R^T ray
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cos = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))


def _reproj_norm(Ps: np.ndarray, xn: np.ndarray, X: np.ndarray) -> np.ndarray:
    xc = Ps[:, :, :3] @ X + Ps[:, :, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(xc[:, :2] / xc[:, 2:3] - xn, axis=1)
    return np.where(xc[:, 2] > 0, e, np.inf)


def triangulate_point(Ps: np.ndarray, xn: np.ndarray, iterations: int = 5) -> np.ndarray:
    """(3,) point seen at normalised image coordinates ``xn`` (V, 2) by cameras ``Ps``
    (V, 3, 4) ``cam_from_world``: linear DLT, then Gauss-Newton on the reprojection error."""
    A = np.concatenate([xn[:, :1] * Ps[:, 2] - Ps[:, 0], xn[:, 1:] * Ps[:, 2] - Ps[:, 1]], axis=0)
    _, _, vt = np.linalg.svd(A)
    X = vt[-1, :3] / vt[-1, 3] if abs(vt[-1, 3]) > 1e-12 else vt[-1, :3] * 1e6
    R, t = Ps[:, :, :3], Ps[:, :, 3]
    for _ in range(iterations):
        xc = R @ X + t
        z = xc[:, 2]
        if np.any(z <= 0):
            break
        proj = xc[:, :2] / z[:, None]
        r = (proj - xn).reshape(-1)
        # d(proj)/d(xc) = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]; d(xc)/dX = R
        J = np.empty((len(Ps), 2, 3))
        J[:, 0] = (R[:, 0] - proj[:, :1] * R[:, 2]) / z[:, None]
        J[:, 1] = (R[:, 1] - proj[:, 1:] * R[:, 2]) / z[:, None]
        J = J.reshape(-1, 3)
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        X = X + step
        if np.linalg.norm(step) < 1e-12 * (1 + np.linalg.norm(X)):
            break
    return X


# --- markers and ball together ----------------------------------------------------------------
def combine_scales(markers: ScaleResult, ball: ScaleResult, agree_k: float = 3.0) -> ScaleResult:
    """One scale from the markers' and the reference ball's: the one found alone, or both
    weighted by inverse variance (``source="markers+ball"``, the world frame the markers'),
    with a warning when they differ by more than ``agree_k`` times their combined standard
    uncertainty. The ball's alone where markers were asked for but gave none: a warning says
    why. Neither: the markers' ``source="none"`` result, both reasons said."""
    m_ok, b_ok = markers.metres_per_unit is not None, ball.metres_per_unit is not None
    if not b_ok:
        if ball.warning is None:  # no ball asked for
            return markers
        joined = "; ".join(w for w in (ball.warning, markers.warning) if w)
        return replace(markers, ball=ball.ball, warning=joined)
    if not m_ok:
        why = (markers.warning or _NOT_ASKED).removesuffix(_MODEL_UNITS)
        if why == _NOT_ASKED:
            return ball
        note = f"the markers gave no scale ({why}): the reference ball's alone is used"
        log.warning("%s", note)
        return replace(ball, warning="; ".join(w for w in (note, ball.warning) if w))
    (sm, em), (sb, eb) = (markers.metres_per_unit, markers.std), (ball.metres_per_unit, ball.std)
    comps = {"markers": (sm, em), "ball": (sb, eb)}
    if not (em is not None and math.isfinite(em) and em > 0):
        note = "the markers' scale has no uncertainty (one length): the ball's alone is used"
        return replace(ball, components=comps, warning=note)
    if not (eb is not None and math.isfinite(eb) and eb > 0):
        note = "the reference ball's scale has no uncertainty: the markers' alone is used"
        log.warning("%s", note)
        return replace(markers, components=comps, ball=ball.ball, warning=note)
    wm, wb = 1.0 / em**2, 1.0 / eb**2
    scale = (wm * sm + wb * sb) / (wm + wb)
    std = 1.0 / math.sqrt(wm + wb)
    warning = markers.warning
    gap = abs(sm - sb) / math.hypot(em, eb)
    if gap > agree_k:
        warning = (
            f"markers and ball disagree on the scale: {sm:.6g} +- {em:.2g} against {sb:.6g} +- "
            f"{eb:.2g} m per unit ({100 * (sb / sm - 1):+.2f} %, {gap:.1f} std apart): a marker "
            "side or the ball's diameter is wrong, or one of them moved"
        )
        log.warning("%s", warning)
    T = np.array(markers.world_from_model, dtype=float)
    T[:3, :3] *= scale / sm
    T[:3, 3] *= scale / sm
    return replace(
        markers,
        source="markers+ball",
        metres_per_unit=scale,
        std=std,
        relative_std=std / scale,
        world_from_model=T,
        warning=warning,
        components=comps,
        ball=ball.ball,
        ball_sphere=ball.ball_sphere,
    )


# --- applying the scale ------------------------------------------------------------------------
def apply_scale(rec: Reconstruction, scale: ScaleResult) -> Reconstruction:
    """``rec`` in metres in the world frame: ``cam_from_world`` ``[R | t]`` with
    ``x_cam = R @ x_world + t`` (metres) and the points in metres. Without a scale
    (``source="none"``) ``rec`` comes back unchanged, in model units (a warning is logged)."""
    if scale.world_from_model is None:
        log.warning("no metric scale: the reconstruction stays in model units")
        return rec
    T = np.asarray(scale.world_from_model, dtype=float)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    Rw, tw = T[:3, :3] / s, T[:3, 3]
    poses = {}
    for n, P in rec.cam_from_world.items():
        R = P[:, :3] @ Rw.T
        poses[n] = np.concatenate([R, (s * P[:, 3] - R @ tw)[:, None]], axis=1)
    return replace(rec, cam_from_world=poses, points=rec.points @ T[:3, :3].T + tw)


def cameras_json(rec: Reconstruction, scale: ScaleResult) -> dict:
    """The ``OUT/cameras.json`` record: ``{"intrinsics": {..., "source"}, "units", "frames":
    [{"image", "R": 3x3 rows, "t": [3]}]}`` for every registered image, ``x_cam = R @ x_world +
    t`` in metres (model units when ``scale`` has none; ``units`` says which); ``source`` where
    the intrinsics came from (:attr:`ScaleResult.intrinsics_source`)."""
    world = apply_scale(rec, scale)
    intr = dict(rec.intrinsics.to_open3d_dict())
    intr["camera_model"] = rec.camera_model
    intr["source"] = scale.intrinsics_source
    intr["dist_coeffs"] = [float(v) for v in rec.dist_coeffs]
    return {
        "intrinsics": intr,
        "units": "m" if scale.world_from_model is not None else "model",
        "frames": [
            {
                "image": n,
                "R": world.cam_from_world[n][:, :3].tolist(),
                "t": world.cam_from_world[n][:, 3].tolist(),
            }
            for n in world.names
        ],
    }
