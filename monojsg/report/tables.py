"""Per-object and per-frame quality tables of a shard set, computed one row group at a time.

:func:`row_group_tables` turns one Parquet row group (a projection of the shard columns, never the
image bytes) into an ``objects`` and a ``frames`` Arrow table; everything is vectorised over the
row group (the only per-frame loop counts the lidar points inside the boxes). Definitions
(``docs/report.md``):

* ``depth`` = camera z of the box's bottom centre; ``distance`` = Euclidean distance of the box's
  gravity centre from the camera centre (m).
* ``difficulty``: KITTI ``easy`` / ``moderate`` / ``hard`` by the devkit's thresholds (2D height,
  occlusion, truncation; :mod:`monojsg.evaluation.kitti.protocol`), ``ignored`` when none applies;
  Waymo ``LEVEL_1`` / ``LEVEL_2`` from ``obj_difficulty``; ``-`` for DontCare.
* ``mask_in_box_fraction``: share of the visible-mask pixels whose centre ``(c, r)`` satisfies
  ``x1 ≤ c ≤ x2`` and ``y1 ≤ r ≤ y2`` of the labelled 2D box.
* ``noc_std_{x,y,z}``: population standard deviation of the object's NOC samples per axis.
* ``reproj_residual_px``: mean pixel distance between each NOC sample's stored ``noc_uv`` and the
  projection (``P2``) of its NOC through the object's box (:func:`monojsg.geometry.noc_to_camera`,
  :func:`monojsg.geometry.project`); ≈ 0 for targets made by ``monojsg preprocess``.
* ``num_lidar_in_camera``: the frame's z-buffered in-image lidar points (``lidar_xyz``) inside the
  box (:func:`monojsg.geometry.points_in_boxes`, no margin); null when the shard has no lidar.
* ``suspicion`` ≥ 1 flags an object worth a look (see :func:`suspicion_scores`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from monojsg.evaluation.kitti.protocol import MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT
from monojsg.geometry import gravity_centre, noc_to_camera, points_in_boxes, project

#: Shard columns the tables read (never ``image``); ``lidar_xyz`` only for ``num_lidar_in_camera``.
TABLE_COLUMNS = (
    "dataset", "split", "frame_id", "image_height", "image_width", "P2",
    "obj_class", "obj_truncated", "obj_occluded", "obj_box2d", "obj_dims_hwl", "obj_location",
    "obj_rotation_y", "obj_num_noc", "obj_num_lidar_points", "obj_mask_rle", "obj_difficulty",
    "obj_source_type", "noc_obj_index", "noc_uv", "noc_xyz",
)  # fmt: skip
LIDAR_COLUMN = "lidar_xyz"
DONTCARE = "DontCare"
KITTI_DIFFICULTIES = ("easy", "moderate", "hard")
WAYMO_LEVELS = {1: "LEVEL_1", 2: "LEVEL_2"}

#: Suspicion rules (``docs/report.md``): an object that should be well covered — nearer than
#: :data:`NEAR_M`, 2D box at least :data:`LARGE_PX` tall, unoccluded, truncation ≤ 0.3 — with
#: fewer than :data:`FEW_NOC` samples; a mean reprojection residual above :data:`RESIDUAL_PX`;
#: a KITTI object labelled fully visible whose mask covers under :data:`MASK_SHARE` of its 2D box.
NEAR_M = 30.0
LARGE_PX = 40.0
FEW_NOC = 10
RESIDUAL_PX = 0.5
#: A KITTI object labelled fully visible whose visible mask covers less than this share of its 2D box.
MASK_SHARE = 0.3

OBJECT_SCHEMA = pa.schema(
    [
        ("frame_id", pa.string()),
        ("shard", pa.string()),
        ("frame_index", pa.int64()),
        ("object", pa.int32()),
        ("dataset", pa.string()),
        ("class", pa.string()),
        ("source_type", pa.string()),
        ("difficulty", pa.string()),
        ("truncated", pa.float64()),
        ("occluded", pa.int8()),
        ("depth", pa.float64()),
        ("distance", pa.float64()),
        ("box2d_width", pa.float64()),
        ("box2d_height", pa.float64()),
        ("box2d_area", pa.float64()),
        ("num_noc", pa.int32()),
        ("num_lidar_points", pa.int32()),
        ("num_lidar_in_camera", pa.int32()),
        ("mask_area", pa.int64()),
        ("mask_in_box_fraction", pa.float64()),
        ("noc_std_x", pa.float64()),
        ("noc_std_y", pa.float64()),
        ("noc_std_z", pa.float64()),
        ("reproj_residual_px", pa.float64()),
        ("suspicion", pa.float64()),
        ("suspicion_reason", pa.string()),
    ]
)

#: Per-object count columns of the shards that the objects table always has; any other ``obj_num_*``
#: column a shard set carries (a dataset's own count, e.g. Waymo's points in the box) is passed
#: through as ``num_*`` (:func:`extra_count_columns`).
KNOWN_COUNT_COLUMNS = frozenset({"obj_num_noc", "obj_num_lidar_points"})


def extra_count_columns(names) -> list[str]:
    """The shard columns ``obj_num_*`` beyond :data:`KNOWN_COUNT_COLUMNS`, sorted."""
    return sorted(c for c in names if c.startswith("obj_num_") and c not in KNOWN_COUNT_COLUMNS)


def object_schema(extra_columns=()) -> pa.Schema:
    """:data:`OBJECT_SCHEMA` plus one ``int64`` column ``num_*`` per extra ``obj_num_*`` shard column."""
    schema = OBJECT_SCHEMA
    for c in extra_columns:
        schema = schema.append(pa.field(c[len("obj_") :], pa.int64()))
    return schema


FRAME_SCHEMA = pa.schema(
    [
        ("frame_id", pa.string()),
        ("shard", pa.string()),
        ("frame_index", pa.int64()),
        ("row_group", pa.int32()),
        ("dataset", pa.string()),
        ("split", pa.string()),
        ("image_width", pa.int32()),
        ("image_height", pa.int32()),
        ("num_objects", pa.int32()),
        ("num_dontcare", pa.int32()),
        ("num_objects_with_noc", pa.int32()),
        ("num_noc", pa.int64()),
        ("num_lidar_in_image", pa.int64()),
        ("skipped", pa.bool_()),
        ("skip_reason", pa.string()),
    ]
)


# --- flattening list columns ---------------------------------------------------------------


def _arr(table: pa.Table, name: str) -> pa.Array:
    col = table.column(name)
    return col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col


def list_offsets(arr: pa.Array) -> np.ndarray:
    """``int64 [R + 1]`` offsets of a list array into :func:`pyarrow.compute.list_flatten` (nulls → empty)."""
    lengths = pc.fill_null(pc.list_value_length(arr), 0).to_numpy(zero_copy_only=False).astype(np.int64)
    return np.concatenate([[0], np.cumsum(lengths)])


def flat_values(arr: pa.Array, k: int | None = None, dtype=np.float64) -> np.ndarray:
    """The values of a list column, concatenated over rows: ``[T]`` or ``[T, k]`` for fixed-size lists."""
    flat = pc.list_flatten(arr)
    if k is not None:
        flat = pc.list_flatten(flat) if isinstance(flat.type, pa.FixedSizeListType) else flat
        return flat.to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(-1, k)
    return flat.to_numpy(zero_copy_only=False).astype(dtype, copy=False)


def _segment_sum(values: np.ndarray, seg: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(seg, weights=values, minlength=n)[:n] if len(seg) else np.zeros(n)


# --- per-object quantities (pure functions, tested against the reference forms) -------------


def kitti_difficulty(box_height: np.ndarray, occluded: np.ndarray, truncated: np.ndarray) -> np.ndarray:
    """KITTI difficulty names ``[N]``: the easiest level whose devkit thresholds the object meets, else ``ignored``."""
    out = np.full(len(box_height), "ignored", dtype=object)
    for level in reversed(range(len(KITTI_DIFFICULTIES))):  # hard first, easier levels overwrite
        ok = (occluded <= MAX_OCCLUSION[level]) & (truncated <= MAX_TRUNCATION[level]) & (box_height > MIN_HEIGHT[level])
        out[ok] = KITTI_DIFFICULTIES[level]
    return out


def mask_stats(
    runs: np.ndarray, run_obj: np.ndarray, heights: np.ndarray, boxes: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Area and pixels inside the 2D box of COCO-RLE masks, without decoding them.

    Args:
        runs: ``[R]`` RLE counts of all masks concatenated (each mask's first run is zeros).
        run_obj: ``[R]`` object of each run (non-decreasing). heights: ``[n]`` mask height (image rows).
        boxes: ``[n, 4]`` 2D boxes (x1, y1, x2, y2); a pixel counts when its centre is inside.
    Returns:
        ``area [n]`` and ``inside [n]`` pixel counts.
    """
    runs = np.asarray(runs, dtype=np.int64)
    run_obj = np.asarray(run_obj, dtype=np.int64)
    if not len(runs):
        return np.zeros(n, np.int64), np.zeros(n, np.int64)
    ends = np.cumsum(runs)
    first = np.flatnonzero(np.r_[True, run_obj[1:] != run_obj[:-1]])  # first run of each mask
    base = np.zeros(len(runs), np.int64)
    base[first] = ends[first] - runs[first]
    base = np.maximum.accumulate(base)  # flat offset where each run's mask starts
    stop = ends - base
    start = stop - runs
    rank = np.arange(len(runs)) - np.repeat(first, np.diff(np.r_[first, len(runs)]))
    on = (rank % 2 == 1) & (runs > 0)
    obj, start, stop = run_obj[on], start[on], stop[on]
    area = np.bincount(obj, weights=stop - start, minlength=n).astype(np.int64)
    h = np.asarray(heights, dtype=np.int64)[obj]
    c0, c1 = start // h, (stop - 1) // h
    nseg = c1 - c0 + 1  # columns each run touches (column-major)
    seg_obj = np.repeat(obj, nseg)
    seg_run = np.repeat(np.arange(len(obj)), nseg)
    col = np.repeat(c0, nseg) + (np.arange(nseg.sum()) - np.repeat(np.cumsum(nseg) - nseg, nseg))
    hh = h[seg_run]
    r0 = np.maximum(start[seg_run], col * hh) - col * hh
    r1 = np.minimum(stop[seg_run], (col + 1) * hh) - col * hh
    b = np.asarray(boxes, dtype=np.float64)[seg_obj]
    xlo, ylo, xhi, yhi = np.ceil(b[:, 0]), np.ceil(b[:, 1]), np.floor(b[:, 2]), np.floor(b[:, 3])
    rows = np.clip(np.minimum(r1, yhi + 1) - np.maximum(r0, ylo), 0, None)
    rows = np.where((col >= xlo) & (col <= xhi), rows, 0)
    inside = np.bincount(seg_obj, weights=rows, minlength=n).astype(np.int64)
    return area, inside


def suspicion_scores(
    cls: np.ndarray,
    depth: np.ndarray,
    box_height: np.ndarray,
    occluded: np.ndarray,
    truncated: np.ndarray,
    num_noc: np.ndarray,
    residual: np.ndarray,
    mask_area: np.ndarray | None = None,
    box_area: np.ndarray | None = None,
    occlusion_labelled: np.ndarray | None = None,
) -> tuple[np.ndarray, list[str | None]]:
    """``suspicion [N]`` (≥ 1: worth a look; 0 for DontCare) and a reason per object (None below 1).

    The largest of: ``few = (FEW_NOC / (num_noc + 1)) · min(box_height / LARGE_PX, 3)`` for near,
    large, unoccluded, untruncated objects (0 otherwise; without an occlusion label "unoccluded" means
    a visible mask of at least half the 2D box); ``resid = residual / RESIDUAL_PX``; and,
    where the occlusion is labelled (KITTI: ``occlusion_labelled``), ``hidden = MASK_SHARE · box_area /
    mask_area`` for objects labelled fully visible with a 2D box ≥ 25 px tall (a visible mask under
    :data:`MASK_SHARE` of the 2D box although nothing is said to hide the object).
    """
    expected = (
        (cls != DONTCARE) & (depth > 0) & (depth < NEAR_M) & (box_height >= LARGE_PX)
        & (occluded <= 0) & (truncated <= 0.3)
    )  # fmt: skip
    if mask_area is not None and box_area is not None and occlusion_labelled is not None:
        # no occlusion label (Waymo): an object whose visible mask covers under half its 2D box is
        # hidden by a nearer one, so few samples are expected
        expected &= occlusion_labelled | (mask_area >= 0.5 * box_area)
    few = np.where(expected, FEW_NOC / (num_noc + 1.0) * np.minimum(box_height / LARGE_PX, 3.0), 0.0)
    res = np.where(np.isfinite(residual), residual, 0.0) / RESIDUAL_PX
    hidden = np.zeros(len(cls))
    if mask_area is not None and box_area is not None and occlusion_labelled is not None:
        visible = occlusion_labelled & (cls != DONTCARE) & (occluded == 0) & (box_height >= 25) & (truncated <= 0.3)
        hidden = np.where(visible, MASK_SHARE * box_area / np.maximum(mask_area, 1.0), 0.0)
    score = np.where(cls == DONTCARE, 0.0, np.maximum(np.maximum(few, res), hidden))
    reasons: list[str | None] = [None] * len(score)
    for i in np.flatnonzero(score >= 1.0):
        if res[i] >= max(few[i], hidden[i]):
            reasons[i] = f"mean reprojection residual {residual[i]:.2f} px"
        elif few[i] >= hidden[i]:
            occ = "labelled unoccluded" if occlusion_labelled is None or occlusion_labelled[i] else "occlusion unlabelled"
            reasons[i] = f"{int(num_noc[i])} NOC for a near ({depth[i]:.0f} m), {box_height[i]:.0f}-px object ({occ})"
        else:
            share = 100 * mask_area[i] / max(box_area[i], 1.0)
            reasons[i] = f"visible mask {share:.0f} % of its 2D box, labelled fully visible"
    return score, reasons


# --- one row group ---------------------------------------------------------------------------


@dataclass
class RowGroupTables:
    objects: pa.Table
    frames: pa.Table
    #: per object: frame position within the row group (for the aggregates and galleries)
    object_row: np.ndarray


def row_group_tables(
    table: pa.Table, shard: str, row_group: int, first_index: int, with_lidar: bool = True,
    extra_columns=(),
) -> RowGroupTables:
    """The ``objects`` / ``frames`` rows of one row group (a projection holding :data:`TABLE_COLUMNS`).

    ``first_index`` is the manifest-order index of the row group's first frame (``viz noc --index``);
    ``extra_columns``: ``obj_num_*`` shard columns passed through (null where this row group lacks one).
    """
    F = table.num_rows
    names = set(table.column_names)
    frame_ids = _arr(table, "frame_id").to_numpy(zero_copy_only=False).astype(object)
    dataset = _arr(table, "dataset").to_numpy(zero_copy_only=False).astype(object)
    heights = _arr(table, "image_height").to_numpy(zero_copy_only=False).astype(np.int64)
    widths = _arr(table, "image_width").to_numpy(zero_copy_only=False).astype(np.int64)
    P2 = pc.list_flatten(_arr(table, "P2")).to_numpy(zero_copy_only=False).reshape(F, 3, 4)

    cls_arr = _arr(table, "obj_class")
    off = list_offsets(cls_arr)
    N = int(off[-1])
    n_per = np.diff(off)
    row = np.repeat(np.arange(F), n_per)
    cls = flat_values(cls_arr, dtype=object)
    trunc = flat_values(_arr(table, "obj_truncated"))
    occl = flat_values(_arr(table, "obj_occluded"), dtype=np.int64)
    box = flat_values(_arr(table, "obj_box2d"), 4)
    dims = flat_values(_arr(table, "obj_dims_hwl"), 3)
    loc = flat_values(_arr(table, "obj_location"), 3)
    ry = flat_values(_arr(table, "obj_rotation_y"))
    num_noc = flat_values(_arr(table, "obj_num_noc"), dtype=np.int64)
    num_lidar = flat_values(_arr(table, "obj_num_lidar_points"), dtype=np.int64)
    obj_in_frame = np.arange(N) - np.repeat(off[:-1], n_per)

    diff_arr = _arr(table, "obj_difficulty") if "obj_difficulty" in names else None
    difficulty = kitti_difficulty(box[:, 3] - box[:, 1], occl, trunc)
    if diff_arr is not None and diff_arr.null_count < len(diff_arr):
        valid = np.repeat(diff_arr.is_valid().to_numpy(zero_copy_only=False), n_per)
        lv = np.zeros(N, np.int64)
        lv[valid] = flat_values(diff_arr, dtype=np.int64)
        named = np.array([WAYMO_LEVELS.get(int(v), f"level_{int(v)}") for v in lv], dtype=object)
        difficulty = np.where(valid, named, difficulty)
    difficulty = np.where(cls == DONTCARE, "-", difficulty)
    src = None
    if "obj_source_type" in names:
        sa = _arr(table, "obj_source_type")
        if sa.null_count < len(sa):
            valid = np.repeat(sa.is_valid().to_numpy(zero_copy_only=False), n_per)
            src = np.full(N, None, dtype=object)
            src[valid] = flat_values(sa, dtype=object)

    # masks
    rle = _arr(table, "obj_mask_rle")
    per_obj = pc.list_flatten(rle)  # list<int32> per object
    run_off = list_offsets(per_obj)
    runs = pc.list_flatten(per_obj).to_numpy(zero_copy_only=False)
    run_obj = np.repeat(np.arange(len(per_obj)), np.diff(run_off))
    mask_area, in_box = mask_stats(runs, run_obj, heights[row], box, N)
    with np.errstate(invalid="ignore", divide="ignore"):
        in_frac = np.where(mask_area > 0, in_box / np.maximum(mask_area, 1), np.nan)

    # NOC samples
    noc_arr = _arr(table, "noc_obj_index")
    noc_off = list_offsets(noc_arr)
    noc_idx = flat_values(noc_arr, dtype=np.int64)
    sample_row = np.repeat(np.arange(F), np.diff(noc_off))
    gobj = off[sample_row] + noc_idx
    noc = flat_values(_arr(table, "noc_xyz"), 3)
    uv = flat_values(_arr(table, "noc_uv"), 2)
    cnt = np.bincount(gobj, minlength=N)[:N].astype(np.float64) if len(gobj) else np.zeros(N)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.stack([_segment_sum(noc[:, a], gobj, N) for a in range(3)], -1) / cnt[:, None]
        sq = np.stack([_segment_sum(noc[:, a] ** 2, gobj, N) for a in range(3)], -1) / cnt[:, None]
        std = np.sqrt(np.maximum(sq - mean**2, 0.0))
        if len(gobj):
            pts = noc_to_camera(noc, loc[gobj], dims[gobj], ry[gobj])
            proj, _ = project(pts, P2[sample_row])
            resid = np.linalg.norm(proj - uv, axis=-1)
        else:
            resid = np.zeros(0)
        residual = _segment_sum(resid, gobj, N) / cnt
    std[cnt == 0] = np.nan

    # lidar points inside the boxes (per frame: different point counts)
    lidar_in_cam = np.full(N, -1, np.int64)
    lidar_per_frame = np.full(F, -1, np.int64)
    if with_lidar and LIDAR_COLUMN in names:
        la = _arr(table, LIDAR_COLUMN)
        lvalid = la.is_valid().to_numpy(zero_copy_only=False)
        l_off = list_offsets(la)
        lidar = flat_values(la, 3, np.float64)
        lidar_per_frame = np.where(lvalid, np.diff(l_off), -1)
        for f in np.flatnonzero(lvalid):
            lo, hi = off[f], off[f + 1]
            if hi == lo:
                continue
            pts = lidar[l_off[f] : l_off[f + 1]]
            k = np.arange(lo, hi)
            k = k[(cls[k] != DONTCARE) & (dims[k] > 0).all(-1)]
            lidar_in_cam[lo:hi] = 0
            if len(k) and len(pts):
                lidar_in_cam[k] = _count_in_boxes(pts, loc[k], dims[k], ry[k])

    centre = gravity_centre(loc, dims)
    depth = loc[:, 2]
    bh = box[:, 3] - box[:, 1]
    bw = box[:, 2] - box[:, 0]
    score, reasons = suspicion_scores(cls, depth, bh, occl, trunc, num_noc, residual, mask_area, bw * bh,
                                      dataset[row] == "kitti")  # fmt: skip

    objects = pa.table(
        {
            "frame_id": pa.array(frame_ids[row], pa.string()),
            "shard": pa.array(np.full(N, shard, dtype=object), pa.string()),
            "frame_index": pa.array(first_index + row, pa.int64()),
            "object": pa.array(obj_in_frame, pa.int32()),
            "dataset": pa.array(dataset[row], pa.string()),
            "class": pa.array(cls, pa.string()),
            "source_type": pa.array(src if src is not None else np.full(N, None, dtype=object), pa.string()),
            "difficulty": pa.array(difficulty, pa.string()),
            "truncated": pa.array(trunc, pa.float64()),
            "occluded": pa.array(occl, pa.int8()),
            "depth": pa.array(depth, pa.float64()),
            "distance": pa.array(np.linalg.norm(centre, axis=-1), pa.float64(), mask=cls == DONTCARE),
            "box2d_width": pa.array(bw, pa.float64()),
            "box2d_height": pa.array(bh, pa.float64()),
            "box2d_area": pa.array(bw * bh, pa.float64()),
            "num_noc": pa.array(num_noc, pa.int32()),
            "num_lidar_points": pa.array(num_lidar, pa.int32()),
            "num_lidar_in_camera": pa.array(lidar_in_cam, pa.int32(), mask=lidar_in_cam < 0),
            "mask_area": pa.array(mask_area, pa.int64()),
            "mask_in_box_fraction": pa.array(in_frac, pa.float64(), from_pandas=True),
            "noc_std_x": pa.array(std[:, 0], pa.float64(), from_pandas=True),
            "noc_std_y": pa.array(std[:, 1], pa.float64(), from_pandas=True),
            "noc_std_z": pa.array(std[:, 2], pa.float64(), from_pandas=True),
            "reproj_residual_px": pa.array(residual, pa.float64(), from_pandas=True),
            "suspicion": pa.array(score, pa.float64()),
            "suspicion_reason": pa.array(reasons, pa.string()),
        },
        schema=OBJECT_SCHEMA,
    )
    for c in extra_columns:
        if c in names and _arr(table, c).null_count < table.num_rows:
            a = _arr(table, c)
            valid = np.repeat(a.is_valid().to_numpy(zero_copy_only=False), n_per)
            v = np.zeros(N, np.int64)
            v[valid] = flat_values(a, dtype=np.int64)
            col = pa.array(v, pa.int64(), mask=~valid)
        else:
            col = pa.nulls(N, pa.int64())
        objects = objects.append_column(pa.field(c[len("obj_") :], pa.int64()), col)
    care = cls != DONTCARE
    n_care = np.bincount(row[care], minlength=F)[:F] if N else np.zeros(F, np.int64)
    n_with = np.bincount(row[care & (num_noc > 0)], minlength=F)[:F] if N else np.zeros(F, np.int64)
    frames = pa.table(
        {
            "frame_id": pa.array(frame_ids, pa.string()),
            "shard": pa.array(np.full(F, shard, dtype=object), pa.string()),
            "frame_index": pa.array(first_index + np.arange(F), pa.int64()),
            "row_group": pa.array(np.full(F, row_group), pa.int32()),
            "dataset": pa.array(dataset, pa.string()),
            "split": _arr(table, "split").cast(pa.string()),
            "image_width": pa.array(widths, pa.int32()),
            "image_height": pa.array(heights, pa.int32()),
            "num_objects": pa.array(n_care, pa.int32()),
            "num_dontcare": pa.array(n_per - n_care, pa.int32()),
            "num_objects_with_noc": pa.array(n_with, pa.int32()),
            "num_noc": pa.array(np.diff(noc_off), pa.int64()),
            "num_lidar_in_image": pa.array(lidar_per_frame, pa.int64(), mask=lidar_per_frame < 0),
            "skipped": pa.array(np.zeros(F, bool)),
            "skip_reason": pa.nulls(F, pa.string()),
        },
        schema=FRAME_SCHEMA,
    )
    return RowGroupTables(objects, frames, row)


def _count_in_boxes(points: np.ndarray, location: np.ndarray, dims: np.ndarray, ry: np.ndarray) -> np.ndarray:
    """Points ``[L, 3]`` inside each of ``K`` boxes → ``[K]``: an (x, z) pre-filter to the boxes' extent
    (half a diagonal around each centre bounds every inside point), then the exact test in one call."""
    centre = gravity_centre(location, dims)
    radius = np.linalg.norm(dims, axis=-1) / 2 + 1e-6
    lo = (centre - radius[:, None]).min(0)
    hi = (centre + radius[:, None]).max(0)
    x, z = points[:, 0], points[:, 2]
    near = points[(x >= lo[0]) & (x <= hi[0]) & (z >= lo[2]) & (z <= hi[2])]
    if not len(near):
        return np.zeros(len(location), np.int64)
    _, inside = points_in_boxes(near, location, dims, ry)
    return inside.sum(1).astype(np.int64)


def skipped_frames_table(skipped: list[dict], start_index: int) -> pa.Table:
    """``frames`` rows of the manifest's skipped entries (KITTI: per frame; Waymo: per segment)."""
    n = len(skipped)
    ids = [str(s.get("frame_id") or s.get("segment") or s.get("file") or "?") for s in skipped]
    reasons = [str(s.get("reason", "")) for s in skipped]
    shards = [s.get("shard") or s.get("file") for s in skipped]
    nul32 = pa.nulls(n, pa.int32())
    return pa.table(
        {
            "frame_id": pa.array(ids, pa.string()),
            "shard": pa.array(shards, pa.string()),
            "frame_index": pa.nulls(n, pa.int64()),
            "row_group": nul32,
            "dataset": pa.nulls(n, pa.string()),
            "split": pa.nulls(n, pa.string()),
            "image_width": nul32,
            "image_height": nul32,
            "num_objects": nul32,
            "num_dontcare": nul32,
            "num_objects_with_noc": nul32,
            "num_noc": pa.nulls(n, pa.int64()),
            "num_lidar_in_image": pa.nulls(n, pa.int64()),
            "skipped": pa.array(np.ones(n, bool)),
            "skip_reason": pa.array(reasons, pa.string()),
        },
        schema=FRAME_SCHEMA,
    )
