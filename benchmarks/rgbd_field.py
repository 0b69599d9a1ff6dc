"""Sizing on field-realistic RGB-D sequences: pomona and three baselines on the same frames,
beside the ideal sensor, and an ablation of the field artefacts (``bench_rgbd.py --realism
field``).

Sequences (:data:`SEQS`): apple trees (red and bicoloured) seen at 1.2-1.5 m by the Azure Kinect
(1920x1080 colour, NFOV unbinned depth) in cloudy and sunny light and by the Kinect v2 (1920x1080
colour, 512x424 depth), three frames each. Seeds: ``seed + seed_offset``; RESULTS.md's held-out
set is ``--seed-offset 7000`` (nothing was chosen on it); settings may be chosen on
``--seed-offset 500`` (the validation set).

Each fruit that shows at least 10 % of its silhouette and 100 pixels is given its visible mask
(the true one for the ideal sensor; :func:`pomona.synth.realism.degrade_mask` of it in the
field: edges off 1-3 px, leaf bits, a shaded side missed), and sized by:

- ``pomona``: the road's 3D stages on that mask (:func:`pomona.pipelines.rgbd.process_frame`),
  each frame alone (the frame's own measurement) and fused over the sequence (its track's
  diameter, as ``pomona rgbd`` writes a sequence);
- ``constant``: the set's mean true diameter (an oracle constant);
- ``box x depth``: the mask's box's longest side times its modal depth;
- ``RANSAC sphere``: the pomegranate paper's sizing, a RANSAC sphere on the mask's points.

The baselines' "fused" figure is the mean of a fruit's per-frame estimates. Metrics
(:func:`pomona.eval.baselines.size_metrics`) over the fruits every method sized.
The segmenter row (:mod:`rgbd_field_detect`): the road with its own colour segmenter on the field
level's frames, detections matched to the true fruits.
Ablation (``--ablation``): each artefact alone on top of the ideal sensor, and the field less
each, and the skin offset at 6 and 10 mm, on the first two frames of the two Azure sequences
(pomona only).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from pomona.errors import PomonaError
from pomona.eval.baselines import (
    box_depth_diameter,
    constant_diameter,
    ransac_sphere_diameter,
    size_metrics,
)
from pomona.pipelines import rgbd as road
from pomona.pipelines.tracking import track_records
from pomona.rgbd.sizing_config import field_sizing
from pomona.rgbd.track import TrackOptions, track_profile
from pomona.segment2d import Instance
from pomona.synth.realism import (
    ARTEFACTS,
    FIELD,
    IDEAL_FIELD,
    FieldRealism,
    MaskDegradation,
    degrade_mask,
    depth_camera,
    draw_sequence_errors,
    simulate_field,
)
from pomona.synth.render import get_lighting, render
from pomona.synth.scene import SceneConfig, make_scene, rgbd_camera_poses
from pomona.synth.sensors import get_sensor, simulate
from pomona.synth.truth import frame_truth
from rgbd_field_detect import SEG_HEAD, SegFrame, fmt_segmenter, score_segmenter

# name, sensor, colour resolution, lighting, seed, frames
SEQS = [
    ("azure-cloudy", "azure_kinect", (1920, 1080), "cloudy", 200, 3),
    ("azure-sunny", "azure_kinect", (1920, 1080), "sunny", 201, 3),
    ("kinect-hd", "kinect_v2", (1920, 1080), "cloudy", 202, 3),
]
DISTANCES = (1.2, 1.35, 1.5)
MIN_VISIBLE, MIN_PIXELS = 0.10, 100
VF_BINS = ((0.0, 0.5, "< 50 %"), (0.5, 0.85, "50-85 %"), (0.85, 1.01, ">= 85 %"))


@dataclass(frozen=True)
class Variant:
    """A sensor level: ``realism`` None for the ideal sensor; ``masks`` degraded or true."""

    name: str
    realism: FieldRealism | None
    degrade: bool


IDEAL = Variant("ideal", None, False)
FIELD_V = Variant("field", FIELD, True)


def ablation_variants() -> list[Variant]:
    out = [Variant(f"ideal + {a}", FIELD.only(a), False) for a in ARTEFACTS]
    out.append(Variant("ideal + masks", IDEAL_FIELD, True))
    out += [Variant(f"field - {a}", FIELD.without(a), True) for a in ARTEFACTS]
    out.append(Variant("field - masks", FIELD, False))
    for skin in (0.006, 0.010):
        out.append(
            Variant(f"field, skin {skin * 1000:.0f} mm", replace(FIELD, skin_offset_m=skin), True)
        )
    return out


class GivenMasks:
    """A segmenter that returns the masks it is given."""

    complete_masks = False

    def __init__(self, masks: list[np.ndarray]):
        self.masks = masks

    def segment(self, color, depth_m=None):
        return [Instance.from_mask(m, 1.0) for m in self.masks]


class Cache:
    """Scenes, colour renders and depth-camera renders shared by every variant."""

    def __init__(self, seed_offset: int):
        self.seed_offset = seed_offset
        self.scenes: dict = {}
        self.renders: dict = {}

    def scene(self, seq, realism: FieldRealism | None):
        shapes = (0.0, 0.5) if realism is None else (realism.shape_jitter, realism.max_tilt_rad)
        key = (seq[0], shapes)
        if key not in self.scenes:
            cfg = SceneConfig(
                n_fruits=30, cultivars=("red", "bicolor"), shape_jitter=shapes[0],
                max_tilt_rad=shapes[1],
            )  # fmt: skip
            scene = make_scene(cfg, seed=seq[4] + self.seed_offset)
            poses = rgbd_camera_poses(scene, seq[5], DISTANCES, rng=seq[4] + self.seed_offset + 1)
            self.scenes[key] = (scene, poses)
        return key, *self.scenes[key]

    def render(self, key, scene, intr, pose, light):
        k = (key, intr, tuple(np.round(pose, 9).ravel()))
        if k not in self.renders:
            self.renders[k] = render(scene, intr, pose, light)
        return self.renders[k]


def _frame(cache: Cache, seq, variant: Variant, i: int, rng: np.random.Generator):
    """(sensor frame, colour render, truth) of frame ``i`` of ``seq`` at ``variant``."""
    _name, sensor_name, res, light_name, seed, _n = seq
    sensor, light = get_sensor(sensor_name), get_lighting(light_name)
    key, scene, poses = cache.scene(seq, variant.realism)
    color = sensor.output_intrinsics(res)
    r = cache.render(key, scene, color, poses[i], light)
    if variant.realism is None:
        sf = simulate(r, sensor, rng, exposure=light.exposure)
    else:
        seq_err = draw_sequence_errors(variant.realism, seed + cache.seed_offset + 2)
        d_intr, cfd = depth_camera(sensor, color, variant.realism)
        d_out = None
        if d_intr != color or np.any(cfd[:3, 3]):
            d_out = cache.render(key, scene, d_intr, poses[i] @ cfd, light)
        sf, _ = simulate_field(
            scene, r, sensor, variant.realism, seq_err, rng, lighting=light,
            exposure=light.exposure, depth_render=d_out,
        )  # fmt: skip
    return sf, r, frame_truth(scene, r)


def _safe(fn, *args, **kw) -> float:
    try:
        return fn(*args, **kw)
    except PomonaError:
        return np.nan


def run_sequence(
    cache: Cache,
    seq,
    variant: Variant,
    frames: int,
    config,
    baselines: bool = True,
    seg_out: list | None = None,
    track_options: TrackOptions | None = None,
) -> list[dict]:
    """One row per (frame, fruit) sized: truth, pomona (frame and fused with
    ``track_options``), the baselines (NaN without ``baselines``). With ``seg_out``, the road
    also runs each frame with its own segmenter (``config.segmenter``) and appends a
    :class:`rgbd_field_detect.SegFrame`."""
    rows, results, depths = [], [], []
    rng = np.random.default_rng(seq[4] + cache.seed_offset + 3)
    for i in range(frames):
        sf, r, truth = _frame(cache, seq, variant, i, rng)
        fruits = [
            t for t in truth.fruits
            if t.visible_fraction >= MIN_VISIBLE and t.visible_pixels >= MIN_PIXELS
        ]  # fmt: skip
        masks = [r.instance_ids == t.id for t in fruits]
        if variant.degrade:
            masks = [degrade_mask(m, rng, MaskDegradation(), sf.color) for m in masks]
        res = road.process_frame(
            sf.color, sf.depth_m, sf.intrinsics, config=config, segmenter=GivenMasks(masks), rng=i
        )
        results.append(res)
        depths.append((sf.depth_m, sf.intrinsics))
        if seg_out is not None:
            seg = road.process_frame(sf.color, sf.depth_m, sf.intrinsics, config=config, rng=i)
            seg_out.append(
                SegFrame(seq[0], i, seg, r.instance_ids, truth.fruits, sf.depth_m, sf.intrinsics)
            )
        owner = _owners(res, masks)
        for k, (t, m) in enumerate(zip(fruits, masks, strict=True)):
            j = owner.get(k)
            est = res.fruits[j].estimate if j is not None else None
            rows.append({
                "seq": seq[0], "frame": i, "id": t.id, "vf": t.visible_fraction,
                "true": t.diameter_m, "j": j,
                "pomona": est.diameter if est else np.nan,
                "pomona_std": est.diameter_std if est else np.nan,
                "box": _safe(box_depth_diameter, m, sf.depth_m, sf.intrinsics) if baselines else 0.0,
                "ransac": _safe(ransac_sphere_diameter, m, sf.depth_m, sf.intrinsics, rng=i)
                if baselines else 0.0,
            })  # fmt: skip
    _fuse(rows, results, depths, track_options)
    return rows


def _owners(res, masks: list[np.ndarray]) -> dict[int, int]:
    """Given mask index -> index of the road's fruit made from it (most shared pixels)."""
    out = {}
    for j, f in enumerate(res.fruits):
        overlap = [np.count_nonzero(f.mask & m) for m in masks]
        if overlap and max(overlap) > 0:
            out.setdefault(int(np.argmax(overlap)), j)
    return out


def _fuse(rows: list[dict], results: list, depths: list, options: TrackOptions | None) -> None:
    """Each row's fused diameter and std: its record's track's, as ``pomona rgbd`` gives it."""
    recs = [(f"f{k}", road.fruit_records(r)) for k, r in enumerate(results)]
    tracked = track_records(recs, options)
    per_frame = [
        tracked.refind(k, d, intr, results[k].depth_noise) for k, (d, intr) in enumerate(depths)
    ]
    for row in rows:
        j = row["j"]
        rec = per_frame[row["frame"]][j] if j is not None else None
        row["fused"] = rec.diameter if rec is not None else np.nan
        row["fused_std"] = rec.diameter_std if rec is not None else np.nan


def _finite_mean(values: list[float]) -> float:
    """The mean of the finite ``values``; NaN when none is."""
    return np.nanmean(values) if any(np.isfinite(v) for v in values) else np.nan


def _fruit_level(rows: list[dict]) -> list[dict]:
    """One row per (sequence, fruit): pomona's fused value from its most visible frame, the
    baselines' mean over its frames."""
    by: dict = {}
    for r in rows:
        by.setdefault((r["seq"], r["id"]), []).append(r)
    out = []
    for group in by.values():
        best = max(group, key=lambda r: r["vf"])
        out.append({
            "vf": best["vf"], "true": best["true"],
            "pomona": best["fused"], "pomona_std": best["fused_std"],
            "box": _finite_mean([r["box"] for r in group]),
            "ransac": _finite_mean([r["ransac"] for r in group]),
        })  # fmt: skip
    return out


METHODS = ("pomona", "constant", "box", "ransac")
LABELS = {"pomona": "pomona", "constant": "constant (set mean)", "box": "box x modal depth",
          "ransac": "RANSAC sphere (paper)"}  # fmt: skip


def _sized_by_all(rows: list[dict]) -> list[dict]:
    """The rows that pomona, box x depth and the RANSAC sphere each sized."""
    return [r for r in rows if all(np.isfinite(r[m]) for m in ("pomona", "box", "ransac"))]


def table(rows: list[dict]) -> dict[str, object]:
    """Metrics per method over the rows every method sized (constant: the rows' mean truth)."""
    ok = _sized_by_all(rows)
    if not ok:
        return {}
    true = np.array([r["true"] for r in ok])
    const = constant_diameter(true)
    out = {}
    for m in METHODS:
        est = np.full(len(ok), const) if m == "constant" else np.array([r[m] for r in ok])
        std = np.array([r["pomona_std"] for r in ok]) if m == "pomona" else None
        out[m] = size_metrics(est, true, std)
    out["missing"] = {m: sum(1 for r in rows if not np.isfinite(r.get(m, 0.0))) for m in METHODS}
    out["n_rows"] = len(rows)
    return out


def fmt_row(label: str, m) -> str:
    z = f"{m.z_rms:5.2f} {m.within_2std:6.0%}" if np.isfinite(m.z_rms) else f"{'':5} {'':6}"
    return (
        f"| {label:<34} | {m.n:4d} | {m.mae_mm:5.2f} | {m.rmse_mm:5.2f} | {m.bias_mm:+6.2f} | "
        f"{m.r2:6.2f} | {z} |"
    )


HEAD = (
    f"| {'level, method, frames':<34} | {'n':>4} | {'MAE':>5} | {'RMSE':>5} | {'bias':>6} | "
    f"{'R2':>6} | {'z RMS':>5} {'<=2sd':>6} |"
)


def run_level(
    cache,
    variant: Variant,
    config,
    frames: int | None = None,
    n_seqs=None,
    baselines=True,
    seg_out: list | None = None,
    track_options: TrackOptions | None = None,
):
    """(per-frame rows, fruit-level rows) of the first ``n_seqs`` sequences (all) at
    ``variant``, ``frames`` frames each (all); ``seg_out``, ``track_options``: see
    :func:`run_sequence`."""
    rows = []
    for seq in SEQS[:n_seqs]:
        rows += run_sequence(
            cache, seq, variant, frames or seq[5], config, baselines, seg_out, track_options
        )
    return rows, _fruit_level(rows)


def print_level(name: str, rows, fruits) -> None:
    for mode, rr in (("each frame", rows), ("fused", fruits)):
        t = table(rr)
        if not t:
            continue
        for m in METHODS:
            print(fmt_row(f"{name}, {LABELS[m]}, {mode}", t[m]))
        miss = t["missing"]
        print(f"|   ({mode}: {t['n_rows']} fruit{' views' if mode == 'each frame' else 's'}; "
              f"not sized: pomona {miss['pomona']}, box {miss['box']}, RANSAC {miss['ransac']}) |")  # fmt: skip


def print_by_visible(name: str, rows) -> None:
    """Each visible-fraction bin's MAE (bias) per method; the constant is the whole level's
    mean true diameter (the table's constant), not the bin's."""
    ok = _sized_by_all(rows)
    set_mean = constant_diameter(np.array([r["true"] for r in ok])) if ok else np.nan
    for lo, hi, label in VF_BINS:
        t = table([r for r in rows if lo <= r["vf"] < hi])
        if not t:
            continue
        cells = " | ".join(
            f"{t[m].mae_mm:5.2f} ({t[m].bias_mm:+5.2f})" for m in ("pomona", "box", "ransac")
        )
        err = [set_mean - r["true"] for r in ok if lo <= r["vf"] < hi]
        const = f"{1000 * np.mean(np.abs(err)):5.2f} ({1000 * np.mean(err):+5.2f})"
        zr = t["pomona"].z_rms
        print(f"| {name:<6} | {label:<8} | {t['pomona'].n:4d} | {cells} | {const} | {zr:5.2f} |")


def print_segmenter(frames: list, sizing: str, track_options: TrackOptions | None = None) -> None:
    """The road with its own colour segmenter on the field frames (:mod:`rgbd_field_detect`)."""
    print()
    print(
        "The road with its colour segmenter (as `pomona rgbd --sizing field` runs on a sensor), "
        "detections matched to the true fruits (IoU >= 0.5): diameter error of the matched, mm"
    )
    print(SEG_HEAD)
    out = score_segmenter(frames, track_options)
    for mode, label in (("frame", "each frame"), ("fused", "fused (tracked)")):
        print(
            fmt_segmenter(f"field, pomona, colour segmenter, --sizing {sizing}, {label}", out[mode])
        )


def main_field(
    seed_offset: int, ablation: bool, quick: bool = False, sizing: str = "field"
) -> None:
    """Print the field benchmark's tables (``quick``: one frame of the first sequence; ``sizing``:
    "field", the road's sizing options for field masks (:func:`field_sizing`) and its tracking
    (:func:`pomona.rgbd.track.field_tracking`), or "default")."""
    global SEQS
    if quick:
        SEQS = [(*SEQS[0][:5], 1)]
    t0 = time.perf_counter()
    config = road.RGBDConfig()
    if sizing == "field":
        config = replace(config, sizing=field_sizing(config.sizing))
    track = track_profile("field" if sizing == "field" else "ideal")
    cache = Cache(seed_offset)
    print(f"field sizing benchmark, seeds {[s[4] + seed_offset for s in SEQS]} "
          f"(offset {seed_offset}), {sum(s[5] for s in SEQS)} frames per level, "
          f"sizing options: {sizing}")  # fmt: skip
    levels, seg_frames = {}, []
    for v in (IDEAL, FIELD_V):
        seg_out = seg_frames if v is FIELD_V else None
        levels[v.name] = run_level(cache, v, config, seg_out=seg_out, track_options=track)
        print(f"  {v.name}: {time.perf_counter() - t0:.0f} s")
    print()
    print("Diameter error, mm (n: fruits every method sized; z: error / pomona's stated std):")
    print(HEAD)
    print("|" + "---|" * 8)
    for name, (rows, fruits) in levels.items():
        print_level(name, rows, fruits)
    print()
    print("By visible fraction, each frame alone: MAE (bias), mm")
    print(
        "| level | visible | n | pomona | box x depth | RANSAC sphere | constant | pomona z RMS |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, (rows, _f) in levels.items():
        print_by_visible(name, rows)
    print_segmenter(seg_frames, sizing, track)
    if ablation:
        print()
        print(
            "Ablation (the first 2 frames of the two Azure sequences): pomona, each frame alone | fused"
        )
        print(
            "| variant | n | MAE | bias | z RMS | <=2sd | fused MAE | fused bias | fused z RMS | <=2sd |"
        )
        print("|" + "---|" * 10)
        for v in [IDEAL, FIELD_V, *ablation_variants()]:
            nf = min(2, SEQS[0][5])
            rows, fruits = run_level(
                cache, v, config, frames=nf, n_seqs=2, baselines=False, track_options=track
            )
            pa, pb = table(rows)["pomona"], table(fruits)["pomona"]
            print(
                f"| {v.name} | {pa.n} | {pa.mae_mm:.2f} | {pa.bias_mm:+.2f} | {pa.z_rms:.2f} | "
                f"{pa.within_2std:.0%} | {pb.mae_mm:.2f} | {pb.bias_mm:+.2f} | {pb.z_rms:.2f} | "
                f"{pb.within_2std:.0%} |",
                flush=True,
            )
    print(f"(field benchmark: {time.perf_counter() - t0:.0f} s)")
