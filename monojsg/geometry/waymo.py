"""Waymo Open Dataset frames and boxes ↔ the KITTI-style camera frame of :mod:`monojsg.geometry`.

Frames (all right-handed, metres; see ``docs/waymo.md``)::

    Waymo vehicle frame           Waymo camera frame            KITTI-style camera frame
    x forward, y left, z up       x optical axis, y left, z up   x right, y down, z forward

    p_kitti = T_WAYMO_CAM_TO_KITTI · E_cam⁻¹ · p_vehicle        (vehicle_to_camera)

``E_cam`` is the camera *extrinsic*, which maps camera → vehicle (``camera_calibration
.extrinsic.transform``, row-major). ``T_WAYMO_CAM_TO_KITTI`` is the axis swap ``X = −y, Y = −z,
Z = x``. The result plays the role of KITTI's ``lidar_to_cam`` (``R0_rect = I``), and
``P2 = [[f_u, 0, c_u, 0], [0, f_v, c_v, 0], [0, 0, 1, 0]]`` (distortion ignored, as in the paper and
its peers).

Boxes: a Waymo box is its **geometric centre** ``(x, y, z)`` in the vehicle frame, ``size = (l, w, h)``
(length along the heading, width, height) and ``heading`` — the yaw about +z (counter-clockwise seen
from above) that turns +x onto the box's front normal. Converted to KITTI's convention with the
existing functions: ``location = bottom_centre(T·c)``, ``dims_hwl = (h, w, l)`` and
``rotation_y = atan2(−d.z, d.x)`` where ``d`` is the heading direction expressed in the camera frame
(the object x axis of :func:`monojsg.geometry.rotation_y` is ``(cos ry, 0, −sin ry)``). A camera that
is pitched or rolled against the vehicle sees an upright vehicle box slightly tilted; a KITTI box
cannot represent the tilt, so the conversion keeps the heading projected onto the camera's x–z plane
(what KITTI-style Waymo converters do). The image of the *true* box is that of its 8 vehicle-frame
corners (:func:`waymo_box_corners`) mapped with ``lidar_to_cam`` (:func:`waymo_box_corners_camera`).

Detection levels (:func:`detection_level`): the one rule of the official metric
(``metrics/tools/compute_detection_metrics_main.cc``) — a human ``LEVEL_1`` / ``LEVEL_2`` label is
kept; an unlabelled (``UNKNOWN`` = 0) box is ``LEVEL_2`` when its lidar point count is at most
:data:`LEVEL_2_MAX_POINTS`, else ``LEVEL_1``. The count is the dataset's ``num_lidar_points_in_box``
(``num_top_lidar_points_in_box`` for the camera-only LET tool).
"""

from __future__ import annotations

import math

import numpy as np

from .boxes import bottom_centre, gravity_centre, wrap_angle
from .transforms import transform_points

#: ``DifficultyLevel`` (``label.proto``): 0 UNKNOWN (not labelled), LEVEL_1, LEVEL_2.
LEVEL_UNKNOWN, LEVEL_1, LEVEL_2 = 0, 1, 2
#: ``kDetectionLevel2NumPointsThreshold`` of ``compute_detection_metrics_main.cc``: an unlabelled box
#: with at most this many lidar points is LEVEL_2.
LEVEL_2_MAX_POINTS = 5

#: Waymo camera frame (x forward, y left, z up) → KITTI-style camera frame (x right, y down, z forward).
T_WAYMO_CAM_TO_KITTI = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]`` (``[R t] ↦ [Rᵀ −Rᵀt]``), exact for rotations."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def vehicle_to_camera(camera_extrinsic: np.ndarray) -> np.ndarray:
    """The KITTI-style ``lidar_to_cam`` ``[4, 4]`` of a Waymo camera: ``T_WAYMO_CAM_TO_KITTI · E_cam⁻¹``.

    Args:
        camera_extrinsic: ``[4, 4]`` (or 16 row-major values) camera → vehicle.
    Returns:
        ``[4, 4]`` float64 mapping vehicle-frame points to the KITTI-style camera frame.
    """
    E = np.asarray(camera_extrinsic, dtype=np.float64).reshape(4, 4)
    return T_WAYMO_CAM_TO_KITTI @ rigid_inverse(E)


def intrinsics_to_P2(intrinsic: np.ndarray) -> np.ndarray:
    """Waymo intrinsic ``[f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]`` → KITTI-form ``P2`` ``[3, 4]``.

    The distortion terms are dropped here (kept separately by the converter); ``c_u, c_v`` are used
    as given, like every KITTI-style Waymo converter.
    """
    k = np.asarray(intrinsic, dtype=np.float64).reshape(-1)
    if k.size < 4:
        raise ValueError(f"Waymo intrinsic needs at least f_u f_v c_u c_v, got {k.size} values")
    return np.array([[k[0], 0.0, k[2], 0.0], [0.0, k[1], k[3], 0.0], [0.0, 0.0, 1.0, 0.0]])


def pose_rpy_to_matrix(rpy_xyz: np.ndarray) -> np.ndarray:
    """Per-pixel poses ``[..., 6]`` = (roll, pitch, yaw, x, y, z) → transforms ``[..., 4, 4]``.

    ``R = R_z(yaw) · R_y(pitch) · R_x(roll)`` (Waymo ``transform_utils.get_rotation_matrix``, an
    intrinsic z-y'-x'' sequence), translation ``(x, y, z)``. Computed in float64.
    """
    p = np.asarray(rpy_xyz, dtype=np.float64)
    roll, pitch, yaw = p[..., 0], p[..., 1], p[..., 2]
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., 0, 0] = cy * cp
    T[..., 0, 1] = cy * sp * sr - sy * cr
    T[..., 0, 2] = cy * sp * cr + sy * sr
    T[..., 1, 0] = sy * cp
    T[..., 1, 1] = sy * sp * sr + cy * cr
    T[..., 1, 2] = sy * sp * cr - cy * sr
    T[..., 2, 0] = -sp
    T[..., 2, 1] = cp * sr
    T[..., 2, 2] = cp * cr
    T[..., :3, 3] = p[..., 3:6]
    T[..., 3, 3] = 1.0
    return T


def matrix_to_pose_rpy(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose_rpy_to_matrix` (pitch in ``(−π/2, π/2)``): ``[..., 4, 4]`` → ``[..., 6]``."""
    T = np.asarray(T, dtype=np.float64)
    yaw = np.arctan2(T[..., 1, 0], T[..., 0, 0])
    pitch = np.arcsin(np.clip(-T[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(T[..., 2, 1], T[..., 2, 2])
    return np.concatenate([np.stack([roll, pitch, yaw], -1), T[..., :3, 3]], -1)


def waymo_boxes_to_kitti(
    center: np.ndarray, size_lwh: np.ndarray, heading: np.ndarray, lidar_to_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Waymo vehicle-frame boxes → KITTI camera-frame boxes.

    Args:
        center: ``[N, 3]`` geometric centres (vehicle frame). size_lwh: ``[N, 3]`` (length, width,
            height). heading: ``[N]`` yaw about +z. lidar_to_cam: ``[4, 4]`` from :func:`vehicle_to_camera`.
    Returns:
        ``location [N, 3]`` (bottom centre), ``dims_hwl [N, 3]``, ``rotation_y [N]`` (in ``[−π, π)``).
    """
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size_lwh, dtype=np.float64).reshape(-1, 3)
    heading = np.asarray(heading, dtype=np.float64).reshape(-1)
    T = np.asarray(lidar_to_cam, dtype=np.float64)
    dims_hwl = size[:, [2, 1, 0]]
    centre_cam = transform_points(T, center)
    location = bottom_centre(centre_cam, dims_hwl)
    d_vehicle = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], -1)
    d_cam = d_vehicle @ T[:3, :3].T
    rotation_y = wrap_angle(np.arctan2(-d_cam[:, 2], d_cam[:, 0]))
    return location, dims_hwl, rotation_y


def kitti_boxes_to_waymo(
    location: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray, lidar_to_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`waymo_boxes_to_kitti`, exact for any camera rotation: the upright
    vehicle-frame box whose KITTI-style camera-frame box is the given one.

    The centre is the gravity centre mapped back as a point. The heading ``h`` is the one whose
    direction ``d = cos h·a + sin h·b`` (``a``, ``b`` the vehicle x and y axes in the camera frame)
    has the camera x–z angle ``rotation_y``: ``f(d) = d_z cos ry + d_x sin ry = 0`` with
    ``g(d) = d_x cos ry − d_z sin ry > 0``, i.e. ``h = atan2(−f(a), f(b))`` or that plus π.

    Returns:
        ``center [N, 3]`` (vehicle frame, geometric centre), ``size_lwh [N, 3]``, ``heading [N]``.
    """
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims_hwl = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
    T = np.asarray(lidar_to_cam, dtype=np.float64)
    center = transform_points(rigid_inverse(T), gravity_centre(location, dims_hwl))
    a, b = T[:3, 0], T[:3, 1]  # vehicle x and y axes in the camera frame
    c, s = np.cos(ry), np.sin(ry)
    f_a, f_b = a[2] * c + a[0] * s, b[2] * c + b[0] * s
    heading = np.arctan2(-f_a, f_b)
    g = np.cos(heading) * (a[0] * c - a[2] * s) + np.sin(heading) * (b[0] * c - b[2] * s)
    heading = wrap_angle(np.where(g < 0, heading + math.pi, heading))
    return center, dims_hwl[:, [2, 1, 0]], heading


def waymo_box_corners(center: np.ndarray, size_lwh: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Vehicle-frame corners ``[N, 8, 3]`` of Waymo boxes in the order of
    :data:`monojsg.geometry.boxes.CORNERS_NOC`, so that after :func:`waymo_boxes_to_kitti` (level
    camera) they equal :func:`monojsg.geometry.box_corners` corner for corner."""
    from .boxes import CORNERS_NOC

    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size_lwh, dtype=np.float64).reshape(-1, 3)
    heading = np.asarray(heading, dtype=np.float64).reshape(-1)
    # NOC (x length, y down, z width) → box-local Waymo (x length, y left, z up). The KITTI object z
    # axis is R_y(ry)·e_z, i.e. the heading turned 90° counter-clockwise seen from above: +y_local.
    # NOC y points down: −z_local.
    local = np.stack([CORNERS_NOC[:, 0], CORNERS_NOC[:, 2], -CORNERS_NOC[:, 1]], -1)  # [8, 3]
    local = local[None] * (size[:, None, :] / 2)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + center[:, None, :]


def points_in_waymo_boxes(points: np.ndarray, center: np.ndarray, size_lwh: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """``inside [K, N]``: vehicle-frame points ``[N, 3]`` inside upright Waymo boxes (``|q| ≤ size/2``,
    ``q = R_z(−heading)·(p − c)``, Waymo ``box_utils.is_within_box_3d``)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size_lwh, dtype=np.float64).reshape(-1, 3)
    heading = np.asarray(heading, dtype=np.float64).reshape(-1)
    q = to_waymo_box_frame(p[None, :, :], center[:, None, :], heading[:, None])
    half = size / 2
    return (
        (np.abs(q[..., 0]) <= half[:, None, 0]) & (np.abs(q[..., 1]) <= half[:, None, 1]) & (np.abs(q[..., 2]) <= half[:, None, 2])
    )


def to_waymo_box_frame(points: np.ndarray, center: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Vehicle-frame points ``[..., 3]`` in the frame of upright Waymo boxes: ``q = R_z(−heading)·(p − c)``.

    ``center [..., 3]`` and ``heading [...]`` broadcast against the points' leading axes (a direction
    is mapped with ``center = 0``).
    """
    d = np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)


def waymo_box_corners_camera(
    center: np.ndarray, size_lwh: np.ndarray, heading: np.ndarray, lidar_to_cam: np.ndarray
) -> np.ndarray:
    """Corners ``[N, 8, 3]`` of the true (upright, vehicle-frame) Waymo boxes in the KITTI-style camera
    frame: :func:`waymo_box_corners` mapped by ``lidar_to_cam`` ``[4, 4]``. Unlike
    ``box_corners(*waymo_boxes_to_kitti(...))`` this keeps the tilt a pitched or rolled camera sees."""
    corners = waymo_box_corners(center, size_lwh, heading)
    return transform_points(np.asarray(lidar_to_cam, dtype=np.float64), corners.reshape(-1, 3)).reshape(corners.shape)


def detection_level(
    num_lidar_points: np.ndarray, human_level: np.ndarray, max_points: int = LEVEL_2_MAX_POINTS
) -> np.ndarray:
    """The official detection level ``int8 [N]`` of boxes (``compute_detection_metrics_main.cc``).

    Args:
        num_lidar_points: ``[N]`` the dataset's point count of each box (``num_lidar_points_in_box``;
            ``num_top_lidar_points_in_box`` for the LET tool).
        human_level: ``[N]`` ``detection_difficulty_level``: 1 / 2 labelled, anything else unlabelled.
        max_points: unlabelled boxes with at most this many points are LEVEL_2.
    Returns:
        a labelled 1 / 2 kept; otherwise 2 iff ``num_lidar_points ≤ max_points``, else 1.
    """
    h = np.asarray(human_level).reshape(-1)
    n = np.asarray(num_lidar_points).reshape(-1)
    by_points = np.where(n <= max_points, LEVEL_2, LEVEL_1)
    return np.where((h == LEVEL_1) | (h == LEVEL_2), h, by_points).astype(np.int8)
