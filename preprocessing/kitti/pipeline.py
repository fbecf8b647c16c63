"""``monojsg preprocess kitti``: a KITTI object-detection tree → shards of schema version 1.

Layout accepted (``root`` = the folder that holds ``training/`` and ``testing/``, or its
``object/`` sub-folder — the common ``kitti/object/training`` nesting)::

    root/ImageSets/{train,val,trainval,test}.txt      (optional)
    root/training/{image_2,calib,label_2,velodyne}/XXXXXX.{png,txt,txt,bin}
    root/testing/{image_2,calib}/XXXXXX.{png,txt}      (no labels; velodyne is not read)

Split resolution (:func:`resolve_split`): ``None`` → every frame of ``training/`` (split name
``training``); ``train`` / ``val`` / ``trainval`` → ``ImageSets/<name>.txt`` (``trainval``
falls back to ``train ∪ val``), frames from ``training/``; ``test`` → ``ImageSets/test.txt`` or
every frame of ``testing/``; a file path → its ids, from ``testing/`` when the file name starts
with ``test`` and from ``training/`` otherwise.

Per frame (:class:`KittiFrameProcessor`): the image bytes are stored untouched (PNG / JPEG
structure checked: PNG chunk CRCs and IEND, JPEG SOI/SOF/EOI; no decode), calibration parsed by
key, labels kept verbatim (DontCare too), the velodyne scan transformed to the rectified camera
and handed to :func:`monojsg.preprocessing.noc.build_noc_targets`. Test frames are lidar-free
rows: image + calibration, no objects, no NOC, ``lidar_xyz`` null.
"""

from __future__ import annotations

import os
import re
import struct
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from monojsg import __version__, storage
from monojsg.geometry import (
    DataFormatError,
    KittiObjects,
    parse_kitti_calib_text,
    parse_kitti_label_lines,
    parse_split_text,
    parse_velodyne_bytes,
    read_split_file,
)
from monojsg.geometry.transforms import transform_points_columns
from monojsg.schema import SCHEMA_VERSION, FrameRecord, object_fields

from ..job import ON_ERROR_CHOICES, JobError, plan_shards, run_sharded_job, summarize_shards
from ..noc import DEFAULT_MARGIN, GROUND_CLEARANCE, NEAR_PLANE, build_noc_targets

#: Default frames per shard (≈ 1.1 MB per KITTI frame with lidar → ≈ 140 MB shards).
DEFAULT_FRAMES_PER_SHARD = 128
NAMED_SPLITS = ("train", "val", "trainval", "test")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# --- layout and splits ----------------------------------------------------------------------


def resolve_root(root_path: str | Path) -> str:
    """The folder holding ``training/`` / ``testing/``: ``root_path`` itself or ``root_path/object``.

    ``root_path`` is a local folder or an object-store URI (:mod:`monojsg.storage`); the result is
    a string of the same kind.
    """
    root = os.fspath(root_path)
    for cand in (root, storage.join(root, "object")):
        if storage.exists(storage.join(cand, "training")) or storage.exists(storage.join(cand, "testing")):
            return cand
    raise DataFormatError(root, "no 'training/' or 'testing/' folder here (nor under 'object/'); "
                                "--root-path must be the folder that holds them")


def _absolute(uri: str) -> str:
    return os.fspath(Path(uri).resolve()) if storage.is_local(uri) else uri


def _parent(uri: str) -> str:
    return os.path.dirname(uri.rstrip("/"))


def _imagesets_dir(root: str, given: str) -> str:
    for cand in (storage.join(root, "ImageSets"), storage.join(given, "ImageSets"), storage.join(_parent(root), "ImageSets")):
        if storage.exists(cand):
            return cand
    return storage.join(root, "ImageSets")


def _folder_ids(folder: str) -> list[str]:
    img = storage.join(folder, "image_2")
    files = storage.list_files(img)
    if not files and not storage.exists(img):
        raise DataFormatError(img, "image folder not found")
    return sorted({stem for stem, ext in (os.path.splitext(os.path.basename(f)) for f in files) if ext.lower() in IMAGE_EXTENSIONS})


def _read_split(uri: str) -> list[str]:
    try:
        text = storage.read_text(uri)
    except storage.StorageError as exc:
        raise DataFormatError(uri, "split file not found" if exc.errno == 2 else f"split file cannot be read ({exc})") from None
    return parse_split_text(text, uri)


@dataclass(frozen=True)
class KittiSplit:
    name: str  # the `split` column
    folder: str  # training/ or testing/ (a local path or a URI)
    frame_ids: tuple[str, ...]
    source: str  # where the ids came from
    labelled: bool


def resolve_split(root_path: str | Path, split: str | None) -> KittiSplit:
    """Frame ids and folder of ``split`` (see the module docstring)."""
    given = os.fspath(root_path)
    root = resolve_root(given)
    sets = _imagesets_dir(root, given)
    if split is None:
        folder = storage.join(root, "training")
        return KittiSplit("training", folder, tuple(_folder_ids(folder)), f"all frames of {folder}", True)
    if split in NAMED_SPLITS:
        test = split == "test"
        folder = storage.join(root, "testing" if test else "training")
        f = storage.join(sets, f"{split}.txt")
        if storage.stat(f) is not None:
            return KittiSplit(split, folder, tuple(_read_split(f)), f, not test)
        if test:
            return KittiSplit(split, folder, tuple(_folder_ids(folder)), f"all frames of {folder}", False)
        train, val = storage.join(sets, "train.txt"), storage.join(sets, "val.txt")
        if split == "trainval" and storage.stat(train) is not None and storage.stat(val) is not None:
            ids = sorted(set(_read_split(train)) | set(_read_split(val)))
            return KittiSplit(split, folder, tuple(ids), f"{train} + {val}", True)
        raise DataFormatError(f, f"split file for '{split}' not found; pass --split PATH, or omit --split "
                                 "to convert every frame of training/")
    p = _absolute(split)
    if storage.stat(p) is None:
        raise DataFormatError(split, f"--split must be one of {', '.join(NAMED_SPLITS)} or an existing file")
    name = os.path.basename(p.rstrip("/"))
    test = name.lower().startswith("test")
    folder = storage.join(root, "testing" if test else "training")
    return KittiSplit(os.path.splitext(name)[0], folder, tuple(_read_split(p)), p, not test)


# --- images ------------------------------------------------------------------------------------


def inspect_image(data: bytes, path: str | Path) -> tuple[str, int, int]:
    """Check an encoded image's structure without decoding it; returns ``(format, height, width)``.

    PNG: signature, IHDR first, every chunk's CRC, IEND last. JPEG: SOI, a SOF marker, EOI.
    Raises :class:`DataFormatError` naming ``path`` for anything else (truncated, corrupt, unknown).
    """
    if data.startswith(_PNG_MAGIC):
        pos, n = 8, len(data)
        width = height = None
        seen_end = False
        while pos < n:
            if pos + 8 > n:
                raise DataFormatError(path, f"corrupt PNG: truncated chunk header at byte {pos}")
            length, ctype = struct.unpack(">I4s", data[pos : pos + 8])
            end = pos + 12 + length
            if end > n:
                raise DataFormatError(path, f"corrupt PNG: chunk {ctype!r} truncated (file ends at byte {n})")
            crc = struct.unpack(">I", data[end - 4 : end])[0]
            if zlib.crc32(data[pos + 4 : end - 4]) != crc:
                raise DataFormatError(path, f"corrupt PNG: CRC mismatch in chunk {ctype!r} at byte {pos}")
            if width is None:
                if ctype != b"IHDR" or length < 8:
                    raise DataFormatError(path, "corrupt PNG: first chunk is not IHDR")
                width, height = struct.unpack(">II", data[pos + 8 : pos + 16])
            if ctype == b"IEND":
                seen_end = True
                break
            pos = end
        if not seen_end:
            raise DataFormatError(path, "corrupt PNG: no IEND chunk (truncated file?)")
        if not width or not height:
            raise DataFormatError(path, "corrupt PNG: zero image size")
        return "png", int(height), int(width)
    if data.startswith(b"\xff\xd8"):
        if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise DataFormatError(path, "corrupt JPEG: no end-of-image marker (truncated file?)")
        pos, n = 2, len(data)
        while pos + 4 <= n:
            if data[pos] != 0xFF:
                raise DataFormatError(path, f"corrupt JPEG: bad marker at byte {pos}")
            marker = data[pos + 1]
            if marker == 0xFF:
                pos += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                pos += 2
                continue
            seg = struct.unpack(">H", data[pos + 2 : pos + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                if pos + 9 > n:
                    break
                height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
                if not width or not height:
                    raise DataFormatError(path, "corrupt JPEG: zero image size")
                return "jpeg", int(height), int(width)
            if marker == 0xDA:
                break
            pos += 2 + seg
        raise DataFormatError(path, "corrupt JPEG: no frame header (SOF) before the scan data")
    raise DataFormatError(path, "not a PNG or JPEG image")


def _read_input(uri: str, what: str) -> bytes:
    try:
        return storage.read_bytes(uri)
    except storage.StorageError as exc:
        raise DataFormatError(uri, f"{what} file not found" if exc.errno == 2 else f"{what} file cannot be read ({exc})") from None


def _read_image(folder: str, frame_id: str) -> tuple[str, bytes]:
    """``(uri, bytes)`` of the frame's image, trying the extensions in order (one GET each on a store)."""
    for ext in IMAGE_EXTENSIONS:
        uri = storage.join(folder, "image_2", f"{frame_id}{ext}")
        try:
            return uri, storage.read_bytes(uri)
        except storage.StorageError as exc:
            if exc.errno != 2:
                raise DataFormatError(uri, f"image file cannot be read ({exc})") from None
    raise DataFormatError(storage.join(folder, "image_2", f"{frame_id}.png"), "image file not found")


def _read_text_input(uri: str, what: str) -> str:
    try:
        return _read_input(uri, what).decode("utf-8")
    except UnicodeDecodeError:
        raise DataFormatError(uri, f"{what} file is not text") from None


# --- one frame ---------------------------------------------------------------------------------


class KittiFrameProcessor:
    """Picklable ``frame_id -> FrameRecord`` for one split (runs in the worker processes)."""

    def __init__(self, split: KittiSplit, margin: float = DEFAULT_MARGIN, ground_clearance: float = GROUND_CLEARANCE,
                 store_lidar: bool = True) -> None:
        self.split = split
        self.margin = float(margin)
        self.ground_clearance = float(ground_clearance)
        self.store_lidar = store_lidar

    def __call__(self, frame_id: str) -> FrameRecord:
        folder = self.split.folder
        img_path, image = _read_image(folder, frame_id)
        fmt, height, width = inspect_image(image, img_path)
        labelled = self.split.labelled
        calib_uri = storage.join(folder, "calib", f"{frame_id}.txt")
        calib = parse_kitti_calib_text(_read_text_input(calib_uri, "calibration"), calib_uri, require_lidar=labelled)
        if labelled:
            label_uri = storage.join(folder, "label_2", f"{frame_id}.txt")
            objects = parse_kitti_label_lines(_read_text_input(label_uri, "label").splitlines(), label_uri)
        else:
            objects = KittiObjects.empty()
        rec = FrameRecord(
            dataset="kitti",
            split=self.split.name,
            frame_id=frame_id,
            image=image,
            image_format=fmt,
            image_height=height,
            image_width=width,
            P2=calib.P2,
            lidar_to_cam=calib.lidar_to_cam,
            **object_fields(objects),
            obj_num_noc=np.zeros(len(objects), np.int32),
            obj_num_lidar_points=np.zeros(len(objects), np.int32),
            obj_mask_rle=[],
            noc_obj_index=np.zeros(0, np.int16),
            noc_uv=np.zeros((0, 2), np.float32),
            noc_xyz=np.zeros((0, 3), np.float32),
            noc_depth=np.zeros(0, np.float32),
        )
        if not labelled:
            return rec
        velo_uri = storage.join(folder, "velodyne", f"{frame_id}.bin")
        scan = parse_velodyne_bytes(_read_input(velo_uri, "velodyne"), velo_uri)
        pts = transform_points_columns(calib.lidar_to_cam, scan)
        t = build_noc_targets(pts, calib.P2, height, width, objects, self.margin,
                              ground_clearance=self.ground_clearance, return_masks=False)
        rec.obj_num_noc = t.obj_num_noc
        rec.obj_num_lidar_points = t.obj_num_lidar_points
        rec.obj_mask_rle = t.obj_mask_rle
        rec.noc_obj_index = t.noc_obj_index
        rec.noc_uv = t.noc_uv
        rec.noc_xyz = t.noc_xyz
        rec.noc_depth = t.noc_depth
        rec.lidar_xyz = t.lidar_xyz if self.store_lidar else None
        return rec


# --- the job -----------------------------------------------------------------------------------


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-]+", "_", name) or "split"


def preprocess_kitti(
    root_path: str | Path,
    out_dir: str | Path,
    split: str | None = None,
    workers: int = 1,
    resume: bool = False,
    frames_per_shard: int = DEFAULT_FRAMES_PER_SHARD,
    box_margin: float = DEFAULT_MARGIN,
    on_error: str = "fail",
    progress: bool = True,
    *,
    ground_clearance: float = GROUND_CLEARANCE,
    store_lidar: bool = True,
) -> dict[str, Any]:
    """Convert a KITTI tree into shards + ``manifest.json``; returns the summary (also in the manifest).

    Args:
        root_path: folder holding ``training/`` / ``testing/`` (or their ``object/`` parent).
        out_dir: output folder.
        split: ``None`` (all of ``training/``), ``train``/``val``/``trainval``/``test`` or a file.
        workers: processes; the output does not depend on it.
        resume: keep finished shards whose manifest entry matches (ids, config, checksum).
        frames_per_shard: frames per Parquet file.
        box_margin: total enlargement of each box dimension for the NOC in-box test (m).
        on_error: ``"fail"`` (raise :class:`~monojsg.preprocessing.job.JobError`) or ``"skip"``.
        progress: tqdm bar.
        ground_clearance: see :data:`monojsg.preprocessing.noc.GROUND_CLEARANCE`.
        store_lidar: fill ``lidar_xyz`` (every z-buffered in-image point).
    Returns:
        ``dict`` with ``frames``, ``objects`` (per class), ``noc_per_object`` (p5/median/p95),
        ``objects_without_noc``, ``noc_samples``, ``skipped``, ``frames_processed``,
        ``frames_reused``, ``shards``, ``wall_s``, ``frames_per_s``, ``out_dir``.
    Raises:
        DataFormatError: bad root or split file. JobError: a bad frame with ``on_error="fail"``.
    """
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {ON_ERROR_CHOICES}, got {on_error!r}")
    if box_margin < 0:
        raise ValueError(f"box_margin must be >= 0, got {box_margin}")
    t0 = time.perf_counter()
    sp = resolve_split(root_path, split)
    config = {
        "dataset": "kitti",
        "split": sp.name,
        "split_source": sp.source,
        "root_path": _absolute(resolve_root(root_path)),
        "folder": os.path.basename(sp.folder.rstrip("/")),
        "labelled": sp.labelled,
        "box_margin": float(box_margin),
        "ground_clearance": float(ground_clearance),
        "near_plane": NEAR_PLANE,
        "frames_per_shard": int(frames_per_shard),
        "store_lidar": bool(store_lidar),
        "schema_version": SCHEMA_VERSION,
    }
    plans = plan_shards(sp.frame_ids, frames_per_shard, f"kitti-{_safe(sp.name)}")
    proc = KittiFrameProcessor(sp, box_margin, ground_clearance, store_lidar)
    res = run_sharded_job(out_dir, plans, proc, dataset="kitti", split=sp.name, config=config, workers=workers,
                          resume=resume, on_error=on_error, progress=progress, desc=f"kitti {sp.name}",
                          code_version=__version__)
    summary = summarize_shards(out_dir, res.manifest)
    wall = time.perf_counter() - t0
    summary.update(
        split=sp.name,
        skipped=len(res.skipped),
        skipped_frames=[{k: s[k] for k in ("frame_id", "reason")} for s in res.skipped],
        frames_processed=res.frames_processed,
        frames_reused=res.frames_reused,
        shards=len(res.manifest.shards),
        shards_written=res.shards_written,
        shards_reused=res.shards_reused,
        workers=int(workers),
        wall_s=round(wall, 3),
        frames_per_s=round(res.frames_processed / res.wall_s, 2) if res.wall_s > 0 and res.frames_processed else None,
        cpu_s={"parent": round(res.parent_cpu_s, 3), "workers": round(res.worker_cpu_s, 3)},
        out_dir=os.fspath(out_dir),
    )
    res.manifest.summary = summary
    res.manifest.write(out_dir)
    return summary


def format_summary(s: dict[str, Any]) -> str:
    """Human-readable summary of :func:`preprocess_kitti`."""
    noc = s["noc_per_object"]

    def f(v):
        return "-" if v is None else f"{v:.0f}"

    lines = [
        f"kitti {s['split']}: {s['frames']} frames in {s['shards']} shards -> {s['out_dir']}",
        "  objects: " + (", ".join(f"{k} {v}" for k, v in s["objects"].items()) or "none"),
        f"  NOC samples per object (DontCare excluded): p5 {f(noc['p5'])}, median {f(noc['median'])}, "
        f"p95 {f(noc['p95'])}; objects without NOC: {s['objects_without_noc']}; total {s['noc_samples']}",
        f"  skipped: {s['skipped']}" + "".join(f"\n    {x['reason']}" for x in s["skipped_frames"][:20])
        + (f"\n    ... and {s['skipped'] - 20} more (see manifest.json)" if s["skipped"] > 20 else ""),
        f"  converted {s['frames_processed']} frames, reused {s['frames_reused']} "
        f"({s['shards_reused']} shards) in {s['wall_s']:.1f} s"
        + (f", {s['frames_per_s']:.1f} frames/s with {s['workers']} worker(s)" if s["frames_per_s"] else ""),
    ]
    return "\n".join(lines)


__all__ = [
    "DEFAULT_FRAMES_PER_SHARD",
    "JobError",
    "KittiFrameProcessor",
    "KittiSplit",
    "format_summary",
    "inspect_image",
    "preprocess_kitti",
    "read_split_file",
    "resolve_root",
    "resolve_split",
]
