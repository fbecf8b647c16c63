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


def mask_to_rle(mask: np.ndarray) -> np.ndarray:
    """Binary ``[H, W]`` mask → COCO uncompressed RLE counts (column-major, first run = zeros)."""
    flat = np.asarray(mask, dtype=bool).reshape(-1, order="F")
    if flat.size == 0:
        return np.zeros(0, dtype=np.int32)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds)
    if flat[0]:
        counts = np.concatenate([[0], counts])
    return counts.astype(np.int32)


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

