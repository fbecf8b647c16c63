"""The report's matplotlib figures, drawn from :class:`~monojsg.report.aggregate.SetAggregates`.

Every function takes one or two aggregates (``sets``; the second is ``--compare``) and writes a
PNG; A is drawn solid, B dashed / hatched, so that both sets appear in every plot.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .aggregate import COVERAGE_THRESHOLDS, DEPTH_EDGES, SetAggregates

DPI = 110
CLASS_ORDER = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc")
DIFF_ORDER = ("easy", "moderate", "hard", "ignored", "LEVEL_1", "LEVEL_2")
SET_STYLES = ({"ls": "-", "alpha": 0.9, "hatch": None}, {"ls": "--", "alpha": 0.55, "hatch": "//"})
#: matplotlib colours per class (the viz module's BGR palette, as RGB).
CLASS_COLOURS = {"Car": "#3cc83c", "Van": "#288c28", "Truck": "#286e28", "Pedestrian": "#e63c3c",
                 "Person_sitting": "#aa2828", "Cyclist": "#28a0e6", "Tram": "#1e78aa", "Misc": "#a0a0a0"}  # fmt: skip
THRESHOLD_COLOURS = ("tab:blue", "tab:orange", "tab:red")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=DPI, metadata={"Software": None})
    _plt().close(fig)
    tmp.replace(path)
    return path


def ordered_classes(sets: Sequence[SetAggregates]) -> list[str]:
    seen = {c for s in sets for c in s.classes()}
    return [c for c in CLASS_ORDER if c in seen] + sorted(seen - set(CLASS_ORDER))


def _colour(cls: str) -> str:
    return CLASS_COLOURS.get(cls, "#777777")


def _label(s: SetAggregates, i: int, n: int) -> str:
    return s.name if n == 1 else f"{'AB'[i]}: {s.name}"


def plot_class_difficulty(sets: Sequence[SetAggregates], path: Path) -> Path:
    """Objects per class, stacked by difficulty (one bar per set and class)."""
    plt = _plt()
    classes = ordered_classes(sets)
    diffs = sorted({d for s in sets for (_, d) in s.class_difficulty},
                   key=lambda d: (DIFF_ORDER.index(d) if d in DIFF_ORDER else 99, d))  # fmt: skip
    cmap = plt.get_cmap("viridis", max(len(diffs), 2))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(classes) * len(sets) + 2), 4.0))
    width = 0.8 / len(sets)
    x = np.arange(len(classes))
    for si, s in enumerate(sets):
        bottom = np.zeros(len(classes))
        for di, d in enumerate(diffs):
            v = np.array([s.class_difficulty.get((c, d), 0) for c in classes], dtype=float)
            ax.bar(x + (si - (len(sets) - 1) / 2) * width, v, width * 0.95, bottom=bottom, color=cmap(di),
                   hatch=SET_STYLES[si]["hatch"], edgecolor="white" if si == 0 else "black", lw=0.5,
                   label=d if si == 0 else None)  # fmt: skip
            bottom += v
        for xi, tot in zip(x, bottom):
            ax.text(xi + (si - (len(sets) - 1) / 2) * width, tot, f"{int(tot)}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, classes)
    ax.set_ylabel("objects")
    title = "objects per class and difficulty"
    if len(sets) > 1:
        title += f" (left/plain: A = {sets[0].name}, right/hatched: B = {sets[1].name})"
    ax.set_title(title, fontsize=10)
    ax.legend(title="difficulty", fontsize=8)
    ax.margins(y=0.12)
    fig.tight_layout()
    return _save(fig, path)


def plot_depth_distribution(sets: Sequence[SetAggregates], path: Path) -> Path:
    """Depth histogram (2 m bins) per class; one step line per class and set."""
    plt = _plt()
    classes = ordered_classes(sets)
    fig, ax = plt.subplots(figsize=(8.0, 4.0))
    for si, s in enumerate(sets):
        for c in classes:
            h = s.depth_hist.get(c)
            if h is None or not h.any():
                continue
            ax.stairs(h, DEPTH_EDGES, color=_colour(c), ls=SET_STYLES[si]["ls"], lw=1.6,
                      label=f"{c}" + (f" ({'AB'[si]})" if len(sets) > 1 else ""))  # fmt: skip
    ax.set_xlabel("depth z (m), 2 m bins (≥ 100 m in the last bin)")
    ax.set_ylabel("objects")
    ax.set_title("depth distribution per class" + _ab_note(sets), fontsize=10)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


def _ab_note(sets: Sequence[SetAggregates]) -> str:
    return f" (solid: A = {sets[0].name}, dashed: B = {sets[1].name})" if len(sets) > 1 else ""


def plot_noc_vs_depth(sets: Sequence[SetAggregates], path: Path) -> Path:
    """NOC samples per object against depth: median and 10–90 % band per 5 m bin, a panel per class."""
    plt = _plt()
    classes = ordered_classes(sets) or ["(none)"]
    cols = min(3, len(classes))
    rows = (len(classes) + cols - 1) // cols
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False, sharex=True, sharey=True)
    for ax in axes.ravel()[len(classes) :]:
        ax.axis("off")
    for ax, c in zip(axes.ravel(), classes):
        for si, s in enumerate(sets):
            q = s.noc_quantiles(c)
            if not q["depth_m"]:
                continue
            d = np.array(q["depth_m"])
            lo, med, hi = (np.maximum(np.array(q[k]), 0.5) for k in ("q10", "q50", "q90"))  # log axis: 0 → 0.5
            ax.fill_between(d, lo, hi, color=_colour(c), alpha=0.25 if si == 0 else 0.12,
                            hatch=SET_STYLES[si]["hatch"], lw=0)  # fmt: skip
            ax.plot(d, med, color=_colour(c), ls=SET_STYLES[si]["ls"], marker="o", ms=3,
                    label=("median, 10–90 %" if len(sets) == 1 else f"{'AB'[si]}: {s.name}"))  # fmt: skip
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_title(c, fontsize=9)
        ax.set_xlabel("depth (m)", fontsize=8)
        ax.set_ylabel("NOC samples per object", fontsize=8)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle("NOC samples per object against depth (0 drawn at 0.5)" + _ab_note(sets), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_coverage(sets: Sequence[SetAggregates], path: Path) -> Path:
    """Share of objects with ≥ 1, ≥ 10, ≥ 50 NOC samples per 10 m depth bin (all classes but DontCare)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9.0, 4.2))
    counts = []
    for si, s in enumerate(sets):
        cov = s.coverage_table()
        centres = (np.array(cov["bin_lo_m"]) + np.array(cov["bin_hi_m"])) / 2
        n = np.array(cov["objects"])
        counts.append(n)
        ok = n > 0
        for t, thr in enumerate(COVERAGE_THRESHOLDS):
            share = np.array([np.nan if v is None else v for v in cov[f"share_ge_{thr}"]], dtype=float)
            ax.plot(centres[ok], 100 * share[ok], color=THRESHOLD_COLOURS[t], ls=SET_STYLES[si]["ls"], marker="o",
                    ms=4, label=f"≥ {thr} NOC" + (f" ({'AB'[si]})" if len(sets) > 1 else ""))  # fmt: skip
    for b, x in enumerate(centres):
        ns = [int(n[b]) for n in counts]
        if any(ns):
            ax.annotate("n=" + " / ".join(str(k) for k in ns), (x, 103), ha="center", fontsize=7, color="0.35")
    ax.set_ylim(-3, 110)
    ax.set_xlim(0, 100)
    ax.set_xticks(np.arange(0, 101, 10))
    ns_note = "n = objects in the bin" + (" (A / B)" if len(sets) > 1 else "")
    ax.set_xlabel(f"depth bin (m, 10 m wide; {ns_note})")
    ax.set_ylabel("objects with at least that many NOC samples (%)", fontsize=9)
    ax.set_title("supervision coverage" + _ab_note(sets), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    return _save(fig, path)


def plot_mask_vs_box(sets: Sequence[SetAggregates], path: Path) -> Path:
    """Visible-mask area against 2D-box area (a uniform sample of objects), log–log, with y = x."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 5.0))
    markers = ("o", "x")
    lo, hi = np.inf, 1.0
    for si, s in enumerate(sets):
        rows = s.scatter.cols
        if not rows:
            continue
        box = np.maximum(rows["box2d_area"].astype(float), 1.0)
        mask = np.maximum(rows["mask_area"].astype(float), 1.0)  # 0 drawn at 1 px
        lo, hi = min(lo, box.min(), mask.min()), max(hi, box.max(), mask.max())
        for c in sorted(set(rows["class"].tolist())):
            sel = rows["class"] == c
            ax.scatter(box[sel], mask[sel], s=10, marker=markers[si], color=_colour(c), alpha=0.6 if si == 0 else 0.4,
                       label=f"{c}" + (f" ({'AB'[si]})" if len(sets) > 1 else ""))  # fmt: skip
    if np.isfinite(lo):
        ax.plot([lo, hi], [lo, hi], color="0.4", lw=1, ls=":", label="mask = box")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("2D box area (px²)")
    ax.set_ylabel("visible mask area (px², 0 drawn at 1)")
    ax.set_title("mask area against 2D-box area" + (" (o: A, x: B)" if len(sets) > 1 else ""), fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


def reason_category(reason: str) -> str:
    """A skipped frame's reason without its file path, line and numbers (for counting)."""
    r = re.sub(r"^\S+?(:\d+)?: ", "", str(reason).strip())
    r = re.sub(r"\d+(\.\d+)?", "N", r)
    return r[:90] + ("…" if len(r) > 90 else "")


def plot_skipped(sets: Sequence[SetAggregates], path: Path) -> Path | None:
    """Skipped frames (or segments) per reason; None when no set skipped anything."""
    if not any(s.skipped for s in sets):
        return None
    plt = _plt()
    counts = [Counter(reason_category(x.get("reason", "")) for x in s.skipped) for s in sets]
    reasons = sorted(set().union(*counts), key=lambda r: -sum(c[r] for c in counts))[:15]
    fig, ax = plt.subplots(figsize=(9.0, 0.45 * len(reasons) + 1.5))
    h = 0.8 / len(sets)
    y = np.arange(len(reasons))
    for si, (s, c) in enumerate(zip(sets, counts)):
        ax.barh(y + si * h, [c[r] for r in reasons], h, hatch=SET_STYLES[si]["hatch"], color="tab:red",
                alpha=0.8 if si == 0 else 0.45, label=_label(s, si, len(sets)))  # fmt: skip
    ax.set_yticks(y + (len(sets) - 1) * h / 2, reasons, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("skipped frames / segments")
    ax.set_title("skipped input and why", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


PLOTS = (
    ("class_difficulty", "Objects per class and difficulty", plot_class_difficulty),
    ("depth", "Depth distribution per class", plot_depth_distribution),
    ("noc_vs_depth", "NOC samples per object against depth", plot_noc_vs_depth),
    ("coverage", "Supervision coverage by depth", plot_coverage),
    ("mask_vs_box", "Visible-mask area against 2D-box area", plot_mask_vs_box),
    ("skipped", "Skipped frames and their reasons", plot_skipped),
)
