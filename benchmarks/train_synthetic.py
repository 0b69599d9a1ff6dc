"""Train the RGB-D Mask R-CNN on generated synthetic frames: the model ``bench_rgbd.py --maskrcnn`` uses.

The training set: 15 seeded sequences of 4 frames (seeds 2000-2024, none of the benchmark's
100-104, the validation set's 600-604, the test set's 7100-7104 or the demo's): apple trees (red
and bicoloured) seen by the simulated Kinect v2 (cloudy and sunny), Azure Kinect 1280x720 and
RealSense D435 640x360, and a pomegranate tree (Kinect v2), three trees of each. The model:
ResNet-18 trunks from scratch (no download), a 128-channel pyramid, torchvision's heads; 1200
steps of 2 random 256-pixel crops (about 55 minutes on the 2-core CPU machine; a GPU does it in
minutes).

Run: .venv/bin/python benchmarks/train_synthetic.py --out model [--iterations 1200] [--resume]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pomona.segment2d.maskrcnn import MaskRCNNConfig
from pomona.segment2d.train import TrainConfig, load_samples
from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset
from train_progress import train_printing

KINDS = [
    ("k-apple-c", {"sensor": "kinect_v2", "cultivars": ("red", "bicolor"), "lighting": "cloudy"}),
    ("k-apple-s", {"sensor": "kinect_v2", "cultivars": ("red", "bicolor"), "lighting": "sunny"}),
    ("az-apple", {"sensor": "azure_kinect", "resolution": (1280, 720),
                  "cultivars": ("red", "bicolor"), "lighting": "cloudy"}),
    ("d435-apple", {"sensor": "realsense_d435", "resolution": (640, 360),
                    "cultivars": ("red", "bicolor"), "lighting": "sunny"}),
    ("k-pom", {"sensor": "kinect_v2", "species": "pomegranate", "cultivars": ("red",),
               "lighting": "cloudy"}),
]  # fmt: skip
MODEL = MaskRCNNConfig(backbone="resnet18", fpn_channels=128)


def make_training_sets(root: Path, trees: int = 3, frames: int = 4) -> list[Path]:
    out = []
    for t in range(trees):
        for j, (name, kw) in enumerate(KINDS):
            d = root / f"{name}-{t}"
            if not (d / "truth.json").exists():
                write_rgbd_dataset(d, RGBDDatasetSpec(frames=frames, seed=2000 + 10 * t + j, **kw))
            out.append(d)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder of the model (model.pt) and the data")
    ap.add_argument("--iterations", type=int, default=1200)
    ap.add_argument("--resume", action="store_true", help="go on from OUT/model.pt")
    args = ap.parse_args()
    out = Path(args.out)
    t0 = time.perf_counter()
    sets = make_training_sets(out / "data")
    samples = load_samples(sets)
    print(f"{len(samples)} training frames in {time.perf_counter() - t0:.0f} s", flush=True)
    cfg = TrainConfig(
        iterations=args.iterations, batch=2, crop=256, lr=0.01, warmup=50, checkpoint_every=50
    )

    train_printing(samples, out, MODEL, cfg, resume=args.resume, t0=t0)


if __name__ == "__main__":
    main()
