"""Reruns of ``pomona rgbd`` into the same output folder: a frame's earlier result is reused only
when its inputs and options are unchanged; a failed run leaves an earlier good run's results as
they were; frames no longer in the sequence leave nothing behind in the new report."""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from pomona.cli.main import main
from pomona.errors import InputError
from pomona.io.frame_results import read_frame_results
from pomona.io.rgbd import read_rgbd_sequence
from pomona.pipelines.rgbd import RGBDConfig
from pomona.pipelines.sequence import config_dict, frame_inputs, run_sequence, weights_digest
from pomona.synth.dataset import RGBDDatasetSpec, write_rgbd_dataset

NAMES = ["frame_00000", "frame_00001"]


def _spec(seed: int) -> RGBDDatasetSpec:
    return RGBDDatasetSpec(
        frames=2, seed=seed, n_fruits=4, n_leaves=20, cultivars=("red",), resolution=(320, 180)
    )


@pytest.fixture(scope="module")
def seqs(tmp_path_factory) -> tuple[Path, Path, Path]:
    """Two tiny sequences of other scenes with the same frame names, and a run of the first."""
    root = tmp_path_factory.mktemp("reruns")
    a, b = root / "a", root / "b"
    write_rgbd_dataset(a, _spec(3))
    write_rgbd_dataset(b, _spec(4))
    out = root / "run_a"
    summary = run_sequence(read_rgbd_sequence(a), out)
    assert summary.done == tuple(NAMES) and len(summary.records) >= 4
    return a, b, out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _fruits(out: Path) -> list[dict]:
    return json.loads((out / "fruits.json").read_text())["fruits"]


def _outputs(out: Path) -> dict[str, bytes]:
    return {n: (out / n).read_bytes() for n in ("fruits.json", "fruits.csv", "report.html")}


def _zero_depth(seq: Path, name: str) -> None:
    p = seq / "depth" / f"{name}.png"
    cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))


def test_another_sequence_with_the_same_names_is_processed_not_reused(seqs, tmp_path):
    _, b, out = seqs
    run = _copy(out, tmp_path / "run")
    summary = run_sequence(read_rgbd_sequence(b), run)
    assert summary.done == tuple(NAMES) and summary.reused == ()
    fresh = run_sequence(read_rgbd_sequence(b), tmp_path / "fresh")
    assert _fruits(run) == _fruits(tmp_path / "fresh") != _fruits(out)
    assert [r.diameter for r in summary.records] == [r.diameter for r in fresh.records]


def test_a_changed_frame_is_processed_again_alone(seqs, tmp_path):
    a, b, out = seqs
    seq = _copy(a, tmp_path / "seq")
    run = _copy(out, tmp_path / "run")
    # Frame 1 becomes the other scene's frame 1 (colour and depth): only it is processed.
    for kind in ("color", "depth"):
        shutil.copy(b / kind / f"{NAMES[1]}.png", seq / kind / f"{NAMES[1]}.png")
    summary = run_sequence(read_rgbd_sequence(seq), run, track=False)
    assert summary.reused == (NAMES[0],) and summary.done == (NAMES[1],)
    other = run_sequence(read_rgbd_sequence(b), tmp_path / "b_run", track=False)
    mine = [r.diameter for r in summary.records if r.frame == NAMES[1]]
    assert mine == [r.diameter for r in other.records if r.frame == NAMES[1]]
    # Its depth becoming all zero: it fails (not reused with its old fruits), frame 0 is reused.
    _zero_depth(seq, NAMES[1])
    summary = run_sequence(read_rgbd_sequence(seq), run, track=False)
    assert summary.reused == (NAMES[0],) and [n for n, _ in summary.failed] == [NAMES[1]]
    assert {r["frame"] for r in _fruits(run)} == {NAMES[0]}
    # Other intrinsics (the same images) change every frame's key.
    intr = json.loads((seq / "intrinsics.json").read_text())
    intr["intrinsic_matrix"][0] *= 1.01
    (seq / "intrinsics.json").write_text(json.dumps(intr))
    summary = run_sequence(read_rgbd_sequence(seq), run, track=False)
    assert summary.reused == () and summary.done == (NAMES[0],)


def test_digests_given_stand_for_the_files(seqs, tmp_path, monkeypatch):
    import pomona.pipelines.sequence as sequence
    from pomona.io.stage_cache import file_digest

    a, _, out = seqs
    run = _copy(out, tmp_path / "run")
    digests = {p: file_digest(p) for d in ("color", "depth") for p in (a / d).iterdir()}
    monkeypatch.setattr(sequence, "file_digest", None)  # the files are not hashed again
    summary = run_sequence(read_rgbd_sequence(a), run, digests=digests)
    assert summary.reused == tuple(NAMES) and summary.done == ()


def test_frame_key_covers_images_intrinsics_scale_weights_and_options(seqs, tmp_path):
    a, _, out = seqs
    ref = read_rgbd_sequence(a).frames[0]
    cfg = RGBDConfig()
    base = frame_inputs(ref, weights_digest(cfg))
    assert base["color"] and base["depth"] and base["weights"] is None
    path = out / "frames" / f"{NAMES[0]}.json"
    options = config_dict(cfg)
    assert read_frame_results(path, NAMES[0], options, base) is not None
    weights = tmp_path / "model.onnx"
    weights.write_bytes(b"model 1")
    learned = RGBDConfig(segmenter="maskrcnn", segmenter_options={"weights": str(weights)})
    w1 = weights_digest(learned)
    weights.write_bytes(b"model 2")
    assert w1 != weights_digest(learned) and len(w1) == 64
    pointnet = tmp_path / "pointnet.onnx"
    pointnet.write_bytes(b"points 1")
    with_stage = RGBDConfig(pointnet=str(pointnet))
    p1 = weights_digest(with_stage)
    pointnet.write_bytes(b"points 2")
    assert p1 != weights_digest(with_stage) and p1 != weights_digest(learned)
    changed = [
        dict(base, weights=w1),
        dict(base, depth_scale=base["depth_scale"] * 2),
        dict(base, color="0" * 64),
        dict(base, intrinsics=dict(base["intrinsics"], fx=base["intrinsics"]["fx"] + 1)),
    ]
    for inputs in changed:
        assert read_frame_results(path, NAMES[0], options, inputs) is None
    other = config_dict(RGBDConfig(min_points=21))
    assert read_frame_results(path, NAMES[0], other, base) is None
    # A frame in memory is keyed by its arrays' content.
    frame = ref.load()
    mem = frame_inputs(frame)
    frame.depth_m[0, 0] += 0.001
    now = frame_inputs(frame)
    assert now["depth_pixels"] != mem["depth_pixels"] and now["color_pixels"] == mem["color_pixels"]


def test_a_cached_frame_missing_a_field_is_processed_again_with_a_warning(seqs, tmp_path, caplog):
    a, _, out = seqs
    run = _copy(out, tmp_path / "run")
    path = run / "frames" / f"{NAMES[0]}.json"
    doc = json.loads(path.read_text())
    assert doc["fruits"]
    for row in doc["fruits"]:
        del row["mask_rle"]
    path.write_text(json.dumps(doc))
    with caplog.at_level(logging.WARNING):
        summary = run_sequence(read_rgbd_sequence(a), run)
    assert summary.done == (NAMES[0],) and summary.reused == (NAMES[1],)
    assert "no 'mask_rle'" in caplog.text and "processing again" in caplog.text
    assert _fruits(run) == _fruits(out)
    assert all(r["mask_rle"] for r in json.loads(path.read_text())["fruits"])


def test_a_failing_redo_keeps_the_earlier_results(seqs, tmp_path, capsys):
    a, _, out = seqs
    seq = _copy(a, tmp_path / "seq")
    run = _copy(out, tmp_path / "run")
    before = _outputs(run)
    files = sorted(p.relative_to(run) for p in run.rglob("*") if p.is_file())
    for n in NAMES:
        _zero_depth(seq, n)
    rc = main(["rgbd", str(seq), "--out", str(run), "--quiet", "--redo"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "none of the 2 frame(s) could be processed" in err and "left as they were" in err
    assert _outputs(run) == before
    assert sorted(p.relative_to(run) for p in run.rglob("*") if p.is_file()) == files
    # A first run where every frame fails writes no results for 'pomona evaluate' to score.
    fresh = tmp_path / "fresh"
    with pytest.raises(InputError, match="none of the 2 frame"):
        run_sequence(read_rgbd_sequence(seq), fresh)
    assert not (fresh / "fruits.json").exists() and not (fresh / "report.html").exists()
    rc = main(["evaluate", str(fresh), "--truth", str(seq / "truth.json")])
    assert rc == 2 and "results file not found" in capsys.readouterr().err


def test_frames_no_longer_in_the_sequence_leave_nothing_in_the_new_report(seqs, tmp_path):
    a, _, out = seqs
    seq = _copy(a, tmp_path / "seq")
    run = _copy(out, tmp_path / "run")
    gone = NAMES[1]
    for kind in ("color", "depth"):
        (seq / kind / f"{gone}.png").unlink()
    summary = run_sequence(read_rgbd_sequence(seq), run)
    assert summary.reused == (NAMES[0],)
    for folder, suffix in (("overlays", "png"), ("clouds", "ply")):
        assert sorted(p.stem for p in (run / folder).glob(f"*.{suffix}")) == [NAMES[0]], folder
    # The frame's cached result stays (keyed by its inputs): back in the sequence, it is reused.
    assert (run / "frames" / f"{gone}.json").exists()
    doc = json.loads((run / "fruits.json").read_text())
    assert doc["frames"] == [NAMES[0]] and set(doc["inputs"]) == {NAMES[0]}
    html = (run / "report.html").read_text()
    assert gone not in html and NAMES[0] in html
    # A frame that now shows no fruit keeps no cloud of the fruits it showed before.
    assert (run / "clouds" / f"{NAMES[0]}.ply").exists()
    cv2.imwrite(str(seq / "color" / f"{NAMES[0]}.png"), np.full((180, 320, 3), 128, np.uint8))
    summary = run_sequence(read_rgbd_sequence(seq), run)
    assert summary.done == (NAMES[0],) and summary.records == ()
    assert not (run / "clouds" / f"{NAMES[0]}.ply").exists()
    for kind in ("color", "depth"):
        shutil.copy(a / kind / f"{gone}.png", seq / kind / f"{gone}.png")
    summary = run_sequence(read_rgbd_sequence(seq), run)
    assert gone in summary.reused and (run / "overlays" / f"{gone}.png").exists()


# --- interrupted and failed writes ------------------------------------------------------------
_KILLED_WRITER = """
import os, signal, sys
from pomona.io.atomic import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    tmp.write_text("half a file")
    os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_writer_killed_mid_write_leaves_a_temp_file_the_next_run_removes(seqs, tmp_path):
    import subprocess
    import sys

    from pomona.io.atomic import TEMP_TAG, atomic_path, remove_stale_temps

    _, _, out = seqs
    run = _copy(out, tmp_path / "run")
    target = run / "frames" / f"{NAMES[0]}.json"
    before = target.read_bytes()
    rc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(target)]).returncode
    assert rc == -9
    left = [p for p in (run / "frames").iterdir() if TEMP_TAG in p.name]
    assert len(left) == 1 and left[0].name.startswith(f".{target.name}.")
    assert target.read_bytes() == before
    # A temp file of a writer still running (this process) stays.
    with atomic_path(run / "x.txt") as mine:
        mine.write_text("in progress")
        assert remove_stale_temps(run) == [] and mine.exists()
    summary = run_sequence(read_rgbd_sequence(seqs[0]), run)
    assert summary.reused == tuple(NAMES)
    assert not [p for p in run.rglob("*") if TEMP_TAG in p.name]


_FULL_DISK = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000))
from pomona.cli.main import main
sys.exit(main(["synth", "rgbd", "--frames", "1", "--resolution", "64x36", "--fruits", "1",
               "--leaves", "0", "--out", sys.argv[1]]))
"""


def test_a_failed_write_names_the_file(tmp_path):
    import errno
    import subprocess
    import sys

    from pomona.io.atomic import atomic_path

    target = tmp_path / "fruits.json"
    with pytest.raises(OSError, match="No space left") as info, atomic_path(target):
        raise OSError(errno.ENOSPC, "No space left on device")
    assert info.value.filename == str(target) and info.value.errno == errno.ENOSPC
    assert list(tmp_path.iterdir()) == []
    # A real write past the file size limit (EFBIG from write(), which names no file).
    out = tmp_path / "seq"
    res = subprocess.run(
        [sys.executable, "-c", _FULL_DISK, str(out)], capture_output=True, text=True
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert re.search(r"error: File too large \(.*seq/\S+\)", res.stderr), res.stderr
    assert not [p for p in out.rglob("*") if p.name.startswith(".")]
