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
import struct
import sys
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
from monojsg.schema import SCHEMA_VERSION, FrameRecord, object_fields, safe_name

from ..engine import ON_ERROR_CHOICES, JobError, JobResult, job_summary, plan_frame_shards, run_job, summarize_shards
from ..engine.job import format_causes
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

    def holds_splits(folder: str) -> bool:
        return storage.exists(storage.join(folder, "training")) or storage.exists(storage.join(folder, "testing"))

    for cand in (root, storage.join(root, "object")):
        if holds_splits(cand):
            return cand
    if not storage.exists(root):
        raise DataFormatError(root, "--root-path does not exist (it must be the KITTI folder that holds training/ "
                                    "and ImageSets/, or their object/ parent)")
    name = os.path.basename(root.rstrip("/"))
    parent = _parent(root)
    if name in FRAME_PARTS and parent and holds_splits(_parent(parent)):  # e.g. training/image_2
        hint = f"it is the {name}/ folder of {os.path.basename(parent)}/: use --root-path {_parent(parent)}"
    elif name in ("training", "testing") or any(storage.exists(storage.join(root, p)) for p in FRAME_PARTS):
        hint = (f"it is a split folder itself ({name}/ with image_2/, calib/, ...): use its parent, "
                f"--root-path {parent or '..'}")
    elif parent and holds_splits(parent):  # e.g. ImageSets/, or an object/ beside training/
        hint = f"its parent holds them: use --root-path {parent}"
    else:
        hint = "--root-path must be the folder that holds them"
    raise DataFormatError(root, f"no 'training/' or 'testing/' folder here (nor under 'object/'); {hint}")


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
    return parse_split_text(_read_text_input(uri, "split"), uri)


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
    named = storage.join(sets, f"{split}.txt")
    if "/" not in split and "\\" not in split and not split.endswith(".txt") and storage.stat(named) is not None:
        test = split.lower().startswith("test")  # any ImageSets/NAME.txt; test* ids come from testing/
        folder = storage.join(root, "testing" if test else "training")
        return KittiSplit(split, folder, tuple(_read_split(named)), named, not test)
    p = _absolute(split)
    if storage.stat(p) is None:
        have = [os.path.splitext(os.path.basename(u))[0] for u in storage.list_files(sets, suffix=".txt")]
        raise DataFormatError(split, f"--split must be one of {', '.join(NAMED_SPLITS)}, the NAME of an "
                                     f"ImageSets/NAME.txt ({', '.join(have) or f'none in {sets}'}) or an existing file")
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


def _unreadable(uri: str, what: str, exc: OSError) -> DataFormatError:
    """The error of an input that exists but could not be read: cause ``io`` (retried by ``--resume``)."""
    err = DataFormatError(uri, f"{what} file cannot be read ({exc})")
    err.cause = "io"  # type: ignore[attr-defined]
    return err


def _read_input(uri: str, what: str) -> bytes:
    try:
        return storage.read_bytes(uri)
    except storage.StorageError as exc:
        if exc.errno == 2:
            raise DataFormatError(uri, f"{what} file not found") from None
        raise _unreadable(uri, what, exc) from None


def _read_image(folder: str, frame_id: str) -> tuple[str, bytes]:
    """``(uri, bytes)`` of the frame's image, trying the extensions in order (one GET each on a store)."""
    for ext in IMAGE_EXTENSIONS:
        uri = storage.join(folder, "image_2", f"{frame_id}{ext}")
        try:
            return uri, storage.read_bytes(uri)
        except storage.StorageError as exc:
            if exc.errno != 2:
                raise _unreadable(uri, "image", exc) from None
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

#: The files of a labelled frame (folder → extension; the image's extension comes from its listing).
FRAME_PARTS = {"image_2": None, "calib": ".txt", "label_2": ".txt", "velodyne": ".bin"}


def split_inputs(sp: KittiSplit) -> tuple[dict[str, list[str]], list[str]]:
    """Each frame's input file URIs, and one message per part with missing files — each folder listed once.

    Returns ``(inputs, problems)``: ``inputs[frame_id]`` are the URIs of its image, calibration and
    (labelled splits) label and velodyne files that exist; ``problems`` reads like
    ``"3704 of 3712 ids have no image_2 file (…/training/image_2; first: 000000, …)"``.
    """
    folder = os.fspath(sp.folder)
    parts = list(FRAME_PARTS) if sp.labelled else ["image_2", "calib"]
    found: dict[str, dict[str, str]] = {}
    for part in parts:
        d = storage.join(folder, part)
        by_id: dict[str, str] = {}
        for uri in storage.list_files(d):
            stem, ext = os.path.splitext(uri.rsplit("/", 1)[-1])
            if part == "image_2":
                if ext.lower() in IMAGE_EXTENSIONS and (stem not in by_id or IMAGE_EXTENSIONS.index(ext.lower())
                                                         < IMAGE_EXTENSIONS.index(os.path.splitext(by_id[stem])[1].lower())):
                    by_id[stem] = uri
            elif ext == FRAME_PARTS[part]:
                by_id[stem] = uri
        found[part] = by_id
    problems = []
    n = len(sp.frame_ids)
    missing = {part: [f for f in sp.frame_ids if f not in found[part]] for part in parts}
    done: set[str] = set()
    for part in parts:
        miss = missing[part]
        if not miss or part in done:
            continue
        same = [q for q in parts if q != part and q not in done and missing[q] == miss]  # one message, not four
        done.update([part, *same])
        first = ", ".join(miss[:5]) + (", …" if len(miss) > 5 else "")
        nor = f", nor {_or_list(same)} files" if same else ""
        problems.append(f"{len(miss)} of {n} ids have no {part} file ({storage.join(folder, part)}; first: {first}){nor}")
    inputs = {f: [found[p][f] for p in parts if f in found[p]] for f in sp.frame_ids}
    return inputs, problems


def _or_list(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]


def missing_files_message(sp: KittiSplit, inputs: dict[str, list[str]], problems: list[str]) -> str:
    """The error for ids of a split without their files: the counts and first ids (``problems`` of
    :func:`split_inputs`), then the two ways out — a split file of the frames at hand, or ``--on-error skip``."""
    parts = len(FRAME_PARTS) if sp.labelled else 2
    complete = sum(len(v) == parts for v in inputs.values())
    sets = _imagesets_dir(_parent(os.fspath(sp.folder)), _parent(os.fspath(sp.folder)))
    names = [os.path.splitext(os.path.basename(u))[0] for u in storage.list_files(sets, suffix=".txt")]
    named = f", or the NAME of an ImageSets/NAME.txt: {', '.join(names)}" if names else ""
    return ("; ".join(problems) + f". Nothing converted: {complete} of {len(inputs)} ids have all their files. "
            f"Either list only the frames you have in a split file (--split FILE{named}), or convert the {complete} "
            "complete frames and record the others as skipped (--on-error skip)")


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
    backend: str = "local",
    ray_address: str | None = None,
    max_retries: int = 1,
    fingerprint_mode: str = "stat",
    break_lease: bool = False,
    rebuild_manifest: bool = False,
    log=None,
) -> dict[str, Any]:
    """Convert a KITTI split into shards + ``manifest-kitti-<split>.json``; returns the summary (also in the manifest).

    Args:
        root_path: folder holding ``training/`` / ``testing/`` (or their ``object/`` parent).
        out_dir: output folder or URI.
        split: ``None`` (all of ``training/``), ``train``/``val``/``trainval``/``test``, the NAME of
            any ``ImageSets/NAME.txt``, or a file.
        workers: 1 converts in this process; more: worker processes (``local``) or the CPUs of a
            local Ray instance; the output does not depend on it.
        resume: reuse finished shards whose fingerprint matches (config, code, inputs); logs what
            is reused and why the rest is redone.
        frames_per_shard: frames per Parquet file.
        box_margin: total enlargement of each box dimension for the NOC in-box test (m).
        on_error: ``"fail"`` (raise :class:`~monojsg.preprocessing.engine.JobError`) or ``"skip"``.
            Files missing for ids of the split are found before any work: ``"fail"`` raises a
            :class:`DataFormatError` naming the split file, ``"skip"`` logs it and skips those frames.
        progress: tqdm bar.
        ground_clearance: see :data:`monojsg.preprocessing.noc.GROUND_CLEARANCE`.
        store_lidar: fill ``lidar_xyz`` (every z-buffered in-image point).
        backend: ``"local"`` or ``"ray"`` (``ray_address``: a running cluster).
        max_retries: retries of a shard whose worker died.
        fingerprint_mode: ``"stat"`` (inputs' sizes and mtimes) or ``"content"`` (their bytes' sha256 too).
        break_lease: take this split's lease even from a live job.
        rebuild_manifest: rebuild a corrupt manifest from the shards' footers (else the job refuses).
        log: where messages go (default: stderr).
    Returns:
        ``dict`` with ``frames``, ``objects`` (per class), ``noc_per_object`` (p5/median/p95),
        ``objects_without_noc``, ``noc_samples``, ``skipped``, ``frames_processed`` (converted in this
        run), ``frames_reused``, ``shards``, ``wall_s``, ``frames_per_s`` (converted frames only),
        ``time_s`` (where the wall time went), ``out_dir``.
    Raises:
        DataFormatError: bad root or split file, or (``on_error="fail"``) files missing for ids of the
        split. JobError: a bad frame with ``on_error="fail"``, a dead worker after its retries.
    """
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {ON_ERROR_CHOICES}, got {on_error!r}")
    if box_margin < 0:
        raise ValueError(f"box_margin must be >= 0, got {box_margin}")
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    sp = resolve_split(root_path, split)
    inputs, problems = split_inputs(sp)
    if problems:
        if on_error == "fail":  # checked before any work; the split file (or folder) is named
            raise DataFormatError(sp.source, missing_files_message(sp, inputs, problems))
        for msg in problems:
            log(f"warning: {sp.source}: {msg}; those frames are skipped")
    root = resolve_root(root_path)
    config = {  # nothing location-dependent: a moved tree keeps its fingerprints
        "dataset": "kitti",
        "split": sp.name,
        "split_source": sp.source.replace(storage.join(root, "x")[:-1], ""),  # paths under the root, relative
        "folder": os.path.basename(sp.folder.rstrip("/")),
        "labelled": sp.labelled,
        "box_margin": float(box_margin),
        "ground_clearance": float(ground_clearance),
        "near_plane": NEAR_PLANE,
        "frames_per_shard": int(frames_per_shard),
        "store_lidar": bool(store_lidar),
        "schema_version": SCHEMA_VERSION,
    }
    prefix = f"kitti-{safe_name(sp.name)}"
    proc = KittiFrameProcessor(sp, box_margin, ground_clearance, store_lidar)
    tasks = plan_frame_shards(sp.frame_ids, frames_per_shard, prefix, proc, inputs.__getitem__)

    def summarize(res: JobResult) -> dict[str, Any]:
        ts = time.perf_counter()
        summary = summarize_shards(out_dir, res.manifest, known=res.object_stats)
        summary.update(job_summary(res))
        summary["time_s"]["summary_s"] = round(time.perf_counter() - ts, 3)
        wall = time.perf_counter() - t0
        summary.update(
            split=sp.name,
            skipped=len(res.skipped),
            skipped_frames=[{k: s.get(k) for k in ("frame_id", "reason", "cause")} for s in res.skipped],
            frames_processed=res.frames_converted,
            shards=len(res.manifest.shards),
            wall_s=round(wall, 3),
            frames_per_s=round(res.frames_converted / wall, 2) if wall > 0 and res.frames_converted else None,
            out_dir=os.fspath(out_dir),
            root_path=_absolute(root),
            manifest=res.manifest.file_name,
        )
        return summary

    res = run_job(out_dir, tasks, dataset="kitti", split=sp.name, config=config, input_root=root,
                  workers=workers, backend=backend, ray_address=ray_address, max_retries=max_retries,
                  resume=resume, on_error=on_error, progress=progress, desc=f"kitti {sp.name}",
                  code_version=__version__, fingerprint_mode=fingerprint_mode, break_lease=break_lease,
                  rebuild_manifest=rebuild_manifest, summarize=summarize, log=log)
    summary = res.summary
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
        f"  skipped: {s['skipped']} ({format_causes(s['skipped_by_cause'])})"
        + "".join(f"\n    [{x.get('cause', 'data')}] {x['reason']}" for x in s["skipped_frames"][:20])
        + (f"\n    ... and {s['skipped'] - 20} more (see {s.get('manifest', 'the manifest')})" if s["skipped"] > 20 else ""),
        f"  converted {s['frames_processed']} frames ({s['frames_skipped_now']} skipped), reused "
        f"{s['frames_reused']} ({s['shards_reused']} shards) in {s['wall_s']:.1f} s"
        + (f", {s['frames_per_s']:.1f} frames/s (converted frames) with {s['workers']} worker(s), {s['executor']}"
           if s["frames_per_s"] else ""),
    ]
    if s.get("retries"):
        lines.append(f"  dead workers retried: {len(s['retries'])}")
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
