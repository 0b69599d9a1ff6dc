"""Whether RGB-D frames are pomona's own simulator's, and at which sensor realism.

``pomona synth rgbd`` and ``pomona synth azure`` write a ``truth.json`` beside their frames (a
sequence folder's, or the folder holding ``recording.mkv``) whose ``format`` names them and whose
``realism.level`` says how real their depth is (``ideal``: today's sensor models, masks that
follow the render; ``field``: :mod:`pomona.synth.realism`). Frames with no such file are a real
sensor's, as far as pomona can tell.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

__all__ = ["SIMULATED_RGBD_FORMATS", "simulated_realism", "sizing_profile_for"]

#: ``truth.json`` formats of pomona's simulated RGB-D frames.
SIMULATED_RGBD_FORMATS = ("pomona-synth-rgbd", "pomona-synth-azure")


def _truth_beside(path: Path) -> Path | None:
    """The ``truth.json`` that would describe ``path``: in a folder itself, beside a recording
    file, or in the sequence folder above a frame's ``color/`` or ``depth/`` image."""
    if path.is_dir():
        place = path
    elif path.parent.name in ("color", "depth"):
        place = path.parent.parent
    else:
        place = path.parent
    truth = place / "truth.json"
    return truth if truth.is_file() else None


def simulated_realism(path: str | Path) -> str | None:
    """The realism level (``"ideal"``, ``"field"`` or ``"custom"``) of pomona's simulated frames
    at ``path`` (a sequence folder, a recording, or one frame's colour image), or None where
    ``path`` is not pomona's simulator's (no ``truth.json`` of a simulated RGB-D format beside
    it, or one that cannot be read). A ``truth.json`` that records no realism (``pomona synth
    azure``'s) is taken as ``"ideal"``: those are made only with today's sensor models."""
    truth = _truth_beside(Path(path))
    if truth is None:
        return None
    try:
        doc = json.loads(truth.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(doc, dict) or doc.get("format") not in SIMULATED_RGBD_FORMATS:
        return None
    realism = doc.get("realism")
    level = realism.get("level") if isinstance(realism, dict) else None
    return level if isinstance(level, str) else "ideal"


def sizing_profile_for(choice: str, sources: Iterable[str | Path]) -> str:
    """The sizing profile (``"ideal"`` or ``"field"``) a run over ``sources`` takes for
    ``choice``: the profile itself, or for ``"auto"`` ``ideal`` only where every source is
    pomona's simulator's ideal-sensor frames (:func:`simulated_realism`) and ``field``
    otherwise: a real sensor's depth and masks are the field profile's case."""
    if choice != "auto":
        return choice
    levels = [simulated_realism(s) for s in sources]
    return "ideal" if levels and all(level == "ideal" for level in levels) else "field"
