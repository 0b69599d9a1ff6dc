"""An HTML report a grower can read: counts, sizes, EU size bands, the overlays and a table.

Self-contained except for the pictures, which it links by relative path (so the report and its
``overlays/`` folder can be zipped and sent together).
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from pomona import __version__
from pomona.grading import grade, grade_std
from pomona.io.atomic import write_text_atomic
from pomona.records import FruitRecord, one_per_fruit

CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
h1{margin-bottom:0}.sub{color:#666;margin-top:.2em}
.cards{display:flex;gap:1em;flex-wrap:wrap}.card{background:#f4f6f0;border-radius:8px;
padding:.8em 1.2em}.card b{font-size:1.6em;display:block}
table{border-collapse:collapse;margin:1em 0}td,th{padding:.25em .6em;border-bottom:1px solid #ddd;
text-align:right}th{background:#eef}td:first-child,th:first-child{text-align:left}
.grid{display:flex;flex-wrap:wrap;gap:8px}.grid figure{margin:0}.grid img{max-width:380px}
figcaption{font-size:.85em;color:#555}
"""


def png_data_uri(fig) -> str:
    """A matplotlib figure as a ``data:image/png;base64,...`` URI (for an inline ``<img>``);
    closes the figure."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _histogram_png(diameters_mm: np.ndarray) -> str:
    """A size histogram as a base64 PNG data URI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3), dpi=100)
    if len(diameters_mm):
        lo = min(50.0, float(np.floor(diameters_mm.min() / 5) * 5))
        hi = max(100.0, float(np.ceil(diameters_mm.max() / 5) * 5))
        ax.hist(diameters_mm, bins=np.arange(lo, hi + 5, 5), color="#b5302a", edgecolor="white")
    ax.axvline(60, color="k", ls="--", lw=1)
    ax.text(60.5, ax.get_ylim()[1] * 0.9, "EU minimum 60 mm", fontsize=8)
    ax.set_xlabel("maximum cross-section diameter (mm)")
    ax.set_ylabel("fruits")
    fig.tight_layout()
    return png_data_uri(fig)


def html_table(rows: list[list], header: list[str]) -> str:
    """An HTML table of ``rows`` under ``header``, every cell escaped."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _num(value, spec: str) -> str:
    """A number for the table; '?' for a missing or non-finite one (JSON null)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "?"
    return format(v, spec) if np.isfinite(v) else "?"


def _cards(fruits: list[FruitRecord], sized: list[FruitRecord], n_frames: int, tracked: bool):
    """The summary cards (name, value) and the line under the title."""
    d = np.array([f.diameter * 1000 for f in sized], dtype=float)
    cards = [
        ("fruits" if n_frames <= 1 else "fruit detections (per frame)", len(fruits)),
        ("frames", n_frames),
        ("median diameter", f"{np.median(d):.1f} mm" if len(d) else "–"),
        ("at or above 60 mm", f"{(d >= 60).mean():.0%}" if len(d) else "–"),
    ]
    if tracked:
        cards.insert(1, ("distinct fruits (tracked across frames)", len(sized)))
        sub = (
            " · a fruit seen in several frames is one track, its size fused over them (x N on"
            " the overlays); sizes and bands count each distinct fruit once"
        )
    elif n_frames > 1:
        sub = " · a fruit seen in several frames is counted in each: frames are measured one by one"
    else:
        sub = ""
    return cards, sub


def _overlays(overlays: list[str]) -> list[str]:
    """The frames' overlays as a grid of linked pictures (nothing without any)."""
    if not overlays:
        return []
    parts = ["<h2>Frames</h2><div class='grid'>"]
    for o in overlays:
        e = html.escape(o)
        parts.append(
            f"<figure><a href='{e}'><img src='{e}' loading='lazy'></a>"
            f"<figcaption>{html.escape(Path(o).stem)}</figcaption></figure>"
        )
    parts.append("</div>")
    return parts


def _fruit_table(fruits: list[FruitRecord]) -> str:
    """One row per record: frame, id, track, views, diameter, EU class, centre, score,
    visible share, method."""
    rows = [
        [
            "" if f.frame is None else f.frame,
            f.id,
            "" if f.track is None else f.track,
            "" if f.track is None else f.views,
            f"{_num(f.diameter * 1000, '.1f')} ± {_num(f.diameter_std * 1000, '.1f')}",
            f.size_class,
            " ".join(_num(c, ".3f") for c in f.center),
            _num(f.score, ".2f"),
            _num(f.visible_fraction, ".2f"),
            f.method,
        ]
        for f in fruits
    ]
    header = ["frame", "id", "track", "views", "diameter (mm)", "EU class", "centre (m)"]
    return html_table(rows, [*header, "score", "visible", "method"])


def write_report(
    path: str | Path,
    fruits: list[FruitRecord],
    *,
    n_frames: int,
    overlays: list[str] = (),
    metrics_table: list[list] | None = None,
    pr_curve: str | None = None,
    title: str = "pomona report",
    notes: list[str] = (),
) -> None:
    """Write the HTML report.

    Args:
        path: the ``report.html`` to write (atomically).
        fruits: the run's fruit records.
        n_frames: frames processed.
        overlays: image paths relative to the report's folder.
        metrics_table: optional evaluation rows ``[name, value, ...]``.
        pr_curve: optional path (relative) of a precision-recall PNG.
        notes: paragraphs under the size bands.
    """
    tracked = n_frames > 1 and bool(fruits) and all(f.track is not None for f in fruits)
    sized = one_per_fruit(fruits) if tracked else fruits
    d = np.array([f.diameter * 1000 for f in sized], dtype=float)
    sd = grade_std(d, [f.diameter_std * 1000 for f in sized])
    cards, sub = _cards(fruits, sized, n_frames, tracked)
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>",
        f"<p class='sub'>pomona {__version__}{html.escape(sub)}</p>",
        "<div class='cards'>"
        + "".join(f"<div class='card'><b>{v}</b>{html.escape(k)}</div>" for k, v in cards)
        + "</div>",
        "<h2>Sizes</h2>",
        f"<img alt='size histogram' src='{_histogram_png(d)}'>",
        "<h3>EU size bands</h3>",
        html_table(
            [[k, f"{v} ± {sd[k]:.1f}"] for k, v in grade(d).items()],
            ["band (mm)", "fruits (± std)"],
        ),
    ]
    parts += [f"<p>{html.escape(n)}</p>" for n in notes]
    if metrics_table:
        parts += [
            "<h2>Accuracy against truth</h2>",
            html_table(metrics_table[1:], metrics_table[0]),
        ]
        if pr_curve:
            parts.append(f"<img alt='precision-recall curve' src='{html.escape(pr_curve)}'>")
    parts += _overlays(overlays)
    parts += ["<h2>Fruits</h2>", _fruit_table(fruits), "</body></html>"]
    write_text_atomic(path, "\n".join(parts))
