"""The RGB-D road on a fixed synthetic set: detection, size, position, splitting, speed, memory.

The set (seeded, regenerated on every run, about a minute): apple trees (red and bicoloured
cultivars, the colours a colour segmenter is for) and a pomegranate tree, seen by the simulated
Kinect v2 (512x424 registered), Azure Kinect (1280x720) and RealSense D435 (640x360), at 1.0, 1.2
and 1.5 m, cloudy and sunny light. Every fruit counts that shows at least 10 % of its silhouette
and 20 pixels (``pomona evaluate``'s default); occlusion classes easy / common / hard.

Three 2D stages feed the same 3D stages (two more with ``--maskrcnn``, below):

* ``color``: the default colour segmenter: the whole road as a user runs it;
* ``truth``: the true instance masks: what the 3D stages (frustum, clustering, sizing) do when
  the 2D stage is perfect;
* ``paper``: the true masks sized as the pomegranate paper does (a RANSAC sphere on each fruit's
  clustered points; no outline, no population prior): the sizing stage's baseline.

Each set is a sequence (one tree from 1.0-1.5 m, up to 47 degrees apart): each segmenter's first
rows are the fruits as ``pomona rgbd`` writes a sequence (tracked over its frames, their sizes and
centres fused, missed ones found again from their tracks; :mod:`pomona.rgbd.track`), its ``/frame``
rows each frame measured alone (what a single frame gets). The paper's sizing is per frame.

Split: of the touching or overlapping truth pairs, those found as two estimates; then how many
were merged into one estimate and the separation rate, split / (split + merged) (the rest had a
fruit missed).

Speed: per-stage time per frame (median), one core (``OMP_NUM_THREADS=1`` is set below), for the
set's frames and for one Kinect v2 frame at its colour resolution, 1920x1080. Manifold OPTICS is
compared with scikit-learn's ``OPTICS(metric="precomputed")`` on the same geodesic distances over
the frustums the road clusters (see ``bench_cluster.py`` for 1,000-5,000-point frustums). Peak
memory: tracemalloc over one 1920x1080 frame. The 3D target is judged on a steadier figure: the
kinect-apple set's frames, colour masks made once, each frame's best of 3 runs, interleaved with
the paper's sizing (a RANSAC sphere, no outline) as the baseline in the same process.

Registration: every pair of frames of two different sets (trees) is registered on its fruits
as tracking does (:func:`pomona.rgbd.track.register_fruits`); none may register (a false registration
would fuse two trees' fruits), and the pairs of one set's frames should.

Run: .venv/bin/python benchmarks/bench_rgbd.py [--quick] [--seed-offset N] [--repeats 3]
     [--maskrcnn MODEL_PT] [--realism field [--ablation]]

``--realism field`` runs the sizing benchmark on field-realistic sequences instead
(:mod:`rgbd_field`: pomona and three baselines on the same frames, each frame alone and fused,
the ideal sensor's figures beside, ``--ablation`` each artefact's effect); the default, ideal,
is this benchmark as it was.

``--maskrcnn`` adds the road with a trained Mask R-CNN (``pomona train``) as its 2D stage.

``--seed-offset N`` makes other trees and views of the same kinds. RESULTS.md's sets: 0 (the
benchmark) and 500 (the validation set), on which the settings were chosen, and 7000 (the test
set), on which nothing was chosen: run only to report.
``--repeats 3`` reruns the colour road with other random streams: the radius RMSE moves by about
0.1 mm between streams, so smaller differences between two versions are chance.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

import cv2
import numpy as np

from pomona.eval.fruits import FramePredictions, evaluate_fruits
from pomona.eval.io import read_truth
from pomona.io.coco import decode_rle
from pomona.io.rgbd import read_rgbd_sequence
from pomona.pipelines import rgbd as road
from pomona.pipelines.sequence import track_records
from pomona.rgbd.track import FrameFruits, register_fruits
from pomona.segment2d import Instance
from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset
from pomona.voxels import voxel_groups

cv2.setNumThreads(1)

# name, sensor, resolution, species, cultivars, lighting, seed, frames
SETS = [
    ("kinect-apple", "kinect_v2", None, "apple", ("red", "bicolor"), "cloudy", 100, 6),
    ("kinect-apple-sun", "kinect_v2", None, "apple", ("red", "bicolor"), "sunny", 101, 3),
    ("azure-apple", "azure_kinect", (1280, 720), "apple", ("red", "bicolor"), "cloudy", 102, 3),
    ("d435-apple", "realsense_d435", (640, 360), "apple", ("red", "bicolor"), "sunny", 103, 3),
    ("kinect-pomegranate", "kinect_v2", None, "pomegranate", ("red",), "cloudy", 104, 3),
]
# Tracking time per frame (ms) of each set run: records made, frames registered, tracks fused.
TRACK_MS: list[float] = []
# Each segmenter's frames' fruits by set (own random stream only), for the registration row.
REG_FRAMES: dict[str, dict[str, list[FrameFruits]]] = {}
TARGETS = {"f1": 0.95, "radius_rmse_mm": 1.5, "center_mae_mm": 3.0, "split": 0.95, "ms3d": 50.0}


class TruthMasks:
    """A segmenter that returns the true instance masks of the frame it is given."""

    complete_masks = True

    def __init__(self) -> None:
        self.ids: np.ndarray | None = None

    def segment(self, color, depth_m=None):
        ids = self.ids
        return [Instance.from_mask(ids == k, 1.0) for k in np.unique(ids) if k > 0]


def make_sets(
    root: Path, quick: bool, seed_offset: int = 0, names: tuple[str, ...] | None = None
) -> list[tuple[str, Path]]:
    """Write the sets (those of ``names``, default all) under ``root``: (name, folder) each."""
    out = []
    for name, sensor, res, species, cultivars, light, seed, frames in SETS:
        if names is not None and name not in names:
            continue
        d = root / name
        spec = RGBDDatasetSpec(
            frames=2 if quick else frames,
            sensor=sensor,
            seed=seed + seed_offset,
            species=species,
            cultivars=cultivars,
            lighting=light,
            resolution=res,
        )
        write_rgbd_dataset(d, spec)
        out.append((name, d))
    return out


def _tracked(results: list, frames: list) -> list[list]:
    """Each frame's fruit records as ``pomona rgbd`` writes a sequence: its fruits tracked over
    the frames, their sizes and centres fused, and the tracked fruits a frame's segmenter
    missed found again in its depth (after the frame's own). ``frames``: (depth, intrinsics)
    of each frame of ``results``."""
    recs = [(f"{r.name}{k}", road.fruit_records(r)) for k, r in enumerate(results)]
    tracked = track_records(recs)
    return [
        tracked.refind(k, depth, intrinsics, results[k].depth_noise)
        for k, (depth, intrinsics) in enumerate(frames)
    ]


def run_set(
    folder: Path,
    segmenter: str,
    config: road.RGBDConfig,
    z_out: dict | None = None,
    rng_offset: int = 0,
    learned=None,
):
    """(predictions, predictions of each frame alone, truths, per-frame timings, frustums
    clustered) of one set: the predictions are the sequence's (fruits tracked over its frames,
    their sizes and centres fused, as ``pomona rgbd`` writes them). With ``z_out``, appends to
    its lists ``"frame"`` and ``"tracked"`` (diameter error) / (stated std) of each fruit whose
    mask matches a truth (IoU >= 0.5 with the truth most of its pixels show). Frame ``i`` runs
    with ``rng=i + rng_offset``. Other segmenter names use the segmenter object ``learned``."""
    names, truths, _ = read_truth(folder / "truth.json")
    preds, times, clustered, results, matched, depths = [], [], [], [], [], []
    oracle = TruthMasks()
    for i, ref in enumerate(read_rgbd_sequence(folder)):
        fr = ref.load()
        seg = learned if segmenter not in ("color", "truth") else None
        if segmenter == "truth":
            oracle.ids = cv2.imread(str(folder / "instances" / f"{ref.name}.png"), -1)
            seg = oracle
        res = road.process_frame(
            fr.color, fr.depth_m, fr.intrinsics, config=config, segmenter=seg, rng=i + rng_offset
        )
        times.append(res.timings)
        results.append(res)
        depths.append((fr.depth_m, fr.intrinsics))
        shape = fr.depth_m.shape
        preds.append(
            FramePredictions(
                scores=np.array([f.score for f in res.fruits]),
                centers=np.array([f.estimate.center for f in res.fruits]).reshape(-1, 3),
                diameters=np.array([f.estimate.diameter for f in res.fruits]),
                masks=np.array([f.mask for f in res.fruits]).reshape(-1, *shape),
            )
        )
        if z_out is not None:
            t = truths[ref.name]
            ids = (
                oracle.ids
                if segmenter == "truth"
                else cv2.imread(str(folder / "instances" / f"{ref.name}.png"), -1)
            )
            for j, f in enumerate(res.fruits):
                vals, counts = np.unique(ids[f.mask], return_counts=True)
                k = np.flatnonzero(t.ids == int(vals[np.argmax(counts)]))
                if not len(k) or t.ignore[k[0]]:
                    continue
                tm = ids == t.ids[k[0]]
                if np.count_nonzero(tm & f.mask) < 0.5 * np.count_nonzero(tm | f.mask):
                    continue
                matched.append((i, j, t.diameters[k[0]]))
        if segmenter == "truth" and len(clustered) < 12:
            clustered += _clustered_frustums(fr, oracle.segment(None), config)
    t0 = time.perf_counter()
    fused = _tracked(results, depths)
    TRACK_MS.append(1000 * (time.perf_counter() - t0) / max(len(results), 1))
    if rng_offset == 0:
        frames_of = REG_FRAMES.setdefault(segmenter, {})
        frames_of.setdefault(folder.name, [_frame_fruits(r) for r in results])
    tracked = []
    for p, recs in zip(preds, fused, strict=True):
        extra = [decode_rle(r.mask_rle) for r in recs[len(p.scores) :]]
        tracked.append(
            FramePredictions(
                scores=np.array([r.score for r in recs]),
                centers=np.array([r.center for r in recs]).reshape(-1, 3),
                diameters=np.array([r.diameter for r in recs]),
                masks=np.concatenate(
                    [p.masks, np.array(extra, dtype=bool).reshape(-1, *p.masks.shape[1:])]
                ),
            )
        )
    if z_out is not None:
        for i, j, d in matched:
            e, r = results[i].fruits[j].estimate, fused[i][j]
            z_out["frame"].append((e.diameter - d) / e.diameter_std)
            z_out["tracked"].append((r.diameter - d) / r.diameter_std)
    return tracked, preds, [truths[n] for n in names], times, clustered


def _frame_fruits(res) -> FrameFruits:
    """A frame's measured fruits as tracking registers them (uncertainties floored at 0.1 mm)."""
    rows = [
        (e.center, e.diameter, ds, np.maximum(e.center_std, 1e-4), min(e.diameter_shared_std, ds))
        for e in (f.estimate for f in res.fruits)
        if e.diameter > 0 and np.isfinite(np.r_[e.center, e.center_std, e.diameter_std]).all()
        for ds in [max(e.diameter_std, 1e-4)]
    ]
    c, d, ds, cs, sh = (np.array(v) for v in zip(*rows, strict=True)) if rows else ([],) * 5
    return FrameFruits(np.reshape(c, (-1, 3)), d, ds, np.reshape(cs, (-1, 3)), sh)


def registrations(frames_by_set: dict[str, list[FrameFruits]]) -> tuple[int, int, int, int]:
    """(registered, pairs) of frames of two different sets (trees: none may register), then
    (registered, pairs) of one set's frames; each pair once, the earlier frame first."""
    items = [(name, f) for name, frames in frames_by_set.items() for f in frames]
    cross = n_cross = same = n_same = 0
    for i, (name_a, a) in enumerate(items):
        for name_b, b in items[i + 1 :]:
            ok = int(register_fruits(a, b) is not None)
            if name_a == name_b:
                same, n_same = same + ok, n_same + 1
            else:
                cross, n_cross = cross + ok, n_cross + 1
    return cross, n_cross, same, n_same


def _clustered_frustums(fr, instances, config) -> list[np.ndarray]:
    """Voxel-thinned centre-view points of the frustums the road would cluster (or, so that the
    comparison has material, of any frustum with enough points)."""
    out = []
    for inst in instances:
        f = road.frustum_points(fr.depth_m, fr.intrinsics, inst.mask)
        if len(f.points) < 200:
            continue
        first, _inverse, _counts = voxel_groups(np.floor(f.points / config.separate.cluster_voxel))
        out.append(f.points[np.sort(first)])
    return out


def optics_vs_sklearn(frustums, config) -> tuple[float, float, float, int]:
    """(ours s, sklearn s, mean ARI, n) over the frustums, same graph and distances."""
    from scipy.sparse.csgraph import dijkstra
    from sklearn.cluster import OPTICS
    from sklearn.metrics import adjusted_rand_score

    from pomona.rgbd.cluster import manifold_optics, neighbor_graph

    t_ours = t_sk = 0.0
    aris = []
    for p in frustums:
        t = time.perf_counter()
        r = manifold_optics(
            p,
            min_samples=config.separate.optics_min_samples,
            max_eps=config.separate.optics_max_eps,
            n_neighbors=config.separate.optics_n_neighbors,
            eps=config.separate.optics_eps,
            attach_noise=False,
        )
        t_ours += time.perf_counter() - t
        t = time.perf_counter()
        g = neighbor_graph(
            p,
            n_neighbors=config.separate.optics_n_neighbors,
            max_edge=config.separate.optics_max_eps,
        )
        dense = dijkstra(g, directed=True)
        dense[~np.isfinite(dense)] = 1e3
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sk = OPTICS(
                metric="precomputed",
                min_samples=config.separate.optics_min_samples,
                max_eps=config.separate.optics_max_eps,
                cluster_method="dbscan",
                eps=config.separate.optics_eps,
            ).fit(dense)
        t_sk += time.perf_counter() - t
        aris.append(adjusted_rand_score(sk.labels_, _relabel_small(r.labels, sk.labels_)))
    return t_ours, t_sk, float(np.mean(aris)) if aris else float("nan"), len(frustums)


def _relabel_small(ours: np.ndarray, theirs: np.ndarray) -> np.ndarray:
    """Our labels with clusters below our min_cluster_size shown as noise, as sklearn's dbscan
    extraction has no size floor; the comparison is of the shared clusters."""
    out = ours.copy()
    for k in np.unique(theirs[theirs >= 0]):
        sel = theirs == k
        if (ours[sel] < 0).all():
            out[sel] = -1
    return out


def rng_spread(sets, config, repeats: int, first) -> str:
    """The colour road's ALL rows (tracked, each frame alone) again with other random streams
    (RANSAC samples, OPTICS subsets: ``rng_offset`` 1000, 2000, ...): how much of a difference
    between two runs is chance. ``first``: the two rows' metrics of the benchmark's own
    stream."""
    rows = {"": [first[0].overall], "/frame": [first[1].overall]}
    for k in range(1, repeats):
        allp, alls, allt = [], [], []
        for _name, folder in sets:
            p, single, t, _times, _cl = run_set(folder, "color", config, rng_offset=1000 * k)
            allp += p
            alls += single
            allt += t
        for mode, preds in (("", allp), ("/frame", alls)):
            m = evaluate_fruits(preds, allt)
            print(f"{'ALL, rng +' + str(1000 * k):<19} {'color' + mode:<14} {fmt(m)}")
            rows[mode].append(m.overall)
    keys = ("f1", "radius_rmse_mm", "center_mae_mm")
    out = []
    for mode, label in (("", "tracked"), ("/frame", "each frame alone")):
        arr = np.array([[getattr(g, k) for k in keys] for g in rows[mode]])
        mean, sd = arr.mean(axis=0), arr.std(axis=0, ddof=1)
        out.append(
            f"colour road ({label}) over {repeats} random streams: F1 {mean[0]:.3f} (sd "
            f"{sd[0]:.3f}), radius RMSE {mean[1]:.2f} mm (sd {sd[1]:.2f}), centre MAE "
            f"{mean[2]:.2f} mm (sd {sd[2]:.2f})"
        )
    return "\n".join(out)


class _Cached:
    """A segmenter that gives one frame's instances again (the colour segmenter's, made once)."""

    complete_masks = False

    def __init__(self, instances):
        self.instances = instances

    def segment(self, color, depth_m=None):
        return self.instances


def steady_3d_ms(folder: Path, configs: dict, repeats: int = 3) -> dict:
    """Per config, the 3D stages' time per frame (ms; median over the set's frames of each
    frame's best of ``repeats`` runs), on the colour segmenter's masks made once: the
    machine's noise (tens of per cent between single runs here) otherwise swamps the stages'.
    The configs run interleaved, frame by frame, so that they see the same machine."""
    from pomona.segment2d import make_segmenter

    frames = [ref.load() for ref in read_rgbd_sequence(folder)]
    cached = [_Cached(make_segmenter("color").segment(fr.color, fr.depth_m)) for fr in frames]
    best = {k: np.full(len(frames), np.inf) for k in configs}
    for i, fr in enumerate(frames):
        for _ in range(repeats):
            for k, cfg in configs.items():
                res = road.process_frame(
                    fr.color, fr.depth_m, fr.intrinsics, config=cfg, segmenter=cached[i], rng=i
                )
                t = res.timings
                best[k][i] = min(best[k][i], t["frustum"] + t["cluster"] + t["fit"])
    return {k: float(np.median(v)) * 1000 for k, v in best.items()}


def timing_row(times: list[dict]) -> dict:
    keys = ("segment", "frustum", "cluster", "fit")
    arr = {k: np.array([t[k] for t in times]) * 1000 for k in keys}
    row = {k: float(np.median(v)) for k, v in arr.items()}
    row["3d"] = float(np.median(arr["frustum"] + arr["cluster"] + arr["fit"]))
    return row


def fmt(m) -> str:
    g = m.overall
    split = (
        f"{m.split_correct}/{m.split_pairs} ({m.split_rate:.1%}) {m.split_merged:3d} "
        f"{m.separation_rate:6.1%}"
        if m.split_pairs
        else "-"
    )
    return (
        f"{g.n_true:5d} {g.precision:6.3f} {g.recall:6.3f} {g.f1:6.3f} {g.ap:6.3f} "
        f"{g.radius_rmse_mm:8.2f} {g.radius_bias_mm:+7.2f} {g.diameter_r2:6.3f} "
        f"{g.center_mae_mm:8.2f}  {split}"
    )


def hd_frame(root: Path) -> Path:
    d = root / "kinect-hd"
    write_rgbd_dataset(
        d,
        RGBDDatasetSpec(
            frames=1, sensor="kinect_v2", seed=7, resolution=(1920, 1080), cultivars=("red",)
        ),
    )
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2 frames per set (a smoke run)")
    ap.add_argument(
        "--maskrcnn",
        metavar="MODEL_PT",
        default=None,
        help="also run the road with this trained Mask R-CNN (`pomona train`) as its segmenter, "
        "alone and combined with the colour segmenter",
    )
    ap.add_argument(
        "--seed-offset",
        type=int,
        default=0,
        help="add this to every set's seed: other trees and views of the same kind (RESULTS.md: "
        "500, the validation set settings were chosen on; 7000, the test set, only to report)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="run the colour road this many times with other random streams and print the "
        "spread of its ALL row (RESULTS.md: 3)",
    )
    ap.add_argument(
        "--realism",
        choices=["ideal", "field"],
        default="ideal",
        help="ideal (default): this benchmark on the ideal sensor; field: the sizing benchmark on "
        "field-realistic sequences, pomona and three baselines, the ideal sensor's figures "
        "beside (rgbd_field.py)",
    )
    ap.add_argument(
        "--ablation", action="store_true", help="with --realism field: each artefact's effect"
    )
    ap.add_argument(
        "--sizing",
        choices=["field", "default"],
        default="field",
        help="with --realism field: the road's sizing options for field masks "
        "(pomona.rgbd.sizing_config.field_sizing, the default here) or the ideal profile's "
        "(SizingConfig's defaults)",
    )
    args = ap.parse_args()
    if args.realism == "field":
        from rgbd_field import main_field

        main_field(args.seed_offset, args.ablation, args.quick, args.sizing)
        return
    t_start = time.perf_counter()
    config = road.RGBDConfig()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        sets = make_sets(root, args.quick, args.seed_offset)
        print(f"generated {len(sets)} sets in {time.perf_counter() - t0:.0f} s")
        # Warm up imports and the compiled code (numba loads each function from its disk cache
        # on its first call, tens of ms in all) over a whole set, so that the first set's times
        # are not those of the loading.
        for i, ref in enumerate(read_rgbd_sequence(sets[0][1])):
            fr = ref.load()
            road.process_frame(fr.color, fr.depth_m, fr.intrinsics, config=config, rng=i)

        head = (
            f"{'set':<19} {'segmenter':<14} {'truths':>5} {'P':>6} {'R':>6} {'F1':>6} {'AP':>6} "
            f"{'rRMSE mm':>8} {'r bias':>7} {'R2':>6} {'cMAE mm':>8}  split (merged, separation)"
        )
        results = {}
        set_times: dict[tuple[str, str], list[dict]] = {}
        frustums = []
        print()
        print(head)
        print("-" * len(head))
        # "paper": the truth masks sized as the pomegranate paper does (OPTICS, then a RANSAC
        # sphere on the fruit's points at a fixed inlier distance; no outline, no population
        # prior): the baseline of the sizing stage, run here in the same process.
        paper = dataclasses.replace(
            config,
            sizing=dataclasses.replace(config.sizing, use_silhouette=False, population_prior=False),
            inlier_noise_sigmas=0.0,
        )
        # (diameter error) / (stated std) of matched fruits, our sizing, per segmenter, of each
        # frame alone and fused over the tracks.
        z = {
            k: {"frame": [], "tracked": []}
            for k in ("color", "truth", "maskrcnn", "color+maskrcnn")
        }
        runs = [("color", config), ("truth", config), ("paper", paper)]
        learned = {}
        if args.maskrcnn:
            from pomona.segment2d.maskrcnn import CombinedSegmenter, MaskRCNNSegmenter

            learned["maskrcnn"] = MaskRCNNSegmenter(args.maskrcnn, threads=1)
            learned["color+maskrcnn"] = CombinedSegmenter(args.maskrcnn, threads=1)
            runs[1:1] = [("maskrcnn", config), ("color+maskrcnn", config)]
        # Each segmenter's rows: the sequence's fruits (tracked over its frames, as `pomona
        # rgbd` gives them), then "/frame": each frame's fruits measured in that frame alone.
        # The paper's sizing is per frame only.
        for seg, cfg in runs:
            allp, alls, allt = [], [], []
            for name, folder in sets:
                p, single, t, times, cl = run_set(
                    folder,
                    "truth" if seg == "paper" else seg,
                    cfg,
                    z.get(seg),
                    learned=learned.get(seg),
                )
                allp += p
                alls += single
                allt += t
                if seg == "paper":
                    print(f"{name:<19} {seg:<14} {fmt(evaluate_fruits(single, t))}")
                    continue
                set_times[(name, seg)] = times
                frustums += cl
                print(f"{name:<19} {seg:<14} {fmt(evaluate_fruits(p, t))}")
                print(f"{name:<19} {seg + '/frame':<14} {fmt(evaluate_fruits(single, t))}")
            if seg != "paper":
                results[seg] = m = evaluate_fruits(allp, allt)
                print(f"{'ALL':<19} {seg:<14} {fmt(m)}")
                seg = seg + "/frame"
            results[seg] = m = evaluate_fruits(alls, allt)
            print(f"{'ALL':<19} {seg:<14} {fmt(m)}")
        if args.repeats > 1:
            print()
            first = (results["color"], results["color/frame"])
            print(rng_spread(sets, config, args.repeats, first))
        print()
        print("By occlusion class (all sets):")
        print(
            f"{'class':<8} {'segmenter':<14} {'truths':>6} {'F1':>6} {'rRMSE mm':>8} {'cMAE mm':>8}"
        )
        for seg, m in results.items():
            for cls, g in m.by_class.items():
                print(
                    f"{cls:<8} {seg:<14} {g.n_true:6d} {g.f1:6.3f} {g.radius_rmse_mm:8.2f} "
                    f"{g.center_mae_mm:8.2f}"
                )

        print()
        print("Time per frame, ms (median over the set's frames, one core):")
        print(f"{'frames':<28} {'segment':>8} {'frustum':>8} {'cluster':>8} {'fit':>8} {'3D':>8}")
        rows = {}
        for (name, seg), times in set_times.items():
            r = timing_row(times)
            rows[(name, seg)] = r
            print(
                f"{name + ', ' + seg:<28} {r['segment']:8.1f} {r['frustum']:8.1f} "
                f"{r['cluster']:8.1f} {r['fit']:8.1f} {r['3d']:8.1f}"
            )
        steady = steady_3d_ms(dict(sets)["kinect-apple"], {"road": config, "paper": paper})
        print(
            f"{'kinect-apple, color, steady':<28} 3D {steady['road']:.1f} ms (each frame's best of"
            f" 3 runs, masks made once); the paper's sizing (sphere only) {steady['paper']:.1f} "
            f"ms, ratio {steady['road'] / steady['paper']:.2f}"
        )
        hd = hd_frame(root)
        fr = next(iter(read_rgbd_sequence(hd))).load()
        tracemalloc.start()
        res = road.process_frame(fr.color, fr.depth_m, fr.intrinsics, config=config, rng=0)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        # Its best of 3 runs (by the 3D stages' total), as for the steady figure above.
        runs = [
            road.process_frame(fr.color, fr.depth_m, fr.intrinsics, config=config, rng=0)
            for _ in range(3)
        ]
        res = min(runs, key=lambda x: timing_row([x.timings])["3d"])
        r = timing_row([res.timings])
        print(
            f"{'Kinect v2 1920x1080, colour':<28} {r['segment']:8.1f} {r['frustum']:8.1f} "
            f"{r['cluster']:8.1f} {r['fit']:8.1f} {r['3d']:8.1f}   ({len(res.fruits)} fruits,"
            " best of 3)"
        )
        print(f"peak traced memory, one 1920x1080 frame: {peak:.0f} MiB")
        print(
            "tracking over a sequence (records, registration, fusion, fruits found again): "
            f"{np.median(TRACK_MS):.1f} ms per frame (median over the {len(TRACK_MS)} set runs)"
        )
        for seg, frames_by_set in REG_FRAMES.items():
            cross, n_cross, same, n_same = registrations(frames_by_set)
            print(
                f"registration, {seg}: frames of different trees {cross} of {n_cross} pairs "
                f"registered (must be 0); frames of the same tree {same} of {n_same}"
            )

        t_ours, t_sk, ari, n = optics_vs_sklearn(frustums, config)
        print()
        print(
            f"manifold OPTICS vs sklearn OPTICS(precomputed) on {n} road frustums "
            f"({np.mean([len(f) for f in frustums]):.0f} points each, voxel-thinned): "
            f"ours {t_ours * 1000 / max(n, 1):.1f} ms, sklearn {t_sk * 1000 / max(n, 1):.1f} ms "
            f"per frustum, {t_sk / max(t_ours, 1e-9):.1f}x; same clusters ARI {ari:.3f}"
        )

        c, c1 = results["color"].overall, results["color/frame"].overall
        t, t1 = results["truth"].overall, results["truth/frame"].overall
        b = results["paper"].overall
        print(
            f"sizing vs the paper's sphere on the same true masks, each frame alone: radius RMSE "
            f"{t1.radius_rmse_mm:.2f} vs {b.radius_rmse_mm:.2f} mm "
            f"({b.radius_rmse_mm / t1.radius_rmse_mm:.1f}x smaller), centre MAE "
            f"{t1.center_mae_mm:.2f} vs {b.center_mae_mm:.2f} mm"
        )
        print()
        print(
            "Targets (colour segmenter = the road, its fruits tracked over the sequence; each "
            "frame alone in brackets; truth masks = the 3D stages alone):"
        )

        def verdict(ok: bool) -> str:
            return "MET" if ok else "NOT MET"

        print(
            f"  detection F1 >= 0.95: {verdict(c.f1 >= 0.95)} ({c.f1:.3f}; truth masks {t.f1:.3f})"
        )
        print(
            f"  radius RMSE <= 1.5 mm: {verdict(c.radius_rmse_mm <= 1.5)} "
            f"({c.radius_rmse_mm:.2f} mm [{c1.radius_rmse_mm:.2f}]; truth masks "
            f"{t.radius_rmse_mm:.2f} mm [{t1.radius_rmse_mm:.2f}])"
        )
        print(
            f"  centre MAE <= 3 mm: {verdict(c.center_mae_mm <= 3.0)} "
            f"({c.center_mae_mm:.2f} mm [{c1.center_mae_mm:.2f}]; truth masks "
            f"{t.center_mae_mm:.2f} mm [{t1.center_mae_mm:.2f}])"
        )
        for seg in learned:
            k = results[seg]
            g, g1 = k.overall, results[seg + "/frame"].overall
            print(
                f"  the road with {seg}: F1 {g.f1:.3f}, radius RMSE {g.radius_rmse_mm:.2f}"
                f" mm [{g1.radius_rmse_mm:.2f}], centre MAE {g.center_mae_mm:.2f} mm "
                f"[{g1.center_mae_mm:.2f}], split {k.split_rate:.3f} (separation "
                f"{k.separation_rate:.3f})"
            )
        for seg, label in (
            ("truth", "true masks"),
            ("color", "the colour road"),
            ("maskrcnn", "the Mask R-CNN road"),
            ("color+maskrcnn", "the colour + Mask R-CNN road"),
        ):
            for mode, what in (("tracked", "tracked"), ("frame", "each frame alone")):
                zs = np.asarray(z[seg][mode])
                if not len(zs):
                    continue
                print(
                    f"  (uncertainty) diameter error / stated std on {label}, {what}: RMS "
                    f"{np.sqrt(np.mean(zs**2)):.2f}, {np.mean(np.abs(zs) < 2):.0%} within 2 std "
                    f"(n={len(zs)}; honest: RMS 1, 95 %)"
                )
        sc, st = results["color"], results["truth"]
        print(
            f"  split >= 0.95: {verdict(sc.split_rate >= 0.95)} ({sc.split_rate:.3f}; "
            f"truth masks {st.split_rate:.3f}); separation of the pairs found (split / split +"
            f" merged, the clustering's share): {sc.separation_rate:.3f}"
        )
        print(
            f"  3D stages <= 50 ms per Kinect v2 frame: {verdict(steady['road'] <= 50)} "
            f"({steady['road']:.1f} ms steady, {rows[('kinect-apple', 'color')]['3d']:.0f} ms in "
            "the single run above; kinect-apple set)"
        )
    print(f"(total {time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
