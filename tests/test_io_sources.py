"""pomona.io.sources: which sources are recordings, and the error of a recording given its camera."""

import pytest

from pomona.errors import InputError
from pomona.io import azure, realsense
from pomona.io.sources import open_rgbd_source, recording_extractor


def test_recordings_are_told_by_their_suffix(tmp_path):
    assert recording_extractor(tmp_path / "a.bag") is realsense.extract_recording
    assert recording_extractor(tmp_path / "a.MKV") is azure.extract_recording
    assert recording_extractor(tmp_path) is None


@pytest.mark.parametrize("given", [{"intrinsics": "kinect_v2"}, {"depth_scale": 1000.0}])
def test_recording_given_its_camera_is_an_error(tmp_path, given):
    with pytest.raises(InputError, match=r"a\.mkv: a recording holds its own intrinsics"):
        open_rgbd_source(tmp_path / "a.mkv", tmp_path / "out", **given)
