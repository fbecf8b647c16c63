"""A writer of synthetic Waymo v2 segments in the exact v2 schema, with known points and boxes.

Used by the tests (small lidar resolutions) and by ``monojsg bench preprocess-waymo`` (the
full-size 5-lidar, 199-frame segment). Column names, Arrow types and nesting follow the v2
component dataclasses (format note §1.3): ``key.*`` columns, ``[<Class>].<path>`` data columns,
``fixed_size_list<float64>[16]`` row-major transforms, ``list<float32>`` range-image values with
an ``fixed_size_list<int32>[3]`` shape.

The scene is exact by construction: every range-image pixel is a ray (the reader's own inclination
/ azimuth / extrinsic / per-pixel pose model) cast against a ground plane (``z = 0`` in the vehicle
frame) and upright boxes; its range is stored as float32 and the *expected* vehicle-frame point is
``origin + float32(range)·direction``. So ``points → range image → points`` can be checked to
float precision, and every lidar point that hits a box lies on that box's surface. The TOP lidar
moves during its sweep (per-pixel poses differ from the frame pose), so motion compensation is
exercised. ``quirks=True`` writes what real files do: string / int32 enum keys, an extra ``index``
column, a float32 ``vehicle_pose`` transform, and shuffled rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from monojsg.geometry import gravity_centre, project, transform_points, wrap_angle
from monojsg.geometry.waymo import (
    matrix_to_pose_rpy,
    pose_rpy_to_matrix,
    rigid_inverse,
    to_waymo_box_frame,
    vehicle_to_camera,
    waymo_box_corners_camera,
    waymo_boxes_to_kitti,
)
from monojsg.preprocessing.noc import box_image_polygon
from monojsg.preprocessing.waymo.frame import CAMERA_NAMES, box_image_extent
from monojsg.preprocessing.waymo.range_image import (
    LASER_NAMES,
    TOP,
    LaserCalibration,
    pixel_rays,
)
from monojsg.preprocessing.waymo.v2 import CAM, LASER, OBJ, SEG, TS, col

#: Real lidar resolutions and ranges (Waymo paper; format note §1.4).
FULL_LIDARS = {"TOP": (64, 2650, 75.0), "FRONT": (200, 600, 20.0), "SIDE_LEFT": (200, 600, 20.0),
               "SIDE_RIGHT": (200, 600, 20.0), "REAR": (200, 600, 20.0)}
#: Reduced resolutions for tests.
SMALL_LIDARS = {"TOP": (24, 360, 75.0), "FRONT": (12, 60, 20.0), "SIDE_LEFT": (8, 40, 20.0),
                "SIDE_RIGHT": (8, 40, 20.0), "REAR": (8, 40, 20.0)}
#: Mounting (x, y, z, yaw) of each lidar on the vehicle (approximately the real layout).
LIDAR_MOUNTS = {"TOP": (1.43, 0.0, 2.18, 0.0148), "FRONT": (4.07, 0.0, 0.69, 0.0),
                "SIDE_LEFT": (3.25, 1.03, 0.98, math.pi / 2), "SIDE_RIGHT": (3.25, -1.03, 0.98, -math.pi / 2),
                "REAR": (-1.15, 0.0, 0.46, math.pi)}
FRAME_PERIOD_S = 0.1  # 10 Hz
#: Ego speed of the synthetic drive (m/s) and the length of one repeat of the object layout (m).
EGO_SPEED = 8.0
TILE_LENGTH_M = 45.0


@dataclass
class SyntheticConfig:
    """Size of a synthetic segment. ``image_size = (W, H)``; ``lidars``: name → (H, W, max range)."""

    num_frames: int = 6
    image_size: tuple[int, int] = (480, 320)
    lidars: dict[str, tuple[int, int, float]] = field(default_factory=lambda: dict(SMALL_LIDARS))
    seed: int = 0
    quirks: bool = False
    compression: str = "snappy"
    with_projection: bool = True
    with_projected_boxes: bool = True
    #: frames per row group of the per-frame components (0: one row group per file). The default, one
    #: frame per row group in time order, is the layout of waymo-open-dataset#841's re-encoding (the
    #: real release's big files have large row groups of unordered rows: see docs/waymo.md).
    row_group_frames: int = 1

    @classmethod
    def full_size(cls, **kw) -> SyntheticConfig:
        """The real resolutions: 5 lidars, 1920×1280 FRONT image, 199 frames."""
        base = dict(num_frames=199, image_size=(1920, 1280), lidars=dict(FULL_LIDARS))
        base.update(kw)
        return cls(**base)


@dataclass
class SyntheticSegment:
    """What was written, for checks. ``truth[(ts, laser, return)] = (flat pixel indices, points [M, 3])``
    (only when requested); ``boxes[ts]`` = (ids, types, centres [N, 3], sizes [N, 3], headings [N])."""

    segment: str
    timestamps: np.ndarray
    camera_extrinsic: np.ndarray
    intrinsic: np.ndarray
    lasers: dict[int, LaserCalibration]
    boxes: dict[int, tuple]
    truth: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]]
    nlz_pixels: dict[tuple[int, int], np.ndarray]


def _pose(t, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """The rigid transform ``[4, 4]`` of translation ``t`` and rotation ``R_z(yaw)·R_y(pitch)·R_x(roll)``
    (:func:`monojsg.geometry.waymo.pose_rpy_to_matrix`; ``+ 0.0`` writes the zero entries as +0.0)."""
    return pose_rpy_to_matrix(np.array([roll, pitch, yaw, *t], dtype=np.float64)) + 0.0


def camera_setup(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """FRONT intrinsic (9 values, scaled from the real 1920×1280 one) and extrinsic (camera → vehicle)
    with a small pitch and yaw, as the real FRONT camera has."""
    s = width / 1920.0
    intrinsic = np.array([2055.0 * s, 2055.0 * s, 0.5 * width - 7.3 * s, 0.5 * height + 6.1 * s,
                          0.0405, -0.330, 0.00104, -0.00157, 0.0])
    pitch, yaw = 0.009, -0.003  # rad
    return intrinsic, _pose((1.54, -0.02, 2.12), yaw, pitch)


def laser_setup(cfg: SyntheticConfig) -> dict[int, tuple[LaserCalibration, float]]:
    out = {}
    for name, (h, _w, rmax) in cfg.lidars.items():
        x, y, z, yaw = LIDAR_MOUNTS[name]
        E = _pose((x, y, z), yaw, roll=0.004 if name == "TOP" else 0.0)
        if name == "TOP":  # non-uniform beams, ascending (denser near the horizon)
            u = np.linspace(0.0, 1.0, h)
            incl = np.deg2rad(-17.6 + 20.0 * (1 - (1 - u) ** 1.6))
            calib = LaserCalibration(LASER_NAMES[name], E, incl, float(incl[0]), float(incl[-1]))
        else:
            calib = LaserCalibration(LASER_NAMES[name], E, None, -math.pi / 2, math.pi / 6)
        out[LASER_NAMES[name]] = (calib, rmax)
    return out


def scene_objects(rng: np.random.Generator, tiles: int = 1) -> list[dict]:
    """World-frame objects relative to the first vehicle pose: cars, pedestrians, a cyclist, a sign,
    one car behind the vehicle (not in FRONT) and moving objects; repeated every
    :data:`TILE_LENGTH_M` metres along the route ``tiles`` times."""
    objs = [
        dict(type=1, c=(14.0, 3.2), size=(4.6, 2.0, 1.6), heading=0.05, v=(0.0, 0.0)),
        dict(type=1, c=(24.0, -3.5), size=(4.3, 1.9, 1.5), heading=math.pi + 0.1, v=(-6.0, 0.0)),
        dict(type=1, c=(38.0, 1.0), size=(4.8, 2.1, 1.7), heading=1.2, v=(0.0, 0.0)),
        dict(type=2, c=(9.0, -2.8), size=(0.8, 0.7, 1.8), heading=-1.4, v=(0.2, 1.2)),
        dict(type=2, c=(17.0, 6.0), size=(0.9, 0.8, 1.7), heading=0.7, v=(0.0, 0.0)),
        dict(type=4, c=(20.0, -7.0), size=(1.8, 0.8, 1.7), heading=0.4, v=(3.0, 1.0)),
        dict(type=3, c=(12.0, -6.5), size=(0.2, 0.7, 0.7), heading=math.pi / 2, v=(0.0, 0.0), z0=2.0),
        dict(type=1, c=(-12.0, 0.5), size=(4.5, 2.0, 1.5), heading=0.0, v=(0.0, 0.0)),
    ]
    out = []
    for tile in range(max(1, int(tiles))):  # the layout repeats along the route, so a long segment keeps traffic
        for o in objs:
            o = dict(o)
            o["c"] = (o["c"][0] + TILE_LENGTH_M * tile + rng.uniform(-0.3, 0.3), o["c"][1] + rng.uniform(-0.2, 0.2))
            out.append(o)
    return out


def _world_boxes(objs: list[dict], t: float, F0: np.ndarray):
    """World boxes at time ``t`` of objects laid out in the first vehicle frame ``F0`` (vehicle → world)."""
    centres, sizes, headings, types = [], [], [], []
    yaw0 = matrix_to_pose_rpy(F0)[2]
    for o in objs:
        l, w, h = o["size"]
        cx, cy = o["c"][0] + o["v"][0] * t, o["c"][1] + o["v"][1] * t
        centres.append(transform_points(F0, np.array([cx, cy, o.get("z0", 0.0) + h / 2])))
        sizes.append((l, w, h))
        headings.append(o["heading"] + yaw0)
        types.append(o["type"])
    return np.array(centres), np.array(sizes, dtype=np.float64), np.array(headings), np.array(types)


def cast_rays(origins: np.ndarray, dirs: np.ndarray, centres: np.ndarray, sizes: np.ndarray, headings: np.ndarray,
              t_min: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit beyond ``t_min`` of rays (``origins [R, 3]`` or ``[3]``, unit ``dirs [R, 3]``) with the
    ground ``z = 0`` and upright boxes: ``t [R]`` (inf: none) and the box index ``[R]`` (−1 ground / none).

    Each box is first culled by its bounding sphere, then the slab test runs on the candidate rays only.
    """
    R = dirs.shape[0]
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), (R, 3))
    t_min = np.broadcast_to(np.asarray(t_min, dtype=np.float64), (R,))
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dirs[:, 2] < -1e-9, -o[:, 2] / dirs[:, 2], np.inf)
    best = np.where(tg > t_min, tg, np.inf)
    which = np.full(R, -1, dtype=np.int64)
    for k in range(centres.shape[0]):
        rad = 0.5 * float(np.linalg.norm(sizes[k]))
        oc = centres[k] - o
        along = np.einsum("ij,ij->i", oc, dirs)
        perp2 = np.einsum("ij,ij->i", oc, oc) - along**2
        cand = np.flatnonzero((perp2 <= rad * rad) & (along > -rad))
        if cand.size == 0:
            continue
        qo = to_waymo_box_frame(o[cand], centres[k], headings[k])
        qd = to_waymo_box_frame(dirs[cand], 0.0, headings[k])
        qd = np.where(np.abs(qd) < 1e-15, 1e-15, qd)
        half = sizes[k] / 2
        t1 = (-half - qo) / qd
        t2 = (half - qo) / qd
        tn = np.minimum(t1, t2).max(1)
        tf = np.maximum(t1, t2).min(1)
        hit = (tf >= tn) & (tn > t_min[cand]) & (tn < best[cand])
        best[cand[hit]] = tn[hit]
        which[cand[hit]] = k
    which = np.where(np.isfinite(best) & (which >= 0), which, -1)
    return best, which


def _enum_array(values, names: dict[str, int], quirks: bool, as_int32: bool = False) -> pa.Array:
    if quirks and not as_int32:
        inv = {v: k for k, v in names.items()}
        return pa.array([inv[int(v)] for v in values], pa.string())
    return pa.array(np.asarray(values), pa.int32() if (quirks and as_int32) else pa.int8())


def _fsl(values: np.ndarray, k: int, t: pa.DataType | None = None) -> pa.Array:
    v = np.ascontiguousarray(np.asarray(values).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(v, t or pa.float64()), k)


def _list_f32(arrays: list[np.ndarray]) -> pa.Array:
    offsets = np.concatenate([[0], np.cumsum([a.size for a in arrays])]).astype(np.int32)
    flat = np.concatenate([a.reshape(-1) for a in arrays]).astype(np.float32) if arrays else np.zeros(0, np.float32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, pa.float32()))


class _Writers:
    """One ParquetWriter per component; a row group every ``row_group_frames`` frames (0: one per file).

    Rows are written in time order, one frame's rows together (``quirks`` shuffles them within a row
    group, as the real files' rows are unordered).
    """

    def __init__(self, root: Path, split: str, segment: str, compression: str, quirks: bool,
                 row_group_frames: int = 1, shuffle_rng: np.random.Generator | None = None) -> None:
        self.root, self.split, self.segment = root, split, segment
        self.compression, self.quirks = compression, quirks
        self.row_group_frames = int(row_group_frames)
        self.shuffle_rng = shuffle_rng
        self.writers: dict[str, pq.ParquetWriter] = {}
        self.paths: dict[str, Path] = {}
        self.rows: dict[str, int] = {}
        self.pending: dict[str, list[pa.Table]] = {}
        self._shuffle: dict[str, bool] = {}

    def write(self, comp: str, columns: dict[str, pa.Array], shuffle: bool = False) -> None:
        n = len(next(iter(columns.values())))
        cols = {SEG: pa.array([self.segment] * n, pa.string()), **columns}
        if self.quirks:
            start = self.rows.get(comp, 0)
            cols = {"index": pa.array([str(start + i) for i in range(n)], pa.string()), **cols}
        table = pa.table(cols)
        self.rows[comp] = self.rows.get(comp, 0) + n
        if comp not in self.writers:
            d = self.root / self.split / comp
            d.mkdir(parents=True, exist_ok=True)
            self.paths[comp] = d / f"{self.segment}.parquet"
            keys = [n for n in table.column_names if n.startswith("key.") or n == "index"]
            self.writers[comp] = pq.ParquetWriter(self.paths[comp].with_suffix(".parquet.tmp"), table.schema,
                                                  compression=self.compression, use_dictionary=keys,
                                                  write_statistics=keys)
        self.pending.setdefault(comp, []).append(table)
        self._shuffle[comp] = shuffle
        if self.row_group_frames and len(self.pending[comp]) >= self.row_group_frames:
            self._flush(comp)

    def _flush(self, comp: str) -> None:
        tables = self.pending.pop(comp, [])
        if not tables:
            return
        table = pa.concat_tables(tables)
        if self._shuffle.get(comp) and self.shuffle_rng is not None and table.num_rows > 1:
            table = table.take(pa.array(self.shuffle_rng.permutation(table.num_rows)))
        self.writers[comp].write_table(table, row_group_size=table.num_rows)

    def close(self) -> None:
        for comp, w in self.writers.items():
            self._flush(comp)
            w.close()
            self.paths[comp].with_suffix(".parquet.tmp").replace(self.paths[comp])


def write_synthetic_segment(
    root: str | Path, split: str, segment: str, cfg: SyntheticConfig | None = None, keep_truth: bool = False
) -> SyntheticSegment:
    """Write one synthetic v2 segment (all components the converter reads) under ``root/split``."""
    cfg = cfg or SyntheticConfig()
    root = Path(root)
    rng = np.random.default_rng(cfg.seed)
    shuffle = np.random.default_rng(cfg.seed + 1) if cfg.quirks else None
    W, H = cfg.image_size
    intrinsic, E_cam = camera_setup(W, H)
    T_cam = vehicle_to_camera(E_cam)
    P2 = np.array([[intrinsic[0], 0, intrinsic[2], 0], [0, intrinsic[1], intrinsic[3], 0], [0, 0, 1, 0]])
    lasers = laser_setup(cfg)
    objs = scene_objects(rng, tiles=1 + math.ceil(EGO_SPEED * cfg.num_frames * FRAME_PERIOD_S / TILE_LENGTH_M))
    ids = np.array([f"obj{i:02d}_{rng.integers(1 << 30):08x}" for i in range(len(objs))], dtype=object)
    t0_us = 1_553_735_853_462_203 + int(cfg.seed) * 1_000_000_000
    timestamps = t0_us + np.arange(cfg.num_frames, dtype=np.int64) * int(FRAME_PERIOD_S * 1e6)
    world_origin = np.array([4012.5, -2203.75, 51.0])
    pose_dtype = np.float32 if cfg.quirks else np.float64
    w = _Writers(root, split, segment, cfg.compression, cfg.quirks, cfg.row_group_frames, shuffle)
    q = cfg.quirks

    # --- calibrations ---------------------------------------------------------------------------
    c = lambda comp, p: col(comp, p)  # noqa: E731
    names = ["f_u", "f_v", "c_u", "c_v", "k1", "k2", "p1", "p2", "k3"]
    small_intr = intrinsic.copy()
    small_intr[:4] *= 0.25
    cams = [(CAMERA_NAMES["FRONT"], intrinsic, E_cam, W, H),
            (CAMERA_NAMES["FRONT_LEFT"], small_intr, _pose((1.49, 0.09, 2.12), 0.78), W // 4, H // 4)]
    cc = "camera_calibration"
    w.write(cc, {CAM: _enum_array([x[0] for x in cams], CAMERA_NAMES, q),
                 **{c(cc, f"intrinsic.{n}"): pa.array([x[1][i] for x in cams], pa.float64()) for i, n in enumerate(names)},
                 c(cc, "extrinsic.transform"): _fsl(np.stack([x[2] for x in cams]), 16),
                 c(cc, "width"): pa.array([x[3] for x in cams], pa.int32()),
                 c(cc, "height"): pa.array([x[4] for x in cams], pa.int32()),
                 c(cc, "rolling_shutter_direction"): pa.array([2, 2], pa.int8())})
    lc = "lidar_calibration"
    cal = [v[0] for v in lasers.values()]
    w.write(lc, {LASER: _enum_array([x.name for x in cal], LASER_NAMES, q, as_int32=True),
                 c(lc, "extrinsic.transform"): _fsl(np.stack([x.extrinsic for x in cal]), 16),
                 c(lc, "beam_inclination.values"): pa.array(
                     [None if x.beam_inclinations is None else x.beam_inclinations.tolist() for x in cal],
                     pa.list_(pa.float64())),
                 c(lc, "beam_inclination.min"): pa.array([x.inclination_min for x in cal], pa.float64()),
                 c(lc, "beam_inclination.max"): pa.array([x.inclination_max for x in cal], pa.float64())})

    # per-laser sensor rays, cached
    rays = {}
    for name, (calib, _rmax) in lasers.items():
        h, wd = next((v[0], v[1]) for k, v in cfg.lidars.items() if LASER_NAMES[k] == name)
        # the reader's own pixel rays (row-major over the h × wd image)
        rays[name] = (h, wd, pixel_rays(calib, np.repeat(np.arange(h), wd), np.tile(np.arange(wd), h), h, wd))

    truth: dict = {}
    nlz_pixels: dict = {}
    boxes_out: dict = {}
    for fi, ts in enumerate(timestamps):
        t = fi * FRAME_PERIOD_S
        ts = int(ts)
        yaw_f = 0.3 + 0.02 * t
        F = _pose(world_origin + EGO_SPEED * t * np.array([math.cos(0.3), math.sin(0.3), 0.0]), yaw_f)
        F = F.astype(pose_dtype).astype(np.float64)
        Finv = rigid_inverse(F)
        if fi == 0:
            F0 = F
        cw, sizes, hw, types = _world_boxes(objs, t, F0)
        # boxes in the frame's vehicle frame (upright: F is a yaw + translation)
        cv_ = transform_points(Finv, cw)
        hv = wrap_angle(hw - matrix_to_pose_rpy(F)[2])
        boxes_out[ts] = (ids, types, cv_, sizes, hv)
        counts = np.zeros(len(objs), np.int64)
        top_counts = np.zeros(len(objs), np.int64)

        lidar_rows, cp_rows, pose_row = [], [], None
        for name, (calib, rmax) in lasers.items():
            h, wd, ray_s = rays[name]
            E = calib.extrinsic
            if name == TOP:
                # the vehicle keeps moving during the sweep: per-column pose (vehicle → world)
                dt = (np.arange(wd) / wd - 0.5) * FRAME_PERIOD_S
                rpy = np.zeros((wd, 6))
                rpy[:, 2] = yaw_f + 0.02 * dt
                rpy[:, 3:] = F[:3, 3] + np.outer(dt, [EGO_SPEED * math.cos(yaw_f), EGO_SPEED * math.sin(yaw_f), 0.0])
                rpy = rpy.astype(np.float32)
                pose_img = np.broadcast_to(rpy[None], (h, wd, 6)).reshape(-1, 6).copy()
                M = Finv[None] @ pose_rpy_to_matrix(rpy.astype(np.float64)) @ E[None]  # [W, 4, 4], one per column
                origins = np.broadcast_to(M[None, :, :3, 3], (h, wd, 3)).reshape(-1, 3)
                dirs = np.einsum("wij,hwj->hwi", M[:, :3, :3], ray_s.reshape(h, wd, 3)).reshape(-1, 3)
            else:
                pose_img = None
                origins = E[:3, 3]
                dirs = ray_s @ E[:3, :3].T
            near = np.linalg.norm(cv_[:, :2] - E[:2, 3], axis=1) < rmax + np.linalg.norm(sizes, axis=1)
            tb, which_l = cast_rays(origins, dirs, cv_[near], sizes[near], hv[near])
            near_idx = np.flatnonzero(near)
            which = near_idx[np.maximum(which_l, 0)] if near_idx.size else np.full(which_l.shape, -1)
            which = np.where(which_l >= 0, which, -1)
            valid = np.isfinite(tb) & (tb <= rmax)
            r1 = np.where(valid, tb, -1.0).astype(np.float32)
            # second return: thin objects (pedestrians, cyclists) let the beam through to what is behind
            thin = valid & (which >= 0) & np.isin(types[np.maximum(which, 0)], (2, 4))
            r2 = np.full(r1.shape, -1.0, np.float32)
            if thin.any():
                t2, _ = cast_rays(origins if np.ndim(origins) == 1 else origins[thin], dirs[thin], cv_[near], sizes[near],
                                  hv[near], t_min=tb[thin] + 0.3)
                ok2 = np.isfinite(t2) & (t2 <= rmax)
                r2[np.flatnonzero(thin)[ok2]] = t2[ok2].astype(np.float32)
            # no-label zone: a few valid ground pixels on the right side
            nlz = np.zeros(r1.shape, np.float32)
            cand = np.flatnonzero(valid & (which < 0))
            if cand.size:
                nlz[cand[:: max(1, cand.size // 25)]] = 1.0
            nlz_pixels[(ts, name)] = np.flatnonzero(nlz == 1)
            counts += np.bincount(which[valid & (which >= 0)], minlength=len(objs))
            if name == TOP:
                top_counts += np.bincount(which[valid & (which >= 0)], minlength=len(objs))
            ri_list, cp_list = [], []
            for ret, r in ((1, r1), (2, r2)):
                ok = r > 0
                o = origins if np.ndim(origins) == 1 else origins[ok]
                pts = o + r[ok, None].astype(np.float64) * dirs[ok]
                if keep_truth:
                    truth[(ts, name, ret)] = (np.flatnonzero(ok), pts)
                intensity = np.where(ok, 0.1 + 0.01 * (np.arange(r.size) % 7), 0).astype(np.float32)
                ri = np.stack([r, intensity, np.zeros_like(r), nlz if ret == 1 else np.zeros_like(r)], -1)
                ri_list.append(ri.reshape(h, wd, 4))
                cp = np.zeros((r.size, 6), np.float32)
                pc_ = transform_points(T_cam, pts)
                uv, _ = project(pc_, P2)
                col_ = np.floor(uv[:, 0] + 0.5)
                row_ = np.floor(uv[:, 1] + 0.5)
                inimg = (pc_[:, 2] > 0.05) & (col_ >= 0) & (col_ < W) & (row_ >= 0) & (row_ < H)
                sel = np.flatnonzero(ok)[inimg]
                cp[sel, 0] = CAMERA_NAMES["FRONT"]
                cp[sel, 1] = col_[inimg]
                cp[sel, 2] = row_[inimg]
                cp_list.append(cp.reshape(h, wd, 6))
            lidar_rows.append((name, ri_list))
            cp_rows.append((name, cp_list))
            if pose_img is not None:
                pose_img = pose_img.reshape(h, wd, 6)
                pose_img[h - 1] = 0  # real files: all-zero poses in the bottom row (guarded by the reader)
                pose_img[h - 1][r1.reshape(h, wd)[h - 1] > 0] = pose_img[h - 2][r1.reshape(h, wd)[h - 1] > 0]
                pose_row = pose_img

        # --- frame components ---------------------------------------------------------------------
        n_l = len(lidar_rows)
        tsa = pa.array([ts] * n_l, pa.int64())
        lnames = [x[0] for x in lidar_rows]
        comp = "lidar"
        w.write(comp, {TS: tsa, LASER: _enum_array(lnames, LASER_NAMES, q, as_int32=True),
                       **{c(comp, f"range_image_return{k}.values"): _list_f32([x[1][k - 1] for x in lidar_rows]) for k in (1, 2)},
                       **{c(comp, f"range_image_return{k}.shape"): _fsl(np.array([x[1][k - 1].shape for x in lidar_rows]), 3, pa.int32())
                          for k in (1, 2)}}, shuffle=True)
        if cfg.with_projection:
            comp = "lidar_camera_projection"
            w.write(comp, {TS: tsa, LASER: _enum_array(lnames, LASER_NAMES, q, as_int32=True),
                           **{c(comp, f"range_image_return{k}.values"): _list_f32([x[1][k - 1] for x in cp_rows]) for k in (1, 2)},
                           **{c(comp, f"range_image_return{k}.shape"): _fsl(np.array([x[1][k - 1].shape for x in cp_rows]), 3, pa.int32())
                              for k in (1, 2)}}, shuffle=True)
        if pose_row is not None:
            comp = "lidar_pose"
            w.write(comp, {TS: pa.array([ts], pa.int64()), LASER: _enum_array([TOP], LASER_NAMES, q, as_int32=True),
                           c(comp, "range_image_return1.values"): _list_f32([pose_row]),
                           c(comp, "range_image_return1.shape"): _fsl(np.array([pose_row.shape]), 3, pa.int32())})
        comp = "vehicle_pose"
        w.write(comp, {TS: pa.array([ts], pa.int64()),
                       c(comp, "world_from_vehicle.transform"): _fsl(F, 16, pa.float32() if q else pa.float64())})
        comp = "lidar_box"
        n = len(objs)
        diff = np.zeros(n, np.int8)
        diff[4] = 2  # one human LEVEL_2 label
        w.write(comp, {TS: pa.array([ts] * n, pa.int64()), OBJ: pa.array(list(ids), pa.string()),
                       **{c(comp, f"box.center.{a}"): pa.array(cv_[:, i]) for i, a in enumerate("xyz")},
                       **{c(comp, f"box.size.{a}"): pa.array(sizes[:, i]) for i, a in enumerate("xyz")},
                       c(comp, "box.heading"): pa.array(hv),
                       c(comp, "type"): pa.array(types, pa.int8()),
                       c(comp, "num_lidar_points_in_box"): pa.array(counts, pa.int64()),
                       c(comp, "num_top_lidar_points_in_box"): pa.array(top_counts, pa.int64()),
                       c(comp, "difficulty_level.detection"): pa.array(diff, pa.int8()),
                       c(comp, "difficulty_level.tracking"): pa.array(diff, pa.int8())}, shuffle=True)
        # projected boxes (of the true boxes, as Waymo's projected_lidar_box) and the image
        loc, dims, ry = waymo_boxes_to_kitti(cv_, sizes, hv, T_cam)
        corners = waymo_box_corners_camera(cv_, sizes, hv, T_cam)
        ext = box_image_extent(corners, P2)
        clipped = np.clip(ext, 0, [W - 1, H - 1, W - 1, H - 1])
        vis = np.isfinite(ext).all(1) & ((clipped[:, 2] - clipped[:, 0]) > 0) & ((clipped[:, 3] - clipped[:, 1]) > 0)
        if cfg.with_projected_boxes:
            comp = "projected_lidar_box"
            k = np.flatnonzero(vis)
            cb = clipped[k]
            w.write(comp, {TS: pa.array([ts] * k.size, pa.int64()), CAM: _enum_array([1] * k.size, CAMERA_NAMES, q),
                           OBJ: pa.array(list(ids[k]), pa.string()),
                           c(comp, "box.center.x"): pa.array((cb[:, 0] + cb[:, 2]) / 2),
                           c(comp, "box.center.y"): pa.array((cb[:, 1] + cb[:, 3]) / 2),
                           c(comp, "box.size.x"): pa.array(cb[:, 2] - cb[:, 0]),
                           c(comp, "box.size.y"): pa.array(cb[:, 3] - cb[:, 1]),
                           c(comp, "type"): pa.array(types[k], pa.int8())})
        img = np.full((H, W, 3), 170, np.uint8)
        img[H // 2 :] = 95
        dist = np.linalg.norm(gravity_centre(loc, dims), axis=1)
        colours = {1: (60, 60, 220), 2: (60, 200, 60), 3: (0, 200, 255), 4: (220, 120, 40)}
        for j in np.argsort(-dist):
            poly = box_image_polygon(corners[j], P2, H, W)
            if poly.shape[0] >= 3:
                cv2.fillConvexPoly(img, np.round(poly).astype(np.int32), colours[int(types[j])])
        jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        small = cv2.imencode(".jpg", img[::4, ::4])[1].tobytes()
        comp = "camera_image"
        w.write(comp, {TS: pa.array([ts, ts], pa.int64()), CAM: _enum_array([2, 1], CAMERA_NAMES, q),
                       c(comp, "image"): pa.array([small, jpeg], pa.binary()),
                       c(comp, "pose.transform"): _fsl(np.stack([F, F]), 16),
                       c(comp, "pose_timestamp"): pa.array([ts * 1e-6] * 2)}, shuffle=True)
    w.close()
    return SyntheticSegment(segment, timestamps, E_cam, intrinsic, {k: v[0] for k, v in lasers.items()},
                            boxes_out, truth, nlz_pixels)

