"""One located and sized fruit of one frame: what the sizing stage gives (metres, camera frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pomona.fit import SphereFit
from pomona.rgbd.cone import SilhouetteFit

__all__ = ["FruitEstimate"]


@dataclass(frozen=True)
class FruitEstimate:
    """One located and sized fruit.

    Attributes:
        center: (3,) float64 centre, camera frame, metres.
        diameter: maximum cross-section diameter estimate, metres.
        diameter_std: its standard uncertainty, metres.
        center_std: (3,) standard uncertainty of the centre, metres.
        visible_fraction: share of the fruit's silhouette seen (not occluded), in [0, 1].
        confidence: how much the measurement is to be trusted, in (0, 1]: exp(-relative error/0.1).
        method: "silhouette", "silhouette+sphere", "sphere" (with "+depth" or "+ray" where the
            sphere was moved onto the measured surface or a ray) or "silhouette+size" (no usable
            depth: placed by the outline at the distance a fruit of the expected size subtends
            it), each with "+prior" where the frame's fruit sizes moved it.
        n_points: 3D points of the fruit.
        silhouette: the cone fit, if one was possible.
        sphere: the 3D sphere fit, if one was possible (None for a "silhouette+size" estimate:
            its points are no surface).
        depth_free: located by the outline alone, so that its distance follows its size (a
            larger fruit of the same outline is proportionally farther).
        diameter_shared_std: the part of ``diameter_std`` (in quadrature, so at most it) whose
            error is the same in every view of the fruit (a tall fruit's outline read by its
            height: :func:`pomona.rgbd.population.state_tall_doubt`), metres; a track fuses it
            as fully correlated across its views (:func:`pomona.rgbd.track.track_fruits`).
    """

    center: np.ndarray
    diameter: float
    diameter_std: float
    center_std: np.ndarray
    visible_fraction: float
    confidence: float
    method: str
    n_points: int
    silhouette: SilhouetteFit | None = None
    sphere: SphereFit | None = None
    depth_free: bool = False
    diameter_shared_std: float = 0.0

    @property
    def radius(self) -> float:
        return 0.5 * self.diameter
