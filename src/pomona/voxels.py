"""Grouping points by voxel: one integer key per voxel, so that a 1-D ``np.unique`` does the
grouping (``np.unique(axis=0)`` on the (N, 3) keys gives the same groups in the same order,
many times slower)."""

from __future__ import annotations

import numpy as np

__all__ = ["voxel_groups"]


def voxel_groups(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The voxels of (N, 3) integer voxel coordinates, in lexicographic order of the keys.

    Returns:
        ``(first, inverse, counts)``: (M,) index of each voxel's first point, (N,) the voxel of
        each point, (M,) points per voxel; as ``np.unique(keys, axis=0, return_index=True,
        return_inverse=True, return_counts=True)``.
    """
    keys = np.asarray(keys, dtype=np.int64)
    if len(keys) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    k = keys - keys.min(axis=0)
    span = k.max(axis=0) + 1
    if float(np.prod(span.astype(float))) < 2.0**62:
        flat = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
        _, first, inverse, counts = np.unique(
            flat, return_index=True, return_inverse=True, return_counts=True
        )
    else:  # a grid too fine for one int64 per voxel
        _, first, inverse, counts = np.unique(
            keys, axis=0, return_index=True, return_inverse=True, return_counts=True
        )
    return first, inverse.reshape(-1), counts
