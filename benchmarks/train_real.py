"""Train a Mask R-CNN on real orchard photographs labelled with boxes only (AppleBBCH81).

The AppleBBCH81 validation split (``../shared/data/applebbch81-val``: 184 640x640 tiles, apple
boxes, no masks, no depth) is cut in two halves in the file's image order: the first 92 images
train, the last 92 are held out (``bench_segment2d_real.py --images 92:`` measures there). Box-only
annotations are learnt as the ellipse inscribed in each box (``pomona train`` does the same). The
model: colour only (the photographs have no depth), a ResNet-18 trunk from scratch (nothing is
downloaded), a 128-channel pyramid and narrower heads (``SMALL_HEADS``: 2.7x faster a step on
this CPU than torchvision's); random 320-pixel crops, 2 per step, 2000 steps (about an hour on
the 2-core CPU machine, one thread).

Run: .venv/bin/python benchmarks/train_real.py --out real_model [--iterations 2000] [--resume]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from pomona.segment2d.maskrcnn import SMALL_HEADS, MaskRCNNConfig
from pomona.segment2d.train import TrainConfig, load_samples
from train_progress import train_printing

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "applebbch81-val"
# The same as `pomona train --backbone resnet18 --no-depth --small-heads`.
MODEL = MaskRCNNConfig(backbone="resnet18", use_depth=False, **SMALL_HEADS)
TRAIN_IMAGES = 92


def write_half(data: Path, out: Path, first: int) -> Path:
    """A COCO file of the first ``first`` images of ``data`` (their annotations), pointing at
    ``data``'s images; returns its path."""
    doc = json.loads((data / "instances_val.json").read_text(encoding="utf-8"))
    images = doc["images"][:first]
    ids = {im["id"] for im in images}
    for im in images:
        im["file_name"] = str((data / "images" / im["file_name"]).resolve())
    half = dict(
        doc, images=images, annotations=[a for a in doc["annotations"] if a["image_id"] in ids]
    )
    out.mkdir(parents=True, exist_ok=True)
    path = out / "train_half.json"
    path.write_text(json.dumps(half), encoding="utf-8")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder of the model (model.pt)")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="applebbch81-val folder")
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--resume", action="store_true", help="go on from OUT/model.pt")
    args = ap.parse_args()
    if not (args.data / "instances_val.json").is_file():
        raise SystemExit(f"no data at {args.data} (instances_val.json missing); give --data")
    out = Path(args.out)
    t0 = time.perf_counter()
    samples = load_samples([write_half(args.data, out, TRAIN_IMAGES)])
    print(f"{len(samples)} training images", flush=True)
    cfg = TrainConfig(
        iterations=args.iterations,
        batch=2,
        crop=320,
        lr=0.01,
        warmup=50,
        checkpoint_every=50,
        threads=args.threads,
    )

    train_printing(samples, out, MODEL, cfg, resume=args.resume, t0=t0)


if __name__ == "__main__":
    main()
