"""The geometry contract of monojsg — the one place where conventions are defined.

Frames (all right-handed, metres)::

    velodyne (lidar)          rectified camera (KITTI "rect")        image
         z up                        z forward                      (0,0) ──► u (columns)
         │  x forward                 ╱                               │
         │ ╱                         ╱                                ▼ v (rows)
  y ◄────┘                          └────► x right
   left                             │
                                    ▼ y down

    p_cam  = lidar_to_cam · p_velo,  lidar_to_cam = R0_rect(4×4) · Tr_velo_to_cam(4×4)
    (u, v) = π(P2 · p_cam)   pixel centres at integer coordinates (OpenCV convention)

Boxes: KITTI ``location`` is the **bottom centre** (camera y down, so the gravity centre is
``location − (0, h/2, 0)``), ``dims_hwl = (h, w, l)``, ``rotation_y`` about camera y; the object's
x axis (length, heading) points along ``(cos ry, 0, −sin ry)``. ``alpha = ry − atan2(x, z)``.

Object frame and NOC (normalized object coordinates)::

                  y_obj (down, height)              noc = diag(2/l, 2/h, 2/w) · R_y(ry)ᵀ · (p − centre)
                  │                                 p   = R_y(ry) · diag(l/2, h/2, w/2) · noc + centre
        ┌─────────┼──────────┐
        │         ●──────────┼──► x_obj (heading, length)     every surface point has max|noc_i| = 1
        │        ╱ centre    │
        └───────╱────────────┘
               z_obj (width)

Corner order, edges and the front face: :mod:`monojsg.geometry.boxes`. Horizontal flip of image,
P2, 2D/3D boxes, NOC (width component negated), pixel positions and masks:
:mod:`monojsg.geometry.flip`. Everything accepts numpy arrays or torch tensors (differentiable), except
the numpy fast paths, each next to its reference form and tested against it:
:func:`transform_points_columns` / :func:`project_columns` (coordinate rows, for whole lidar scans) and
:func:`points_in_boxes_sparse` (pairs instead of the dense ``[K, N]`` test). Waymo frames, boxes and
detection levels: :mod:`monojsg.geometry.waymo`.
"""

from .boxes import (
    BOX_EDGES,
    CORNERS_NOC,
    FRONT_FACE,
    NUM_HEADING_BINS,
    alpha_to_ry,
    bottom_centre,
    box_corners,
    boxes2d_from_points,
    camera_to_noc,
    clip_box_near_plane,
    decode_heading,
    encode_heading,
    gravity_centre,
    half_extents,
    inside_enlarged_box,
    noc_to_camera,
    points_in_boxes,
    points_in_boxes_sparse,
    project_box_corners,
    ray_angle,
    ry_to_alpha,
    wrap_angle,
)
from .calibration import KittiCalibration, parse_kitti_calib_text, read_kitti_calib
from .errors import DataFormatError
from .flip import (
    flip_boxes2d,
    flip_boxes3d,
    flip_image,
    flip_noc,
    flip_points,
    flip_projection,
    flip_uv,
    flip_yaw,
)
from .kitti import (
    KITTI_CLASS_MEAN_HWL,
    KITTI_CLASSES,
    KittiObjects,
    format_kitti_lines,
    parse_kitti_label_lines,
    parse_split_text,
    parse_velodyne_bytes,
    read_kitti_label,
    read_split_file,
    read_velodyne,
    result_file_name,
    write_kitti_label,
    write_velodyne,
)
from .transforms import (
    apply_image_affine_to_boxes2d,
    apply_image_affine_to_P,
    apply_image_affine_to_uv,
    image_affine,
    project,
    project_columns,
    rotation_y,
    transform_points,
    transform_points_columns,
    unproject,
)

__all__ = [name for name in dir() if not name.startswith("_")]
