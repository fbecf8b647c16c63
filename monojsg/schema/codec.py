"""Codecs: COCO uncompressed RLE for masks, and :class:`FrameRecord` s ↔ Arrow tables."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from monojsg.schema.columns import (
    COLUMNS,
    NESTED_WIDTH,
    NOC_COLUMNS,
    NULLABLE,
    OBJECT_COLUMNS,
    FrameRecord,
    arrow_schema,
)

# --- RLE (COCO uncompressed) --------------------------------------------------------------
# The one encoder is :func:`rle_from_labels` (every object's mask of a label image in one pass;
# :func:`mask_to_rle` is its one-mask case). The decoders: :func:`rle_to_mask` (the reference, dense)
# and :func:`rle_values_at` (its fast path at given pixels), tested against each other.


def rle_from_labels(labels_cm: np.ndarray, num_objects: int) -> list[np.ndarray]:
    """COCO uncompressed RLE of every mask ``labels == k`` from one label image, in one pass.

    Args:
        labels_cm: ``int [H·W]`` the label image flattened **column-major** (−1 = none).
        num_objects: N.
    Returns:
        ``N × int32 [R]`` counts (first run zeros, no empty trailing run; objects without pixels get
        ``[H·W]``).
    """
    labels_cm = np.asarray(labels_cm).reshape(-1)
    total = labels_cm.size
    change = np.flatnonzero(labels_cm[1:] != labels_cm[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [total]])
    vals = labels_cm[starts] if total else np.zeros(0, dtype=np.int64)
    keep = vals >= 0
    starts, ends, vals = starts[keep], ends[keep], vals[keep]
    out: list[np.ndarray] = [np.array([total], dtype=np.int32)] * num_objects
    if vals.size == 0:
        return list(out)
    order = np.argsort(vals, kind="stable")
    starts, ends, vals = starts[order], ends[order], vals[order]
    bounds = np.flatnonzero(np.diff(vals)) + 1
    groups_start = np.concatenate([[0], bounds])
    groups_end = np.concatenate([bounds, [vals.size]])
    for g0, g1 in zip(groups_start, groups_end):
        k = int(vals[g0])
        s, e = starts[g0:g1], ends[g0:g1]
        # runs: zeros before each one-run, the one-run, and the trailing zeros
        zeros = np.empty(s.size, dtype=np.int64)
        zeros[0] = s[0]
        zeros[1:] = s[1:] - e[:-1]
        counts = np.empty(2 * s.size + 1, dtype=np.int64)
        counts[0:-1:2] = zeros
        counts[1::2] = e - s
        counts[-1] = total - e[-1]
        out[k] = (counts if counts[-1] else counts[:-1]).astype(np.int32)  # no empty trailing run
    return out


def mask_to_rle(mask: np.ndarray) -> np.ndarray:
    """Binary ``[H, W]`` mask → COCO uncompressed RLE counts (column-major, first run = zeros)."""
    flat = np.asarray(mask, dtype=bool).reshape(-1, order="F")
    if flat.size == 0:
        return np.zeros(0, dtype=np.int32)
    return rle_from_labels(np.where(flat, 0, -1), 1)[0]


def rle_to_mask(counts: Sequence[int] | np.ndarray, height: int, width: int) -> np.ndarray:
    """COCO uncompressed RLE counts → bool ``[H, W]`` mask."""
    counts = np.asarray(counts, dtype=np.int64)
    total = height * width
    if counts.sum() != total:
        raise ValueError(f"RLE counts sum to {counts.sum()}, expected {total} for a {height}x{width} mask")
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, counts)
    return flat.reshape((width, height)).T


def rle_values_at(counts: Sequence[int] | np.ndarray, flat_index: np.ndarray) -> np.ndarray:
    """Fast path of :func:`rle_to_mask` at a few pixels: ``bool [P]`` values of the mask at column-major
    flat indices ``flat_index [P]`` (``col·H + row``), without decoding the whole mask."""
    counts = np.asarray(counts, dtype=np.int64)
    ends = np.cumsum(counts)
    run = np.searchsorted(ends, np.asarray(flat_index), side="right")
    return (run % 2 == 1) & (run < len(counts))


def rle_area(counts: Sequence[int] | np.ndarray) -> int:
    return int(np.asarray(counts, dtype=np.int64)[1::2].sum())


# --- record ↔ table -----------------------------------------------------------------------


def _list_of_fixed(arrays: Sequence[np.ndarray | None], k: int, dtype) -> pa.Array:
    offsets = [0]
    chunks = []
    valid = []
    for a in arrays:
        if a is None:
            valid.append(False)
            offsets.append(offsets[-1])
            continue
        a = np.ascontiguousarray(np.asarray(a, dtype=dtype).reshape(-1, k))
        chunks.append(a.reshape(-1))
        offsets.append(offsets[-1] + a.shape[0])
        valid.append(True)
    values = np.concatenate(chunks) if chunks else np.zeros(0, dtype=dtype)
    inner = pa.FixedSizeListArray.from_arrays(pa.array(values, type=pa.from_numpy_dtype(dtype)), k)
    mask = None if all(valid) else pa.array([not v for v in valid])
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), inner, mask=mask)


def records_to_table(records: Sequence[FrameRecord]) -> pa.Table:
    """Build a version-1 table from frame records (vectorised per column)."""
    cols: dict[str, pa.Array] = {}
    for name, t in COLUMNS.items():
        vals = [getattr(r, name) for r in records]
        if name in NESTED_WIDTH:
            dtype = np.float32 if t.value_type.value_type == pa.float32() else np.float64
            cols[name] = _list_of_fixed(vals, NESTED_WIDTH[name], dtype)
        elif name in ("P2", "lidar_to_cam"):
            k = 12 if name == "P2" else 16
            flat = np.stack([np.asarray(v, dtype=np.float64).reshape(k) for v in vals]) if vals else np.zeros((0, k))
            cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), k)
        elif name == "obj_mask_rle":
            cols[name] = pa.array([[np.asarray(c, dtype=np.int32) for c in v] for v in vals], type=t)
        elif name in ("obj_class", "obj_source_type"):
            cols[name] = pa.array([None if v is None else [str(s) for s in v] for v in vals], type=t)
        elif pa.types.is_list(t):
            np_t = t.value_type.to_pandas_dtype()
            cols[name] = pa.array([None if v is None else np.asarray(v, dtype=np_t) for v in vals], type=t)
        else:
            cols[name] = pa.array(vals, type=t)
    return pa.Table.from_arrays(list(cols.values()), schema=arrow_schema())


def _column_numpy(col: pa.ChunkedArray | pa.Array, k: int | None, dtype) -> list[np.ndarray | None]:
    """Per-row numpy arrays for a list column, zero-copy where possible."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    out: list[np.ndarray | None] = []
    offsets = col.offsets.to_numpy()
    values = col.values
    if k is not None:
        if isinstance(values.type, pa.FixedSizeListType):
            flat = values.flatten().to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(-1, k)
        else:  # flat list of N*k values
            flat = values.to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(-1, k)
            offsets = offsets // k
    else:
        flat = values.to_numpy(zero_copy_only=False)
        if dtype is not object:
            flat = flat.astype(dtype, copy=False)
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    for i in range(len(col)):
        out.append(flat[offsets[i] : offsets[i + 1]] if valid[i] else None)
    return out


def table_to_records(table: pa.Table) -> list[FrameRecord]:
    """Decode a table (all columns of version 1, or a projection) into :class:`FrameRecord` s.

    Columns missing from ``table`` are filled with empty / None values, so a reader can project.
    """
    n = table.num_rows
    names = set(table.column_names)
    get: dict[str, list[Any]] = {}
    for name, t in COLUMNS.items():
        if name not in names:
            get[name] = [None] * n
            continue
        col = table.column(name)
        if name in NESTED_WIDTH:
            dtype = np.float32 if name in ("noc_uv", "noc_xyz", "lidar_xyz") else np.float64
            get[name] = _column_numpy(col, NESTED_WIDTH[name], dtype)
        elif name in ("P2", "lidar_to_cam"):
            k = 12 if name == "P2" else 16
            vals = col.combine_chunks().flatten().to_numpy(zero_copy_only=False).reshape(n, k)
            get[name] = [v.reshape(3, 4) if k == 12 else v.reshape(4, 4) for v in vals]
        elif name == "obj_mask_rle":
            get[name] = [None if v is None else [np.asarray(c, dtype=np.int32) for c in v] for v in col.to_pylist()]
        elif name in ("obj_class", "obj_source_type"):
            get[name] = [None if v is None else np.asarray(v, dtype=object) for v in col.to_pylist()]
        elif pa.types.is_list(t):
            get[name] = _column_numpy(col, None, t.value_type.to_pandas_dtype())
        else:
            get[name] = col.to_pylist()
    records = []
    for i in range(n):
        kw = {name: get[name][i] for name in COLUMNS}
        for name in OBJECT_COLUMNS + NOC_COLUMNS:
            if kw[name] is None and name not in NULLABLE:
                kw[name] = _empty(name)
        records.append(FrameRecord(**kw))
    return records


def _empty(name: str):
    if name == "obj_mask_rle":
        return []
    if name in NESTED_WIDTH:
        return np.zeros((0, NESTED_WIDTH[name]), dtype=np.float32 if name.startswith("noc") else np.float64)
    if name == "obj_class":
        return np.zeros(0, dtype=object)
    return np.zeros(0, dtype=COLUMNS[name].value_type.to_pandas_dtype())

