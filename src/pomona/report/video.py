"""Pictures and the HTML report of a video run: keyframes with the fruit masks and each fruit's
fitted sphere reprojected, the camera path, the size distribution with the EU class bounds."""

from __future__ import annotations

import html
from pathlib import Path

import cv2
import numpy as np

from pomona import __version__
from pomona.grading import BAND_MM, EU_MIN_DIAMETER_MM, TOP_MM, grade, grade_std
from pomona.io.atomic import write_bytes_atomic, write_text_atomic
from pomona.io.video_outputs import sphere_limb
from pomona.report.html import CSS, html_table, png_data_uri
from pomona.video.frames import read_rgb
from pomona.video.result import VideoResult
from pomona.video.undistort import undistorter

_CSS = (
    CSS
    + """
.warn{background:#fde8e4;padding:.6em 1em;border-radius:6px}.grid img{max-width:580px}
"""
)

MASK_RGB = (255, 255, 0)
SPHERE_RGB = (255, 0, 255)


def _encode_jpeg(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 88]
    )
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise RuntimeError("JPEG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


def draw_keyframe(result: VideoResult, k: int, image: np.ndarray) -> np.ndarray:
    """Keyframe ``k`` (index into the keyframes), undistorted like the masks, with its instances'
    outlines (yellow) and every fruit's sphere reprojected (magenta, with its diameter in mm, or
    its number without a metric scale). A frame under 1000 px wide is enlarged by a whole factor
    first so that the labels stay legible."""
    kf, rec = result.keyframes, result.reconstruction
    name, f = kf.names[k], kf.files[k]
    img = undistorter(rec).image(np.ascontiguousarray(image))
    up = int(np.ceil(1000 / img.shape[1])) if img.shape[1] < 1000 else 1
    if up > 1:
        img = cv2.resize(img, None, fx=up, fy=up, interpolation=cv2.INTER_LINEAR)
    th = max(1, round(max(img.shape[:2]) / 900))
    for inst in result.instances.get(name, ()):
        cs, _ = cv2.findContours(
            inst.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE
        )
        cv2.drawContours(img, [c * up for c in cs], -1, MASK_RGB, th)
    if f not in rec.cam_from_world:
        return img
    scale = max(0.4, max(img.shape[:2]) / 2600)
    metric = result.scale.world_from_model is not None
    P = rec.cam_from_world[f]
    for r in result.records:
        xc = sphere_limb(r.center, r.radius, P) @ P[:, :3].T + P[:, 3]
        if not len(xc) or not (xc[:, 2] > 0).all():
            continue
        uv = up * (rec.intrinsics.project(xc) + 0.5) - 0.5
        cv2.polylines(img, [np.round(uv).astype(np.int32)], True, SPHERE_RGB, th, cv2.LINE_AA)
        text = f"{r.diameter * 1000:.0f}" if metric else f"#{r.id}"
        org = (int(uv[:, 0].min()), max(int(uv[:, 1].min()) - 3, 12))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), th + 2, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, SPHERE_RGB, th, cv2.LINE_AA)
    return img


def write_overlays(folder: Path, result: VideoResult, most: int = 12) -> list[Path]:
    """Up to ``most`` keyframes, evenly spread, drawn by :func:`draw_keyframe` as JPEGs."""
    kf = result.keyframes
    n = len(kf.names)
    picks = sorted(set(np.linspace(0, n - 1, min(most, n)).round().astype(int).tolist()))
    paths = []
    for k in picks:
        img = draw_keyframe(result, k, read_rgb(kf.image_dir / kf.files[k]))
        p = folder / f"{kf.names[k]}.jpg"
        _encode_jpeg(p, img)
        paths.append(p)
    return paths


def _histogram(d_mm: np.ndarray) -> str:
    """Size histogram in 5 mm bands with the EU class bounds drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3), dpi=100)
    lo = min(EU_MIN_DIAMETER_MM - 15, float(np.floor(d_mm.min() / 5) * 5)) if len(d_mm) else 45
    hi = max(TOP_MM + 10, float(np.ceil(d_mm.max() / 5) * 5)) if len(d_mm) else 100
    if len(d_mm):
        ax.hist(d_mm, bins=np.arange(lo, hi + 5, 5), color="#b5302a", edgecolor="white")
    for b in np.arange(EU_MIN_DIAMETER_MM, TOP_MM + 1, BAND_MM):
        ax.axvline(b, color="k", ls=":" if b > EU_MIN_DIAMETER_MM else "--", lw=0.8)
    ax.text(EU_MIN_DIAMETER_MM + 0.5, ax.get_ylim()[1] * 0.9, "EU min", fontsize=8)
    ax.set_xlabel("maximum cross-section diameter (mm); dotted: EU 5 mm classes")
    ax.set_ylabel("fruits")
    fig.tight_layout()
    return png_data_uri(fig)


def _camera_path(result: VideoResult) -> str:
    """Top view (x, y of the world frame) of the keyframe cameras and the fruits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = result.reconstruction
    c = rec.centers()
    fig, ax = plt.subplots(figsize=(5, 4), dpi=100)
    ax.plot(c[:, 0], c[:, 1], "-o", ms=3, color="#2a5db5", label="keyframe cameras")
    if result.records:
        f = np.array([r.center for r in result.records])
        ax.scatter(f[:, 0], f[:, 1], s=14, color="#b5302a", label="fruits")
    ax.set_aspect("equal", adjustable="datalim")
    unit = "m" if result.scale.world_from_model is not None else "model units"
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return png_data_uri(fig)


def _cards(result: VideoResult, d_mm: np.ndarray) -> str:
    kf, rec, sc = result.keyframes, result.reconstruction, result.scale
    scale = (
        f"{sc.source}, ±{100 * sc.relative_std:.2f} %"
        if sc.relative_std is not None
        else "none: model units"
    )
    cards = [
        ("fruits counted (each once)", len(result.records)),
        ("seen but not sized (few keyframes, uncertain)", result.unsized),
        ("seen in one keyframe only", result.single_view),
        (
            "keyframes registered / chosen / frames",
            f"{rec.n_registered} / {len(kf.names)} / {kf.n_frames}",
        ),
        ("median diameter", f"{np.median(d_mm):.1f} mm" if len(d_mm) else "–"),
        ("metric scale", scale),
    ]
    return (
        "<div class='cards'>"
        + "".join(
            f"<div class='card'><b>{html.escape(str(v))}</b>{html.escape(k)}</div>"
            for k, v in cards
        )
        + "</div>"
    )


def write_video_report(path: Path, result: VideoResult, overlays: list[str], title: str) -> None:
    """Write ``report.html`` for a video run (atomically)."""
    metric = result.scale.world_from_model is not None
    d_mm = np.array([r.diameter * 1000 for r in result.records]) if metric else np.zeros(0)
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>",
        f"<p class='sub'>pomona {__version__} · video road · {html.escape(result.camera_note)}</p>",
    ]
    if result.scale.warning:
        parts.append(f"<p class='warn'>{html.escape(result.scale.warning)}</p>")
    parts.append(_cards(result, d_mm))
    if metric:
        bands = grade(d_mm)
        sd = grade_std(d_mm, [r.diameter_std * 1000 for r in result.records])
        parts += [
            "<h2>Sizes</h2>",
            f"<img src='{_histogram(d_mm)}' alt='size histogram'>",
            html_table(
                [[k, f"{v} ± {sd[k]:.1f}"] for k, v in bands.items()],
                ["EU size class (mm)", "fruits (± std)"],
            ),
        ]
    parts += [
        "<h2>Keyframes</h2><p>Yellow: the fruit masks; magenta: each fruit's fitted sphere "
        "reprojected, with its diameter in mm.</p><div class='grid'>",
        *(
            f"<figure><img src='{html.escape(o)}'><figcaption>{html.escape(Path(o).stem)}"
            "</figcaption></figure>"
            for o in overlays
        ),
        "</div><h2>Camera path</h2>",
        f"<img src='{_camera_path(result)}' alt='camera path'>",
        "<h2>Time per stage</h2>",
        html_table(
            [
                [k, f"{v:.1f}", "reused" if k in result.reused else ""]
                for k, v in result.times.items()
            ],
            ["stage", "seconds", ""],
        ),
    ]
    if result.records:
        unit = "mm" if metric else "model units"
        f = 1000 if metric else 1
        rows = [
            [
                r.id,
                f"{r.diameter * f:.1f} ± {r.diameter_std * f:.1f}",
                r.size_class if metric else "",
                r.views,
                ", ".join(f"{v:.3f}" for v in r.center),
                r.method,
            ]
            for r in result.records
        ]
        parts += [
            "<h2>Fruits</h2>",
            html_table(
                rows, ["#", f"diameter ({unit})", "class", "keyframes", "centre (world)", "method"]
            ),
        ]
    parts.append("</body></html>")
    write_text_atomic(path, "\n".join(parts))
