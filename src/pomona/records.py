"""The fruit record: one fruit as pomona reports it, from any road.

Every road (the RGB-D frames, a tracked sequence, a point cloud, a video) ends in
:class:`FruitRecord` values, made by :func:`make_record` alone; :mod:`pomona.io.records` turns them
into the ``fruits.json`` / ``fruits.csv`` rows and back. Units are SI inside (metres); the
millimetre names (``diameter_mm``) exist only in those files.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from pomona.errors import InputError
from pomona.grading import size_class

#: The frames a record's centre can be given in.
FRAMES_OF_REFERENCE = ("camera", "world")


def size_confidence(diameter_std: float, diameter: float) -> float:
    """A record's ``confidence``: exp(-relative standard error / 0.1), in (0, 1]."""
    return float(math.exp(-(diameter_std / diameter) / 0.1))


@dataclass(frozen=True)
class ViewMeasure:
    """What one frame measured of a fruit before its track fused the frames.

    Attributes:
        center: (3,) float64 metres, that frame's camera frame.
        diameter: metres.
        diameter_std: standard uncertainty of ``diameter``, metres.
    """

    center: np.ndarray
    diameter: float
    diameter_std: float


@dataclass(frozen=True)
class FittedSphere:
    """The sphere a point-cloud record's size rests on (what ``spheres.ply`` draws).

    Attributes:
        center: (3,) float64 metres, the cloud's frame.
        radius: metres.
        n_inliers: points within the inlier distance of its surface.
        rmse: metres, root mean square distance of those points from its surface.
    """

    center: np.ndarray
    radius: float
    n_inliers: int
    rmse: float


@dataclass(frozen=True)
class FruitRecord:
    """One fruit: where it is, how large, how sure, and how it was found.

    Attributes:
        center: (3,) float64 metres: in the camera frame of ``frame`` (RGB-D road, point clouds)
            or in the world frame (video road; ``reference`` says which).
        center_std: (3,) float64 metres, standard uncertainty of each coordinate.
        diameter: the maximum cross-section diameter, metres.
        diameter_std: its standard uncertainty, metres.
        method: how the size was measured (e.g. ``"silhouette+sphere"``, ``"track"``,
            ``"outline"``).
        score: detection confidence in [0, 1], comparable within one road.
        id: the record's number within its frame (or within the run for the video road), from 1
            (from 0 for a point cloud's fruits, as ``pomona fit`` numbers them).
        frame: the frame or keyframe it was measured in; ``None`` for a fruit of the world.
        label: class name from the segmenter.
        confidence: exp(-relative standard error / 0.1) (:func:`size_confidence`).
        box_xyxy: (4,) float64 pixels in ``frame``, or ``None``.
        mask_rle: the fruit's pixels in ``frame`` as a COCO RLE dict
            (:func:`pomona.io.coco.encode_rle`), or ``None``.
        n_points: 3D points (or outline pixels) the size rests on.
        visible_fraction: share of the fruit's outline seen, or ``None``.
        track: the distinct fruit it belongs to (one number per fruit over a sequence), or
            ``None`` when not tracked.
        views: frames (or keyframes) whose measurements the size fuses.
        view: the frame's own measurement before fusion, or ``None``.
        reference: ``"camera"`` or ``"world"``: the frame ``center`` is given in.
        seen_in: names of the frames or keyframes that saw it (video road), else empty.
        sphere: the fitted sphere a point cloud's fruit was found by, or ``None``.
        coverage: share of that sphere the fruit's points cover (the point-cloud road's
            automatic measure), or ``None``.
        reason: why that measure chose its estimate (e.g. ``"coverage 0.24 < 0.40"``), or
            ``None``.
        diameter_shared_std: the part of ``diameter_std`` (in quadrature) whose error is the
            same in every view of the fruit (a tall fruit read by its height), metres; a track
            does not average it away. 0 where none is stated.
    """

    center: np.ndarray
    center_std: np.ndarray
    diameter: float
    diameter_std: float
    method: str
    score: float
    id: int = 0
    frame: str | None = None
    label: str = "fruit"
    confidence: float = float("nan")
    box_xyxy: np.ndarray | None = None
    mask_rle: dict | None = field(default=None, repr=False)
    n_points: int = 0
    visible_fraction: float | None = None
    track: int | None = None
    views: int = 1
    view: ViewMeasure | None = None
    reference: str = "camera"
    seen_in: tuple[str, ...] = ()
    sphere: FittedSphere | None = None
    coverage: float | None = None
    reason: str | None = None
    diameter_shared_std: float = 0.0

    @property
    def radius(self) -> float:
        """Half the diameter, metres."""
        return self.diameter / 2

    @property
    def size_class(self) -> str:
        """The EU size band of the diameter (:func:`pomona.grading.size_class`)."""
        return size_class(self.diameter * 1000)


def make_record(
    *,
    center,
    center_std,
    diameter: float,
    diameter_std: float,
    method: str,
    score: float,
    id: int = 0,
    frame: str | None = None,
    label: str = "fruit",
    confidence: float | None = None,
    box_xyxy=None,
    mask_rle: dict | None = None,
    n_points: int = 0,
    visible_fraction: float | None = None,
    track: int | None = None,
    views: int = 1,
    view: ViewMeasure | None = None,
    reference: str = "camera",
    seen_in: tuple[str, ...] = (),
    sphere: FittedSphere | None = None,
    coverage: float | None = None,
    reason: str | None = None,
    diameter_shared_std: float = 0.0,
) -> FruitRecord:
    """The one place a :class:`FruitRecord` is made: checks and normalises its fields.

    ``confidence`` defaults to :func:`size_confidence` of the diameter and its uncertainty;
    ``diameter_shared_std`` is kept within ``[0, diameter_std]``.

    Raises:
        InputError: a centre that is not 3 numbers, a negative or non-finite diameter, an
            unknown ``reference``.
    """
    c = np.asarray(center, dtype=np.float64).reshape(-1)
    cs = np.asarray(center_std, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or cs.shape != (3,):
        raise InputError(f"a fruit record needs a 3D centre and its 3 stds, got {c}, {cs}")
    d, ds = float(diameter), float(diameter_std)
    if not d > 0 or not math.isfinite(d):
        raise InputError(f"a fruit record needs a positive finite diameter, got {diameter}")
    if reference not in FRAMES_OF_REFERENCE:
        raise InputError(f"reference must be one of {FRAMES_OF_REFERENCE}, got {reference!r}")
    box = None if box_xyxy is None else np.asarray(box_xyxy, dtype=np.float64).reshape(4)
    conf = size_confidence(ds, d) if confidence is None else float(confidence)
    return FruitRecord(
        center=c,
        center_std=cs,
        diameter=d,
        diameter_std=ds,
        method=str(method),
        score=float(score),
        id=int(id),
        frame=frame,
        label=str(label),
        confidence=conf,
        box_xyxy=box,
        mask_rle=mask_rle,
        n_points=int(n_points),
        visible_fraction=None if visible_fraction is None else float(visible_fraction),
        track=None if track is None else int(track),
        views=int(views),
        view=view,
        reference=reference,
        seen_in=tuple(seen_in),
        sphere=sphere,
        coverage=None if coverage is None else float(coverage),
        reason=None if reason is None else str(reason),
        diameter_shared_std=min(max(float(diameter_shared_std), 0.0), ds),
    )


def with_fused(
    record: FruitRecord,
    *,
    center,
    center_std,
    diameter: float,
    diameter_std: float,
    track: int,
    views: int,
) -> FruitRecord:
    """``record`` with its track's fused values, the frame's own kept as its ``view`` (its
    shared uncertainty kept, within the fused one)."""
    own = record.view or ViewMeasure(record.center, record.diameter, record.diameter_std)
    return replace(
        record,
        center=np.asarray(center, dtype=np.float64).reshape(3),
        center_std=np.asarray(center_std, dtype=np.float64).reshape(3),
        diameter=float(diameter),
        diameter_std=float(diameter_std),
        diameter_shared_std=min(record.diameter_shared_std, float(diameter_std)),
        confidence=size_confidence(float(diameter_std), float(diameter)),
        track=int(track),
        views=int(views),
        view=own,
    )


def with_track(record: FruitRecord, track: int) -> FruitRecord:
    """``record`` as a track of its own: a fruit its sequence saw in this frame only (or whose
    measurement could not be tracked), its values its frame's."""
    return replace(record, track=int(track), views=1)


def one_per_fruit(records: list) -> list:
    """One record per distinct fruit: the first of each ``track`` (a track's records all hold
    its fused size), records without a track each their own. Takes :class:`FruitRecord` values
    or their ``fruits.json`` rows (dicts)."""
    first: dict = {}
    for k, r in enumerate(records):
        track = r.get("track") if isinstance(r, dict) else r.track
        first.setdefault(("untracked", k) if track is None else track, r)
    return list(first.values())
