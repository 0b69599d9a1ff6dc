"""``pomona rgbd --sizing``: the sizing profile chosen by name, its settings, and a field frame."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pomona.cli.main import build_parser, main
from pomona.cli.rgbd import build_config
from pomona.errors import InputError
from pomona.rgbd.sizing_config import SizingConfig, sizing_profile


def _config(*extra: str):
    return build_config(build_parser().parse_args(["rgbd", "seq", "--out", "o", *extra]))


def test_ideal_profile_by_name():
    cfg = _config("--sizing", "ideal").sizing
    assert cfg == SizingConfig(prior=cfg.prior)
    assert cfg.mask_edge_px == 1.5 and not cfg.largest_width


def _write_truth(folder: Path, doc: dict) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "truth.json").write_text(json.dumps(doc))
    return folder


@pytest.mark.parametrize(
    ("truth", "expected"),
    [
        (None, "field"),  # a real sensor's folder: no truth.json
        ({"format": "pomona-synth-rgbd"}, "ideal"),  # the simulator's ideal sensor
        ({"format": "pomona-synth-azure", "realism": None}, "ideal"),
        ({"format": "pomona-synth-rgbd", "realism": {"level": "field"}}, "field"),
        ({"format": "pomona-synth-rgbd", "realism": {"level": "custom"}}, "field"),
        ({"format": "someone-elses-truth"}, "field"),
        ("not json {", "field"),
    ],
)
def test_auto_profile_is_ideal_only_for_the_simulators_ideal_frames(tmp_path, truth, expected):
    from pomona.io.provenance import sizing_profile_for

    seq = tmp_path / "seq"
    (seq / "color").mkdir(parents=True)
    if isinstance(truth, str):
        (seq / "truth.json").write_text(truth)
    elif truth is not None:
        _write_truth(seq, truth)
    args = build_parser().parse_args(["rgbd", str(seq), "--out", "o"])
    assert args.sizing == "auto"
    field = build_config(args).sizing.largest_width
    assert field == (expected == "field")
    # the same folder named by a recording in it or by one of its colour images
    assert sizing_profile_for("auto", [seq / "recording.mkv"]) == expected
    assert sizing_profile_for("auto", [seq / "color" / "0001.png"]) == expected
    assert sizing_profile_for("ideal", [seq]) == "ideal"


def test_auto_profile_of_several_sources_is_ideal_only_when_all_are(tmp_path):
    from pomona.io.provenance import sizing_profile_for

    ideal = _write_truth(tmp_path / "a", {"format": "pomona-synth-rgbd"})
    real = tmp_path / "b"
    real.mkdir()
    assert sizing_profile_for("auto", [ideal, ideal]) == "ideal"
    assert sizing_profile_for("auto", [ideal, real]) == "field"
    assert sizing_profile_for("auto", []) == "field"


def test_field_profile_settings_and_an_explicit_mask_edge():
    cfg = _config("--sizing", "field").sizing
    assert cfg.largest_width and cfg.silhouette.snap_search_px == 4.0
    assert cfg.silhouette.rim_tol_px == 1.5 and cfg.mask_edge_px == 0.8
    cfg = _config("--sizing", "field", "--mask-edge-px", "0.5", "--diameter-range-mm", "40", "90")
    assert cfg.sizing.mask_edge_px == 0.5 and cfg.sizing.largest_width
    assert cfg.sizing.prior.radius_bounds == pytest.approx((0.02, 0.045))


def test_unknown_profile_is_a_clear_error():
    with pytest.raises(InputError, match="not one of ideal, field"):
        sizing_profile("lab")


def test_field_profile_on_a_field_frame(tmp_path: Path, capsys):
    """A field-realistic Azure Kinect frame (ToF depth on its own grid, irregular fruit at any
    angle) through the colour segmenter: with the field profile (``--sizing auto`` picks it for
    them) the radius RMSE is 1.02 mm on this frame (the ideal profile: 2.27 mm)."""
    seq, out = tmp_path / "seq", tmp_path / "out"
    synth = ["synth", "rgbd", "--frames", "1", "--sensor", "azure_kinect", "--seed", "3",
             "--fruits", "8", "--leaves", "120", "--cultivars", "red", "--lighting", "cloudy",
             "--resolution", "960x540", "--realism", "field", "--out", str(seq)]  # fmt: skip
    assert main(synth) == 0
    assert main(["rgbd", str(seq), "--out", str(out)]) == 0  # auto: field for these frames
    options = json.loads((out / "fruits.json").read_text())["options"]
    assert options["sizing"]["largest_width"] is True
    assert "sizing profile: field" in capsys.readouterr().err
    assert "Sized with the field profile" in (out / "report.html").read_text()
    assert main(["evaluate", str(out), "--truth", str(seq / "truth.json")]) == 0
    metrics = json.loads((out / "evaluation.json").read_text())["overall"]
    assert metrics["recall"] >= 0.85 and metrics["precision"] >= 0.95
    assert metrics["radius_rmse_mm"] <= 1.6


def test_bad_mask_edge_is_a_clear_error():
    with pytest.raises(InputError, match="--mask-edge-px needs 0 <= PX <= 20, got -1"):
        _config("--sizing", "field", "--mask-edge-px", "-1")


def test_the_command_lines_offer_the_profiles_the_road_has():
    from pomona.cli.rgbd import SIZING_CHOICES
    from pomona.rgbd.sizing_config import SIZING_PROFILES

    assert ("auto", *SIZING_PROFILES) == SIZING_CHOICES
    for cmd in ("rgbd", "batch"):
        args = build_parser().parse_args([cmd, "x", "--out", "o", "--sizing", "field"])
        assert args.sizing == "field"
        assert build_parser().parse_args([cmd, "x", "--out", "o"]).sizing == "auto"
