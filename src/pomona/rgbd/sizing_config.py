"""Options of the sizing stage (outline, sphere, their fusion, the frame's size distribution).

Every number that decides a size is a field of :class:`SizingConfig`, so the options a run saves
(``fruits.json``) hold all of them. Lengths in metres unless a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

from pomona.errors import InputError
from pomona.fit import RansacParams
from pomona.rgbd.cone import SilhouetteConfig
from pomona.rgbd.sphere import SizePrior, SphereModel
from pomona.rgbd.trim import MaskTrim

__all__ = [
    "FIELD_SILHOUETTE",
    "FIELD_SIZING",
    "SIZING_PROFILES",
    "SizingConfig",
    "field_sizing",
    "sizing_profile",
]


@dataclass(frozen=True)
class SizingConfig:
    """Options of the sizing stage.

    Attributes:
        prior: admissible fruit sizes.
        core_fraction: depth pixels within this fraction of the cone's half-angle from its axis
            give the centre distance (the rest, near the limb, are too grazing to trust).
        ransac_max_distance: inlier distance of the 3D sphere fit, metres (a few sensor sigmas).
        min_points: fewest 3D points for the sphere fit.
        max_fit_points: the sphere is fitted to a random subset of at most this many points
            (its accuracy is limited by the sensor's bias, not by the count).
        sphere_support: least share of the (subset of) points the measuring sphere needs as
            inliers.
        front_tolerance: a sphere-only fit whose surface lies farther than this (metres, median
            along the rays) from the measured depth is moved along its ray onto it.
        use_silhouette: measure the outline too (False: the 3D sphere alone, as the
            pomegranate paper does; for comparison).
        snap_edges: with the colour image, move the outline onto its colour edges (a mask that
            stops short of the limb reads the fruit small).
        population_prior: size poorly measured fruits with the help of the well measured ones of
            the same frame (see :func:`pomona.rgbd.population.shrink_to_population`).
        population_min: fewest well measured fruits (diameter std under ``population_good``,
            metres, or the ``population_fallback`` ones) for that.
        population_fallback: where fewer than ``population_min`` fruits are measured better
            than ``population_good``, the ``population_min`` best measured of those under this
            (metres) make the distribution (0: none; then the frame has no population step).
        population_trim, population_min_sd: the spread of a frame's well measured diameters is
            their standard deviation, those beyond ``population_trim`` robust sigmas left out (a
            gross error, such as two fruits read as one), at least ``population_min_sd``; not
            the MAD's sigma, which reads a flat distribution of sizes (fruit of one tree are not
            Gaussian in size) about 1.3 times too wide.
        silhouette_floor: systematic floor on the silhouette radius error, pixels.
        sphere_floor: systematic floor on the 3D sphere's radius error, metres (time-of-flight
            depth of fruit is biased by scattering inside the skin by a few millimetres).
        agree_floor: systematic floor on the difference of the outline's and the sphere's radii,
            metres, when deciding whether they agree (both read an apple's mean radius, so
            much of their bias is shared; a wider floor let an outline 7 mm off outvote a
            well-fitting sphere).
        misfit_ratio: where outline and sphere disagree, the sphere wins only if the fruit's
            points fit it this much better (median distance ratio): noisy depth (stereo) fits a
            wrong sphere about as well as the right one, and then the outline is the better
            witness.
        sphere_lateral_rmse: when the outline's and the sphere's centres are weighed, the
            sphere's lateral position is not taken as better known than this many times the RMS
            of its points' residuals (its covariance treats them as independent, but stereo
            noise is spatially correlated and edge artefacts are systematic).
        sphere_radius_rmse: nor its radius as better known than this many times that RMS (or
            ``sphere_floor``): the radius of a cap of noisy, correlated depth is off by more
            than its covariance says.
        center_prior_scale: the outline's centre is fitted under a prior at the sphere's centre,
            uncertain by this many times the sphere's lateral error.
        centred_lateral_factor: where the outline was fitted under that prior, its centre
            already holds the sphere's; weighed against it again, the sphere's lateral error
            counts this many times larger.
        aspect_sigmas: an outline whose height / width lies this many sigmas of the aspect prior
            (``silhouette.aspect_prior``) from a fruit's is not one (a mask run onto a
            neighbour): where the depth is one surface, the sphere sizes the fruit.
        aspect_any_angle: that test at any orientation of the fruit: an outline is none only
            where its axes' ratio is beyond any a fruit within ``aspect_sigmas`` shows from some
            side (:func:`pomona.rgbd.outline.implausible_aspect`; a flattened fruit lying on its
            side is taller than wide in the image). The field profile's, for fruit that hang at
            any angle.
        shape_diameter_error, shape_center_error: shape-model uncertainty of an outline-based
            diameter and centre, per unit of diameter and of the hidden share of the outline.
        center_floor: floor on an outline-based centre's uncertainty, metres.
        fusion_lateral_shape: the same as ``shape_center_error`` for the outline's lateral
            centre when it is weighed against a sphere's, per unit of radius.
        mask_edge_px: how far, in pixels, a mask's edge may lie off the fruit's limb after the
            colour-edge snap, beyond what the outline fit sees (one offset for the whole outline,
            so not averaged over its pixels): ``2 mask_edge_px z / f`` joins the stated
            uncertainty of every diameter (:func:`pomona.rgbd.population.state_mask_edge`). It changes what is stated, not what
            is measured. 1.5 px: chosen on two field-realism validation sets (masks off by 1-3
            px; benchmarks/DECISIONS.md); 0 for exact masks.
        center_doubt: share of :attr:`pomona.rgbd.cone.SilhouetteFit.center_doubt` (what the
            choice between the outline's own centre and its sphere's makes to the outline's
            radius) that joins the outline's radius error, before the population step: 0.5,
            either witness may be right (the field profile); 0: not stated. An outline of a
            fruit mostly hidden whose short free arc is a leaf's edge, not its limb, fits a
            small circle whose centre lies far from the fruit's sphere's; so stated, the frame's
            sizes size it instead.
        disagreement: share of the gap between a fruit's final diameter and its 3D sphere's that
            joins its stated uncertainty (see :func:`pomona.rgbd.population.state_disagreement`).
        disagreement_visible: that gap is stated only for fruit whose seen share
            (:attr:`pomona.rgbd.estimate.FruitEstimate.visible_fraction`) is under this; None:
            every fruit. On
            time-of-flight depth a well seen fruit's sphere errs by several millimetres where its
            outline errs by one or two, so the gap tells the sphere's error, not the size's;
            a mostly hidden fruit's short outline is the one the gap catches (0.5 in the field
            profile; benchmarks/DECISIONS.md).
        largest_width: the outline-based diameter is the outline's largest width (its
            ellipse's major axis) rather than its width across the expected stem direction: a
            fruit that may hang at any angle (wind, a branch) and is oblate, as most apples are,
            shows its largest (equatorial) diameter as the major axis of its outline at any
            orientation.
        minor_weight: with ``largest_width``, the diameter is the major axis less this share of
            its excess over the minor: a tall (prolate) fruit's equator is its outline's minor
            axis, and the outline alone does not tell tall from flat.
        tall_doubt: with ``largest_width``, what that costs joins the stated uncertainty: the
            RMS error of the reading when the fruit's equator is its outline's minor axis (a
            tall fruit, with the probability :func:`pomona.rgbd.outline.tall_probability` gives
            for the outline's axes under ``silhouette.aspect_prior`` at any orientation) or its
            major (a flat one). A tall fruit seen from the side reads its height: every view of
            it alike, so a track's views share that error.
        flat_max_share, flat_min_sigmas: a fruit is left out when its points' relief (RMS
            distance from their best plane) is under ``flat_max_share`` of the relief its
            measured sphere would show along the same rays, where that is at least
            ``flat_min_sigmas`` depth noises (a third of ``ransac_max_distance``): a leaf
            outlined as a fruit is flat (:func:`pomona.rgbd.flatness.is_flat`; 0: never).
        leaf_green_a: with the colour image, the mask's leaf-green regions (a* under minus
            this) leave it before the outline is fitted, as occluders
            (:func:`pomona.rgbd.leaf_trim.trim_green`; 0: never).
        trim: which regions of the mask whose depth lies off the fruit's sphere leave it before
            the outline is fitted (:func:`pomona.rgbd.trim.trim_to_sphere`).
        silhouette: the outline fit's options (:class:`pomona.rgbd.silhouette.SilhouetteConfig`).
    """

    prior: SizePrior = field(default_factory=SizePrior)
    core_fraction: float = 0.7
    ransac_max_distance: float = 0.006
    min_points: int = 12
    max_fit_points: int = 600
    sphere_support: float = 0.3
    front_tolerance: float = 0.015
    use_silhouette: bool = True
    snap_edges: bool = True
    population_prior: bool = True
    population_min: int = 4
    population_good: float = 0.003
    population_fallback: float = 0.0
    population_trim: float = 4.0
    population_min_sd: float = 0.004
    silhouette_floor: float = 0.3
    sphere_floor: float = 0.003
    agree_floor: float = 0.001
    misfit_ratio: float = 0.5
    sphere_lateral_rmse: float = 1.0
    sphere_radius_rmse: float = 2.0
    center_prior_scale: float = 0.75
    centred_lateral_factor: float = 2.0
    aspect_sigmas: float = 3.5
    aspect_any_angle: bool = False
    shape_diameter_error: float = 0.06
    shape_center_error: float = 0.05
    center_floor: float = 0.0012
    fusion_lateral_shape: float = 0.1
    mask_edge_px: float = 1.5
    disagreement: float = 0.5
    disagreement_visible: float | None = None
    center_doubt: float = 0.0
    largest_width: bool = False
    minor_weight: float = 0.0
    tall_doubt: bool = False
    flat_max_share: float = 0.0
    leaf_green_a: float = 0.0
    flat_min_sigmas: float = 3.0
    trim: MaskTrim = field(default_factory=MaskTrim)
    silhouette: SilhouetteConfig = field(default_factory=SilhouetteConfig)

    def __post_init__(self) -> None:
        if not 0 <= self.minor_weight <= 1:
            raise InputError(f"sizing: minor_weight must be in [0, 1], got {self.minor_weight}")
        if self.disagreement_visible is not None and not self.disagreement_visible > 0:
            raise InputError(
                f"sizing: disagreement_visible must be > 0 or None, got {self.disagreement_visible}"
            )
        if not self.center_doubt >= 0:
            raise InputError(f"sizing: center_doubt must be >= 0, got {self.center_doubt}")

    @cached_property
    def sphere(self) -> SphereModel:
        """The fruit's sphere model these options fit with (size prior, inlier distance, the
        points' subset), which the earlier stages share."""
        return SphereModel(self.prior, self.ransac_max_distance, self.max_fit_points)

    def ransac(self, **overrides) -> RansacParams:
        """RANSAC parameters of a fruit's sphere: this config's inlier distance and size prior,
        with ``overrides`` (other :class:`pomona.fit.RansacParams` fields)."""
        return self.sphere.ransac(**overrides)


# The field options of :func:`field_sizing`, chosen on the field-realism validation sets (seed
# offsets 500 and 600 of ``bench_rgbd.py --realism field``; benchmarks/DECISIONS.md).
FIELD_SIZING = {
    "largest_width": True,
    "minor_weight": 0.1,
    "tall_doubt": True,
    "sphere_radius_rmse": 6.0,
    "mask_edge_px": 0.8,
    "flat_max_share": 0.4,
    "leaf_green_a": 8.0,
    "center_doubt": 0.5,
    "population_good": 0.0025,
    "population_fallback": 0.003,
    "disagreement_visible": 0.5,
    "aspect_any_angle": True,
}
FIELD_SILHOUETTE = {"snap_search_px": 4.0, "rim_tol_px": 1.5}


def field_sizing(base: SizingConfig | None = None) -> SizingConfig:
    """``base`` (default :class:`SizingConfig`) for a field segmenter's masks of fruit that hang
    at any angle: the mask's edge searched for the colour edge on either side of it
    (``silhouette.snap_search_px``: edges off the limb by 1-3 px either way), the outline's rim
    found by consensus (``silhouette.rim_tol_px``: leaf bits taken in, shaded sides missed),
    the diameter read as the outline's largest width (``largest_width``, ``minor_weight``: an
    oblate fruit at any orientation; ``tall_doubt``: what a tall one costs it, stated) and a
    sphere's radius on field depth trusted less (``sphere_radius_rmse``), and a mask edge left off the limb by less after the search
    (``mask_edge_px``, what is stated), and an outline whose depth is flat where a fruit of its
    size would bulge left out (``flat_max_share``: a leaf the segmenter took), and the mask's
    leaf-green regions taken out of the outline as occluders (``leaf_green_a``), and the outline's
    radius in doubt by what its centre's disagreement with the sphere's makes to it
    (``center_doubt``: a mostly hidden fruit's short arc on a leaf's edge), and the frame's size
    distribution made of its fruits measured to 2.5 mm (``population_good``; the 3 mm best ones
    where too few are, ``population_fallback``), and the gap between a fruit's size and its
    sphere's stated only for fruit seen under half (``disagreement_visible``: the sphere of a well
    seen fruit is the worse witness on such depth), and the outline's aspect tested at any
    orientation (``aspect_any_angle``: a flat fruit on its side is taller than wide). The defaults
    keep to masks that follow the colour edge of fruit hanging stem up, as the ideal
    benchmark's segmenters give them: there the two-sided search and the largest width each
    cost (benchmarks/DECISIONS.md)."""
    cfg = base or SizingConfig()
    sil = replace(cfg.silhouette, **FIELD_SILHOUETTE)
    return replace(cfg, silhouette=sil, **FIELD_SIZING)


#: The sizing profiles a user picks by name (``pomona rgbd --sizing``): ``ideal``, the defaults,
#: for masks that follow the colour edge (the simulator's exact renders, a segmenter trained on
#: them); ``field``, :func:`field_sizing`, for a real sensor's frames and a field segmenter's masks.
SIZING_PROFILES = ("ideal", "field")


def sizing_profile(name: str, base: SizingConfig | None = None) -> SizingConfig:
    """``base`` (default :class:`SizingConfig`) under the profile ``name`` of
    :data:`SIZING_PROFILES`."""
    if name not in SIZING_PROFILES:
        raise InputError(f"sizing profile {name!r}: not one of {', '.join(SIZING_PROFILES)}")
    base = base or SizingConfig()
    return field_sizing(base) if name == "field" else base
