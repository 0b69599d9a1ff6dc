"""``pomona batch``: every tree of an orchard's manifest, on this machine or a Dask cluster."""

from __future__ import annotations

import argparse
import logging
import sys

from pomona.cli.rgbd import SIZING_CHOICES


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "batch",
        help="a whole orchard: every tree of a manifest, locally or on a Dask cluster",
        description=(
            "Run every tree of MANIFEST (a CSV: tree, path, and optionally row, block, date, "
            "road, intrinsics, depth_scale, marker_size_mm) through its road, one Dask task per "
            "tree: on a local cluster of --workers processes, or on the cluster whose scheduler "
            "is at --scheduler (its workers must see the manifest's paths and OUT at the same "
            "paths). Writes OUT/trees/TREE/ (each tree's usual outputs), OUT/orchard.csv, "
            "OUT/fruits.csv and OUT/orchard.html. A rerun runs only the trees whose inputs or "
            "settings changed, or that failed; the exit code is 1 when a tree failed."
        ),
    )
    p.add_argument("manifest", help="the orchard's manifest (CSV with a header)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--scheduler",
        default=None,
        help="a running Dask scheduler: tcp://HOST:8786 or a scheduler file (default: a local "
        "cluster on this machine)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes of the local cluster (default: the cores); each runs one tree "
        "at a time",
    )
    p.add_argument(
        "--road",
        choices=["rgbd", "video"],
        default="rgbd",
        help="the road of the rows that name none (default rgbd)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random parts (0)")
    p.add_argument(
        "--every", type=int, default=1, help="of an RGB-D recording, every N-th frame (1)"
    )
    p.add_argument(
        "--no-track", action="store_true", help="RGB-D road: count every frame's fruits alone"
    )
    p.add_argument(
        "--sizing",
        choices=SIZING_CHOICES,
        default="auto",
        help="RGB-D road: the sizing profile, as pomona rgbd --sizing (auto, default: ideal "
        "when every tree's frames are pomona's simulated ideal-sensor ones, else field, for "
        "a real sensor's frames; it tracks with the same profile)",
    )
    p.add_argument("--redo", action="store_true", help="run complete trees again too")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import distributed  # noqa: F401 - its import sets its loggers' levels, reset below

    from pomona.errors import InputError
    from pomona.io.provenance import sizing_profile_for
    from pomona.orchard import (
        OrchardSettings,
        cluster_client,
        orchard_rows,
        read_manifest,
        run_orchard,
        write_orchard_tables,
    )
    from pomona.orchard.run import dashboard
    from pomona.pipelines.rgbd import RGBDConfig
    from pomona.report.orchard import write_orchard_report
    from pomona.rgbd.sizing_config import sizing_profile
    from pomona.rgbd.track import track_profile

    if not getattr(args, "verbose", 0):  # Dask's INFO lines (workers starting, closing)
        logging.getLogger("distributed").setLevel(logging.WARNING)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a folder")
    trees = read_manifest(args.manifest, road=args.road)
    profile = sizing_profile_for(args.sizing, [t.path for t in trees if t.road == "rgbd"])
    if args.sizing == "auto" and any(t.road == "rgbd" for t in trees):
        print(f"RGB-D sizing profile: {profile} (--sizing ideal|field to choose)", file=sys.stderr)
    settings = OrchardSettings(
        rgbd=RGBDConfig(sizing=sizing_profile(profile)),
        seed=args.seed,
        every=args.every,
        track=False if args.no_track else track_profile(profile),
    )
    out.mkdir(parents=True, exist_ok=True)
    with cluster_client(args.scheduler, args.workers) as client:
        n = len(client.scheduler_info()["workers"])
        where = f"the cluster at {args.scheduler}" if args.scheduler else "a local cluster"
        print(f"{len(trees)} tree recording(s) on {where} of {n} worker(s)", file=sys.stderr)
        if not n:
            print("no workers yet: the trees wait for the first to join", file=sys.stderr)
        if (link := dashboard(client)) is not None:
            print(f"Dask dashboard: {link}", file=sys.stderr)
        bar = _bar(len(trees), args.quiet)
        try:
            outcomes = run_orchard(
                trees, out, client, settings, redo=args.redo, progress=bar.update
            )
        finally:
            bar.close()
    rows = orchard_rows(trees, outcomes)
    write_orchard_tables(out, rows)
    write_orchard_report(out / "orchard.html", rows)
    return _report(rows, out)


class _bar:
    """A tqdm bar over trees (nothing when quiet), the last tree's key and status beside it."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.tqdm = None
        if not quiet:
            from tqdm import tqdm

            self.tqdm = tqdm(total=total, unit="tree", desc="orchard", file=sys.stderr)

    def update(self, done: int, total: int, outcome) -> None:
        if self.tqdm is not None:
            self.tqdm.set_postfix_str(f"{outcome.key} {outcome.status}")
            self.tqdm.update(done - self.tqdm.n)

    def close(self) -> None:
        if self.tqdm is not None:
            self.tqdm.close()


def _report(rows, out) -> int:
    """Print what became of the trees; 1 when any failed."""
    n = {s: sum(r.outcome.status == s for r in rows) for s in ("done", "reused", "failed")}
    fruits = sum(len(r.outcome.fruits) for r in rows)
    for r in rows:
        if not r.ok:
            print(
                f"tree {r.spec.key} (line {r.spec.line}) failed: {r.outcome.error}", file=sys.stderr
            )
    print(
        f"{len(rows)} tree recording(s): {n['done']} run, {n['reused']} unchanged since their "
        f"last complete run, {n['failed']} failed; {fruits} fruits; wrote {out}/orchard.csv, "
        f"{out}/fruits.csv and {out}/orchard.html"
    )
    return 1 if n["failed"] else 0
