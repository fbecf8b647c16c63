"""NOC targets and visible masks of one frame, from lidar points and 3D boxes (KITTI and Waymo).

:func:`build_noc_targets` is the one implementation of the supervision that MonoJSG needs; the
rules (documented for users in ``docs/geometry.md``):

1. **Image points.** Camera-frame points with ``z > 0`` are projected with ``P2``; a point is in
   the image when its pixel index ``(floor(u + 0.5), floor(v + 0.5))`` is inside ``H × W``
   (pixel centres at integer coordinates, the contract of :mod:`monojsg.geometry.transforms`).
2. **z-buffer.** One point per pixel: the one with the smallest camera ``z`` (ties: the earlier
   point in the input). These are ``lidar_xyz``. The official code keeps the *last* point written
   instead, so occluded far points can overwrite near ones (official_code_notes §7 B8).
3. **Visible masks.** Each object's 3D box is clipped by the near plane ``z = NEAR_PLANE``, its
   vertices projected, and the convex hull filled (the projection of a convex solid is the convex
   hull of its projected vertices), clipped to the image. Objects are painted far to near by the
   distance of their gravity centre from the camera centre, and where footprints overlap each
   pixel goes to the box its viewing ray enters first (:func:`visible_owner_map`), so each
   object's visible mask is its filled projection minus the projections of the objects nearer at
   that pixel; masks are disjoint.
4. **NOC samples.** A z-buffered point becomes a NOC sample of object ``k`` when its pixel is in
   ``k``'s visible mask (so only ``k`` can claim it) and it lies inside ``k``'s box enlarged by
   ``margin`` metres in total per dimension (``margin/2`` each side; 0.1 m as the official code).
   **Lidar evidence beats the box approximation:** a return that lies outside the box of its
   pixel's owner but inside another object's enlarged box shows that the pixel sees that object
   (a far car seen above a near van's bonnet, through the empty part of the van's box); the pixel
   moves to that object's mask and the point becomes its sample (lowest index if in several).
   So every sample is in its object's mask, masks stay disjoint, and a box never hides what the
   lidar saw.
5. **Ground rule.** Points lower than ``ground_clearance`` above the box's bottom face are never
   NOC samples: the enlarged box reaches ``margin/2`` *below* the labelled bottom, and the
   bottom itself is only as accurate as the label (± a few cm, plus road slope under a 4–5 m
   car), so the lowest band of every box is where road points sit. Rejecting it costs a few tyre /
   shoe points and removes the road. ``obj_num_lidar_points`` applies the same in-box and ground
   rules to *all* input points (before the image crop and the z-buffer).
6. **DontCare** objects (and any object with a non-positive or non-finite dimension) get no NOC
   samples, an empty mask, and take no pixels from other objects' masks.

Everything is vectorised per frame; the only Python loops run over objects (polygon fill).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from monojsg.geometry import (
    KittiObjects,
    box_corners,
    camera_to_noc,
    gravity_centre,
    half_extents,
    project,
    rotation_y,
    unproject,
)
from monojsg.geometry.boxes import clip_box_near_plane, inside_enlarged_box, points_in_boxes_sparse
from monojsg.geometry.transforms import MIN_DEPTH, project_columns
from monojsg.schema.codec import rle_from_labels

#: Default total enlargement of each box dimension (m); official MonoJSG configs,
#: ``GenerateNocs(box_outside_range=0.1)``.
DEFAULT_MARGIN = 0.1
#: Height above a box's bottom face below which points are treated as ground (m); see rule 5.
GROUND_CLEARANCE = 0.1
#: Near clipping plane for the box projection (m, camera z).
NEAR_PLANE = 0.05
#: Class names that never get NOC samples or masks (KITTI devkit ``DontCare`` regions).
IGNORED_CLASSES = frozenset({"DontCare"})

# Sub-pixel bits for cv2.fillConvexPoly (coordinates in 1/16 px).
_SHIFT = 4


@dataclass
class NocTargets:
    """Per-frame lidar supervision.

    Attributes:
        noc_obj_index: ``int16 [M]`` object index (into the frame's object lists) of each sample;
            samples are sorted by object, then by pixel index (row-major).
        noc_uv: ``float32 [M, 2]`` exact projected image position of the lidar point.
        noc_xyz: ``float32 [M, 3]`` NOC (:func:`monojsg.geometry.camera_to_noc`).
        noc_depth: ``float32 [M]`` camera-frame z of the point (m).
        obj_num_noc: ``int32 [N]`` samples per object.
        obj_num_lidar_points: ``int32 [N]`` input points inside the enlarged box (ground rule
            applied), whatever the image and the z-buffer.
        obj_mask_rle: ``N × int32 [R]`` visible masks as COCO uncompressed RLE (column-major,
            first run zeros) of an ``height × width`` mask.
        masks: ``N × bool [H, W]`` the same masks decoded (empty list when not requested).
        lidar_xyz: ``float32 [L, 3]`` every z-buffered in-image point (camera frame), sorted by
            pixel index (row-major).
        lidar_uv: ``float32 [L, 2]`` their exact image positions.
        visible_owner: ``int32 [H, W]`` index of the object owning each pixel, −1 none (the
            masks are ``visible_owner == k``).
    """

    noc_obj_index: np.ndarray
    noc_uv: np.ndarray
    noc_xyz: np.ndarray
    noc_depth: np.ndarray
    obj_num_noc: np.ndarray
    obj_num_lidar_points: np.ndarray
    obj_mask_rle: list[np.ndarray]
    masks: list[np.ndarray] = field(default_factory=list)
    lidar_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    lidar_uv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    visible_owner: np.ndarray | None = None


def eligible_objects(objects: KittiObjects) -> np.ndarray:
    """``bool [N]``: objects that get NOC samples and a mask (not DontCare, finite positive dims)."""
    if len(objects) == 0:
        return np.zeros(0, dtype=bool)
    dims = np.asarray(objects.dims_hwl, dtype=np.float64)
    ok = np.isfinite(dims).all(1) & (dims > 0).all(1)
    ok &= np.isfinite(np.asarray(objects.location, dtype=np.float64)).all(1)
    ok &= np.isfinite(np.asarray(objects.rotation_y, dtype=np.float64))
    ok &= np.array([str(c) not in IGNORED_CLASSES for c in objects.cls], dtype=bool)
    return ok


def zbuffer(points_cam: np.ndarray, P2: np.ndarray, height: int, width: int):
    """Project, crop to the image and keep the nearest point per pixel.

    Args:
        points_cam: ``[N, 3]`` rectified camera frame. P2: ``[3, 4]``.
    Returns:
        ``keep int64 [L]`` indices into ``points_cam`` sorted by pixel index, ``uv float64 [L, 2]``,
        ``pix int64 [L]`` (row-major pixel index ``row·W + col``).
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    # the fast path of `project` (contiguous coordinate rows; free when the caller passes an [N, 3]
    # view of a contiguous [3, N] array, as `transform_points_columns` returns and the KITTI job uses)
    u, v, w = project_columns(pts, P2)
    z = pts[:, 2]
    col = np.floor(u + 0.5)
    row = np.floor(v + 0.5)
    ok = (z > 0) & (np.abs(w) >= MIN_DEPTH) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    idx = np.flatnonzero(ok)
    pix = row[idx].astype(np.int64) * width + col[idx].astype(np.int64)
    uv = np.stack([u[idx], v[idx]], -1)
    if idx.size == 0:
        return idx, uv, pix
    # one stable sort on pixel + depth/(max depth): by pixel, then depth, then input order
    zi = z[idx]
    order = np.argsort(pix + zi / (zi.max() * 1.001), kind="stable")
    pix_sorted = pix[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    sel = order[first]
    return idx[sel], uv[sel], pix[sel]


def _clip_polygon(poly: np.ndarray, xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon ``[V, 2]`` to an axis-aligned rectangle."""
    pts = [tuple(p) for p in poly]
    for axis, bound, keep_greater in ((0, xmin, True), (0, xmax, False), (1, ymin, True), (1, ymax, False)):
        if not pts:
            break
        out = []
        n = len(pts)
        for i in range(n):
            cur, prev = pts[i], pts[i - 1]
            cur_in = cur[axis] >= bound if keep_greater else cur[axis] <= bound
            prev_in = prev[axis] >= bound if keep_greater else prev[axis] <= bound
            if cur_in != prev_in:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if cur_in:
                out.append(cur)
        pts = out
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def box_image_polygon(corners: np.ndarray, P2: np.ndarray, height: int, width: int) -> np.ndarray:
    """Filled image footprint of one box: convex polygon ``[V, 2]`` (V = 0 when not visible).

    The box ``corners [8, 3]`` is clipped by the plane ``z = NEAR_PLANE``, the remaining vertices
    projected with ``P2``, their convex hull taken and clipped to ``[-0.5, W-0.5] × [-0.5, H-0.5]``.
    """
    verts, valid = clip_box_near_plane(corners, NEAR_PLANE)
    if not valid.any():
        return np.zeros((0, 2))
    verts = verts[valid]
    uv, _ = project(verts, P2)
    hull_idx = cv2.convexHull(uv.astype(np.float32), returnPoints=False).reshape(-1)
    hull = uv[hull_idx]  # float64 vertices (the float32 copy only orders them)
    if hull.shape[0] < 3:
        return np.zeros((0, 2))
    return _clip_polygon(hull, -0.5, -0.5, width - 0.5, height - 0.5)


def ray_box_entry_depth(u: np.ndarray, v: np.ndarray, P2: np.ndarray, location: np.ndarray, dims_hwl: np.ndarray,
                        ry: float) -> np.ndarray:
    """Camera z at which the viewing rays of pixels ``(u, v)`` enter one box (``inf`` where they miss).

    The ray of a pixel is ``unproject((u, v), z, P2)`` for ``z > 0``, affine in ``z``; the entry is
    the slab-method intersection with the box in its object frame, clamped to ``NEAR_PLANE``.
    """
    uv = np.stack([u, v], -1)
    a = unproject(uv, np.zeros_like(u), P2)  # ray point at z = 0
    b = unproject(uv, np.ones_like(u), P2) - a  # d(point)/dz
    R = rotation_y(np.float64(ry))
    q0 = (a - gravity_centre(location, dims_hwl)) @ R  # object frame: R^T (p - c) as row vectors
    q1 = b @ R
    half = half_extents(dims_hwl)
    q1 = np.where(np.abs(q1) < 1e-12, 1e-12, q1)
    t1, t2 = (-half - q0) / q1, (half - q0) / q1
    t_in = np.minimum(t1, t2).max(-1)
    t_out = np.maximum(t1, t2).min(-1)
    hit = (t_in <= t_out) & (t_out > NEAR_PLANE)
    return np.where(hit, np.maximum(t_in, NEAR_PLANE), np.inf)


def visible_owner_map(P2: np.ndarray, height: int, width: int, location: np.ndarray, dims_hwl: np.ndarray,
                      rotation_y_: np.ndarray, eligible: np.ndarray) -> np.ndarray:
    """``int32 [H, W]``: the object whose box each pixel's viewing ray meets first (−1 none).

    Each eligible box's footprint (:func:`box_image_polygon`) is filled; pixels covered by one box
    belong to it. Where footprints overlap, the ray of the pixel centre is cast against every box
    covering it and the pixel goes to the box entered at the smallest camera z; pixels whose ray
    misses all of them (footprint boundary pixels) keep the painter's order (far to near by the
    distance of the gravity centre; lower index wins a tie). This is "the filled projection minus
    the projections of nearer objects", with "nearer" decided per pixel, so a long truck does not
    hide a pedestrian standing in front of its far end.
    """
    owner = np.full((height, width), -1, dtype=np.int32)
    elig = np.flatnonzero(eligible)
    if elig.size == 0:
        return owner
    corners = box_corners(location[elig], dims_hwl[elig], rotation_y_[elig])  # [K, 8, 3]
    dist = np.linalg.norm(gravity_centre(location[elig], dims_hwl[elig]), axis=-1)
    count = np.zeros((height, width), dtype=np.uint8)
    fills = []
    for j in np.lexsort((elig, dist))[::-1]:  # farthest first; equal distance: lower index painted last, wins
        poly = box_image_polygon(corners[j], P2, height, width)
        if poly.shape[0] < 3:
            continue
        x0, y0 = (int(max(0, np.floor(poly[:, i].min()))) for i in (0, 1))
        x1 = int(min(width - 1, np.ceil(poly[:, 0].max())))
        y1 = int(min(height - 1, np.ceil(poly[:, 1].max())))
        local = np.zeros((y1 - y0 + 1, x1 - x0 + 1), dtype=np.uint8)
        shifted = np.round((poly - [x0, y0]) * (1 << _SHIFT)).astype(np.int32)
        cv2.fillConvexPoly(local, shifted, 1, lineType=cv2.LINE_8, shift=_SHIFT)
        m = local.view(bool)
        owner[y0 : y1 + 1, x0 : x1 + 1][m] = int(elig[j])
        count[y0 : y1 + 1, x0 : x1 + 1] += local
        fills.append((int(elig[j]), x0, y0, m))
    rows, cols = np.nonzero(count >= 2)
    if rows.size:
        best = np.full(rows.size, np.inf)
        best_k = owner[rows, cols].copy()
        for k, x0, y0, m in fills:
            lr, lc = rows - y0, cols - x0
            inb = (lr >= 0) & (lr < m.shape[0]) & (lc >= 0) & (lc < m.shape[1])
            sel = np.flatnonzero(inb)
            sel = sel[m[lr[sel], lc[sel]]]
            if sel.size == 0:
                continue
            d = ray_box_entry_depth(cols[sel].astype(np.float64), rows[sel].astype(np.float64), P2,
                                    location[k], dims_hwl[k], rotation_y_[k])
            better = d < best[sel]
            best[sel[better]] = d[better]
            best_k[sel[better]] = k
        owner[rows, cols] = np.where(np.isfinite(best), best_k, owner[rows, cols])
    return owner


def _above_ground(noc: np.ndarray, dims_hwl: np.ndarray, ground_clearance: float) -> np.ndarray:
    """The ground rule (5): height above the bottom face ``h/2·(1 − noc_y)`` reaches ``ground_clearance``."""
    return half_extents(dims_hwl)[..., 1] * (1 - noc[..., 1]) >= ground_clearance


def _inside_rule(noc: np.ndarray, dims_hwl: np.ndarray, margin: float, ground_clearance: float) -> np.ndarray:
    """In-box test with the enlarged box and the ground rule; ``noc [..., 3]``, ``dims_hwl [..., 3]``."""
    return inside_enlarged_box(noc, dims_hwl, margin) & _above_ground(noc, dims_hwl, ground_clearance)


def _points_in_objects(points: np.ndarray, loc: np.ndarray, dims: np.ndarray, ry: np.ndarray, elig: np.ndarray,
                       margin: float, ground_clearance: float, exclusive: bool):
    """``(index into points, object index, noc)`` of the ``points [M, 3]`` in an eligible object's enlarged
    box with the ground rule applied (:func:`monojsg.geometry.boxes.points_in_boxes_sparse`); with
    ``exclusive`` a point in several boxes goes to the lowest object index only."""
    i, j, noc = points_in_boxes_sparse(points, loc[elig], dims[elig], ry[elig], margin)
    k = elig[j]
    ok = _above_ground(noc, dims[k], ground_clearance)
    i, k, noc = i[ok], k[ok], noc[ok]
    if exclusive and i.size:
        order = np.lexsort((k, i))  # by point, then object
        first = np.ones(order.size, dtype=bool)
        first[1:] = i[order[1:]] != i[order[:-1]]
        sel = np.sort(order[first])  # keep the (object, point) order of the pairs
        i, k, noc = i[sel], k[sel], noc[sel]
    return i, k, noc


def build_noc_targets(
    points_cam: np.ndarray,
    P2: np.ndarray,
    height: int,
    width: int,
    objects: KittiObjects,
    margin: float = DEFAULT_MARGIN,
    *,
    ground_clearance: float = GROUND_CLEARANCE,
    return_masks: bool = True,
) -> NocTargets:
    """NOC samples, visible masks and z-buffered lidar of one frame (rules in the module docstring).

    Args:
        points_cam: ``[N, 3]`` lidar points in the rectified camera frame (any float dtype;
            ``[0, 3]`` for a frame without lidar).
        P2: ``[3, 4]`` projection of the image. height, width: the image size (px).
        objects: the frame's labelled objects (all of them, DontCare included; indices of the
            outputs refer to this order).
        margin: total enlargement of each box dimension (m).
        ground_clearance: points lower than this above a box's bottom face are ground (m).
        return_masks: also decode the masks as ``bool [H, W]`` arrays into ``masks``.
    Returns:
        :class:`NocTargets`.
    """
    height, width = int(height), int(width)
    P2 = np.asarray(P2, dtype=np.float64).reshape(3, 4)
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    n_obj = len(objects)
    ok = eligible_objects(objects)
    loc = np.asarray(objects.location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(objects.dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(objects.rotation_y, dtype=np.float64).reshape(-1)

    # --- visible masks: fill, paint far to near, resolve overlaps per pixel by ray casting ------
    elig = np.flatnonzero(ok)
    owner = visible_owner_map(P2, height, width, loc, dims, ry, ok)

    # --- z-buffer --------------------------------------------------------------------------
    keep, uv, pix = zbuffer(pts, P2, height, width)
    zb = pts[keep]

    # --- NOC samples: the owner of the pixel, if the point is in its enlarged box ------------
    cand = owner.reshape(-1)[pix] if pix.size else np.zeros(0, dtype=np.int32)
    has = np.flatnonzero(cand >= 0)
    k = cand[has].astype(np.int64)
    noc = camera_to_noc(zb[has], loc[k], dims[k], ry[k]) if has.size else np.zeros((0, 3))
    inside = _inside_rule(noc, dims[k], margin, ground_clearance) if has.size else np.zeros(0, bool)
    sel = has[inside]
    k, noc = k[inside], noc[inside]
    # lidar evidence beats the box approximation: a return outside its pixel owner's box but inside
    # another object's (enlarged, ground-ruled) box shows that this object is what the pixel sees
    # (through the empty parts of a nearer box, or in front of it): pixel and sample go to it.
    unclaimed = np.ones(pix.size, dtype=bool)
    unclaimed[sel] = False
    rest = np.flatnonzero(unclaimed)
    if rest.size and elig.size:
        g_idx, g_k, g_noc = _points_in_objects(zb[rest], loc, dims, ry, elig, margin, ground_clearance, exclusive=True)
        if g_idx.size:
            moved = rest[g_idx]
            owner.reshape(-1)[pix[moved]] = g_k
            sel = np.concatenate([sel, moved])
            k = np.concatenate([k, g_k])
            noc = np.concatenate([noc, g_noc])
    obj_mask_rle = rle_from_labels(owner.T.reshape(-1), n_obj)
    masks = [owner == kk for kk in range(n_obj)] if return_masks else []
    order = np.lexsort((pix[sel], k))
    sel, k, noc = sel[order], k[order], noc[order]
    obj_num_noc = np.bincount(k, minlength=n_obj).astype(np.int32) if n_obj else np.zeros(0, np.int32)

    # --- all input points inside each enlarged box ------------------------------------------
    obj_num_lidar = np.zeros(n_obj, dtype=np.int32)
    if elig.size and pts.shape[0]:
        _, in_k, _ = _points_in_objects(pts, loc, dims, ry, elig, margin, ground_clearance, exclusive=False)
        obj_num_lidar = np.bincount(in_k, minlength=n_obj).astype(np.int32)

    return NocTargets(
        noc_obj_index=k.astype(np.int16),
        noc_uv=uv[sel].astype(np.float32),
        noc_xyz=noc.astype(np.float32),
        noc_depth=zb[sel, 2].astype(np.float32),
        obj_num_noc=obj_num_noc,
        obj_num_lidar_points=obj_num_lidar,
        obj_mask_rle=obj_mask_rle,
        masks=masks,
        lidar_xyz=zb.astype(np.float32),
        lidar_uv=uv.astype(np.float32),
        visible_owner=owner,
    )
