"""Train the colour-only Mask R-CNN the video road's ``bench_video.py --rows maskrcnn`` uses.

The training set: 12 ``pomona synth video`` walks (seeds 3000-3011, none of the benchmark's 1, 2,
101, 102), each 6 s at 5 fps (30 frames, as every 6th frame of a 30 fps walk), of
trees of red and bicoloured apples (the benchmark's) and of all apple colours, cloudy and sunny,
at 640x360 (the benchmark's) and 960x540, walked at 1.2-1.8 m. Each frame is learnt twice: the
lossless PNG and the same frame decoded from the walk's ``video.mp4`` (the codec's artefacts the
road's keyframes carry). The model: a colour-only Mask R-CNN (no depth trunk), ResNet-18 from
scratch (no download), the small heads (a 128-channel pyramid); 700 steps of 2 random 256-pixel
crops on one torch thread: 2.5-7 s a step on the shared 2-core machine (51 min there, the 12 walks
rendered in 13 more, 2026-12-21); the model is 129 MB, not in the repository.

Run: .venv/bin/python benchmarks/train_video.py --out video_model [--iterations 700] [--resume]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2

from pomona.segment2d.maskrcnn import SMALL_HEADS, MaskRCNNConfig
from pomona.segment2d.train import TrainConfig, TrainingSample, video_samples
from pomona.synth.video import VideoSpec, write_video_dataset
from train_progress import train_printing

RB = ("red", "bicolor")
ALL = ("red", "green", "yellow", "bicolor")
# (seed, cultivars, lighting, resolution, radius_m)
WALKS = [
    (3000, RB, "cloudy", (640, 360), 1.5),
    (3001, RB, "cloudy", (640, 360), 1.2),
    (3002, RB, "cloudy", (640, 360), 1.8),
    (3003, RB, "sunny", (640, 360), 1.5),
    (3004, RB, "sunny", (640, 360), 1.3),
    (3005, ALL, "cloudy", (640, 360), 1.5),
    (3006, ALL, "sunny", (640, 360), 1.6),
    (3007, ALL, "cloudy", (640, 360), 1.4),
    (3008, RB, "cloudy", (960, 540), 1.5),
    (3009, RB, "sunny", (960, 540), 1.7),
    (3010, ALL, "sunny", (960, 540), 1.5),
    (3011, ALL, "cloudy", (960, 540), 1.3),
]  # fmt: skip
MODEL = MaskRCNNConfig(backbone="resnet18", use_depth=False, **SMALL_HEADS)


def make_walks(root: Path, seconds: float = 6.0, fps: float = 5.0) -> list[Path]:
    """The training walks under ``root`` (rendered once, then reused)."""
    out = []
    for seed, cultivars, lighting, resolution, radius in WALKS:
        d = root / f"walk_{seed}"
        if not (d / "truth.json").exists():
            spec = VideoSpec(
                seconds=seconds,
                fps=fps,
                seed=seed,
                resolution=resolution,
                radius_m=radius,
                cultivars=cultivars,
                lighting=lighting,
            )
            write_video_dataset(d, spec)
        out.append(d)
    return out


def decoded_samples(walk: Path, samples: list[TrainingSample]) -> list[TrainingSample]:
    """The same frames as ``samples`` decoded from ``walk/video.mp4`` (written once into
    ``walk/decoded/``), paired with the same instance maps."""
    folder = walk / "decoded"
    if not folder.is_dir() or len(list(folder.glob("*.png"))) < len(samples):
        folder.mkdir(exist_ok=True)
        cap = cv2.VideoCapture(str(walk / "video.mp4"))
        k = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            cv2.imwrite(str(folder / f"frame_{k:05d}.png"), frame)
            k += 1
        cap.release()
    out = []
    for s in samples:
        p = folder / s.color_path.name
        if p.is_file():
            out.append(TrainingSample(f"{walk.name}/mp4/{s.name}", p, None, 1.0, s.instances_path))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder of the model (model.pt) and the data")
    ap.add_argument("--iterations", type=int, default=700)
    ap.add_argument("--crop", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--resume", action="store_true", help="go on from OUT/model.pt")
    args = ap.parse_args()
    out = Path(args.out)
    t0 = time.perf_counter()
    samples: list[TrainingSample] = []
    for walk in make_walks(out / "data"):
        png = video_samples(walk)
        samples += png + decoded_samples(walk, png)
    print(f"{len(samples)} training frames in {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = TrainConfig(
        iterations=args.iterations,
        batch=2,
        crop=args.crop,
        lr=0.01,
        warmup=50,
        checkpoint_every=50,
        threads=args.threads,
    )

    train_printing(samples, out, MODEL, cfg, resume=args.resume, t0=t0, every=25)


if __name__ == "__main__":
    main()
