"""``pomona batch`` on Dask: the manifest's checks, the same fruits as ``pomona rgbd`` tree by
tree, reruns that do nothing or one tree, a failing tree, a worker killed mid-run.

Three tiny synthetic trees (2 frames of 128x106, 6 fruits) are made once for the module; one
local cluster of two worker processes, as the command starts it, serves the tests
(``--scheduler`` its address); the worker-loss test starts a ``dask scheduler`` and two ``dask
worker`` processes.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pomona.cli.main import main
from pomona.errors import InputError
from pomona.orchard import (
    OrchardSettings,
    cluster_client,
    read_manifest,
    run_orchard,
    run_tree,
)
from pomona.orchard.manifest import TreeSpec
from pomona.records import one_per_fruit
from pomona.synth.orchard import OrchardSpec, write_orchard

distributed = pytest.importorskip("distributed")

SPEC = OrchardSpec(trees=3, frames=2, resolution=(128, 106), n_fruits=6, n_leaves=60, seed=5)


@pytest.fixture(scope="module")
def orchard(tmp_path_factory) -> Path:
    """The orchard's folder (manifest.csv, trees/T001..T003)."""
    root = tmp_path_factory.mktemp("orchard") / "o"
    write_orchard(root, SPEC)
    return root


@pytest.fixture(scope="module")
def scheduler():
    """The address of the local cluster ``pomona batch`` starts without ``--scheduler``: two
    worker processes, one thread each, their kernels warmed."""
    with cluster_client(None, 2) as client:
        yield client.scheduler.address


def _batch(capsys, manifest, out, *extra) -> tuple[int, str]:
    rc = main(["batch", str(manifest), "--out", str(out), "--quiet", *map(str, extra)])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return rc, cap.out + cap.err


def _table(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _status(out: Path) -> dict[str, str]:
    return {r["tree"]: r["status"] for r in _table(out / "orchard.csv")}


# --- the manifest ------------------------------------------------------------------------------


def _manifest(tmp_path: Path, orchard: Path, rows: list[str], header="tree,path") -> Path:
    p = tmp_path / "m.csv"
    p.write_text("\n".join([header, *rows]) + "\n")
    return p


@pytest.mark.parametrize(
    ("header", "row", "message"),
    [
        ("tree,path", "T1,{o}/trees/nothing", r"line 2 \(tree 'T1'\): path .* does not exist"),
        ("tree,path", ",{o}/trees/T001", "line 2: no tree id"),
        ("tree,path", "T 1,{o}/trees/T001", "tree id must be letters"),
        ("tree,path,road", "T1,{o}/trees/T001,lidar", "unknown road 'lidar'"),
        ("tree,path,depth_scale", "T1,{o}/trees/T001,-3", "depth_scale must be a positive"),
        ("tree,path,depth_scale", "T1,{o}/trees/T001,abc", "depth_scale 'abc' is not a number"),
        ("tree,path,date", "T1,{o}/trees/T001,2025-13-01", "is not a date"),
        ("tree,path,marker_size_mm", "T1,{o}/trees/T001,100", "marker_size_mm is for the video"),
        ("tree,path", "T1,{o}/trees/T001/color", "not an RGB-D sequence folder"),
        ("tree,path,intrinsics", "T1,{o}/trees/T001,kinect_v9", "neither a file nor a preset"),
        ("tree,path,colour", "T1,{o}/trees/T001,red", "unknown column"),
        ("tree", "T1", "lacks path"),
    ],
)
def test_bad_manifest_row_is_named(tmp_path, orchard, header, row, message):
    m = _manifest(tmp_path, orchard, [row.format(o=orchard)], header)
    with pytest.raises(InputError, match=message):
        read_manifest(m)


def test_manifest_same_tree_twice_names_both_lines(tmp_path, orchard):
    rows = [f"T1,{orchard}/trees/T001,2025-07-01", f"T1,{orchard}/trees/T002,2025-07-01"]
    with pytest.raises(InputError, match="line 3: tree 'T1' on 2025-07-01 is already on line 2"):
        read_manifest(_manifest(tmp_path, orchard, rows, "tree,path,date"))


def test_manifest_reads_rows_relative_to_itself(orchard):
    trees = read_manifest(orchard / "manifest.csv")
    assert [t.tree for t in trees] == ["T001", "T002", "T003"]
    assert trees[0] == TreeSpec(
        "T001", (orchard / "trees" / "T001").resolve(), "rgbd", "1", "A", line=2
    )


def test_tree_folder_is_a_bare_sequence(orchard):
    tree = orchard / "trees" / "T001"
    assert sorted(p.name for p in tree.iterdir()) == [
        "color", "depth", "intrinsics.json", "truth.json"
    ]  # fmt: skip
    truth = json.loads((tree / "truth.json").read_text())
    assert truth["realism"] == {"level": "ideal"} and len(truth["frames"]) == SPEC.frames
    assert set(truth["frames"][0]) == {
        "name", "world_from_cam", "touching_pairs", "overlapping_pairs", "fruits"
    }  # fmt: skip
    assert "sphere_equivalent_diameter_mm" not in truth["frames"][0]["fruits"][0]


def test_bad_manifest_fails_before_anything_runs(tmp_path, orchard, capsys):
    m = _manifest(tmp_path, orchard, [f"T1,{orchard}/trees/T001", "T2,missing"])
    rc, text = _batch(capsys, m, tmp_path / "out")
    assert rc == 2 and "line 3 (tree 'T2'): path" in text
    assert not (tmp_path / "out" / "trees").exists()


# --- the cluster -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def batch_out(orchard, scheduler, tmp_path_factory) -> Path:
    """The orchard run once on the local cluster (through the command)."""
    out = tmp_path_factory.mktemp("batch") / "out"
    assert main(["batch", str(orchard / "manifest.csv"), "--out", str(out), "--quiet",
                 "--scheduler", scheduler]) == 0  # fmt: skip
    return out


def test_batch_gives_the_fruits_of_rgbd_on_each_tree(orchard, batch_out, tmp_path):
    fruits = _table(batch_out / "fruits.csv")
    rows = {r["tree"]: r for r in _table(batch_out / "orchard.csv")}
    for tree in ("T001", "T002", "T003"):
        solo = tmp_path / tree
        assert main(["rgbd", str(orchard / "trees" / tree), "--out", str(solo), "--quiet"]) == 0
        want = one_per_fruit(json.loads((solo / "fruits.json").read_text())["fruits"])
        got = json.loads((batch_out / "trees" / tree / "fruits.json").read_text())["fruits"]
        assert len(want) >= 3  # the tree has fruits to compare
        mine = [f for f in fruits if f["tree"] == tree]
        assert len(mine) == len(want) == int(rows[tree]["fruits"])
        np.testing.assert_array_equal(
            [float(f["diameter_mm"]) for f in mine], [w["diameter_mm"] for w in want]
        )
        np.testing.assert_array_equal(
            [f["center_m"] for f in one_per_fruit(got)], [w["center_m"] for w in want]
        )
        d = np.array([w["diameter_mm"] for w in want])
        assert float(rows[tree]["mean_diameter_mm"]) == pytest.approx(d.mean(), abs=0.01)
        assert rows[tree]["status"] == "done" and rows[tree]["block"] == "A"
        n_classes = sum(int(v) for k, v in rows[tree].items() if k.startswith("eu_"))
        n_bands = sum(int(v) for k, v in rows[tree].items() if k.startswith("band_"))
        assert n_classes == n_bands == len(want)


def test_batch_sizes_the_synthetic_fruits(orchard, batch_out):
    """The orchard's distinct fruits against the trees' truth: sizes within a few mm."""
    from pomona.synth.orchard import diameters_mm

    truth = np.concatenate(
        [diameters_mm(json.loads((orchard / "trees" / t / "truth.json").read_text()))
         for t in ("T001", "T002", "T003")]
    )  # fmt: skip
    got = np.array([float(f["diameter_mm"]) for f in _table(batch_out / "fruits.csv")])
    assert len(got) >= 0.6 * len(truth)
    assert abs(np.median(got) - np.median(truth)) < 6.0


def test_rerun_does_nothing(orchard, batch_out, scheduler, capsys):
    markers = sorted((batch_out / "trees").glob("*/tree.json"))
    outputs = sorted((batch_out / "trees").glob("*/fruits.json"))
    before = [p.stat().st_mtime_ns for p in markers + outputs]
    rc, text = _batch(capsys, orchard / "manifest.csv", batch_out, "--scheduler", scheduler)
    assert rc == 0 and "0 run, 3 unchanged" in text
    assert [p.stat().st_mtime_ns for p in markers + outputs] == before
    assert set(_status(batch_out).values()) == {"reused"}


def test_changed_input_reruns_that_tree_alone(orchard, batch_out, scheduler, tmp_path, capsys):
    import cv2

    o2, out2 = tmp_path / "o", tmp_path / "out"
    shutil.copytree(orchard, o2)
    shutil.copytree(batch_out, out2)
    depth_png = o2 / "trees" / "T002" / "depth" / "frame_00001.png"
    depth = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    depth[:10] = 0  # the top rows lost
    cv2.imwrite(str(depth_png), depth)
    rc, _ = _batch(capsys, o2 / "manifest.csv", out2, "--scheduler", scheduler)
    assert rc == 0
    assert _status(out2) == {"T001": "reused", "T002": "done", "T003": "reused"}


def test_a_trees_inputs_are_hashed_once(orchard, tmp_path, monkeypatch):
    """The tree key's digests stand for the frames' own: their fingerprints read no file."""
    import pomona.pipelines.sequence as sequence

    def no_second_read(path):
        raise AssertionError(f"{path} hashed again")

    monkeypatch.setattr(sequence, "file_digest", no_second_read)
    spec = read_manifest(orchard / "manifest.csv")[0]
    outcome = run_tree(spec, tmp_path, OrchardSettings())
    assert outcome.status == "done" and outcome.error is None
    assert outcome.frames == SPEC.frames


def test_failing_tree_leaves_the_others_complete(orchard, scheduler, tmp_path, capsys):
    o2 = tmp_path / "o"
    shutil.copytree(orchard, o2)
    for p in (o2 / "trees" / "T003" / "color").iterdir():
        p.write_bytes(b"not a png")
    rc, text = _batch(capsys, o2 / "manifest.csv", tmp_path / "out", "--scheduler", scheduler)
    assert rc == 1 and "tree T003 (line 4) failed" in text
    rows = {r["tree"]: r for r in _table(tmp_path / "out" / "orchard.csv")}
    assert rows["T001"]["status"] == rows["T002"]["status"] == "done"
    assert rows["T003"]["status"] == "failed" and "frame" in rows["T003"]["error"]
    assert (tmp_path / "out" / "trees" / "T001" / "tree.json").is_file()
    assert not (tmp_path / "out" / "trees" / "T003" / "tree.json").exists()
    page = (tmp_path / "out" / "orchard.html").read_text()
    assert "Failed trees (1)" in page and "T003" in page


# --- a worker lost mid-run ---------------------------------------------------------------------


def _start(args: list[str], log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(args, stdout=log.open("w"), stderr=subprocess.STDOUT, env=env)


@pytest.mark.slow
def test_killed_worker_still_ends_with_every_tree_complete(orchard, tmp_path):
    dask = str(Path(sys.executable).with_name("dask"))
    sfile = tmp_path / "scheduler.json"
    procs = [
        _start([dask, "scheduler", "--port", "0", "--no-dashboard", "--scheduler-file",
                str(sfile)], tmp_path / "scheduler.log")
    ]  # fmt: skip
    try:
        for _ in range(600):
            if sfile.exists():
                break
            time.sleep(0.1)
        for k in range(2):
            procs.append(
                _start([dask, "worker", "--scheduler-file", str(sfile), "--nthreads", "1",
                        "--no-nanny", "--no-dashboard"], tmp_path / f"worker{k}.log")
            )  # fmt: skip
        client = distributed.Client(scheduler_file=str(sfile), timeout="60s")
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)
        trees = read_manifest(orchard / "manifest.csv")
        result: dict = {}
        runner = threading.Thread(
            target=lambda: result.update(
                outcomes=run_orchard(trees, tmp_path / "out", client, OrchardSettings())
            )
        )
        runner.start()
        victim = None
        for _ in range(600):  # a worker with a tree in hand
            busy = [w for w, keys in client.processing().items() if keys and w in pids]
            if busy:
                victim = busy[0]
                break
            time.sleep(0.05)
        assert victim is not None
        time.sleep(0.5)
        os.kill(pids[victim], signal.SIGKILL)
        runner.join(timeout=240)
        client.close()
    finally:
        for p in procs:
            p.kill()
            p.wait()
    outcomes = result["outcomes"]
    assert [o.status for o in outcomes] == ["done"] * 3
    assert all(o.worker.split(":")[1] != str(pids[victim]) for o in outcomes)
    for t in trees:
        assert (tmp_path / "out" / "trees" / t.key / "tree.json").is_file()


def test_the_trees_key_holds_the_tracking_profile():
    from pomona.rgbd.track import FIELD_VIEW_CORRELATION, track_profile

    ideal = OrchardSettings(track=track_profile("ideal")).for_road("rgbd")["track"]
    field = OrchardSettings(track=track_profile("field")).for_road("rgbd")["track"]
    assert field["view_correlation"] == FIELD_VIEW_CORRELATION != ideal["view_correlation"]
    assert OrchardSettings(track=False).for_road("rgbd")["track"] is False
    json.dumps(field)


@pytest.mark.parametrize("profile", ["ideal", "field"])
def test_batch_tracks_with_its_sizing_profile(monkeypatch, tmp_path, profile):
    """``pomona batch --sizing field`` hands the trees the field tracking profile."""
    import pomona.orchard as orch
    from pomona.rgbd.track import track_profile

    seen = {}

    class Stop(Exception):
        pass

    def settings(**kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(orch, "read_manifest", lambda *a, **k: [])
    monkeypatch.setattr(orch, "OrchardSettings", settings)
    with pytest.raises(Stop):
        main(["batch", str(tmp_path / "m.csv"), "--out", str(tmp_path / "o"), "--sizing", profile])
    assert seen["track"] == track_profile(profile)
    assert seen["rgbd"].sizing.largest_width == (profile == "field")
