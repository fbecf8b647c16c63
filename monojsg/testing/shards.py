"""Shards with exactly known geometry, for tests and for benchmarking without a dataset.

Every NOC sample is a point on a visible face of its box, made with
:func:`monojsg.geometry.noc_to_camera` and projected with ``P2``; the visible mask of an object is
the set of pixels its samples land in (dilated), the 2D box the extent of its projected corners.
Images are smooth gradients with one distinct colour per object region, PNG-encoded.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from monojsg.geometry import (
    KITTI_CLASS_MEAN_HWL,
    boxes2d_from_points,
    noc_to_camera,
    project,
    project_box_corners,
    rotation_y,
    ry_to_alpha,
)
from monojsg.schema import FrameRecord, Manifest, ShardEntry, mask_to_rle, write_shard

#: A KITTI-like P2 (the calibration of KITTI training frame 000000, rounded).
KITTI_LIKE_P2 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
)

_DIMS = KITTI_CLASS_MEAN_HWL


def scaled_p2(width: int, height: int) -> np.ndarray:
    """``KITTI_LIKE_P2`` rescaled to an image of ``width × height`` (from 1242 × 375)."""
    sx, sy = width / 1242.0, height / 375.0
    P = KITTI_LIKE_P2.copy()
    P[0] *= sx
    P[1] *= sy
    return P


def face_samples(dims_hwl: np.ndarray, ry: float, location: np.ndarray, per_face: int, rng: np.random.Generator) -> np.ndarray:
    """NOC ``[M, 3]`` of random points on the faces of a box that face the camera (at the origin)."""
    out = []
    R = rotation_y(np.float64(ry))
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n_obj = np.zeros(3)
            n_obj[axis] = sign
            face_centre = noc_to_camera(n_obj, location, dims_hwl, np.float64(ry))
            if np.dot(R @ n_obj, face_centre) >= 0:  # faces away from the camera
                continue
            pts = rng.uniform(-0.95, 0.95, size=(per_face, 3))
            pts[:, axis] = sign
            out.append(pts)
    return np.concatenate(out) if out else np.zeros((0, 3))


def make_frame_record(
    frame_id: str,
    seed: int = 0,
    width: int = 621,
    height: int = 188,
    classes: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist", "Van"),
    per_face: int = 120,
    dataset: str = "kitti",
) -> FrameRecord:
    """One frame with one object per entry of ``classes`` at random poses in front of the camera."""
    rng = np.random.default_rng(seed)
    P2 = scaled_p2(width, height)
    img = np.zeros((height, width, 3), np.uint8)
    img[:] = np.linspace(40, 200, width, dtype=np.uint8)[None, :, None]
    img[..., 1] = np.linspace(30, 220, height, dtype=np.uint8)[:, None]
    locs, dims, rys, cls_, box2d, alphas, masks = [], [], [], [], [], [], []
    noc_all, uv_all, obj_all, depth_all = [], [], [], []
    for i, c in enumerate(classes):
        for _ in range(100):
            z = rng.uniform(6.0, 40.0)
            x = rng.uniform(-0.35, 0.35) * z
            loc = np.array([x, 1.65, z])
            d = np.array(_DIMS[c])
            ry = rng.uniform(-np.pi, np.pi)
            uv_c, zc = project_box_corners(loc, d, np.float64(ry), P2)
            if (zc > 0.5).all() and uv_c[:, 0].min() > 2 and uv_c[:, 0].max() < width - 3:
                break
        noc = face_samples(d, ry, loc, per_face, rng)
        pts = noc_to_camera(noc, loc, d, np.float64(ry))
        uv, _ = project(pts, P2)
        inside = (uv[:, 0] > -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < height - 0.5)
        noc, pts, uv = noc[inside], pts[inside], uv[inside]
        mask = np.zeros((height, width), np.uint8)
        pix = np.floor(uv + 0.5).astype(np.int64)
        mask[pix[:, 1], pix[:, 0]] = 1
        mask = cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)
        img[mask] = (50 + 60 * i) % 256
        locs.append(loc)
        dims.append(d)
        rys.append(ry)
        cls_.append(c)
        box2d.append(boxes2d_from_points(uv_c, width, height))
        alphas.append(float(ry_to_alpha(ry, loc[0], loc[2])))
        masks.append(mask_to_rle(mask))
        noc_all.append(noc)
        uv_all.append(uv)
        depth_all.append(pts[:, 2])
        obj_all.append(np.full(len(noc), i, np.int16))
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    n = len(classes)
    return FrameRecord(
        dataset=dataset,
        split="train",
        frame_id=frame_id,
        image=png.tobytes(),
        image_format="png",
        image_height=height,
        image_width=width,
        P2=P2,
        lidar_to_cam=np.eye(4),
        obj_class=np.asarray(cls_, dtype=object),
        obj_truncated=np.zeros(n),
        obj_occluded=np.zeros(n, np.int8),
        obj_alpha=np.asarray(alphas),
        obj_box2d=np.asarray(box2d).reshape(n, 4),
        obj_dims_hwl=np.asarray(dims).reshape(n, 3),
        obj_location=np.asarray(locs).reshape(n, 3),
        obj_rotation_y=np.asarray(rys),
        obj_num_noc=np.asarray([len(a) for a in noc_all], np.int32),
        obj_num_lidar_points=np.asarray([len(a) for a in noc_all], np.int32),
        obj_mask_rle=masks,
        noc_obj_index=np.concatenate(obj_all).astype(np.int16),
        noc_uv=np.concatenate(uv_all).astype(np.float32),
        noc_xyz=np.concatenate(noc_all).astype(np.float32),
        noc_depth=np.concatenate(depth_all).astype(np.float32),
    )


def write_synthetic_shards(
    out_dir: str | Path,
    num_frames: int,
    frames_per_shard: int = 8,
    row_group_frames: int = 4,
    seed: int = 0,
    **record_kwargs,
) -> Manifest:
    """Write ``num_frames`` synthetic frames as shards + their manifest into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest = Manifest(dataset="synthetic", split="train", config={"seed": seed}, code_version="test")
    for si, start in enumerate(range(0, num_frames, frames_per_shard)):
        recs = [make_frame_record(f"{i:06d}", seed=seed * 100003 + i, **record_kwargs) for i in range(start, min(num_frames, start + frames_per_shard))]
        name = f"shard-{si:05d}.parquet"
        digest = write_shard(out / name, recs, row_group_frames=row_group_frames)
        manifest.shards.append(
            ShardEntry(
                file=name,
                frame_ids=[r.frame_id for r in recs],
                num_rows=len(recs),
                sha256=digest,
                num_row_groups=-(-len(recs) // row_group_frames),
            )
        )
    manifest.write(out)
    return manifest


def repeated_manifest(shard_dir: str | Path, out_dir: str | Path, times: int) -> Path:
    """A manifest in ``out_dir`` that lists every shard of ``shard_dir`` ``times`` times (absolute paths).

    Grows a dataset for memory / throughput benchmarks without copying shard files.
    """
    src = Manifest.read(shard_dir)
    root = Path(shard_dir).resolve()
    entries = []
    for t in range(times):
        for s in src.shards:
            entries.append(
                ShardEntry(
                    file=str(root / s.file),
                    frame_ids=[f"{fid}#{t}" for fid in s.frame_ids] if t else list(s.frame_ids),
                    num_rows=s.num_rows,
                    sha256=s.sha256,
                    num_row_groups=s.num_row_groups,
                    num_bytes=s.num_bytes,
                )
            )
    m = Manifest(
        dataset=src.dataset,
        split=src.split,
        config={**src.config, "repeated_from": str(root), "times": times},
        code_version=src.code_version,
        shards=entries,
    )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m.write(out)
    return out


class CountingProxy:
    """A TCP proxy in front of an HTTP server that counts the bytes the server sends back.

    Put between the loader and the local S3 server (``AWS_ENDPOINT_URL`` → :attr:`endpoint`), it
    measures what crosses the wire — response headers and bodies of every process (main, workers),
    real bytes over HTTP — without patching a client. ``reset()`` zeroes the counters.
    """

    def __init__(self, target_host: str, target_port: int) -> None:
        import socket
        import threading

        self.target = (target_host, int(target_port))
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(64)
        self.port = int(self._sock.getsockname()[1])
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self.bytes_down = 0
        self.bytes_up = 0
        self.connections = 0
        self._lock = threading.Lock()
        self._closed = False
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def reset(self) -> None:
        with self._lock:
            self.bytes_down = self.bytes_up = self.connections = 0

    def _accept(self) -> None:
        import socket
        import threading

        while not self._closed:
            try:
                client, _ = self._sock.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target)
            except OSError:
                client.close()
                continue
            with self._lock:
                self.connections += 1
            threading.Thread(target=self._pipe, args=(client, upstream, False), daemon=True).start()
            threading.Thread(target=self._pipe, args=(upstream, client, True), daemon=True).start()

    def _pipe(self, src, dst, down: bool) -> None:
        import socket

        try:
            while True:
                data = src.recv(1 << 16)
                if not data:
                    break
                with self._lock:  # counted before it is forwarded: a reader never sees bytes not yet counted
                    if down:
                        self.bytes_down += len(data)
                    else:
                        self.bytes_up += len(data)
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def close(self) -> None:
        self._closed = True
        self._sock.close()

    def __enter__(self) -> CountingProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def upload_shards(shard_dir: str | Path, dest: str, storage_options: dict | None = None) -> str:
    """Copy a local shard directory (its manifest + the shards it lists) to ``dest`` (a URI); returns ``dest``."""
    from monojsg import storage

    src = Path(shard_dir)
    m = Manifest.read(src)
    for entry in m.shards:
        storage.write_bytes(storage.join(dest, entry.file), (src / entry.file).read_bytes(), storage_options)
    storage.write_bytes(storage.join(dest, m.file_name), (src / m.file_name).read_bytes(), storage_options)
    return dest


def write_segment_shards(out_dir: str | Path, segments: int, frames_per_segment: int, row_group_frames: int = 16,
                         **record_kwargs) -> Manifest:
    """Waymo-like shards: one shard per segment of ``frames_per_segment`` consecutive frames, row
    groups of ``row_group_frames`` (:func:`write_synthetic_shards` with one shard per segment)."""
    record_kwargs.setdefault("dataset", "waymo")
    return write_synthetic_shards(out_dir, segments * frames_per_segment, frames_per_shard=frames_per_segment,
                                  row_group_frames=row_group_frames, **record_kwargs)
