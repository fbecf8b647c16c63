"""Bounded-memory aggregates of the objects table: what the report's plots and galleries draw.

Everything here has a size fixed by its bins and sample sizes, never by the number of frames:
counters per (class, difficulty), histograms on fixed depth bins, exact NOC-count distributions
per (class, depth bin) as value counters (bounded by the largest count, not by the objects),
bottom-k samples by a seeded random key (a uniform sample, vectorised), top-k by suspicion.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

#: Depth histogram bins (m): 2 m wide up to 100 m (beyond goes in the last bin).
DEPTH_EDGES = np.arange(0.0, 102.0, 2.0)
#: Depth bins of the NOC-per-object quantile curves (m).
NOC_DEPTH_EDGES = np.arange(0.0, 105.0, 5.0)
#: Depth bins of the coverage plot (m) and its NOC thresholds (the issue's ≥ 1, ≥ 10, ≥ 50).
COVERAGE_EDGES = np.arange(0.0, 110.0, 10.0)
COVERAGE_THRESHOLDS = (1, 10, 50)
SCATTER_SAMPLE = 4000
GALLERY_SIZE = 24
CHANGED_SIZE = 200

#: Columns of the objects table a gallery entry keeps.
GALLERY_FIELDS = ("frame_id", "shard", "frame_index", "object", "class", "depth", "num_noc",
                  "box2d_height", "reproj_residual_px", "suspicion", "suspicion_reason", "difficulty")  # fmt: skip


def depth_bin(depth: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Bin index of each depth: ``[edges[i], edges[i + 1])``; beyond the last edge → the last bin, < 0 → 0."""
    return np.clip(np.searchsorted(edges, depth, side="right") - 1, 0, len(edges) - 2)


class BottomK:
    """The ``k`` rows with the smallest keys seen so far (rows are dicts of numpy columns)."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.keys = np.zeros(0)
        self.cols: dict[str, np.ndarray] = {}

    def add(self, keys: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        if not len(keys):
            return
        keys = np.concatenate([self.keys, keys])
        merged = {n: np.concatenate([self.cols[n], np.asarray(v)]) if n in self.cols else np.asarray(v)
                  for n, v in cols.items()}  # fmt: skip
        if len(keys) > self.k:
            # stable order (key, arrival) so that equal keys keep the earliest rows
            keep = np.sort(np.lexsort((np.arange(len(keys)), keys))[: self.k])
            keys = keys[keep]
            merged = {n: v[keep] for n, v in merged.items()}
        self.keys, self.cols = keys, merged

    def rows(self) -> list[dict[str, Any]]:
        order = np.lexsort((np.arange(len(self.keys)), self.keys))
        return [{n: _py(v[i]) for n, v in self.cols.items()} for i in order]


def _py(v):
    return v.item() if isinstance(v, np.generic) else v


@dataclass
class SetAggregates:
    """What one shard set contributes to the report (bounded; see the module docstring)."""

    name: str
    seed: int = 0
    frames: int = 0
    objects: int = 0
    dontcare: int = 0
    noc_samples: int = 0
    objects_without_noc: int = 0
    class_difficulty: Counter = field(default_factory=Counter)
    depth_hist: dict[str, np.ndarray] = field(default_factory=dict)
    noc_by_depth: dict[str, dict[int, Counter]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(Counter)))
    coverage: dict[str, np.ndarray] = field(default_factory=dict)  # class → [bins, 1 + thresholds]
    skipped: list[dict] = field(default_factory=list)
    datasets: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self.scatter = BottomK(SCATTER_SAMPLE)
        self.random = BottomK(GALLERY_SIZE)
        self.suspicious = BottomK(GALLERY_SIZE)

    def add(self, objects: pa.Table, frames: pa.Table) -> None:
        """Fold one row group's ``objects`` / ``frames`` tables in."""
        self.frames += frames.num_rows
        for d, c in Counter(frames.column("dataset").to_pylist()).items():
            self.datasets[d] += c
        cls_all = objects.column("class").to_numpy(zero_copy_only=False).astype(object)
        care = cls_all != "DontCare"
        self.dontcare += int((~care).sum())
        col = {n: objects.column(n).to_numpy(zero_copy_only=False) for n in
               ("depth", "num_noc", "box2d_area", "mask_area", "suspicion")}  # fmt: skip
        cls = cls_all[care]
        depth = col["depth"][care].astype(np.float64)
        n = col["num_noc"][care].astype(np.int64)
        self.objects += len(cls)
        self.noc_samples += int(n.sum())
        self.objects_without_noc += int((n == 0).sum())
        diff = objects.column("difficulty").to_numpy(zero_copy_only=False).astype(object)[care]
        for (c, d), k in Counter(zip(cls.tolist(), diff.tolist())).items():
            self.class_difficulty[(c, d)] += k
        db = depth_bin(depth, DEPTH_EDGES)
        nb = depth_bin(depth, NOC_DEPTH_EDGES)
        cb = depth_bin(depth, COVERAGE_EDGES)
        for c in np.unique(cls):
            sel = cls == c
            h = self.depth_hist.setdefault(c, np.zeros(len(DEPTH_EDGES) - 1, np.int64))
            h += np.bincount(db[sel], minlength=len(h))
            cov = self.coverage.setdefault(c, np.zeros((len(COVERAGE_EDGES) - 1, 1 + len(COVERAGE_THRESHOLDS)), np.int64))
            cov[:, 0] += np.bincount(cb[sel], minlength=len(cov))
            for t, thr in enumerate(COVERAGE_THRESHOLDS):
                cov[:, 1 + t] += np.bincount(cb[sel & (n >= thr)], minlength=len(cov))
            pairs, counts = np.unique(np.stack([nb[sel], n[sel]], -1), axis=0, return_counts=True)
            per = self.noc_by_depth[c]
            for (b, v), k in zip(pairs.tolist(), counts.tolist()):
                per[b][v] += k
        keep = np.flatnonzero(care)
        self.scatter.add(
            self._rng.random(len(keep)),
            {"class": cls, "box2d_area": col["box2d_area"][care], "mask_area": col["mask_area"][care]},
        )
        g = {f: objects.column(f).to_numpy(zero_copy_only=False)[keep] for f in GALLERY_FIELDS}
        self.random.add(self._rng.random(len(keep)), g)
        s = col["suspicion"][care]
        hit = s >= 1.0
        self.suspicious.add(-s[hit], {f: v[hit] for f, v in g.items()})

    # --- derived numbers (what the plots draw) -------------------------------------------------

    def classes(self) -> list[str]:
        return sorted(self.depth_hist)

    def coverage_table(self, cls: str | None = None) -> dict[str, list]:
        """Coverage per 10 m bin: ``objects`` and the share with ≥ t NOC samples (all classes or one)."""
        mats = [self.coverage[c] for c in ([cls] if cls else self.coverage)]
        m = np.sum(mats, axis=0) if mats else np.zeros((len(COVERAGE_EDGES) - 1, 1 + len(COVERAGE_THRESHOLDS)), int)
        with np.errstate(invalid="ignore", divide="ignore"):
            shares = m[:, 1:] / m[:, :1]
        out: dict[str, list] = {
            "bin_lo_m": COVERAGE_EDGES[:-1].tolist(),
            "bin_hi_m": COVERAGE_EDGES[1:].tolist(),
            "objects": m[:, 0].tolist(),
        }
        for t, thr in enumerate(COVERAGE_THRESHOLDS):
            out[f"with_ge_{thr}"] = m[:, 1 + t].tolist()
            out[f"share_ge_{thr}"] = [None if not np.isfinite(v) else float(v) for v in shares[:, t]]
        return out

    def noc_quantiles(self, cls: str, qs=(0.1, 0.5, 0.9)) -> dict[str, list]:
        """Per 5 m depth bin with objects: bin centre and the exact quantiles (lower) of NOC samples per object."""
        per = self.noc_by_depth.get(cls, {})
        centres, counts, quant = [], [], {q: [] for q in qs}
        for b in sorted(per):
            vals = np.array(sorted(per[b]))
            k = np.array([per[b][v] for v in vals])
            cum = np.cumsum(k)
            centres.append(float((NOC_DEPTH_EDGES[b] + NOC_DEPTH_EDGES[b + 1]) / 2))
            counts.append(int(cum[-1]))
            for q in qs:
                quant[q].append(float(vals[np.searchsorted(cum, q * cum[-1], side="left")]))
        return {"depth_m": centres, "objects": counts, **{f"q{int(q * 100)}": v for q, v in quant.items()}}

    def summary(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "datasets": dict(self.datasets),
            "frames": self.frames,
            "skipped": len(self.skipped),
            "objects": self.objects,
            "dontcare": self.dontcare,
            "noc_samples": self.noc_samples,
            "objects_without_noc": self.objects_without_noc,
            "objects_per_class_difficulty": {f"{c}/{d}": k for (c, d), k in sorted(self.class_difficulty.items())},
            "coverage": self.coverage_table(),
            "coverage_per_class": {c: self.coverage_table(c) for c in self.classes()},
            "noc_per_object_by_depth": {c: self.noc_quantiles(c) for c in self.classes()},
        }


@dataclass
class ChangeTracker:
    """Objects of A and B matched by (frame id, object index, class); keeps the largest NOC-count changes."""

    b_counts: dict[str, tuple[np.ndarray, np.ndarray]]  # frame id → (classes, num_noc) of B
    k: int = CHANGED_SIZE
    matched: int = 0
    changed: int = 0
    frames_matched: int = 0

    def __post_init__(self) -> None:
        self.top = BottomK(self.k)

    def add(self, objects: pa.Table) -> None:
        fid = objects.column("frame_id").to_numpy(zero_copy_only=False).astype(object)
        if not len(fid):
            return
        obj = objects.column("object").to_numpy(zero_copy_only=False).astype(np.int64)
        cls = objects.column("class").to_numpy(zero_copy_only=False).astype(object)
        na = objects.column("num_noc").to_numpy(zero_copy_only=False).astype(np.int64)
        depth = objects.column("depth").to_numpy(zero_copy_only=False)
        nb = np.full(len(fid), -1, np.int64)
        starts = np.flatnonzero(np.r_[True, fid[1:] != fid[:-1]])
        for s, e in zip(starts, np.r_[starts[1:], len(fid)]):
            b = self.b_counts.get(fid[s])
            if b is None:
                continue
            self.frames_matched += 1
            bc, bn = b
            o = obj[s:e]
            ok = o < len(bc)
            ok[ok] &= bc[o[ok]] == cls[s:e][ok]
            nb[s:e][ok] = bn[o[ok]]
        m = (nb >= 0) & (cls != "DontCare")
        delta = na - nb
        self.matched += int(m.sum())
        ch = m & (delta != 0)
        self.changed += int(ch.sum())
        self.top.add(
            -np.abs(delta[ch]).astype(np.float64),
            {"frame_id": fid[ch], "frame_index": objects.column("frame_index").to_numpy()[ch], "object": obj[ch],
             "class": cls[ch], "depth": depth[ch], "num_noc_a": na[ch], "num_noc_b": nb[ch], "delta": delta[ch]},
        )  # fmt: skip
