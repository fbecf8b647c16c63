"""``evaluate_kitti`` / ``evaluate_kitti_dirs`` (label files) / ``evaluate_kitti_shards`` (labels stored in
shards) and their result, :class:`KittiEvalResult`."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monojsg.geometry import (
    KITTI_CLASSES,
    DataFormatError,
    KittiObjects,
    read_kitti_label,
    read_split_file,
    result_file_name,
)

from .engine import (
    _dontcare_ioa,
    _Flat,
    _overlaps,
    ap_r11,
    ap_r40,
    clean_data,
    devkit_compute_aos,
    evaluate_config,
    min_overlap,
)
from .protocol import (
    ALL_METRICS,
    DEFAULT_CLASSES,
    DIFFICULTIES,
    EVAL_CLASSES,
    METRICS,
    MIN_OVERLAPS,
    N_SAMPLE_PTS,
    OVERLAP_SETS,
    RECALL_MODES,
)


@dataclass
class KittiEvalResult:
    """AP of every class × overlap set × metric × difficulty × recall mode.

    ``ap[c, s, m, d, r]``: class ``classes[c]``, overlap set ``OVERLAP_SETS[s]`` ("strict",
    "loose"), metric ``ALL_METRICS[m]`` (bbox, bev, 3d, aos), difficulty ``DIFFICULTIES[d]``,
    recall mode ``RECALL_MODES[r]`` (R11, R40); in percent. AOS is NaN when it was not computed
    (detections without orientation, alpha = −10). ``precision[c, s, m, d]`` holds the 41-point
    interpolated curves (the AOS row holds the orientation-similarity curve).
    """

    classes: tuple[str, ...]
    ap: np.ndarray
    precision: np.ndarray
    compute_aos: bool
    num_frames: int
    num_gt: dict[str, list[int]]  # valid ground truths per class and difficulty
    num_dt: dict[str, int]  # detections per evaluated class
    unknown_classes: dict[str, dict[str, int]] = field(default_factory=dict)  # {"gt"|"dt": {name: n}}
    missing_predictions: int = 0  # frames without a result file (evaluated as no detections)
    extra_predictions: int = 0  # prediction frames that are not in the ground truth (ignored)

    def value(self, cls: str, metric: str = "3d", difficulty: str = "moderate", mode: str = "R40", overlap: str = "strict") -> float:
        """One AP, e.g. ``value("Car", "3d", "moderate", "R40")`` — the KITTI leaderboard number."""
        return float(
            self.ap[
                self.classes.index(cls),
                OVERLAP_SETS.index(overlap),
                ALL_METRICS.index(metric),
                DIFFICULTIES.index(difficulty),
                RECALL_MODES.index(mode),
            ]
        )

    def thresholds(self, cls: str, overlap: str = "strict") -> tuple[float, float, float]:
        """Minimum overlaps (bbox, bev, 3d) of a class in an overlap set."""
        return tuple(float(v) for v in MIN_OVERLAPS[cls][OVERLAP_SETS.index(overlap)])  # type: ignore[return-value]

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """:meth:`to_dict` as JSON text, also written to ``path`` (atomically) when given."""
        import json

        text = json.dumps(self.to_dict(), indent=2) + "\n"
        if path is not None:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_name(p.name + ".tmp")
            tmp.write_text(text)
            os.replace(tmp, p)
        return text

    def to_dict(self) -> dict:
        """JSON-ready: ``results[class][overlap set][recall mode][metric][difficulty]`` plus the
        thresholds, counts, flat keys (``Car_3d_moderate_R40_strict``) and the input summary."""
        results: dict = {}
        flat: dict[str, float | None] = {}
        for c, cls in enumerate(self.classes):
            per_cls: dict = {}
            for s, sname in enumerate(OVERLAP_SETS):
                entry: dict = {"min_overlap": dict(zip(METRICS, self.thresholds(cls, sname)))}
                for r, mode in enumerate(RECALL_MODES):
                    entry[mode] = {}
                    for m, metric in enumerate(ALL_METRICS):
                        if metric == "aos" and not self.compute_aos:
                            continue
                        entry[mode][metric] = {}
                        for d, diff in enumerate(DIFFICULTIES):
                            v = self.ap[c, s, m, d, r]
                            val = None if np.isnan(v) else float(v)
                            entry[mode][metric][diff] = val
                            flat[f"{cls}_{metric}_{diff}_{mode}_{sname}"] = val
                per_cls[sname] = entry
            per_cls["num_gt"] = dict(zip(DIFFICULTIES, self.num_gt[cls]))
            per_cls["num_dt"] = self.num_dt[cls]
            results[cls] = per_cls
        return {
            "protocol": "KITTI object devkit (Python-port semantics), AP|R11 and AP|R40, values in percent",
            "num_frames": self.num_frames,
            "compute_aos": self.compute_aos,
            "results": results,
            "flat": flat,
            "unknown_classes": self.unknown_classes,
            "missing_predictions": self.missing_predictions,
            "extra_predictions": self.extra_predictions,
        }

    def format_report(self) -> str:
        """The devkit port's printed blocks, per class and overlap set, R11 then R40::

            Car AP@0.70, 0.70, 0.70:
            bbox AP:90.1234, 88.0000, 87.5000
            bev  AP:…
            3d   AP:…
            aos  AP:90.01, 87.80, 87.20
            Car AP_R40@0.70, 0.70, 0.70:
            …
        """
        lines: list[str] = []
        for c, cls in enumerate(self.classes):
            for s, sname in enumerate(OVERLAP_SETS):
                th = self.thresholds(cls, sname)
                for r, tag in enumerate(("AP", "AP_R40")):
                    lines.append(f"{cls} {tag}@{th[0]:.2f}, {th[1]:.2f}, {th[2]:.2f}:")
                    for m, label in enumerate(("bbox AP", "bev  AP", "3d   AP")):
                        v = self.ap[c, s, m, :, r]
                        lines.append(f"{label}:{v[0]:.4f}, {v[1]:.4f}, {v[2]:.4f}")
                    if self.compute_aos:
                        v = self.ap[c, s, 3, :, r]
                        lines.append(f"aos  AP:{v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}")
        return "\n".join(lines) + "\n"

    def headline(self) -> str:
        """A compact table: AP|R40 at the strict overlaps (the leaderboard setting), and 3D AP|R11."""
        head = f"{'class':<12}{'metric':<10}{'easy':>8}{'mod.':>8}{'hard':>8}   #GT (E/M/H)"
        out = [f"KITTI AP|R40, strict overlaps; {self.num_frames} frames", head, "-" * len(head)]
        rows = [("3d", "R40"), ("bev", "R40"), ("bbox", "R40")]
        if self.compute_aos:
            rows.append(("aos", "R40"))
        rows.append(("3d", "R11"))
        for c, cls in enumerate(self.classes):
            for k, (metric, mode) in enumerate(rows):
                v = self.ap[c, 0, ALL_METRICS.index(metric), :, RECALL_MODES.index(mode)]
                name = cls if k == 0 else ""
                tag = metric if mode == "R40" else f"{metric} R11"
                extra = "   " + "/".join(str(n) for n in self.num_gt[cls]) if k == 0 else ""
                out.append(f"{name:<12}{tag:<10}{v[0]:8.2f}{v[1]:8.2f}{v[2]:8.2f}{extra}")
        notes = []
        for side in ("gt", "dt"):
            unk = self.unknown_classes.get(side) or {}
            if unk:
                what = "ground truth" if side == "gt" else "detections"
                notes.append(f"unknown class names in {what}: " + ", ".join(f"{k} ×{v}" for k, v in sorted(unk.items())))
        if self.missing_predictions:
            notes.append(f"{self.missing_predictions} frames had no result file (evaluated as no detections)")
        if self.extra_predictions:
            notes.append(f"{self.extra_predictions} result files without ground truth were ignored")
        return "\n".join(out + notes) + "\n"


def _check_classes(classes: Sequence[str] | str) -> tuple[str, ...]:
    if isinstance(classes, str):
        classes = [classes]
    by_lower = {c.lower(): c for c in EVAL_CLASSES}
    out = []
    for c in classes:
        if c.lower() not in by_lower:
            raise ValueError(f"cannot evaluate class {c!r}: the devkit defines overlaps for {', '.join(EVAL_CLASSES)}")
        out.append(by_lower[c.lower()])
    return tuple(out)


def _unknown(frames: Iterable[KittiObjects]) -> dict[str, int]:
    counts: Counter[str] = Counter()
    known = set(KITTI_CLASSES)
    for objs in frames:
        for name in objs.cls:
            if name not in known:
                counts[str(name)] += 1
    return dict(counts)


def evaluate_kitti(
    gt: Mapping[str, KittiObjects],
    dt: Mapping[str, KittiObjects],
    classes: Sequence[str] | str = DEFAULT_CLASSES,
    *,
    dontcare_all_metrics: bool = False,
) -> KittiEvalResult:
    """Evaluate detections against KITTI ground truth with the official protocol.

    Args:
        gt: frame id → ground-truth objects (``label_2`` contents, DontCare included).
        dt: frame id → detections (with scores); a frame absent here has no detections, frames not
            in ``gt`` are ignored (and counted in ``extra_predictions``).
        classes: classes to evaluate (Car, Pedestrian, Cyclist by default; Van, Person_sitting and
            Truck are also defined).
        dontcare_all_metrics: the Python port discounts detections inside DontCare regions for the
            2D metric only; the C++ devkit does it for BEV and 3D too. Default: the port.
    Returns:
        :class:`KittiEvalResult`.
    """
    cls_list = _check_classes(classes)
    ids = list(gt.keys())
    gt_frames = [gt[i] for i in ids]
    dt_frames = [dt.get(i, KittiObjects.empty()) for i in ids]
    missing = sum(1 for i in ids if i not in dt)
    extra = sum(1 for i in dt if i not in gt)
    for i, objs in zip(ids, dt_frames):
        if len(objs) and np.isnan(objs.score).any():
            raise ValueError(f"frame {i}: detections need scores (16-field result lines)")
    g, d = _Flat.build(gt_frames), _Flat.build(dt_frames)
    ov = _overlaps(g, d)
    dc = _dontcare_ioa(g, d)
    compute_aos = devkit_compute_aos(dt_frames)

    n_cls = len(cls_list)
    ap = np.full((n_cls, len(OVERLAP_SETS), len(ALL_METRICS), len(DIFFICULTIES), len(RECALL_MODES)), np.nan)
    precision = np.zeros((n_cls, len(OVERLAP_SETS), len(ALL_METRICS), len(DIFFICULTIES), N_SAMPLE_PTS))
    num_gt: dict[str, list[int]] = {}
    num_dt: dict[str, int] = {}
    for c, cls in enumerate(cls_list):
        num_gt[cls] = []
        num_dt[cls] = int((d.lower == cls.lower()).sum())
        for di in range(len(DIFFICULTIES)):
            ig_gt, ig_dt, n_valid = clean_data(g, d, cls, di)
            num_gt[cls].append(n_valid)
            cache: dict[tuple[int, float], object] = {}
            for s in range(len(OVERLAP_SETS)):
                for m in range(len(METRICS)):
                    mo = min_overlap(cls, s, m)
                    key = (m, mo)
                    if key not in cache:
                        use_dc = dc if (m == 0 or dontcare_all_metrics) else None
                        cache[key] = evaluate_config(g, d, ov, m, ig_gt, ig_dt, n_valid, mo, use_dc, compute_aos and m == 0)
                    res = cache[key]
                    precision[c, s, m, di] = res.precision
                    ap[c, s, m, di] = (ap_r11(res.precision), ap_r40(res.precision))
                    if m == 0 and res.aos is not None:
                        precision[c, s, 3, di] = res.aos
                        ap[c, s, 3, di] = (ap_r11(res.aos), ap_r40(res.aos))
    return KittiEvalResult(
        classes=cls_list,
        ap=ap,
        precision=precision,
        compute_aos=compute_aos,
        num_frames=len(ids),
        num_gt=num_gt,
        num_dt=num_dt,
        unknown_classes={"gt": _unknown(gt_frames), "dt": _unknown(dt_frames)},
        missing_predictions=missing,
        extra_predictions=extra,
    )


def read_kitti_dirs(
    gt_dir: str | os.PathLike, pred_dir: str | os.PathLike, ids: Sequence[str] | str | os.PathLike | None = None
) -> tuple[dict[str, KittiObjects], dict[str, KittiObjects]]:
    """Read ``label_2``-style ground truth and result files (``<id>.txt``) into the dicts that
    :func:`evaluate_kitti` takes. ``ids``: frame ids, a split file, or None for every ``*.txt`` in
    ``gt_dir``. Missing result files are left out (= no detections); a missing label file, or a
    malformed line in either, raises :class:`DataFormatError` naming file and line."""
    gt_root, pred_root = Path(gt_dir), Path(pred_dir)
    if not gt_root.is_dir():
        raise DataFormatError(gt_root, "ground-truth folder not found")
    if not pred_root.is_dir():
        raise DataFormatError(pred_root, "prediction folder not found")
    if ids is None:
        id_list = sorted(p.stem for p in gt_root.glob("*.txt"))
        if not id_list:
            raise DataFormatError(gt_root, "no *.txt label files")
    elif isinstance(ids, (str, os.PathLike)):
        id_list = read_split_file(ids)
    else:
        id_list = [str(i) for i in ids]
    gt = {i: read_kitti_label(gt_root / f"{i}.txt", with_score=False) for i in id_list}
    return gt, read_result_files(pred_root, id_list)


def read_result_files(pred_dir: str | os.PathLike, ids: Iterable[str]) -> dict[str, KittiObjects]:
    """The KITTI result files ``pred_dir/<id>.txt`` (16 fields, with score) of the frames ``ids`` that
    have one (a missing file = no detections); a malformed line raises :class:`DataFormatError`."""
    root = Path(pred_dir)
    if not root.is_dir():
        raise DataFormatError(root, "prediction folder not found")
    out: dict[str, KittiObjects] = {}
    for i in ids:
        p = root / result_file_name(i)
        if p.is_file():
            out[i] = read_kitti_label(p, with_score=True)
    return out


#: The shard columns that hold a frame's labelled objects.
SHARD_GT_COLUMNS = ("obj_class", "obj_truncated", "obj_occluded", "obj_alpha", "obj_box2d", "obj_dims_hwl",
                    "obj_location", "obj_rotation_y")  # fmt: skip


def read_shard_ground_truth(
    shards: str | os.PathLike, frame_ids: Iterable[str] | None = None, split: str | None = None
) -> dict[str, KittiObjects]:
    """The labelled objects a shard set stores, as KITTI objects by frame id (every frame, or those of
    ``frame_ids``; ``split``: the split to read when the folder holds several). For KITTI these are the ``label_2`` objects as ``monojsg preprocess kitti`` read
    them (DontCare included, float64 as in the file), so that :func:`evaluate_kitti` gives the values
    it gives on the label files; for Waymo the camera-frame boxes of ``monojsg preprocess waymo``."""
    from monojsg.schema import ShardReader

    wanted = None if frame_ids is None else set(frame_ids)
    out: dict[str, KittiObjects] = {}
    with ShardReader(shards, columns=SHARD_GT_COLUMNS, split=split) as reader:
        for i in range(len(reader)):
            rec = reader[i]
            if wanted is None or rec.frame_id in wanted:
                out[rec.frame_id] = rec.objects()
    return out


def evaluate_kitti_shards(
    shards: str | os.PathLike,
    pred_dir: str | os.PathLike,
    classes: Sequence[str] | str = DEFAULT_CLASSES,
    *,
    split: str | None = None,
    dontcare_all_metrics: bool = False,
) -> KittiEvalResult:
    """:func:`evaluate_kitti` of the result files in ``pred_dir`` against the labels stored in a KITTI
    shard set (:func:`read_shard_ground_truth`): the values of :func:`evaluate_kitti_dirs` on the
    ``label_2`` files the shards were made from. Raises :class:`~monojsg.schema.ShardError` for a
    shard set that is not KITTI or has no labels (the test split)."""
    from monojsg.schema import Manifest, ShardError

    m = Manifest.read(shards, split=split)
    if m.dataset != "kitti":
        raise ShardError(f"{shards}: a {m.dataset!r} shard set, not KITTI (monojsg preprocess kitti)")
    if m.config.get("labelled") is False:
        raise ShardError(f"{shards}: split {m.split!r} has no labels (KITTI testing/); nothing to evaluate")
    gt = read_shard_ground_truth(shards, split=split)
    return evaluate_kitti(gt, read_result_files(pred_dir, gt), classes, dontcare_all_metrics=dontcare_all_metrics)


def evaluate_kitti_dirs(
    gt_dir: str | os.PathLike,
    pred_dir: str | os.PathLike,
    ids: Sequence[str] | str | os.PathLike | None = None,
    classes: Sequence[str] | str = DEFAULT_CLASSES,
    *,
    dontcare_all_metrics: bool = False,
) -> KittiEvalResult:
    """:func:`read_kitti_dirs` then :func:`evaluate_kitti` (see both)."""
    gt, dt = read_kitti_dirs(gt_dir, pred_dir, ids)
    return evaluate_kitti(gt, dt, classes, dontcare_all_metrics=dontcare_all_metrics)
