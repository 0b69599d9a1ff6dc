"""`pomona video` flags a run cannot use fail before any work, with a clear message."""

import pytest

from pomona.errors import InputError


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--marker-dict", "DICT_FOO"], "unknown ArUco dictionary"),
        (["--segmenter", "maskrcnn"], "needs --weights"),
        (["--segmenter", "maskrcnn", "--weights", "nothere.pt"], "no such file"),
    ],
)
def test_flags_a_run_cannot_use_fail_before_any_work(flags, message):
    from pomona.cli.main import build_parser
    from pomona.cli.video import config_from_args

    args = build_parser().parse_args(["video", "clip.mp4", "--out", "o", *flags])
    with pytest.raises(InputError, match=message):
        config_from_args(args)
