"""Training data from a ``pomona synth video`` folder (``pomona.segment2d.train.video_samples``)."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from pomona.errors import InputError
from pomona.segment2d.train import load_samples, video_samples
from pomona.synth.video import VideoSpec, write_video_dataset


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    d = tmp_path_factory.mktemp("walk") / "video"
    spec = VideoSpec(
        seconds=0.1, fps=30, seed=5, resolution=(160, 90), arc_deg=1, n_fruits=6, n_leaves=60
    )
    write_video_dataset(d, spec)
    return d


def test_video_folder_yields_each_frame_with_its_fruit_masks(walk):
    truth = json.loads((walk / "truth.json").read_text())
    samples = video_samples(walk)
    assert (
        [s.name for s in samples]
        == [f["name"] for f in truth["frames"]]
        == [
            "frame_00000",
            "frame_00001",
            "frame_00002",
        ]
    )
    for s, frame in zip(samples, truth["frames"], strict=True):
        color, depth, masks = s.load()
        assert depth is None and s.depth_path is None
        bgr = cv2.imread(str(walk / frame["image"]))
        np.testing.assert_array_equal(color, bgr[:, :, ::-1])
        ids = cv2.imread(str(walk / frame["instances"]), cv2.IMREAD_UNCHANGED)
        total = np.sum(masks, axis=0)
        assert total.max() == 1 and (total > 0).sum() == (ids > 0).sum()
        # One mask per fruit the frame shows (in id order), each of exactly its visible pixels.
        seen = sorted(
            (f["id"], f["visible_pixels"]) for f in frame["fruits"] if f["visible_pixels"]
        )
        assert len(seen) >= 3
        assert [int(m.sum()) for m in masks] == [n for _, n in seen]
        assert all(m.any() and (ids[m] == ids[m][0]).all() for m in masks)


def test_every_nth_frame_and_load_samples_reads_a_video_folder(walk):
    assert [s.name for s in video_samples(walk, every=2)] == ["frame_00000", "frame_00002"]
    assert load_samples([walk]) == video_samples(walk)


def test_bad_video_folders_are_clear_errors(walk, tmp_path):
    with pytest.raises(InputError, match="every"):
        video_samples(walk, every=0)
    bare = tmp_path / "bare"
    shutil.copytree(walk / "frames", bare / "frames")
    with pytest.raises(InputError, match="instances/"):
        video_samples(bare)
    (bare / "instances").mkdir()
    with pytest.raises(InputError, match="no frame"):
        video_samples(bare)
