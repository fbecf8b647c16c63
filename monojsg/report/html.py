"""``index.html``: one self-contained page (inline CSS, no script, no network) beside a folder of PNGs."""

from __future__ import annotations

import html
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .aggregate import COVERAGE_THRESHOLDS, SetAggregates
from .gallery import GalleryItem
from .plots import reason_category

CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:24px auto;max-width:1280px;
     color:#1b1b1b;padding:0 16px;line-height:1.45}
h1{font-size:1.6em;margin-bottom:0.2em} h2{margin-top:1.6em;border-bottom:1px solid #ddd;padding-bottom:4px}
table{border-collapse:collapse;margin:8px 0 16px 0;font-size:0.9em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right} th{background:#f2f2f2}
td.l,th.l{text-align:left}
img.plot{max-width:100%;border:1px solid #eee}
.gallery{display:flex;flex-wrap:wrap;gap:10px}
figure{margin:0;width:220px;font-size:0.78em} figure img{width:220px;display:block}
figcaption code{font-size:0.95em;display:block;margin-top:2px}
code .nw{white-space:nowrap} code .path{overflow-wrap:anywhere}
code{background:#f5f5f5;padding:1px 3px}
.note{color:#555}
"""


def _e(v: Any) -> str:
    return html.escape(str(v))


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], left: int = 1) -> str:
    th = "".join(f'<th class="{"l" if i < left else ""}">{_e(h)}</th>' for i, h in enumerate(header))
    body = "".join(
        "<tr>" + "".join(f'<td class="{"l" if i < left else ""}">{_e(v)}</td>' for i, v in enumerate(r)) + "</tr>"
        for r in rows
    )
    return f"<table><tr>{th}</tr>{body}</table>"


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def command_html(command: str) -> str:
    """A shell command for a narrow caption: it wraps only between arguments, never inside a flag or
    between a flag and a short value (``--frame-id 000007`` stays on one line); a long path may
    wrap, after a ``/`` where it has one."""
    import shlex

    words = shlex.split(command)
    parts: list[str] = []
    i = 0
    while i < len(words):
        w = words[i]
        nxt = words[i + 1] if i + 1 < len(words) else None
        if w.startswith("-") and nxt is not None and not nxt.startswith("-") and len(nxt) <= 24:
            parts.append(f'<span class="nw">{_e(shlex.quote(w))} {_e(shlex.quote(nxt))}</span>')
            i += 2
            continue
        if w.startswith("-") or len(w) <= 24:
            parts.append(f'<span class="nw">{_e(shlex.quote(w))}</span>')
        else:
            parts.append('<span class="path">' + _e(shlex.quote(w)).replace("/", "/<wbr>") + "</span>")
        i += 1
    return " ".join(parts)


def _gallery(items: list[GalleryItem], empty: str) -> str:
    """The crops with what they do not show themselves: the suspicion reason (the crop carries
    ``#object class depth n=NOC`` and the frame id) and the command that opens the frame."""
    if not items:
        return f'<p class="note">{_e(empty)}</p>'
    figs = []
    for it in items:
        extra = "".join(f"{_e(x)}<br>" for x in it.caption[2:])
        figs.append(
            f'<figure><img src="{_e(it.path)}" alt="{_e(" ".join(it.caption[:2]))}" width="220">'
            f"<figcaption>{extra}<code>{command_html(it.command)}</code></figcaption></figure>"
        )
    return '<div class="gallery">' + "".join(figs) + "</div>"


def write_index(
    out_dir: Path,
    sets: Sequence[SetAggregates],
    roots: Sequence[str],
    plots: dict[str, str],
    galleries: dict[str, list[GalleryItem]],
    changes: dict[str, Any] | None,
    elapsed_s: float,
) -> Path:
    """Write ``out_dir/index.html`` (atomically) from the aggregates, plot paths and gallery items."""
    a = sets[0]
    parts = [f"<h1>monojsg report: {_e(a.name)}" + (f" vs {_e(sets[1].name)}" if len(sets) > 1 else "") + "</h1>"]
    parts.append(
        '<p class="note">Tables: <a href="objects.parquet">objects.parquet</a> (one row per object), '
        '<a href="frames.parquet">frames.parquet</a> (one row per frame, skipped ones included), '
        '<a href="summary.json">summary.json</a> (every number drawn here). Definitions: docs/report.md. '
        f"Built in {elapsed_s:.1f} s.</p>"
    )
    rows = []
    for s, root in zip(sets, roots):
        rows.append([s.name, root, ", ".join(sorted(s.datasets)), s.frames, len(s.skipped), s.objects, s.dontcare,
                     s.noc_samples, s.objects_without_noc])  # fmt: skip
    parts.append("<h2>Shard sets</h2>")
    parts.append(_table(["set", "folder", "dataset", "frames", "skipped", "objects", "DontCare", "NOC samples",
                         "objects without NOC"], rows, left=3))  # fmt: skip
    titles = {
        "class_difficulty": "Objects per class and difficulty",
        "depth": "Depth distribution per class",
        "noc_vs_depth": "NOC samples per object against depth",
        "coverage": "Supervision coverage by depth",
        "mask_vs_box": "Visible-mask area against 2D-box area",
        "skipped": "Skipped frames and their reasons",
    }
    for key, title in titles.items():
        parts.append(f"<h2>{_e(title)}</h2>")
        if key in plots:
            parts.append(f'<img class="plot" src="{_e(plots[key])}" alt="{_e(title)}">')
        if key == "coverage":
            for s in sets:
                cov = s.coverage_table()
                body = [[f"{lo:.0f}–{hi:.0f} m", n, *[_pct(cov[f"share_ge_{t}"][i]) for t in COVERAGE_THRESHOLDS]]
                        for i, (lo, hi, n) in enumerate(zip(cov["bin_lo_m"], cov["bin_hi_m"], cov["objects"])) if n]  # fmt: skip
                parts.append(f"<p><b>{_e(s.name)}</b></p>")
                parts.append(_table(["depth", "objects", *[f"≥ {t} NOC" for t in COVERAGE_THRESHOLDS]], body))
        if key == "skipped":
            if not any(s.skipped for s in sets):
                parts.append('<p class="note">No frame or segment was skipped.</p>')
            for s in sets:
                if s.skipped:
                    body = [[x.get("frame_id") or x.get("segment") or "?", x.get("shard") or x.get("file") or "",
                             reason_category(x.get("reason", "")), x.get("reason", "")] for x in s.skipped[:100]]  # fmt: skip
                    parts.append(f"<p><b>{_e(s.name)}</b>: {len(s.skipped)} skipped"
                                 + (" (first 100 listed; all in frames.parquet)" if len(s.skipped) > 100 else "") + "</p>")  # fmt: skip
                    parts.append(_table(["frame / segment", "shard", "reason (kind)", "reason"], body, left=4))
    if changes is not None:
        parts.append("<h2>Objects whose NOC count changed the most (A − B)</h2>")
        parts.append(
            f"<p>{changes['matched']} objects matched by frame id, object index and class "
            f"({changes['frames_matched']} frames); {changes['changed']} changed their NOC count.</p>"
        )
        if changes["rows"]:
            body = [[r["frame_id"], r["object"], r["class"], f"{r['depth']:.1f}", r["num_noc_a"], r["num_noc_b"],
                     f"{r['delta']:+d}"] for r in changes["rows"][:50]]  # fmt: skip
            parts.append(_table(["frame", "object", "class", "depth (m)", "NOC A", "NOC B", "A − B"], body, left=3))
    for s_i, s in enumerate(sets):
        tag = "" if len(sets) == 1 else f" ({'AB'[s_i]}: {s.name})"
        parts.append(f"<h2>Most suspicious objects{_e(tag)}</h2>")
        parts.append(
            '<p class="note">Near (&lt; 30 m), large (≥ 40 px), unoccluded, untruncated objects with few NOC samples, '
            "or a mean reprojection residual above 0.5 px (suspicion ≥ 1); most suspicious first. "
            "Each crop is labelled with its object index (<code>#i</code>, the label in <code>monojsg viz noc</code>), "
            "class, depth, NOC samples and frame id; below it, the reason it is suspicious and the command that "
            "opens its frame.</p>"
        )
        parts.append(_gallery(galleries.get(f"suspicious{s_i}", []), "No object is suspicious by these rules."))
        parts.append(f"<h2>Random objects{_e(tag)}</h2>")
        parts.append(_gallery(galleries.get(f"random{s_i}", []), "No objects."))
    doc = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>monojsg report: {_e(a.name)}</title><style>{CSS}</style></head><body>\n"
        + "\n".join(parts)
        + "\n</body></html>\n"
    )
    path = out_dir / "index.html"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(doc, encoding="utf-8")
    tmp.replace(path)
    return path
