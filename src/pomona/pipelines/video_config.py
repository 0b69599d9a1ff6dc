"""The video road's settings: :class:`VideoConfig`, every stage's own settings composed, and the
road's choices between them (:mod:`pomona.pipelines.video` runs them)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pomona.errors import InputError
from pomona.video.associate import AssociateConfig
from pomona.video.ball import BallConfig
from pomona.video.calibrate import MarkerCalibrationConfig
from pomona.video.dense import DenseConfig
from pomona.video.keyframes import KeyframeConfig
from pomona.video.outline import OutlineConfig
from pomona.video.pairs import PairConfig
from pomona.video.resplit import CircleSplitConfig, ResplitConfig
from pomona.video.scale import ScaleConfig
from pomona.video.sfm import SfmConfig
from pomona.video.working import working_size

__all__ = ["SEGMENTER_CONTAINMENT", "SEGMENTER_UNSIZED_VIEWS", "VideoConfig"]

#: :attr:`VideoConfig.mask_containment` for a segmenter's masks.
SEGMENTER_CONTAINMENT = 0.8

#: :attr:`VideoConfig.unsized_views` for a segmenter's masks.
SEGMENTER_UNSIZED_VIEWS = 4


@dataclass(frozen=True)
class VideoConfig:
    """Settings of the video road, one field per stage.

    Attributes:
        keyframes: Apple3D's keyframe rule.
        every_nth: take every n-th frame instead of the keyframe rule (the simple baseline);
            None for the rule.
        segmenter: 2D fruit instances per keyframe (``pomona.segment2d`` name: "color", or
            "maskrcnn" with ``weights``).
        weights: a trained Mask R-CNN (``.pt`` or ``.onnx``) for ``segmenter="maskrcnn"``.
        segmenter_options: ``(name, value)`` pairs for the colour segmenter
            (:class:`~pomona.segment2d.color.ColorSegmenterConfig`), chosen on the benchmark's
            validation videos (``benchmarks/DECISIONS.md``): a video's view of a whole tree
            shows fruits small (20-30 px across at 640x360), and here the 3D stage confirms
            each fruit (seen in ``min_views`` keyframes, fitting their outlines) as depth does
            on the RGB-D road, so: its least instance area where depth confirms a fruit (3e-4
            of the frame, not 1.5e-3); hysteresis (fruit grown from its seeds over weaker
            fruit colour: yellow and bicoloured apples' pale flanks, which the seeds alone
            missed whole); yellow fruit 6 rather than 12 a*b* units less saturated than red
            (pale yellow-green apples, a* about -4, b* about 38); touching pieces merged again
            only across a border of 0.85 of the thinner piece's peak (0.7). On seeds 1, 2 it
            found 66 % of the fruit views (IoU 0.3) against 44 %.
        masks_dir: instance masks made elsewhere instead of a segmenter: ``DIR/NAME.png``, one
            16-bit (or 8-bit) image per frame name, 0 for no fruit and one id per fruit.
        min_score: least instance score kept (None: the segmenter's own; the Mask R-CNN's 0.5).
        sfm: image orientation.
        scale: metric scale from ArUco markers (``marker_side_m``).
        ball: metric scale from a reference ball (``diameter_m``), combined with the markers'.
        calibration: the focal length from the ArUco markers when nothing gives the intrinsics
            (no intrinsics file, no EXIF), the SfM's starting camera; None: SfM self-calibrates.
        associate: joining each fruit's instances across keyframes.
        outline: each fruit's size from its outlines.
        dense: masked dense matching whose points refine the counted fruits' outline fits
            where they agree with them (:func:`find_fruits`, :func:`_with_points`); None:
            outlines only. It never changes which fruits are counted. On the validation
            videos SGBM's points of a fruit lay 2-25 times their stated sigmas off its outline
            surface, an offset shared by the fruit's points, so weighted by that they change
            the sizes by hundredths of a millimetre (``benchmarks/RESULTS.md``).
        diameter_range_mm: fruits sized outside it are dropped (and counted), never clamped.
        min_views: keyframes a fruit must be seen in to be sized and counted (two views fix a
            sphere only loosely: on the benchmark most two-view tracks were fragments or
            duplicates).
        min_view_separation_deg: the views counted toward ``min_views`` are at least this many
            degrees apart as seen from the track's centre (in view order, a view counts when its
            camera lies this far from every view counted before); 0: every keyframe counts.
            Nearly the same view is not new evidence: with every frame of a 1080p walk a
            keyframe (0.75 degrees apart) slivers of fruits cut by leaves or a marker board
            held together over 3 keyframes 1-2 degrees apart. 2.5 is half the keyframe rule's
            mean spacing on the 640x360 benchmark (18 keyframes over 90 degrees), where no
            track changes; on seed 7's 1080p walk it drops 3 of 7 false fruits and no true one
            (P 0.781 -> 0.862; 5 degrees would drop a true 3-view fruit of validation seed 2).
            Held out (seed 107, 1080p, every frame): P 0.800 -> 0.857, R 0.667 -> 0.600, the
            two lost being slivers of true fruits seen in 3-4 keyframes and sized 15-17 mm small.
        mask_edge_px: standard error of a mask's outline, pixels, that every view of a fruit may
            share (a segmenter that stops short of the skin's edge does so in every keyframe, so
            the outline fit cannot see it or average it away): added to each size's stated
            uncertainty as ``2 * mask_edge_px * depth / focal``. None: 0.75 for a segmenter's
            outlines snapped to the colour edges (``snap_edges``; error / stated std RMS on the
            validation videos 1.01 colour, 0.82 Mask R-CNN, against 0.84 and 0.71 with 1.0),
            1.0 for a segmenter's outlines as they are (the
            colour segmenter's masks against the true ones on the validation videos: equivalent
            radius 0.2 px short on average, RMS 1.5 px; with the resplit pass, error / std RMS
            0.87 over its fruits there, 98 % within 2 std; 1.5 px: 0.64), 0 for given maps.
        mask_bleed_px: outline pixels more than this outside a fruit's fitted cone are set
            aside as a touching fruit merged into its mask (:attr:`~pomona.video.outline.
            OutlineConfig.bleed_px`; used when ``outline.bleed_px`` is None). None: 3.0 for a
            segmenter (on the validation videos 4 and 6 counted fewer fruits), off for given
            instance maps.
        mask_misfit_px: the limb misfit of a good outline fit, pixels
            (:attr:`~pomona.video.outline.OutlineConfig.misfit_ref_px`: above it the fit's stated
            uncertainty grows as the misfit squared). None: 0.7 for a segmenter (its good fits'
            median on the validation videos, fits within 3 mm of the truth: 0.67 px, against
            0.39 px with true masks), ``outline.misfit_ref_px`` for given instance maps.
        snap_edges: move each view's free outline (not along the image border, not against a
            nearer fruit) onto the keyframe's colour edge before the outline fit
            (:attr:`~pomona.video.outline.OutlineConfig.edges`: its settings; the colour kept
            only round the instances, :class:`~pomona.video.crops.ColorPatches`), in a last
            sizing of the tracks (the resplit's cuts are made on the masks' own outlines).
            None (the default): on for a segmenter, off for given instance maps. Which tracks
            are fruits is decided before it, and a fruit keeps its unsnapped size where the
            snapped fit fails or moves its size farther than the snap reaches
            (:func:`snapped_sizes`). On the validation videos (``benchmarks/DECISIONS.md``) it
            took the colour segmenter's median diameter error from 3.15 to 2.11 mm (bias -3.1
            to -1.0 mm, RMSE 7.3 to 5.8 mm) and the Mask R-CNN's from 3.61 to 1.72 mm (bias
            +1.0 to -0.2 mm, RMSE 6.9 to 6.0 mm), the same fruits counted; with the true masks,
            exact already, it made them worse (median 0.58 to 0.94 mm).
        mask_containment: the least share of an instance's pixels within a fruit's projected
            disc for it to join the fruit's track (:attr:`~pomona.video.associate.
            AssociateConfig.containment`). None: 0.8 for a segmenter (its masks of one fruit
            are cut short, bleed into a neighbour's or are cut apart unevenly across keyframes;
            on the validation videos containment 0.85 / 0.8 / 0.7 / 0.65 gave recall 0.75 /
            0.78 / 0.78 / 0.80, precision 0.96 / 0.96 / 0.90 / 0.98, sizes worse below 0.8),
            ``associate.containment`` for given instance maps.
        duplicate_frac: two sized fruits whose centres lie closer than this share of the sum
            of their radii are one fruit that came out as two tracks (no two fruits
            interpenetrate): the one seen in fewer keyframes (then the less certain) is dropped.
            On the benchmark's colour road 9 such pairs lay 0.04-0.49 apart, touching fruits
            0.77-0.88, and with true masks no pair closer than 0.9.
        drop_pieces: a counted fruit each of whose instances lies inside the projected disc of
            another counted fruit, in the association's sense (``containment`` of its pixels
            within the disc widened by ``disc_pad``), is pieces of that fruit and is dropped
            (:func:`drop_pieces`): the pixels inside a counted fruit's silhouette show that
            fruit (one behind it is hidden there; no depth is compared, so a smaller fruit in
            front of it inside its disc in every view would be dropped too, where the views'
            spread shows it outside in none), so such a track shows nothing of its own
            (a leaf cut the fruit's mask and the pieces formed a track of their own, fitted
            anywhere along the rays: 1-5 true radii from the fruit, where ``duplicate_frac``
            does not reach). The silhouette is the one the fruit's diameter less its stated
            std projects (with a segmenter's masks the std with ``outlier_spreads``' doubt):
            a fruit sized too large vouches only for what its size is sure of (on seed 7's
            1080p walk at every frame two merged fruits sized 113 +- 31 mm held a true 70 mm
            neighbour in their full disc). Judged last, on all counted fruits; it only
            removes. On the
            validation videos (seeds 1-4, ``benchmarks/DECISIONS.md``) it dropped 3 of the
            colour road's 6 false fruits, 1 of the Mask R-CNN's 9 and 1 of the true masks' 2,
            and no true fruit (a true fruit's least-inside instance had at most 0.63 of its
            pixels in another's disc, against 0.8 needed): precision 0.940 -> 0.969, 0.919 ->
            0.927, 0.983 -> 0.991, recall and sizes unchanged; on seed 7's 1080p walk 2 of
            its 4 false fruits (P 0.862 -> 0.926, R unchanged). False: off.
        circle_split: for a segmenter's masks, before association, each instance whose
            outline is one circle's rim and arcs of others beyond it cut into one instance
            per circle (:func:`pomona.video.resplit.split_by_circles`: touching fruits merged
            into one mask); None: instances as the segmenter gave them.
        resplit: for a segmenter's masks, each sized fruit's instances cut to its projected
            outline (the rest is another fruit merged into the mask) and the fruits found again
            (:func:`pomona.video.resplit.split_by_spheres`); None: one pass.
        pairs: for a segmenter's masks, with ``resplit``, each track seen in ``min_views``
            keyframes that was not sized is fitted with two spheres jointly
            (:func:`pomona.video.pairs.split_pairs`: two touching fruits merged into one mask in
            most keyframes); where the evidence takes two fruits, after the last association,
            its instances are cut between them into one track per fruit, each sized from its
            own outlines by the normal sizing. Off for given instance maps (no ``resplit``
            pass).
            On the validation videos (seeds 1-4, ``benchmarks/DECISIONS.md``) colour P / R
            0.969 / 0.803 -> 0.970 / 0.821, diameter RMSE 9.88 -> 9.42 mm; Mask R-CNN 0.927 /
            0.872 -> 0.937 / 0.889, 7.14 -> 6.90 mm (8aae3a8); the true masks' unchanged. None: off.
        max_relative_std: a fruit whose diameter's standard uncertainty exceeds this share of
            the diameter is not counted as sized (reported among the unsized).
        spheroid_doubt: a counted fruit whose spheroid came out taller than wide (aspect above 1)
            has its stated diameter std widened by the gap to the sphere model's diameter
            (outline sphere times ``outline.sphere_bias``): on the validation videos 4 of the 5
            fruits that leaves hid in every view, sized 16-26 mm short, had a tall spheroid
            (aspect 1.22-1.57) whose equator took the shortfall. Applied after the
            ``max_relative_std`` cut, so it changes no count. False: the fit's std alone.
        outlier_spreads: with a segmenter's masks (given instance maps are exact), after the
            counted fruits' last sizing (:func:`find_fruits`), a fruit whose diameter lies more
            than this many spreads from the median
            of the run's counted diameters (spread: 1.4826 x their median absolute deviation)
            has its stated diameter std widened, in quadrature, by the excess: the fruits 10-45
            mm off (leaf edges taken for limb, a neighbour's bleed, a track of few cut masks)
            land in the tails of the tree's sizes, and their outlines do not show it. After
            the counting cuts, so no count and no size moves; with fewer than
            ``outlier_min_fruits`` counted fruits it is not applied. 1.0 (validation seeds
            1-4, ``benchmarks/DECISIONS.md``): the colour road's error / std RMS 0.76 -> 0.70,
            96 -> 96 % within 2 std on seeds 1, 2; 1.21 -> 0.89, 91 -> 98 % on seeds 3, 4 (held
            out 101, 102, run once to report: 1.71 -> 1.09, 87 -> 94 %).
            None: off.
        outlier_min_fruits: fewest counted fruits for ``outlier_spreads`` to apply (>= 2).
        unsized_views: a track that fails only the ``max_relative_std`` cut is still counted
            (:func:`far_unsized`) when it is seen in this many keyframes or more (counted
            ``min_view_separation_deg`` apart) and its fit's centre lies at least
            ``unsized_sep`` times the sum of the two radii from every fruit counted: a fruit
            seen that often, where no other is, is a fruit even when its outlines do not size
            it (a segmenter's ragged, leaf-cut or merged masks); it keeps its fit's wide
            stated std. None: 4 for a segmenter's masks, off for given instance maps; 0: off.
            On the validation videos (seeds 1-4, ``benchmarks/DECISIONS.md``) the colour road
            lost 12 of its 20 missed fruits (against the true masks) to masks merged with a
            neighbour's and 3 to clean tracks whose fits the misfit inflation put over the cut;
            4 / sep 2.0: P / R 0.937 / 0.761 -> 0.940 / 0.803, diameter RMSE 8.95 -> 10.91 mm
            (the 5 added fruits sized 7-45 mm off, each within its stated std of 30-190 mm:
            error / std RMS 0.80 -> 0.81); 5 / 6 / 8 views: R 0.795 / 0.786 / 0.761; sep 1.5:
            P 0.931. With the true masks (4, 2.0) one fruit more (R 0.923 -> 0.932) but RMSE
            3.03 -> 3.67 mm: off there. Outside the regime it was chosen in it can add false
            fruits: the 2 s test clip at a 427x240 working resolution two (seed 7's 1080p walk
            at every frame one, seen over 10 degrees: ``unsized_span_deg`` stops it).
        unsized_sep: see ``unsized_views`` (a second track of a counted fruit lies within
            about one sum of radii of it; on the validation videos 1.5 let one such through).
        unsized_span_deg: such a track's keyframes must also see it from directions at least
            this far apart (degrees, from its fit's centre): seen over a narrower arc its depth
            along the rays, so its distance from the counted fruits, is not known. The true
            fruits it counted on the validation videos spanned 36-82 degrees; the false one on
            seed 7's 1080p walk at every frame 10.
        working_short_px: with a segmenter, keyframes whose shorter side is longer are segmented,
            their instances joined and their fruits sized at a working resolution of this
            shorter side (:mod:`pomona.video.working`: every pixel setting of the masks, the
            association, the cuts, the outline fit and the edge snap was chosen on 640x360
            video, and the colour segmenter's masks grow their errors with the image); the SfM,
            the markers and the ball use the full frames, and the instances come back at full
            size. None (the default): the full frames throughout (given instance maps always
            are). On a 1920x1080 validation walk (``benchmarks/DECISIONS.md``) 360 cut the
            merged pairs that full frames left whole with 18 keyframes (diameter RMSE 17.6 to
            7.2 mm), but lost the full frames' sizing of well-seen fruits and, with 120
            keyframes, counted and sized worse (precision 0.78 to 0.71, RMSE 10.4 to 14.6 mm);
            its fruit stage ran 2-3x faster.
        fit_threads: threads the fruits' outline fits run on (-1: one per CPU core this
            process may use); each fit is one fruit's alone, so the results do not depend on it.
        seed: seeds the segmenter's random parts.
    """

    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    every_nth: int | None = None
    segmenter: str = "color"
    weights: str | None = None
    segmenter_options: tuple[tuple[str, float | str | bool], ...] = (
        ("min_area_fraction", 3e-4),
        ("hysteresis", True),
        ("yellow_offset", 6.0),
        ("merge_ratio", 0.85),
    )
    masks_dir: str | None = None
    min_score: float | None = None
    sfm: SfmConfig = field(default_factory=SfmConfig)
    scale: ScaleConfig = field(default_factory=ScaleConfig)
    ball: BallConfig = field(default_factory=BallConfig)
    calibration: MarkerCalibrationConfig | None = field(default_factory=MarkerCalibrationConfig)
    associate: AssociateConfig = field(default_factory=AssociateConfig)
    outline: OutlineConfig = field(default_factory=OutlineConfig)
    dense: DenseConfig | None = None
    diameter_range_mm: tuple[float, float] = (30.0, 140.0)
    min_views: int = 3
    min_view_separation_deg: float = 2.5
    mask_edge_px: float | None = None
    mask_bleed_px: float | None = None
    mask_misfit_px: float | None = None
    snap_edges: bool | None = None
    mask_containment: float | None = None
    duplicate_frac: float = 0.6
    drop_pieces: bool = True
    circle_split: CircleSplitConfig | None = field(default_factory=CircleSplitConfig)
    resplit: ResplitConfig | None = field(default_factory=ResplitConfig)
    pairs: PairConfig | None = field(default_factory=PairConfig)
    max_relative_std: float = 0.25
    spheroid_doubt: bool = True
    outlier_spreads: float | None = 1.0
    outlier_min_fruits: int = 8
    unsized_views: int | None = None
    unsized_sep: float = 2.0
    unsized_span_deg: float = 20.0
    working_short_px: int | None = None
    fit_threads: int = -1
    seed: int = 0

    def __post_init__(self) -> None:
        lo, hi = self.diameter_range_mm
        if not 0 < lo < hi:
            raise InputError(f"diameter range must be 0 < min < max mm, got {lo}-{hi}")
        if self.min_views < 2 or not self.max_relative_std > 0:
            raise InputError("min_views must be >= 2 and max_relative_std > 0")
        if not 0 <= self.min_view_separation_deg < 90:
            raise InputError(
                f"min_view_separation_deg must be in [0, 90), got {self.min_view_separation_deg}"
            )
        if self.outlier_spreads is not None and not self.outlier_spreads >= 0:
            raise InputError(f"outlier_spreads must be >= 0 or None, got {self.outlier_spreads}")
        if self.unsized_views not in (None, 0) and self.unsized_views < self.min_views:
            raise InputError(
                f"unsized_views must be None, 0 (off) or >= min_views ({self.min_views}), "
                f"got {self.unsized_views}"
            )
        if not self.unsized_sep > 0:
            raise InputError(f"unsized_sep must be > 0, got {self.unsized_sep}")
        if not 0 <= self.unsized_span_deg < 180:
            raise InputError(f"unsized_span_deg must be in [0, 180), got {self.unsized_span_deg}")
        if self.outlier_min_fruits < 2:
            raise InputError(f"outlier_min_fruits must be >= 2, got {self.outlier_min_fruits}")
        if self.working_short_px is not None:
            working_size(16, 16, self.working_short_px)  # raises for a size under 16 px
        if not 0 <= self.duplicate_frac < 1:
            raise InputError(f"duplicate_frac must be in [0, 1), got {self.duplicate_frac}")
        if self.fit_threads == 0 or self.fit_threads < -1:
            raise InputError(f"fit_threads must be -1 (all) or positive, got {self.fit_threads}")
        if self.every_nth is not None and self.every_nth < 1:
            raise InputError(f"every_nth must be >= 1, got {self.every_nth}")
