"""``OUT/orchard.html``: an orchard's totals, its size distribution per block and over the
orchard, the growth of that distribution over the recording dates, the trees ranked and the
trees that failed.

Self-contained (figures inline); the same table and stylesheet as the per-tree reports
(:func:`pomona.report.html.html_table`, :data:`pomona.report.html.CSS`). With several dates the
totals, blocks and ranking take each tree's latest recording (a fruit recorded twice is one
fruit), and the growth section every date.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pomona import __version__
from pomona.grading import EU_MIN_DIAMETER_MM, grade, size_classes
from pomona.io.atomic import write_text_atomic
from pomona.orchard.outputs import TreeRow, band_edges
from pomona.orchard.outputs import all_diameters_mm as _diams
from pomona.report.html import CSS, html_table, png_data_uri

__all__ = ["latest_rows", "write_orchard_report"]

RANKED = 100


def latest_rows(rows: Sequence[TreeRow]) -> list[TreeRow]:
    """Each tree's latest complete recording (by date; a tree without dates: its row)."""
    best: dict[str, TreeRow] = {}
    for r in rows:
        if not r.ok:
            continue
        prev = best.get(r.spec.tree)
        if prev is None or (r.spec.date or "") > (prev.spec.date or ""):
            best[r.spec.tree] = r
    return list(best.values())


def _axes(figsize=(7.5, 3.2)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=figsize, dpi=100)


def _size_figure(groups: dict[str, np.ndarray], edges: np.ndarray, shares: bool) -> str:
    """Fruits (or their share) per 5 mm band, one outline per group over the orchard's bars."""
    fig, ax = _axes()
    every = np.concatenate(list(groups.values())) if groups else np.zeros(0)
    if not shares and len(every):
        ax.hist(every, bins=edges, color="#d9b8b5", edgecolor="white", label="orchard")
    for name, d in groups.items():
        if len(d):
            w = np.full(len(d), 100.0 / len(d)) if shares else None
            ax.hist(d, bins=edges, weights=w, histtype="step", lw=1.8, label=name)
    ax.axvline(EU_MIN_DIAMETER_MM, color="k", ls="--", lw=1)
    ax.set_xlabel("maximum cross-section diameter (mm), 5 mm bands")
    ax.set_ylabel("share of fruits (%)" if shares else "fruits")
    if groups:
        ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return png_data_uri(fig)


def _pct(d: np.ndarray) -> str:
    return f"{(d >= EU_MIN_DIAMETER_MM).mean():.0%}" if len(d) else "–"


def _mean_sd(d: np.ndarray) -> str:
    if not len(d):
        return "–"
    return f"{d.mean():.1f} ± {d.std(ddof=1):.1f}" if len(d) > 1 else f"{d.mean():.1f}"


def _cards(rows: Sequence[TreeRow], latest: list[TreeRow]) -> str:
    d = _diams(latest)
    n_trees = len({r.spec.tree for r in rows})
    cards = [
        ("trees", n_trees),
        ("recordings complete", sum(r.ok for r in rows)),
        ("failed", sum(not r.ok for r in rows)),
        ("fruits", len(d)),
        ("fruits per tree", f"{len(d) / len(latest):.1f}" if latest else "–"),
        ("mean diameter (mm)", f"{d.mean():.1f}" if len(d) else "–"),
        (f"at or above {EU_MIN_DIAMETER_MM:.0f} mm", _pct(d)),
    ]
    body = "".join(f"<div class='card'><b>{v}</b>{html.escape(k)}</div>" for k, v in cards)
    return f"<div class='cards'>{body}</div>"


def _blocks(latest: list[TreeRow]) -> dict[str, list[TreeRow]]:
    out: dict[str, list[TreeRow]] = {}
    for r in sorted(latest, key=lambda r: r.spec.block):
        out.setdefault(r.spec.block or "(no block)", []).append(r)
    return out


def _sizes_section(latest: list[TreeRow], edges: np.ndarray) -> list[str]:
    blocks = _blocks(latest)
    diams = {b: _diams(rs) for b, rs in blocks.items()}
    groups = {f"block {b}": d for b, d in diams.items()}
    summary = [
        [b, len(rs), len(d := diams[b]), f"{len(d) / len(rs):.1f}", _mean_sd(d), _pct(d)]
        for b, rs in blocks.items()
    ]
    classes = size_classes()
    graded = {b: grade(d) for b, d in diams.items()}
    every = grade(_diams(latest))
    eu = [[c, every[c], *(graded[b][c] for b in blocks)] for c in classes]
    return [
        "<h2>Sizes over the orchard and per block</h2>",
        f"<img alt='size distribution per block' src='{_size_figure(groups, edges, False)}'>",
        html_table(
            summary,
            [
                "block",
                "trees",
                "fruits",
                "per tree",
                "diameter (mm)",
                f"≥ {EU_MIN_DIAMETER_MM:.0f} mm",
            ],
        ),
        "<h3>EU size classes</h3>",
        html_table(eu, ["class (mm)", "orchard", *(f"block {b}" for b in blocks)]),
    ]


def _growth_section(rows: Sequence[TreeRow], edges: np.ndarray) -> list[str]:
    by_date: dict[str, list[TreeRow]] = {}
    for r in sorted(rows, key=lambda r: r.spec.date or ""):
        if r.ok and r.spec.date:
            by_date.setdefault(r.spec.date, []).append(r)
    if len(by_date) < 2:
        return []
    groups = {d: _diams(rs) for d, rs in by_date.items()}
    table = [
        [
            date,
            len(rs),
            len(d := groups[date]),
            _mean_sd(d),
            f"{np.median(d):.1f}" if len(d) else "–",
            _pct(d),
        ]
        for date, rs in by_date.items()
    ]
    return [
        "<h2>Growth over the season</h2>",
        "<p>The size distribution on each recording date (share of that date's fruits per 5 mm "
        "band), every tree recorded that day.</p>",
        f"<img alt='size distribution per date' src='{_size_figure(groups, edges, True)}'>",
        html_table(
            table,
            [
                "date",
                "trees",
                "fruits",
                "diameter (mm)",
                "median (mm)",
                f"≥ {EU_MIN_DIAMETER_MM:.0f} mm",
            ],
        ),
    ]


def _ranked(latest: list[TreeRow]) -> list[str]:
    ranked = sorted(latest, key=lambda r: (-len(r.outcome.fruits), r.spec.tree))
    rows = [
        [
            i + 1,
            r.spec.tree,
            r.spec.row,
            r.spec.block,
            r.spec.date or "",
            len(r.outcome.fruits),
            _mean_sd(r.diameters_mm),
            _pct(r.diameters_mm),
            r.outcome.status,
            f"{r.outcome.seconds:.1f}",
        ]
        for i, r in enumerate(ranked[:RANKED])
    ]
    head = ["rank", "tree", "row", "block", "date", "fruits", "diameter (mm)"]
    more = f" (the first {RANKED}; all in orchard.csv)" if len(ranked) > RANKED else ""
    return [
        f"<h2>Trees by fruit count{more}</h2>",
        html_table(rows, [*head, f"≥ {EU_MIN_DIAMETER_MM:.0f} mm", "status", "run (s)"]),
    ]


def _failed(rows: Sequence[TreeRow]) -> list[str]:
    bad = [
        [r.spec.tree, r.spec.date or "", str(r.spec.path), r.outcome.error]
        for r in rows
        if not r.ok
    ]
    if not bad:
        return []
    return [
        f"<h2>Failed trees ({len(bad)})</h2>",
        "<p>Run <code>pomona batch</code> again once the cause is fixed: only these trees run.</p>",
        html_table(bad, ["tree", "date", "path", "error"]),
    ]


def write_orchard_report(
    path: str | Path, rows: Sequence[TreeRow], title: str = "pomona: orchard"
) -> None:
    """Write the orchard's HTML report (module docstring) to ``path``, atomically."""
    latest = latest_rows(rows)
    edges = band_edges(_diams([r for r in rows if r.ok]))
    dates = sorted({r.spec.date for r in rows if r.spec.date})
    sub = f"pomona {__version__} · {len(rows)} recordings"
    if dates:
        sub += f" on {len(dates)} date(s), {dates[0]} to {dates[-1]}"
    sub += " · sizes are each distinct fruit's maximum cross-section diameter"
    if len(dates) > 1:
        sub += "; totals, blocks and ranking take each tree's latest recording"
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>",
        f"<p class='sub'>{html.escape(sub)}</p>",
        _cards(rows, latest),
        *_sizes_section(latest, edges),
        *_growth_section(rows, edges),
        *_ranked(latest),
        *_failed(rows),
        "<p class='sub'>Tables: orchard.csv (one row per tree and date), fruits.csv (every "
        "fruit); each tree's own report: trees/TREE/report.html.</p></body></html>",
    ]
    write_text_atomic(path, "\n".join(parts))
