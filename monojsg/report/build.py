"""``build_report``: the tables, the plots, the galleries and ``index.html`` of one shard set (or two)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from monojsg import storage
from monojsg.schema import Manifest, shard_folder

from .aggregate import ChangeTracker, SetAggregates
from .plots import PLOTS
from .scan import scan_shard_set

IMG_DIR = "img"


def _name(root: str | Path) -> str:
    r = os.fspath(root)
    if r.rstrip("/").endswith(".json"):  # a manifest of a folder with several splits: folder/dataset-split
        stem = r.rstrip("/").replace("\\", "/").rsplit("/", 1)[-1][: -len(".json")]
        return f"{_name(shard_folder(r))}/{stem.removeprefix('manifest-')}"
    if not storage.is_local(root):
        parts = os.fspath(root).rstrip("/").rsplit("/", 2)
        return "/".join(parts[-2:]) if parts[-1] == "shards" else parts[-1]
    p = Path(root).resolve()
    return p.name if p.name not in ("", "shards") else f"{p.parent.name}/{p.name}"


def _bar(root: str | Path, label: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=Manifest.read(root).num_frames, desc=f"report {label}", unit="frame", disable=not enabled)


def build_report(
    shards: str | Path,
    out_dir: str | Path,
    compare: str | Path | None = None,
    names: tuple[str, str] | None = None,
    seed: int = 0,
    html: bool = True,
    with_lidar: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Write the report of ``shards`` (and ``compare``) to ``out_dir``; returns ``summary.json``'s content.

    Output: ``objects.parquet``, ``frames.parquet``, ``summary.json`` and, with ``html``,
    ``index.html`` plus ``img/*.png`` (plots) and ``img/gallery/*.png`` (crops). With ``compare``
    the second set is scanned first (its per-frame NOC counts kept in memory, a few bytes per
    object) so that the objects that changed the most are found in the same pass over A.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name_a = names[0] if names else _name(shards)
    sets: list[SetAggregates] = []
    tracker = None
    agg_b = None
    if compare is not None:
        name_b = names[1] if names else _name(compare)
        if name_b == name_a:
            name_a, name_b = str(shards), str(compare)
        with _bar(compare, "B", progress) as bar:
            agg_b, counts = scan_shard_set(compare, name_b, None, seed, with_lidar, keep_counts=True,
                                           progress=bar.update)  # fmt: skip
        tracker = ChangeTracker(counts or {})
    with _bar(shards, "A" if compare is not None else "", progress) as bar:
        agg_a, _ = scan_shard_set(shards, name_a, out, seed, with_lidar, change_tracker=tracker, progress=bar.update)
    sets = [agg_a] + ([agg_b] if agg_b is not None else [])
    changes = None
    if tracker is not None:
        changes = {"matched": tracker.matched, "changed": tracker.changed, "frames_matched": tracker.frames_matched,
                   "rows": tracker.top.rows()}  # fmt: skip
        _write_changes(out / "compare_changes.parquet", changes["rows"])
    summary: dict[str, Any] = {"sets": [s.summary() for s in sets], "roots": [str(shards)] + ([str(compare)] if compare else [])}
    if changes is not None:
        summary["changes"] = changes
    plots: dict[str, str] = {}
    galleries: dict[str, list] = {}
    if html:
        from .gallery import render_gallery
        from .html import write_index

        for key, _title, fn in PLOTS:
            p = fn(sets, out / IMG_DIR / f"{key}.png")
            if p is not None:
                plots[key] = f"{IMG_DIR}/{key}.png"
        for i, (s, root) in enumerate(zip(sets, [shards, compare])):
            for kind, sample in (("suspicious", s.suspicious), ("random", s.random)):
                items, sheet = render_gallery(root, sample.rows(), out, f"{IMG_DIR}/gallery", f"{kind}{i}")
                galleries[f"{kind}{i}"] = items
                if sheet:
                    plots[f"gallery_{kind}{i}"] = sheet
        summary["plots"] = plots
        summary["galleries"] = {k: [it.__dict__ for it in v] for k, v in galleries.items()}
    _write_json(out / "summary.json", summary)
    if html:
        write_index(out, sets, summary["roots"], plots, galleries, changes, time.perf_counter() - t0)
    return summary


def _write_changes(path: Path, rows: list[dict]) -> None:
    import pyarrow as pa

    cols = ("frame_id", "frame_index", "object", "class", "depth", "num_noc_a", "num_noc_b", "delta")
    t = pa.table({c: [r[c] for r in rows] for c in cols}) if rows else pa.table({c: pa.array([], pa.int64()) for c in cols})
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(t, tmp)
    tmp.replace(path)


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_jsonable))
    tmp.replace(path)


def _jsonable(v):
    import numpy as np

    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v))
