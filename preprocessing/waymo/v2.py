"""Waymo v2 Parquet segments, read with pyarrow and numpy only — one segment at a time, each file once.

Layout ``<root>/<split>/<component>/<segment>.parquet``; columns ``key.<field>`` and
``[<ComponentClass>].<path>`` (format note §1). Quirks of real files are tolerated: enum keys
stored as int8, int32 or strings (``'FRONT'``), transforms as ``fixed_size_list<float32|float64>``,
extra columns (a leading ``index``), rows in any order and row groups of any size.

Memory (§1.5: one segment's ``lidar`` + ``lidar_camera_projection`` are ≈ 10 GB decoded): the big
components are streamed in small record batches with column projection, rows of unwanted frames
are dropped as they come, and only what the camera needs is kept between passes —

1. ``lidar_camera_projection``: a packed bit mask per (frame, laser, return) of the pixels that
   project into the camera;
2. ``lidar``: the vehicle-frame points of those pixels (and, for TOP, their pixel indices);
3. ``lidar_pose``: the TOP pixels' poses, applied at once (motion compensation);
4. ``camera_image``: the camera's JPEGs of the wanted frames;

then frames are assembled in timestamp order. The small components (calibrations, poses, boxes)
are read whole with column projection and filtered rows. Every component file is closed as soon as
its pass is done (at most one open at a time, also when a pass stops early).

Reads scale with the frames converted: with ``frame_stride`` k the streamed components read only
the row groups whose ``key.frame_timestamp_micros`` statistics (min / max) can hold a wanted
frame (:func:`row_groups_for`); a file without statistics, or whose row groups each span many
frames, is read whole (a Parquet reader cannot read part of a row group's column chunk). Every
byte the reader asks of its files is counted (:attr:`SegmentReader.bytes_read`).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from monojsg import storage
from monojsg.geometry import DataFormatError

from .frame import CAMERA_NAMES, CameraCalibration, CameraFrame, WaymoLabels
from .range_image import LASER_NAMES, TOP, LaserCalibration, motion_compensate, range_image_to_points, select_pixels

#: Component tag → class name of its columns (``v2/__init__.py: TAG_BY_COMPONENT``).
COMPONENT_CLASS = {
    "camera_image": "CameraImageComponent",
    "camera_calibration": "CameraCalibrationComponent",
    "lidar": "LiDARComponent",
    "lidar_calibration": "LiDARCalibrationComponent",
    "lidar_pose": "LiDARPoseComponent",
    "lidar_camera_projection": "LiDARCameraProjectionComponent",
    "lidar_box": "LiDARBoxComponent",
    "projected_lidar_box": "ProjectedLiDARBoxComponent",
    "vehicle_pose": "VehiclePoseComponent",
}
#: Needed for every segment (``lidar_pose`` only when the segment has TOP rows).
REQUIRED = ("camera_image", "camera_calibration", "lidar", "lidar_calibration", "lidar_box", "vehicle_pose")
#: Used when present: the camera projection of the lidar (else points are projected), Waymo's list of
#: boxes in each camera (else the box projection decides).
OPTIONAL = ("lidar_pose", "lidar_camera_projection", "projected_lidar_box")

SEG, TS, CAM, LASER, OBJ = (
    "key.segment_context_name",
    "key.frame_timestamp_micros",
    "key.camera_name",
    "key.laser_name",
    "key.laser_object_id",
)
#: Rows per record batch when streaming the range-image components (≈ 3–30 MB per row).
STREAM_BATCH_ROWS = 4
#: Read buffer for streamed column chunks, so a chunk is never loaded whole.
STREAM_BUFFER_BYTES = 1 << 23


def col(component: str, path: str) -> str:
    """Column name of ``path`` in ``component``: ``[<Class>].<path>``."""
    return f"[{COMPONENT_CLASS[component]}].{path}"


class WaymoSegmentError(DataFormatError):
    """Bad input in one segment; names the segment and the component (and its file).

    ``cause``: ``"data"`` (malformed) or ``"io"`` (a file that could not be read).
    """

    def __init__(self, segment: str, component: str | None, path: str | Path | None, message: str,
                 cause: str = "data") -> None:
        self.segment = segment
        self.component = component
        self.cause = cause
        what = f"segment {segment}" + (f", component {component}" if component else "")
        super().__init__(path, f"{what}: {message}")


def component_path(root: str | os.PathLike[str], split: str, component: str, segment: str) -> str:
    """``<root>/<split>/<component>/<segment>.parquet`` (``root`` a local folder or a URI)."""
    return storage.join(root, split, component, f"{segment}.parquet")


def list_segments(root: str | os.PathLike[str], split: str) -> list[str]:
    """Segment names present in any required component folder of ``<root>/<split>`` (sorted)."""
    names: set[str] = set()
    for comp in REQUIRED:
        for f in storage.list_files(storage.join(root, split, comp), suffix=".parquet"):
            names.add(os.path.basename(f)[: -len(".parquet")])
    return sorted(names)


@dataclass
class _ReadCount:
    bytes: int = 0  # what the reader asked of its files (storage.CountingFile adds to it)


def row_groups_for(pf: pq.ParquetFile, wanted: np.ndarray) -> list[int] | None:
    """Row groups of ``pf`` whose ``key.frame_timestamp_micros`` min / max can hold one of ``wanted`` (sorted);
    None (read all) when the file has no such statistics."""
    md = pf.metadata
    try:
        ci = pf.schema_arrow.names.index(TS)
    except ValueError:
        return None
    if md.schema.column(ci).path != TS:  # nested columns shift the leaf index: find it by path
        leaves = [md.schema.column(j).path for j in range(md.num_columns)]
        if TS not in leaves:
            return None
        ci = leaves.index(TS)
    out = []
    for i in range(md.num_row_groups):
        st = md.row_group(i).column(ci).statistics
        if st is None or not st.has_min_max:
            return None
        lo, hi = int(st.min), int(st.max)
        j = int(np.searchsorted(wanted, lo))
        if j < wanted.size and wanted[j] <= hi:
            out.append(i)
    return out


# --- key and value decoding -------------------------------------------------------------------


def _plain(arr: pa.Array | pa.ChunkedArray) -> pa.Array:
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks() if arr.num_chunks != 1 else arr.chunk(0)
    if pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_decode()
    return arr


def enum_values(arr: pa.Array | pa.ChunkedArray, names: dict[str, int]) -> np.ndarray:
    """An enum key column (int8 / int32 / int64 or its name as a string) → ``int64 [n]``."""
    arr = _plain(arr)
    if pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type):
        vals = arr.to_pylist()
        out = np.empty(len(vals), dtype=np.int64)
        for i, v in enumerate(vals):
            if v in names:
                out[i] = names[v]
            elif v is not None and v.lstrip("-").isdigit():
                out[i] = int(v)
            else:
                raise ValueError(f"unknown enum value {v!r} (expected one of {sorted(names)})")
        return out
    return arr.cast(pa.int64()).to_numpy(zero_copy_only=False)


def int_values(arr) -> np.ndarray:
    arr = _plain(arr)
    if pa.types.is_string(arr.type):
        return np.array([int(v) for v in arr.to_pylist()], dtype=np.int64)
    return arr.cast(pa.int64()).to_numpy(zero_copy_only=False)


def float_values(arr) -> np.ndarray:
    arr = _plain(arr)
    return arr.cast(pa.float64()).to_numpy(zero_copy_only=False)


def fixed_values(arr, k: int) -> np.ndarray:
    """A ``fixed_size_list<T>[k]`` (or ``list<T>`` of length k) column → ``float64 [n, k]``."""
    arr = _plain(arr)
    flat = arr.flatten().cast(pa.float64()).to_numpy(zero_copy_only=False)
    if flat.size != len(arr) * k:
        raise ValueError(f"expected {k} values per row, got {flat.size} for {len(arr)} rows")
    return flat.reshape(len(arr), k)


def list_rows(arr) -> tuple[np.ndarray, np.ndarray]:
    """A ``list<T>`` column → (flat values, offsets ``[n + 1]`` into them), without Python lists."""
    arr = _plain(arr)
    offsets = arr.offsets.to_numpy()
    values = arr.values.to_numpy(zero_copy_only=False)
    return values, offsets


#: Margin (px) around the image within which points are kept when there is no camera projection
#: component; TOP points move by motion compensation after this test.
NEAR_IMAGE_MARGIN_PX = 64


def _near_image(points_vehicle: np.ndarray, camera: CameraCalibration) -> np.ndarray:
    """Points that project within :data:`NEAR_IMAGE_MARGIN_PX` of the image, in front of the camera."""
    from monojsg.geometry import project, transform_points

    pc = transform_points(camera.lidar_to_cam, points_vehicle)
    uv, _ = project(pc, camera.P2)
    m = NEAR_IMAGE_MARGIN_PX
    return (pc[:, 2] > 0.05) & (uv[:, 0] > -m) & (uv[:, 0] < camera.width + m) & (uv[:, 1] > -m) & (
        uv[:, 1] < camera.height + m)


# --- the segment ------------------------------------------------------------------------------


@dataclass
class SegmentIndex:
    """What a segment holds: its frames (sorted timestamps) and the lasers of each."""

    timestamps: np.ndarray
    lasers: list[int]


class SegmentReader:
    """One v2 segment of one split: validates its components, then yields :class:`CameraFrame` s.

    Args:
        root, split, segment: where (``<root>/<split>/<component>/<segment>.parquet``).
        camera_name: the camera (``CameraName``; 1 = FRONT).
        returns: range-image returns to use (1, 2).
    Raises:
        WaymoSegmentError naming the segment and the component for a missing or unreadable
        component file, a missing column, or components that disagree on the frames.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        segment: str,
        camera_name: int = CAMERA_NAMES["FRONT"],
        returns: tuple[int, ...] = (1, 2),
    ) -> None:
        self.root, self.split, self.segment = os.fspath(root), split, segment
        self.camera_name = int(camera_name)
        self.returns = tuple(returns)
        self.paths: dict[str, str] = {}
        self._counter = _ReadCount()
        self._metadata: dict[str, pq.FileMetaData] = {}
        for comp in REQUIRED + OPTIONAL:
            p = component_path(root, split, comp, segment)
            if storage.stat(p) is not None:
                self.paths[comp] = p
            elif comp in REQUIRED:
                raise WaymoSegmentError(segment, comp, p, "component file is missing")

    # -- low-level reading with errors that name the component --------------------------------
    def _err(self, comp: str, message: str, cause: str = "data") -> WaymoSegmentError:
        return WaymoSegmentError(self.segment, comp, self.paths.get(comp), message, cause)

    @property
    def bytes_read(self) -> int:
        """Bytes read from the segment's files so far (what an object store would serve)."""
        return self._counter.bytes

    @contextmanager
    def _file(self, comp: str, streamed: bool = False) -> Iterator[pq.ParquetFile]:
        """The component's file, open for the ``with`` block."""
        try:
            source = storage.CountingFile(storage.open_input(self.paths[comp]), self._counter)
        except OSError as exc:
            raise self._err(comp, f"cannot be opened ({exc})", "io") from None
        try:
            md = self._metadata.get(comp)  # each footer is read once per segment
            try:
                if streamed:
                    pf = pq.ParquetFile(source, metadata=md, buffer_size=STREAM_BUFFER_BYTES, pre_buffer=False)
                else:
                    pf = pq.ParquetFile(source, metadata=md)
            except pa.ArrowInvalid as exc:
                raise self._err(comp, f"not a readable Parquet file ({exc})") from None
            except OSError as exc:
                raise self._err(comp, f"cannot be read ({exc})", "io") from None
            self._metadata[comp] = pf.metadata
            yield pf
        finally:
            source.close()

    def _schema_names(self, comp: str) -> list[str]:
        with self._file(comp) as pf:
            return list(pf.schema_arrow.names)

    def _check_columns(self, comp: str, pf: pq.ParquetFile, columns: list[str]) -> None:
        have = set(pf.schema_arrow.names)
        missing = [c for c in columns if c not in have]
        if missing:
            raise self._err(comp, f"missing column(s) {missing}")

    def _read(self, comp: str, columns: list[str]) -> pa.Table:
        with self._file(comp) as pf:
            self._check_columns(comp, pf, columns)
            try:
                t = pf.read(columns=columns, use_threads=False)
            except pa.ArrowInvalid as exc:
                raise self._err(comp, f"cannot be read ({exc})") from None
            except OSError as exc:
                raise self._err(comp, f"cannot be read ({exc})", "io") from None
        if SEG in t.column_names:  # a file must hold only its own segment's rows
            seg = _plain(t.column(SEG))
            t = t.filter(pc.equal(seg, self.segment))
        return t

    def _stream(self, comp: str, columns: list[str], wanted: set[int] | None = None) -> Iterator[pa.RecordBatch]:
        """Record batches of ``columns``; with ``wanted`` timestamps only the row groups that can hold them."""
        with self._file(comp, streamed=True) as pf:
            self._check_columns(comp, pf, columns)
            groups = None if wanted is None else row_groups_for(pf, np.array(sorted(wanted), dtype=np.int64))
            if groups is not None and not groups:
                return
            try:
                yield from pf.iter_batches(batch_size=STREAM_BATCH_ROWS, row_groups=groups, columns=columns,
                                           use_threads=False)
            except pa.ArrowInvalid as exc:
                raise self._err(comp, f"cannot be read ({exc})") from None
            except OSError as exc:
                raise self._err(comp, f"cannot be read ({exc})", "io") from None

    def _keys(self, comp: str, with_laser: bool = False, with_camera: bool = False) -> tuple[np.ndarray, ...]:
        cols = [TS] + ([LASER] if with_laser else []) + ([CAM] if with_camera else [])
        t = self._read(comp, cols)
        try:
            out = [int_values(t.column(TS))]
            if with_laser:
                out.append(enum_values(t.column(LASER), LASER_NAMES))
            if with_camera:
                out.append(enum_values(t.column(CAM), CAMERA_NAMES))
        except (ValueError, pa.ArrowInvalid) as exc:
            raise self._err(comp, str(exc)) from None
        return tuple(out)

    # -- segment-level tables -------------------------------------------------------------------
    def index(self) -> SegmentIndex:
        """Frames and lasers, checked for agreement across components."""
        if hasattr(self, "_index"):
            return self._index
        ts_img, cam = self._keys("camera_image", with_camera=True)
        frames = np.unique(ts_img[cam == self.camera_name])
        if frames.size == 0:
            raise self._err("camera_image", f"no image of camera {self.camera_name}")
        (ts_pose,) = self._keys("vehicle_pose")
        self._same_frames("vehicle_pose", np.unique(ts_pose), "camera_image", frames)
        ts_l, laser = self._keys("lidar", with_laser=True)
        lasers = sorted(int(v) for v in np.unique(laser))
        for las in lasers:
            self._same_frames("lidar", np.unique(ts_l[laser == las]), "camera_image", frames, f" (laser {las})")
        for comp in ("lidar_camera_projection", "lidar_pose"):
            if comp not in self.paths:
                continue
            ts_c, laser_c = self._keys(comp, with_laser=True)
            if comp == "lidar_pose":
                if TOP in lasers:
                    self._same_frames(comp, np.unique(ts_c[laser_c == TOP]), "lidar", frames, " (laser TOP)")
                continue
            for las in lasers:
                self._same_frames(comp, np.unique(ts_c[laser_c == las]), "lidar", frames, f" (laser {las})")
        if TOP in lasers and "lidar_pose" not in self.paths:
            raise WaymoSegmentError(self.segment, "lidar_pose", component_path(self.root, self.split, "lidar_pose", self.segment),
                                    "component file is missing (needed for the TOP lidar's per-pixel pose)")
        for comp in ("lidar_box", "projected_lidar_box"):
            if comp in self.paths:
                (ts_b,) = self._keys(comp)
                extra = np.setdiff1d(np.unique(ts_b), frames)
                if extra.size:
                    raise self._err(comp, f"{extra.size} frame(s) not in camera_image, e.g. timestamp {int(extra[0])}")
        self._index = SegmentIndex(frames, lasers)
        return self._index

    def _same_frames(self, comp: str, ts: np.ndarray, ref: str, ref_ts: np.ndarray, what: str = "") -> None:
        if ts.size == ref_ts.size and np.array_equal(ts, ref_ts):
            return
        missing = np.setdiff1d(ref_ts, ts)
        extra = np.setdiff1d(ts, ref_ts)
        detail = []
        if missing.size:
            detail.append(f"{missing.size} frame(s) of {ref} missing here, e.g. timestamp {int(missing[0])}")
        if extra.size:
            detail.append(f"{extra.size} frame(s) not in {ref}, e.g. timestamp {int(extra[0])}")
        raise self._err(comp, f"components disagree on the frames{what}: {ts.size} frames vs {ref_ts.size} in {ref}; "
                        + "; ".join(detail))

    def camera_calibration(self) -> CameraCalibration:
        comp = "camera_calibration"
        c = lambda p: col(comp, p)  # noqa: E731
        names = ["f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3"]
        cols = [CAM] + [c(f"intrinsic.{n}") for n in names] + [c("extrinsic.transform"), c("width"), c("height")]
        t = self._read(comp, cols)
        try:
            cam = enum_values(t.column(CAM), CAMERA_NAMES)
            rows = np.flatnonzero(cam == self.camera_name)
            if rows.size != 1:
                raise ValueError(f"{rows.size} rows for camera {self.camera_name} (expected 1)")
            t = t.take(pa.array(rows))
            intrinsic = np.array([float_values(t.column(c(f"intrinsic.{n}")))[0] for n in names])
            rsd = 0
            if c("rolling_shutter_direction") in self._schema_names(comp):
                rsd_col = self._read(comp, [c("rolling_shutter_direction")]).column(0)
                rsd = int(int_values(rsd_col.take(pa.array(rows)))[0])
            return CameraCalibration(
                name=self.camera_name,
                intrinsic=intrinsic,
                extrinsic=fixed_values(t.column(c("extrinsic.transform")), 16)[0].reshape(4, 4),
                width=int(int_values(t.column(c("width")))[0]),
                height=int(int_values(t.column(c("height")))[0]),
                rolling_shutter_direction=rsd,
            )
        except (ValueError, pa.ArrowInvalid) as exc:
            raise self._err(comp, str(exc)) from None

    def laser_calibrations(self) -> dict[int, LaserCalibration]:
        comp = "lidar_calibration"
        c = lambda p: col(comp, p)  # noqa: E731
        cols = [LASER, c("extrinsic.transform"), c("beam_inclination.min"), c("beam_inclination.max")]
        has_values = c("beam_inclination.values") in self._schema_names(comp)
        t = self._read(comp, cols + ([c("beam_inclination.values")] if has_values else []))
        try:
            names = enum_values(t.column(LASER), LASER_NAMES)
            E = fixed_values(t.column(c("extrinsic.transform")), 16)
            lo, hi = float_values(t.column(c("beam_inclination.min"))), float_values(t.column(c("beam_inclination.max")))
            values = t.column(c("beam_inclination.values")).to_pylist() if has_values else [None] * len(names)
        except (ValueError, pa.ArrowInvalid) as exc:
            raise self._err(comp, str(exc)) from None
        out = {}
        for i, n in enumerate(names):
            v = values[i]
            out[int(n)] = LaserCalibration(int(n), E[i].reshape(4, 4), None if not v else np.asarray(v, np.float64),
                                           float(lo[i]), float(hi[i]))
        return out

    def vehicle_poses(self) -> dict[int, np.ndarray]:
        comp = "vehicle_pose"
        t = self._read(comp, [TS, col(comp, "world_from_vehicle.transform")])
        try:
            ts = int_values(t.column(TS))
            T = fixed_values(t.column(1), 16).reshape(-1, 4, 4)
        except (ValueError, pa.ArrowInvalid) as exc:
            raise self._err(comp, str(exc)) from None
        return {int(a): b for a, b in zip(ts, T)}

    def labels(self) -> dict[int, WaymoLabels]:
        comp = "lidar_box"
        c = lambda p: col(comp, p)  # noqa: E731
        geo = [c(f"box.center.{a}") for a in "xyz"] + [c(f"box.size.{a}") for a in "xyz"] + [c("box.heading")]
        cols = [TS, OBJ, *geo, c("type"), c("num_lidar_points_in_box")]
        names = self._schema_names(comp)
        optional = [n for n in (c("num_top_lidar_points_in_box"), c("difficulty_level.detection")) if n in names]
        t = self._read(comp, cols + optional)
        try:
            ts = int_values(t.column(TS))
            ids = np.array(_plain(t.column(OBJ)).cast(pa.string()).to_pylist(), dtype=object)
            g = np.stack([float_values(t.column(n)) for n in geo], -1) if t.num_rows else np.zeros((0, 7))
            typ = int_values(t.column(c("type")))
            npts = int_values(t.column(c("num_lidar_points_in_box")))
            ntop = int_values(t.column(optional[0])) if c("num_top_lidar_points_in_box") in optional else np.zeros_like(npts)
            dname = c("difficulty_level.detection")
            diff = np.nan_to_num(float_values(t.column(dname))).astype(np.int64) if dname in optional else np.zeros_like(npts)
        except (ValueError, pa.ArrowInvalid) as exc:
            raise self._err(comp, str(exc)) from None
        if not np.isfinite(g).all():
            raise self._err(comp, "non-finite box values")
        out: dict[int, WaymoLabels] = {}
        order = np.lexsort((ids.astype(str), ts)) if ts.size else np.zeros(0, np.int64)  # by frame, then id
        ts_sorted = ts[order]
        bounds = np.flatnonzero(np.diff(ts_sorted)) + 1
        for rows in np.split(order, bounds) if ts.size else []:
            out[int(ts[rows[0]])] = WaymoLabels(ids[rows], typ[rows], g[rows, 0:3], g[rows, 3:6], g[rows, 6],
                                                npts[rows], ntop[rows], diff[rows])
        return out

    def visible_ids(self) -> dict[int, set[str]] | None:
        comp = "projected_lidar_box"
        if comp not in self.paths:
            return None
        t = self._read(comp, [TS, CAM, OBJ])
        try:
            ts = int_values(t.column(TS))
            cam = enum_values(t.column(CAM), CAMERA_NAMES)
            ids = _plain(t.column(OBJ)).cast(pa.string()).to_pylist()
        except (ValueError, pa.ArrowInvalid) as exc:
            raise self._err(comp, str(exc)) from None
        out: dict[int, set[str]] = {}
        for i in np.flatnonzero(cam == self.camera_name):
            out.setdefault(int(ts[i]), set()).add(ids[i])
        return out

    # -- streamed passes ------------------------------------------------------------------------
    def _range_rows(self, comp: str, wanted: set[int], channels_ret: tuple[int, ...]):
        """Yield ``(ts, laser, ret, array [H, W, C])`` for the wanted frames of a range-image component."""
        cols = [TS, LASER]
        for r in channels_ret:
            cols += [col(comp, f"range_image_return{r}.values"), col(comp, f"range_image_return{r}.shape")]
        for batch in self._stream(comp, cols, wanted):
            try:
                ts = int_values(batch.column(0))
                laser = enum_values(batch.column(1), LASER_NAMES)
                hit = np.flatnonzero(np.isin(ts, list(wanted)))
                if hit.size == 0:
                    continue
                for j, r in enumerate(channels_ret):
                    values, offsets = list_rows(batch.column(2 + 2 * j))
                    shapes = fixed_values(batch.column(3 + 2 * j), 3).astype(np.int64)
                    for i in hit:
                        v = values[offsets[i] : offsets[i + 1]]
                        if v.size == 0:
                            continue
                        if v.size != int(np.prod(shapes[i])):
                            raise ValueError(f"frame {int(ts[i])} laser {int(laser[i])} return {r}: "
                                             f"{v.size} values for shape {shapes[i].tolist()}")
                        yield int(ts[i]), int(laser[i]), r, v.reshape(shapes[i])
            except (ValueError, pa.ArrowInvalid) as exc:
                raise self._err(comp, str(exc)) from None

    def frames(self, frame_stride: int = 1) -> Iterator[CameraFrame]:
        """Every ``frame_stride``-th frame (in time order) as a :class:`CameraFrame`."""
        idx = self.index()
        wanted_ts = idx.timestamps[:: max(1, int(frame_stride))]
        wanted = {int(t) for t in wanted_ts}
        camera = self.camera_calibration()
        lasers = self.laser_calibrations()
        missing = [las for las in idx.lasers if las not in lasers]
        if missing:
            raise self._err("lidar_calibration", f"no calibration of laser(s) {missing}")
        poses = self.vehicle_poses()
        labels = self.labels()
        visible = self.visible_ids()

        # pass 1: which pixels project into the camera (bit masks)
        in_cam: dict[tuple[int, int, int], tuple[tuple[int, int], np.ndarray]] | None = None
        if "lidar_camera_projection" in self.paths:
            in_cam = {}
            for ts, las, r, cp in self._range_rows("lidar_camera_projection", wanted, self.returns):
                m = (cp[..., 0] == self.camera_name) | (cp[..., 3] == self.camera_name)
                in_cam[(ts, las, r)] = (m.shape, np.packbits(m.reshape(-1)))

        # pass 2: the points of those pixels
        points: dict[int, list[np.ndarray]] = {t: [] for t in wanted}
        top_pending: dict[int, list[tuple[np.ndarray, np.ndarray, tuple[int, int]]]] = {t: [] for t in wanted}
        for ts, las, r, ri in self._range_rows("lidar", wanted, self.returns):
            pix = select_pixels(ri)
            if in_cam is not None:
                key = (ts, las, r)
                if key not in in_cam:
                    raise self._err("lidar_camera_projection", f"no projection for frame {ts} laser {las} return {r}")
                shape, bits = in_cam.pop(key)
                if tuple(shape) != ri.shape[:2]:
                    raise self._err("lidar_camera_projection", f"frame {ts} laser {las}: projection {shape} "
                                    f"vs range image {ri.shape[:2]}")
                m = np.unpackbits(bits, count=shape[0] * shape[1]).astype(bool)
                pix = pix[m[pix]]
            pts, pix = range_image_to_points(ri, lasers[las], pix)
            if in_cam is None:  # no projection component: keep what projects near the image (bounded memory)
                near = _near_image(pts, camera)
                pts, pix = pts[near], pix[near]
            if las == TOP:
                top_pending[ts].append((pts, pix, ri.shape[:2]))
            else:
                points[ts].append(pts)

        # pass 3: per-pixel pose of TOP
        if any(top_pending.values()):
            for ts, las, _r, pose in self._range_rows("lidar_pose", wanted, (1,)):
                if las != TOP:
                    continue
                for pts, pix, shape in top_pending[ts]:
                    if tuple(pose.shape[:2]) != tuple(shape):
                        raise self._err("lidar_pose", f"frame {ts}: pose image {pose.shape[:2]} vs range image {shape}")
                    points[ts].append(motion_compensate(pts, pose.reshape(-1, pose.shape[-1])[pix], poses[ts]))
                top_pending[ts] = []
            left = [t for t, v in top_pending.items() if v]
            if left:
                raise self._err("lidar_pose", f"no TOP pose for frame {left[0]}")

        # pass 4: the images
        comp = "camera_image"
        images: dict[int, bytes] = {}
        for batch in self._stream(comp, [TS, CAM, col(comp, "image")], wanted):
            try:
                ts = int_values(batch.column(0))
                cam = enum_values(batch.column(1), CAMERA_NAMES)
            except (ValueError, pa.ArrowInvalid) as exc:
                raise self._err(comp, str(exc)) from None
            for i in np.flatnonzero((cam == self.camera_name) & np.isin(ts, list(wanted))):
                images[int(ts[i])] = batch.column(2)[int(i)].as_py()

        for t in wanted_ts:
            t = int(t)
            pts = points.pop(t)
            yield CameraFrame(
                segment=self.segment,
                timestamp_micros=t,
                image=images.pop(t),
                camera=camera,
                points_vehicle=np.concatenate(pts) if pts else np.zeros((0, 3)),
                labels=labels.get(t, WaymoLabels.empty()),
                visible_ids=None if visible is None else visible.get(t, set()),
            )
