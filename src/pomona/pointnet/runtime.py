"""Running a trained PointNet: an ONNX export on onnxruntime (no torch), or a ``.pt`` on torch.

:func:`open_model` reads either (kept per process while the file is unchanged) and
:meth:`PointNetModel.segment` gives, for each cluster, every point's fruit probability and the
amodal box (centre and size, camera frame, metres) with the box centre's uncertainty (its RMS
error on the validation clusters when it was trained).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pomona.errors import InputError, require
from pomona.pointnet.config import PointNetConfig
from pomona.pointnet.inputs import FrameImages, chunks, make_batch, to_camera

__all__ = ["ClusterOutput", "PointNetModel", "open_model"]

_MAX_ROWS = 64  # rows per network call


@dataclass(frozen=True)
class ClusterOutput:
    """What the network says of one cluster.

    Attributes:
        prob: (M,) float fruit probability of each of its points.
        center: (3,) amodal box centre, camera frame, metres.
        size: (3,) box side lengths, metres (centre-view axes).
        center_std: (3,) standard uncertainty of ``center`` a camera axis, metres, or None
            (the model was validated on no 3D truth).
    """

    prob: np.ndarray
    center: np.ndarray
    size: np.ndarray
    center_std: np.ndarray | None


class PointNetModel:
    """A trained PointNet (:func:`open_model`): ``config``, ``center_rms`` (3,) metres or None,
    ``path``, and a ``run(feeds) -> (prob, center, size)`` of the network itself."""

    def __init__(self, path: Path, config: PointNetConfig, center_rms, run) -> None:
        self.path = path
        self.config = config
        rms = np.asarray(center_rms, float) if center_rms is not None else None
        self.center_rms = rms if rms is not None and np.isfinite(rms).all() else None
        self._run = run

    def run(self, feeds: dict[str, np.ndarray]):
        """``(prob (B, N), center (B, 3), size (B, 3))`` of the network's inputs
        (:meth:`pomona.pointnet.inputs.Batch.feeds`); InputError for another N than the
        model's."""
        n = feeds["points"].shape[1] if feeds["points"].ndim == 3 else -1
        if n != self.config.n_points:
            raise InputError(
                f"{self.path.name} was trained for {self.config.n_points} points per cluster, "
                f"given {n}: sample each cluster to {self.config.n_points} points "
                "(PointNetModel.segment does)"
            )
        return self._run(feeds)

    def segment(
        self,
        clusters: list[np.ndarray],
        frames: list[FrameImages],
        rng: np.random.Generator,
        max_rows: int | None = None,
    ) -> list[ClusterOutput]:
        """Each cluster's point probabilities and box (:class:`ClusterOutput`).

        Args:
            clusters: (M_i, 3) camera-frame points, metres; frames: the images of each.
            max_rows: at most this many network inputs a cluster (None: as many as cover all
                of its points); the points they leave out take the probability of their
                nearest point in them.
        """
        cfg = self.config
        if not clusters:
            return []
        if any(len(c) == 0 for c in clusters):
            raise InputError("PointNet: a cluster without points has nothing to segment")
        rows = [chunks(len(c), cfg.n_points, rng) for c in clusters]
        if max_rows is not None:
            rows = [r[: max(1, int(max_rows))] for r in rows]
        batch = make_batch(clusters, frames, cfg, rows)
        probs, centers, sizes = [], [], []
        feeds = batch.feeds()
        for k in range(0, len(batch.owner), _MAX_ROWS):
            part = {name: v[k : k + _MAX_ROWS] for name, v in feeds.items()}
            p, c, s = self.run(part)
            probs.append(p)
            centers.append(c)
            sizes.append(s)
        prob = np.concatenate(probs)
        center = to_camera(batch, np.concatenate(centers), cfg)
        size = np.concatenate(sizes) * cfg.scale
        return [self._gather(i, c, batch, prob, center, size) for i, c in enumerate(clusters)]

    def _gather(self, i, points, batch, prob, center, size) -> ClusterOutput:
        m = len(points)
        rows = np.flatnonzero(batch.owner == i)
        acc, cnt = np.zeros(m), np.zeros(m)
        np.add.at(acc, batch.index[rows].ravel(), prob[rows].ravel())
        np.add.at(cnt, batch.index[rows].ravel(), 1.0)
        seen = cnt > 0
        if not seen.all():
            from scipy.spatial import cKDTree

            near = cKDTree(points[seen]).query(points[~seen])[1]
            acc[~seen], cnt[~seen] = (acc[seen] / cnt[seen])[near], 1.0
        std = None
        if self.center_rms is not None:
            rot = batch.rotation[rows[0]]
            std = np.sqrt((rot.T**2) @ self.center_rms**2)  # diag of R^T diag(s^2) R
        return ClusterOutput(
            acc / np.maximum(cnt, 1.0), center[rows].mean(axis=0), size[rows].mean(axis=0), std
        )


def _onnx_model(path: Path, threads: int | None) -> PointNetModel:
    from pomona.io.onnx_files import open_session, read_metadata
    from pomona.pointnet.export import ONNX_FORMAT

    session = open_session(path, threads, what="a PointNet .onnx model")
    meta = read_metadata(session)
    kind = meta.get("format")
    if kind != ONNX_FORMAT:
        from pomona.segment2d.maskrcnn_onnx import ONNX_FORMAT as MASKRCNN_FORMAT

        what = "a Mask R-CNN export" if kind == MASKRCNN_FORMAT else "no pomona PointNet"
        raise InputError(f"{path} is {what}, not a PointNet export (`pomona export M/pointnet.pt`)")
    cfg = PointNetConfig.from_dict(json.loads(meta["config"]))
    declared = session.get_inputs()[0].shape
    if len(declared) != 3 or declared[1] != cfg.n_points:
        raise InputError(
            f"{path}: its network takes {declared[1:2]} points but its settings say "
            f"{cfg.n_points}: the file was altered; export the model again"
        )
    rms = json.loads(meta.get("center_rms_m", "null"))
    rms = None if rms is None or any(v is None or not math.isfinite(v) for v in rms) else rms

    # The export drops inputs the network does not use (a classic model's image and uv).
    names = [i.name for i in session.get_inputs()]

    def run(feeds):
        return tuple(session.run(None, {k: feeds[k] for k in names}))

    return PointNetModel(path, cfg, rms, run)


def _torch_model(path: Path, threads: int | None) -> PointNetModel:
    torch = require(
        "torch", "train", what="a PointNet .pt model (export it to .onnx to run it without torch)"
    )
    from pomona.pointnet.train import load_checkpoint

    if threads is not None:
        torch.set_num_threads(int(threads))
    model, cfg, ckpt = load_checkpoint(path)

    def run(feeds):
        t = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in feeds.items()}
        with torch.no_grad():
            logits, _c1, center, size = model(t["points"], t["uv"], t["image"], t["range"])
        return torch.sigmoid(logits).numpy(), center.numpy(), size.numpy()

    return PointNetModel(path, cfg, ckpt.get("val", {}).get("center_rms_m"), run)


_CACHE: dict[tuple, PointNetModel] = {}


def open_model(path: str | Path, *, threads: int | None = None) -> PointNetModel:
    """The PointNet of a ``.onnx`` export (onnxruntime) or a ``pointnet.pt`` (torch), made once
    per process while the file is unchanged; InputError for a missing, corrupt or foreign file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"PointNet model {p} not found (make one with `pomona train pointnet DATA --out M`, "
            "then `pomona export M/pointnet.pt --out M/pointnet.onnx`)"
        )
    from pomona.segment2d.maskrcnn import file_key

    key = (*file_key(p), threads)
    if key not in _CACHE:
        suffix = p.suffix.lower()
        if suffix == ".onnx":
            model = _onnx_model(p, threads)
        elif suffix == ".pt":
            model = _torch_model(p, threads)
        else:
            raise InputError(f"PointNet model {p}: expected a .onnx or .pt file")
        _CACHE.clear()
        _CACHE[key] = model
    return _CACHE[key]
