"""3D boxes in the rectified camera frame, the normalized object coordinates (NOC), yaw and alpha.

A box is KITTI's ``location`` (the **bottom centre**, rectified camera frame, metres),
``dims_hwl`` ``(h, w, l)`` and ``rotation_y``. Its gravity centre is ``location - (0, h/2, 0)``
(camera y points down).

The **object frame**: origin at the gravity centre, x along the length (the heading), y down
along the height, z along the width. A point's NOC is its object-frame coordinate divided by
the half dimensions::

    P_cam = R_y(ry) · diag(l/2, h/2, w/2) · noc + centre          (noc_to_camera)
    noc   = diag(2/l, 2/h, 2/w) · R_y(ry)ᵀ · (P_cam − centre)      (camera_to_noc)

so a point on the box surface has ``max|noc_i| = 1``. The paper's Eq. 1 prints the scale as a
diagonal matrix applied *after* the rotation (scaling the camera axes); that only agrees with the
form above when ``ry`` is a multiple of π/2, because the dimensions belong to the object's own
axes (length along the heading). The object-axis form is the one that makes NOC independent of
the object's pose, which is what the network is asked to predict.

Corner order (the KITTI devkit's ``computeBox3D`` order), in NOC units::

        4 -------- 5            index  x(len)  y(h)  z(w)
       /|         /|              0     +1     +1    +1     bottom face: 0 1 2 3
      7 -------- 6 |              1     +1     +1    -1     top face:    4 5 6 7 (above 0 1 2 3)
      | |        | |              2     -1     +1    -1     front face (+x, heading): 0 1 5 4
      | 0 -------| 1              3     -1     +1    +1
      |/         |/               4..7  as 0..3 with y = -1 (top; y points down)
      3 -------- 2
"""

from __future__ import annotations

import math

import numpy as np

from ._backend import asarray_like, is_torch, ns, stack
from .transforms import project, rotation_y

#: Corner NOC in the documented order, ``[8, 3]``.
CORNERS_NOC = np.array(
    [
        [1, 1, 1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, 1, 1],
        [1, -1, 1],
        [1, -1, -1],
        [-1, -1, -1],
        [-1, -1, 1],
    ],
    dtype=np.float64,
)

#: The 12 edges of a box as corner-index pairs (bottom, top, verticals).
BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)
#: The front face (+x object axis, the heading) as a corner cycle.
FRONT_FACE = np.array([0, 1, 5, 4])


def wrap_angle(a):
    """Wrap angles to ``[-π, π)``."""
    mod = ns(a)
    return mod.remainder(a + math.pi, 2 * math.pi) - math.pi if mod is not np else np.mod(a + np.pi, 2 * np.pi) - np.pi


def gravity_centre(location, dims_hwl):
    """Bottom centre ``Tensor[..., 3]`` + ``(h, w, l)`` → gravity centre ``Tensor[..., 3]``."""
    h = dims_hwl[..., 0]
    zero = h * 0
    return location - stack([zero, h / 2, zero])


def bottom_centre(centre, dims_hwl):
    """Gravity centre → KITTI bottom centre (``location``)."""
    h = dims_hwl[..., 0]
    zero = h * 0
    return centre + stack([zero, h / 2, zero])


def half_extents(dims_hwl):
    """``(h, w, l)`` → half extents along the object axes ``(l/2, h/2, w/2)``, ``Tensor[..., 3]``."""
    return stack([dims_hwl[..., 2], dims_hwl[..., 0], dims_hwl[..., 1]]) / 2


def noc_to_camera(noc, location, dims_hwl, ry):
    """NOC → rectified camera frame.

    Args:
        noc: ``Tensor[..., 3]`` (x along length, y along height, z along width; ±1 on the surface).
        location: ``Tensor[..., 3]`` KITTI bottom centre. dims_hwl: ``Tensor[..., 3]``. ry: ``Tensor[...]``.
        All broadcast against each other (index per-point box parameters yourself).
    Returns:
        ``Tensor[..., 3]`` camera-frame points.
    """
    mod = ns(noc, location, dims_hwl, ry)
    local = noc * half_extents(dims_hwl)
    return mod.einsum("...ij,...j->...i", rotation_y(ry), local) + gravity_centre(location, dims_hwl)


def camera_to_noc(points, location, dims_hwl, ry):
    """Rectified camera frame → NOC, the inverse of :func:`noc_to_camera` (same broadcasting)."""
    mod = ns(points, location, dims_hwl, ry)
    d = points - gravity_centre(location, dims_hwl)
    local = mod.einsum("...ji,...j->...i", rotation_y(ry), d)  # R^T d
    return local / half_extents(dims_hwl)


def box_corners(location, dims_hwl, ry):
    """The 8 corners ``Tensor[..., 8, 3]`` of boxes ``location [..., 3]``, ``dims_hwl [..., 3]``, ``ry [...]``."""
    corners = asarray_like(CORNERS_NOC, location)
    return noc_to_camera(corners, location[..., None, :], dims_hwl[..., None, :], ry[..., None])


def clip_box_near_plane(corners: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """The part of boxes in front of the plane ``z = near``: vertices ``[..., 20, 3]`` (the 8 corners,
    then the 12 edge points of :data:`BOX_EDGES` at ``z = near``) and ``valid bool [..., 20]`` (corners
    with ``z ≥ near``, and the points of the edges that cross the plane). The valid vertices are the
    vertices of the clipped solid, so its projection is their convex hull (numpy, ``corners [..., 8, 3]``)."""
    corners = np.asarray(corners, dtype=np.float64)
    a, b = corners[..., BOX_EDGES[:, 0], :], corners[..., BOX_EDGES[:, 1], :]  # [..., 12, 3]
    za, zb = a[..., 2], b[..., 2]
    cross = (za >= near) != (zb >= near)
    t = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
    verts = np.concatenate([corners, a + t[..., None] * (b - a)], axis=-2)
    valid = np.concatenate([corners[..., 2] >= near, cross], axis=-1)
    return verts, valid


def project_box_corners(location, dims_hwl, ry, P):
    """Corners projected with ``P`` (3×4): ``uv [..., 8, 2]`` and camera depth ``z [..., 8]``."""
    corners = box_corners(location, dims_hwl, ry)
    uv, _ = project(corners, P)
    return uv, corners[..., 2]


def ray_angle(x, z):
    """Azimuth of the viewing ray to ``(x, z)``: ``atan2(x, z)`` (0 straight ahead, positive to the right)."""
    return ns(x, z).arctan2(x, z) if ns(x, z) is np else ns(x, z).atan2(x, z)


def ry_to_alpha(ry, x, z):
    """KITTI observation angle: ``alpha = ry − atan2(x, z)``, wrapped to ``[-π, π)``."""
    return wrap_angle(ry - ray_angle(x, z))


def alpha_to_ry(alpha, x, z):
    """Inverse of :func:`ry_to_alpha`: ``ry = alpha + atan2(x, z)``, wrapped to ``[-π, π)``."""
    return wrap_angle(alpha + ray_angle(x, z))


def inside_enlarged_box(noc, dims_hwl, margin: float = 0.0):
    """``bool [...]``: NOC points ``[..., 3]`` inside their box ``dims_hwl [..., 3]`` enlarged by ``margin``
    metres in total per dimension (``margin/2`` each side): ``|noc_i| ≤ 1 + (margin/2)/half_i``."""
    mod = ns(noc, dims_hwl)
    limit = 1 + (margin / 2) / half_extents(dims_hwl)
    return (mod.abs(noc) <= limit).all(-1) if mod is np else (noc.abs() <= limit).all(-1)


def points_in_boxes(points, location, dims_hwl, ry, margin: float = 0.0):
    """Which points lie inside which boxes, each box enlarged by ``margin`` metres in total per dimension.

    The reference form (dense, every point against every box); :func:`points_in_boxes_sparse` is
    the fast path for many points and few boxes.

    Args:
        points: ``Tensor[N, 3]`` camera frame. location / dims_hwl: ``Tensor[K, 3]``, ry: ``Tensor[K]``.
        margin: total enlargement per dimension (``margin/2`` on each side).
    Returns:
        ``noc [K, N, 3]`` of every point in every box and ``inside [K, N]`` (bool).
    """
    noc = camera_to_noc(points[None, :, :], location[:, None, :], dims_hwl[:, None, :], ry[:, None])
    return noc, inside_enlarged_box(noc, dims_hwl[:, None, :], margin)


def points_in_boxes_sparse(points: np.ndarray, location: np.ndarray, dims_hwl: np.ndarray, ry: np.ndarray,
                           margin: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (point, box) pairs of :func:`points_in_boxes` (numpy), without the dense ``[K, N]`` test.

    Points outside the union of the boxes' bounding cubes are dropped in one pass; each box then tests
    only the points within its bounding sphere's cube (radius: half the diagonal of the enlarged box).

    Args:
        points: ``[N, 3]``; location / dims_hwl: ``[K, 3]``; ry: ``[K]``; margin as :func:`points_in_boxes`.
    Returns:
        ``point_index int64 [P]``, ``box_index int64 [P]`` (sorted by box, then point) and
        ``noc float64 [P, 3]`` — exactly the pairs where ``points_in_boxes(...)[1]`` is true (tested).
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(ry, dtype=np.float64).reshape(-1)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))
    if pts.shape[0] == 0 or loc.shape[0] == 0:
        return empty
    centre = gravity_centre(loc, dims)
    radius = 0.5 * np.linalg.norm(dims + margin, axis=-1)
    lo, hi = (centre - radius[:, None]).min(0), (centre + radius[:, None]).max(0)
    near = np.flatnonzero(((pts >= lo) & (pts <= hi)).all(1))  # one pass; most points are far from boxes
    sub = pts[near]
    out_i, out_k, out_noc = [], [], []
    for k in range(loc.shape[0]):
        c = np.flatnonzero((np.abs(sub - centre[k]) <= radius[k]).all(1))
        if c.size == 0:
            continue
        nk = camera_to_noc(sub[c], loc[k], dims[k], ry[k])
        ins = inside_enlarged_box(nk, dims[k], margin)
        if ins.any():
            out_i.append(near[c[ins]])
            out_k.append(np.full(int(ins.sum()), k, dtype=np.int64))
            out_noc.append(nk[ins])
    if not out_i:
        return empty
    return np.concatenate(out_i), np.concatenate(out_k), np.concatenate(out_noc)


def boxes2d_from_points(uv, width: int | None = None, height: int | None = None):
    """Axis-aligned extent ``Tensor[..., 4]`` (x1, y1, x2, y2) of point sets ``Tensor[..., P, 2]``, optionally clipped."""
    mod = ns(uv)
    if mod is np:
        lo, hi = uv.min(-2), uv.max(-2)
    else:
        lo, hi = uv.min(-2).values, uv.max(-2).values
    box = stack([lo[..., 0], lo[..., 1], hi[..., 0], hi[..., 1]])
    if width is not None and height is not None:
        lim = asarray_like(np.array([width - 1, height - 1, width - 1, height - 1], dtype=np.float64), box)
        box = mod.clip(box, 0 * lim, lim) if mod is np else mod.minimum(mod.maximum(box, 0 * lim), lim)
    return box


# --- heading: MonoDLE's multi-bin encoding of the observation angle alpha -----------------

#: Number of heading bins (MonoDLE, Ma et al. CVPR 2021, ``num_heading_bin = 12``).
NUM_HEADING_BINS = 12


def encode_heading(alpha, num_bins: int = NUM_HEADING_BINS):
    """alpha → (bin index, residual to the bin centre); bins of width 2π/num_bins centred on k·2π/num_bins."""
    mod = ns(alpha)
    step = 2 * math.pi / num_bins
    a = alpha % (2 * math.pi) if mod is np else mod.remainder(alpha, 2 * math.pi)
    shifted = (a + step / 2) % (2 * math.pi) if mod is np else mod.remainder(a + step / 2, 2 * math.pi)
    if mod is np:
        cls = np.floor(shifted / step).astype(np.int64)
    else:
        cls = mod.floor(shifted / step).long()
    cls = cls.clip(0, num_bins - 1) if mod is np else cls.clamp(0, num_bins - 1)
    # torch: long * float would be computed in the default dtype (float32); keep alpha's precision
    centre = cls * step if mod is np else cls.to(shifted.dtype) * step
    residual = shifted - (centre + step / 2)
    return cls, residual


def decode_heading(cls, residual, num_bins: int = NUM_HEADING_BINS):
    """(bin index, residual) → alpha wrapped to ``[-π, π)``."""
    step = 2 * math.pi / num_bins
    if is_torch(cls) and is_torch(residual):
        cls = cls.to(residual.dtype)  # long * float would drop to float32
    return wrap_angle(cls * step + residual)


def is_tensor(x) -> bool:  # re-exported for callers that branch on the kind
    return is_torch(x)
