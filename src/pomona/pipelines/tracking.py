"""A sequence's fruit records joined into tracks: each frame's records
(:class:`pomona.records.FruitRecord`, as measured there) in, the same records with their
track's fused centre and size out (:func:`pomona.records.with_fused`; the frame's own kept as
``view``), and the tracked fruits a frame's segmenter missed found again in its depth.

The tracking itself (frames registered by their fruits' centres, tracks fused) is
:mod:`pomona.rgbd.track`; this module gives it the records' metres and makes records of what it
returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pomona.io.coco import decode_rle, encode_rle
from pomona.io.tracking import tracking_entry
from pomona.records import FruitRecord, make_record, with_fused, with_track
from pomona.rgbd.track import FrameFruits, TrackOptions, Tracks, refind_fruits, track_fruits


def frame_fruits(records: list[FruitRecord]) -> tuple[FrameFruits, np.ndarray]:
    """The fruits of one frame's records that can be tracked, and their indices (a record
    without a finite centre, diameter or uncertainty keeps its own values); uncertainties
    below 0.1 mm are taken as 0.1 mm, the shared part of a diameter's within it."""
    rows, keep = [], []
    for k, r in enumerate(records):
        c, cs, d, ds = r.center, r.center_std, r.diameter, r.diameter_std
        if np.isfinite(np.r_[c, cs, d, ds]).all() and d > 0:
            ds = max(ds, 1e-4)
            rows.append((c, d, ds, np.maximum(cs, 1e-4), min(r.diameter_shared_std, ds)))
            keep.append(k)
    if not rows:
        return FrameFruits(np.zeros((0, 3)), [], [], np.zeros((0, 3))), np.zeros(0, dtype=int)
    c, d, ds, cs, sh = (np.array(v) for v in zip(*rows, strict=True))
    return FrameFruits(c, d, ds, cs, sh), np.array(keep)


@dataclass(frozen=True)
class TrackedRecords:
    """A sequence's fruit records after tracking.

    Attributes:
        records: per frame (in the order given), its records with their tracks' fused values.
        info: the ``tracking`` entry of ``fruits.json`` (:func:`pomona.io.tracking.
            tracking_entry`).
        tracks: the tracks themselves (:class:`pomona.rgbd.track.Tracks`).
        options: the options they were made with.
        by_track: the records of each track (by its ``track`` number).
        names: the frames' names, in the order given.
    """

    records: list[list[FruitRecord]]
    info: dict
    tracks: Tracks
    options: TrackOptions
    by_track: dict[int, list[FruitRecord]]
    names: list[str]

    def refind(
        self, k: int, depth_m: np.ndarray, intrinsics, depth_noise: float | None = None
    ) -> list[FruitRecord]:
        """Frame ``k``'s records and, after them, those of the tracked fruits found again in
        its depth (:func:`pomona.rgbd.track.refind_fruits`, ``depth_noise`` the frame's, metres;
        ``method`` "track", ``views`` the track's, its score the track's mean times the share
        of the fruit seen)."""
        recs = self.records[k]
        group = self.tracks.group[k]
        if not self.options.refind or all(f.group != group for f in self.tracks.fused.values()):
            return recs
        claimed = np.zeros(depth_m.shape, dtype=bool)
        for r in recs:
            if r.mask_rle is not None:
                claimed |= decode_rle(r.mask_rle)
        found = refind_fruits(
            self.tracks, k, depth_m, intrinsics, claimed, self.options, depth_noise=depth_noise
        )
        out = list(recs)
        for f in found:
            others = self.by_track[f.track + 1]
            ys, xs = np.nonzero(f.mask)
            out.append(
                make_record(
                    center=f.center,
                    center_std=f.center_std,
                    diameter=f.diameter,
                    diameter_std=f.diameter_std,
                    method="track",
                    score=float(np.mean([r.score for r in others])) * f.visible_fraction,
                    id=len(out) + 1,
                    frame=self.names[k],
                    label=others[0].label,
                    box_xyxy=(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1),
                    mask_rle=encode_rle(f.mask),
                    n_points=len(xs),
                    visible_fraction=f.visible_fraction,
                    track=f.track + 1,
                    views=others[0].views,
                )
            )
        return out


def _fused_frame(
    recs: list[FruitRecord], keep: np.ndarray, tracks: Tracks, k: int, next_id: int
) -> tuple[list[FruitRecord], int]:
    """Frame ``k``'s records with their tracks' values (``keep``: those tracked, in the order
    of the tracks' arrays), each untracked one a track of its own numbered after ``next_id``;
    and the last track number given."""
    fused = {
        int(idx): with_fused(
            recs[idx],
            center=tracks.center[k][j],
            center_std=tracks.center_std[k][j],
            diameter=tracks.diameter[k][j],
            diameter_std=tracks.diameter_std[k][j],
            track=int(tracks.track[k][j]) + 1,
            views=int(tracks.views[k][j]),
        )
        for j, idx in enumerate(keep)
    }
    out = []
    for idx, r in enumerate(recs):
        if idx in fused:
            out.append(fused[idx])
        else:
            next_id += 1
            out.append(with_track(r, next_id))
    return out, next_id


def track_records(
    frames: list[tuple[str, list[FruitRecord]]], options: TrackOptions | None = None
) -> TrackedRecords:
    """Join the fruit records of a sequence's frames (``(name, records)`` in the order taken)
    into tracks and give each record its track's fused values (module docstring); tracks are
    numbered from 1."""
    opts = options or TrackOptions()
    parts = [frame_fruits(recs) for _name, recs in frames]
    tracks = track_fruits([p[0] for p in parts], opts)
    out: list[list[FruitRecord]] = []
    next_id = tracks.n_tracks
    for k, ((_name, recs), (_ff, keep)) in enumerate(zip(frames, parts, strict=True)):
        new, next_id = _fused_frame(recs, keep, tracks, k, next_id)
        out.append(new)
    names = [name for name, _ in frames]
    by_track: dict[int, list[FruitRecord]] = {}
    for frame in out:
        for r in frame:
            by_track.setdefault(r.track, []).append(r)
    info = tracking_entry(names, tracks, opts, next_id)
    return TrackedRecords(out, info, tracks, opts, by_track, names)
