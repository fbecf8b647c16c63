"""One Waymo FRONT-camera frame (from v2 Parquet or v1 TFRecord) → a schema-v1 :class:`FrameRecord`.

Both readers reduce a frame to a :class:`CameraFrame`: the camera's JPEG, calibration, the lidar
points (vehicle frame) that project into that camera, and the frame's 3D labels. :func:`convert_frame`
does the rest with the shared code: boxes into the KITTI-style camera frame
(:mod:`monojsg.geometry.waymo`), and NOC samples / visible masks with
:func:`monojsg.preprocessing.noc.build_noc_targets` — exactly what KITTI uses.

Which box each column describes (``docs/waymo.md``): the 3D label (``obj_location``,
``obj_dims_hwl``, ``obj_rotation_y``, ``obj_alpha``) is the KITTI-style camera-frame box, whose heading
is projected onto the camera's x–z plane; ``obj_box2d`` and ``obj_truncated`` are the image of the
*true* Waymo box (its 8 vehicle-frame corners projected through the camera), as Waymo's own
``projected_lidar_box`` is; the visible masks and NOC samples belong to the 3D label's box.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from monojsg.geometry import (
    KittiObjects,
    gravity_centre,
    project,
    ry_to_alpha,
    transform_points,
)
from monojsg.geometry.boxes import clip_box_near_plane
from monojsg.geometry.waymo import (
    detection_level,
    intrinsics_to_P2,
    vehicle_to_camera,
    waymo_box_corners_camera,
    waymo_boxes_to_kitti,
)
from monojsg.schema import FrameRecord, object_fields

from ..noc import DEFAULT_MARGIN, NEAR_PLANE, build_noc_targets

#: ``Label.Type`` (``label.proto``) → (monojsg class, the original name kept in ``obj_source_type``).
WAYMO_TYPES = {0: "TYPE_UNKNOWN", 1: "TYPE_VEHICLE", 2: "TYPE_PEDESTRIAN", 3: "TYPE_SIGN", 4: "TYPE_CYCLIST"}
CLASS_OF_TYPE = {1: "Car", 2: "Pedestrian", 4: "Cyclist"}
#: ``CameraName`` enum (``dataset.proto``).
CAMERA_NAMES = {"UNKNOWN": 0, "FRONT": 1, "FRONT_LEFT": 2, "FRONT_RIGHT": 3, "SIDE_LEFT": 4, "SIDE_RIGHT": 5}
#: Boxes with fewer lidar points are dropped (the official evaluation drops 0-point GT, as do
#: mmdetection3d and DEVIANT).
DEFAULT_MIN_LIDAR_POINTS = 1


@dataclass
class CameraCalibration:
    """``intrinsic [9]`` = f_u f_v c_u c_v k1 k2 p1 p2 k3; ``extrinsic [4, 4]`` camera → vehicle."""

    name: int
    intrinsic: np.ndarray
    extrinsic: np.ndarray
    width: int
    height: int
    rolling_shutter_direction: int = 0

    @property
    def P2(self) -> np.ndarray:
        return intrinsics_to_P2(self.intrinsic)

    @property
    def lidar_to_cam(self) -> np.ndarray:
        return vehicle_to_camera(self.extrinsic)

    @property
    def distortion(self) -> np.ndarray:
        """``k1 k2 p1 p2 k3`` (OpenCV order), stored but ignored downstream."""
        d = np.zeros(5)
        k = np.asarray(self.intrinsic, dtype=np.float64).reshape(-1)[4:9]
        d[: k.size] = k
        return d


@dataclass
class WaymoLabels:
    """3D labels of one frame (vehicle frame): ``id [N]`` str, ``type [N]`` int, ``center [N, 3]``,
    ``size [N, 3]`` (l, w, h), ``heading [N]``, ``num_lidar_points [N]``, ``num_top_lidar_points [N]``,
    ``difficulty [N]`` (human ``detection_difficulty_level``; 0 = unknown)."""

    id: np.ndarray
    type: np.ndarray
    center: np.ndarray
    size: np.ndarray
    heading: np.ndarray
    num_lidar_points: np.ndarray
    num_top_lidar_points: np.ndarray
    difficulty: np.ndarray

    @classmethod
    def empty(cls) -> WaymoLabels:
        z = np.zeros(0)
        return cls(np.zeros(0, object), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), z,
                   np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return int(len(self.type))

    def take(self, idx: np.ndarray) -> WaymoLabels:
        return WaymoLabels(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


@dataclass
class CameraFrame:
    """Everything :func:`convert_frame` needs about one frame of one camera.

    ``points_vehicle [M, 3]``: lidar points (vehicle frame, motion-compensated) that project into
    the camera. ``visible_ids``: the label ids Waymo projects into this camera
    (``projected_lidar_box``), or ``None`` when that component is not available (then the
    projection of the box decides alone).
    """

    segment: str
    timestamp_micros: int
    image: bytes
    camera: CameraCalibration
    points_vehicle: np.ndarray
    labels: WaymoLabels
    visible_ids: set[str] | None = None

    @property
    def frame_id(self) -> str:
        return f"{self.segment}/{self.timestamp_micros}"


def box_image_extent(corners_cam: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """Unclipped image extent ``[N, 4]`` (x1 y1 x2 y2) of boxes ``[N, 8, 3]``, the part in front of the
    near plane (edges crossing it are cut there); NaN rows for boxes wholly behind it."""
    verts, valid = clip_box_near_plane(np.asarray(corners_cam, dtype=np.float64).reshape(-1, 8, 3), NEAR_PLANE)
    uv, _ = project(verts, P2)
    u = np.where(valid, uv[..., 0], np.nan)
    v = np.where(valid, uv[..., 1], np.nan)
    out = np.full((verts.shape[0], 4), np.nan)
    ok = valid.any(1)
    if ok.any():
        out[ok] = np.stack([np.nanmin(u[ok], 1), np.nanmin(v[ok], 1), np.nanmax(u[ok], 1), np.nanmax(v[ok], 1)], -1)
    return out


def frame_objects(
    labels: WaymoLabels,
    camera: CameraCalibration,
    visible_ids: set[str] | None = None,
    min_lidar_points: int = DEFAULT_MIN_LIDAR_POINTS,
) -> tuple[KittiObjects, np.ndarray, np.ndarray, np.ndarray]:
    """The labelled vehicles, pedestrians and cyclists in the camera, as KITTI camera-frame objects.

    Keeps types 1, 2, 4 with at least ``min_lidar_points`` points (the dataset's
    ``num_lidar_points_in_box``), whose true box (its 8 vehicle-frame corners in the camera frame,
    cut by the near plane) projects onto the image with positive area, and — when given — whose id
    Waymo projects into this camera. ``box2d`` is that projected extent clipped to
    ``[0, W−1] × [0, H−1]``, ``truncated`` the fraction of the unclipped extent's area outside the
    image, ``occluded`` 0 (Waymo has no occlusion label). The 3D fields are the KITTI-style box of
    :func:`~monojsg.geometry.waymo.waymo_boxes_to_kitti`.

    Returns:
        ``objects`` (:class:`KittiObjects`), ``difficulty int8 [N]`` (the official level,
        :func:`~monojsg.geometry.waymo.detection_level`), ``source_type [N]`` (str) and
        ``index int64 [N]`` (the row of ``labels`` of each object).
    """
    W, H = int(camera.width), int(camera.height)
    P2, T = camera.P2, camera.lidar_to_cam
    keep = np.isin(labels.type, list(CLASS_OF_TYPE)) & (labels.num_lidar_points >= min_lidar_points)
    if visible_ids is not None:
        keep &= np.array([str(i) in visible_ids for i in labels.id], dtype=bool).reshape(-1)
    idx = np.flatnonzero(keep)
    loc, dims, ry = waymo_boxes_to_kitti(labels.center[idx], labels.size[idx], labels.heading[idx], T)
    extent = box_image_extent(waymo_box_corners_camera(labels.center[idx], labels.size[idx], labels.heading[idx], T), P2)
    lim = np.array([W - 1, H - 1, W - 1, H - 1], dtype=np.float64)
    clipped = np.clip(extent, 0, lim)
    area = lambda b: np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)  # noqa: E731
    full, inside = area(extent), area(clipped)
    ok = np.isfinite(extent).all(1) & (inside > 0)
    idx, loc, dims, ry, extent, clipped = idx[ok], loc[ok], dims[ok], ry[ok], extent[ok], clipped[ok]
    truncated = 1.0 - inside[ok] / np.maximum(full[ok], 1e-12)
    centre = gravity_centre(loc, dims)
    alpha = ry_to_alpha(ry, centre[:, 0], centre[:, 2])
    n = len(idx)
    objects = KittiObjects(
        cls=np.array([CLASS_OF_TYPE[int(t)] for t in labels.type[idx]], dtype=object),
        truncated=np.clip(truncated, 0.0, 1.0),
        occluded=np.zeros(n, dtype=np.int64),
        alpha=np.asarray(alpha, dtype=np.float64),
        box2d=clipped,
        dims_hwl=dims,
        location=loc,
        rotation_y=ry,
        score=np.full(n, np.nan),
    )
    difficulty = detection_level(labels.num_lidar_points[idx], labels.difficulty[idx])
    source = np.array([WAYMO_TYPES[int(t)] for t in labels.type[idx]], dtype=object)
    return objects, difficulty, source, idx


def convert_frame(
    frame: CameraFrame,
    split: str,
    margin: float = DEFAULT_MARGIN,
    min_lidar_points: int = DEFAULT_MIN_LIDAR_POINTS,
    keep_lidar: bool = True,
) -> FrameRecord:
    """A :class:`CameraFrame` → one shard row (``dataset = "waymo"``, ``frame_id = "<segment>/<ts>"``)."""
    cam = frame.camera
    H, W = int(cam.height), int(cam.width)
    P2, T = cam.P2, cam.lidar_to_cam
    objects, difficulty, source, idx = frame_objects(frame.labels, cam, frame.visible_ids, min_lidar_points)
    points_cam = transform_points(T, np.asarray(frame.points_vehicle, dtype=np.float64).reshape(-1, 3))
    targets = build_noc_targets(points_cam, P2, H, W, objects, margin, return_masks=False)
    return FrameRecord(
        dataset="waymo",
        split=split,
        frame_id=frame.frame_id,
        image=bytes(frame.image),
        image_format="jpeg",
        image_height=H,
        image_width=W,
        P2=P2,
        lidar_to_cam=T,
        **object_fields(objects),
        obj_num_noc=targets.obj_num_noc,
        obj_num_lidar_points=targets.obj_num_lidar_points,
        obj_mask_rle=targets.obj_mask_rle,
        noc_obj_index=targets.noc_obj_index,
        noc_uv=targets.noc_uv,
        noc_xyz=targets.noc_xyz,
        noc_depth=targets.noc_depth,
        obj_difficulty=difficulty,
        obj_source_type=source,
        distortion=cam.distortion,
        timestamp_micros=int(frame.timestamp_micros),
        lidar_xyz=targets.lidar_xyz if keep_lidar else None,
        obj_num_lidar_points_in_box=np.asarray(frame.labels.num_lidar_points)[idx].astype(np.int32),
        obj_num_top_lidar_points_in_box=np.asarray(frame.labels.num_top_lidar_points)[idx].astype(np.int32),
    )


class NoLidarFrames:
    """Counts the frames of one segment that have no lidar point in the camera, and warns once.

    A v1 record without range images (like the real v1 sample) converts to a row with no NOC
    samples; that must not pass silently (one ``warning:`` line on stderr). Use one per segment: :meth:`observe` each converted row;
    :attr:`count` is what the job reports per segment (summed into the job summary).
    """

    def __init__(self, segment: str, camera: str | int = "FRONT") -> None:
        names = {v: k for k, v in CAMERA_NAMES.items()}
        self.segment = segment
        self.camera = camera if isinstance(camera, str) else names.get(int(camera), str(camera))
        self.count = 0

    def observe(self, record: FrameRecord, num_points_in_camera: int) -> None:
        """Count ``record`` if its frame had no lidar point in the camera (``num_points_in_camera``:
        ``len(frame.points_vehicle)`` of its :class:`CameraFrame`); the segment's first such frame warns."""
        if num_points_in_camera > 0:
            return
        self.count += 1
        if self.count == 1:
            print(  # a message for the user (like the job's other warnings), not a Python warning with a source line
                f"warning: segment {self.segment}: frame {record.frame_id} has no lidar point in the {self.camera} "
                "camera (a v1 record without range images?); its rows get no NOC samples. Further such frames of "
                "this segment are only counted (frames_without_lidar in the summary).",
                file=sys.stderr, flush=True,
            )
