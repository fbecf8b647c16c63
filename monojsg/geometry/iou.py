"""Box overlaps: axis-aligned 2D IoU, exact rotated-rectangle intersection, BEV and 3D IoU.

Everything here is float64 numpy (the evaluators' hot path), except :func:`box_iou_2d_torch`, the
torch twin of :func:`box_iou_2d` for the model's proposal–GT matching (same convention, on the
tensors' device and dtype; torch is imported only when it is called).

**2D image boxes** ``(x1, y1, x2, y2)``: the KITTI devkit convention — width ``x2 − x1`` and height
``y2 − y1`` with **no +1** (the C++ ``boxoverlap`` and the Python port's ``image_box_overlap`` agree
on this), and an overlap only when both the intersection width and height are > 0.

**Rotated rectangles** ``(cx, cy, length_x, width_y, yaw)`` in any right-handed 2D frame: the
length lies along ``(cos yaw, sin yaw)`` (yaw counter-clockwise from +x), the width along
``(−sin yaw, cos yaw)``. Their intersection is computed **exactly** (up to float64 rounding) by
Sutherland–Hodgman clipping of one rectangle by the four edge half-planes of the other, vectorised
over box pairs. Identical boxes give an intersection equal to their area bit for bit, hence IoU
exactly 1 — the C++ devkit's behaviour. The Python port of the devkit
(``kitti-object-eval-python``'s ``rotate_iou``) works in float32 with a corner-in-quadrilateral
test and segment crossings by strict inequalities; its values differ from ours by ~1e-7 and in
degenerate configurations (coincident edges) can be off by much more. This is a deliberate
difference: we follow the exact geometry.

**KITTI camera-frame 3D boxes** as ``[N, 7]`` rows ``(x, y, z, h, w, l, ry)`` with ``(x, y, z)`` the
bottom centre (the batch contract's ``boxes3d`` layout). The bird's-eye plane is camera ``(x, z)``.
The object's length axis points along ``(cos ry, 0, −sin ry)`` (:func:`monojsg.geometry.rotation_y`),
i.e. along angle ``−ry`` in the ``(x, z)`` plane, so the BEV rectangle is
``(x, z, l, w, −ry)`` (:func:`kitti_bev_rects`). The height extent is ``[y − h, y]`` (y points down).
3D IoU = BEV intersection × height overlap / (V_a + V_b − intersection), the devkit's definition.
"""

from __future__ import annotations

import numpy as np

#: A vertex whose signed distance to a clipping line is exactly 0 counts as inside and creates no
#: crossing point; no tolerance is needed because a near-zero distance only moves a crossing point
#: by as much, which changes the area by a rounding-sized amount.
_ON_LINE_EPS = 0.0


# ---------------------------------------------------------------------------------------------
# 2D axis-aligned boxes (KITTI devkit convention)
# ---------------------------------------------------------------------------------------------


def box_intersection_2d(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """Intersection areas of axis-aligned boxes, KITTI devkit convention (no +1 on widths).

    Args:
        a: ``Tensor[N, 4]`` (x1, y1, x2, y2). b: ``Tensor[M, 4]`` (or ``[N, 4]`` with ``aligned``).
        aligned: pair ``a[i]`` with ``b[i]`` instead of all pairs.
    Returns:
        ``Tensor[N, M]`` (``[N]`` when aligned), 0 where the width or height of the overlap is ≤ 0.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    if not aligned:
        a, b = a[:, None, :], b[None, :, :]
    iw = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    ih = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    return np.where((iw > 0) & (ih > 0), iw * ih, 0.0)


def box_area_2d(boxes: np.ndarray) -> np.ndarray:
    """``(x2 − x1)·(y2 − y1)`` of ``Tensor[N, 4]`` boxes (no +1)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def box_iou_2d(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """IoU of axis-aligned boxes exactly as the KITTI devkit computes it.

    ``inter / (area_a + area_b − inter)`` with areas ``(x2 − x1)(y2 − y1)`` (no +1) and the overlap
    counted only when its width and height are both > 0.

    Args:
        a: ``Tensor[N, 4]`` (x1, y1, x2, y2). b: ``Tensor[M, 4]`` (``[N, 4]`` with ``aligned``).
    Returns:
        ``Tensor[N, M]`` (``[N]`` when aligned).
    """
    inter = box_intersection_2d(a, b, aligned=aligned)
    area_a, area_b = box_area_2d(a), box_area_2d(b)
    union = area_a + area_b if aligned else area_a[:, None] + area_b[None, :]
    union = union - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(inter > 0, inter / np.where(inter > 0, union, 1.0), 0.0)


def box_iou_2d_torch(a, b):
    """:func:`box_iou_2d` (all pairs) on torch tensors: ``Tensor[N, M]`` in the dtype and on the device of ``a``.

    The same convention (no +1, an overlap only when its width and height are both > 0) and the
    same values up to the dtype's rounding (``tests/test_iou.py`` compares the two).

    Args:
        a: ``Tensor[N, 4]`` (x1, y1, x2, y2). b: ``Tensor[M, 4]``.
    """
    import torch

    b = b.to(a.dtype)
    lo = torch.maximum(a[:, None, :2], b[None, :, :2])
    hi = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = hi - lo
    inter = torch.where((wh[..., 0] > 0) & (wh[..., 1] > 0), wh[..., 0] * wh[..., 1], torch.zeros_like(wh[..., 0]))
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return torch.where(inter > 0, inter / torch.where(inter > 0, union, torch.ones_like(union)), torch.zeros_like(inter))


def box_ioa_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over the area of ``a``: ``Tensor[N, M]`` (the devkit's criterion 0, used for
    detections against DontCare regions)."""
    inter = box_intersection_2d(a, b)
    area_a = box_area_2d(a)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(inter > 0, inter / np.where(inter > 0, area_a, 1.0), 0.0)


# ---------------------------------------------------------------------------------------------
# rotated rectangles
# ---------------------------------------------------------------------------------------------


def rotated_box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``Tensor[N, 4, 2]`` of rectangles ``Tensor[N, 5]`` (cx, cy, length_x, width_y, yaw).

    Counter-clockwise order (for positive sizes): ``(+l/2, +w/2), (−l/2, +w/2), (−l/2, −w/2),
    (+l/2, −w/2)`` in the box frame, rotated by ``yaw`` (counter-clockwise) and translated.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
    hl, hw = boxes[:, 2] / 2, boxes[:, 3] / 2
    lx = np.stack([hl, -hl, -hl, hl], axis=1)  # [N, 4]
    ly = np.stack([hw, hw, -hw, -hw], axis=1)
    x = c[:, None] * lx - s[:, None] * ly + boxes[:, 0:1]
    y = s[:, None] * lx + c[:, None] * ly + boxes[:, 1:2]
    return np.stack([x, y], axis=-1)


def polygon_area(poly: np.ndarray, count: np.ndarray | None = None) -> np.ndarray:
    """Shoelace area of convex polygons ``Tensor[P, K, 2]`` whose first ``count[P]`` vertices are valid
    (all ``K`` when ``count`` is None), counter-clockwise positive."""
    poly = np.asarray(poly, dtype=np.float64)
    P, K = poly.shape[:2]
    if count is None:
        nxt = np.roll(poly, -1, axis=1)
        return 0.5 * (poly[..., 0] * nxt[..., 1] - poly[..., 1] * nxt[..., 0]).sum(axis=1)
    idx = np.arange(K)[None, :]
    cnt = np.maximum(count, 1)[:, None]
    nxt_idx = np.where(idx + 1 < cnt, idx + 1, 0)
    nxt = np.take_along_axis(poly, nxt_idx[..., None].repeat(2, axis=2), axis=1)
    cross = poly[..., 0] * nxt[..., 1] - poly[..., 1] * nxt[..., 0]
    cross = np.where(idx < count[:, None], cross, 0.0)
    return 0.5 * cross.sum(axis=1)


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sutherland–Hodgman: intersect convex CCW quadrilaterals ``subject [P, 4, 2]`` with convex CCW
    quadrilaterals ``clip [P, 4, 2]``. Returns the polygons ``[P, K, 2]`` (K ≤ 8 in exact arithmetic)
    and vertex counts ``[P]``; vertices beyond a polygon's count are padding."""
    P = subject.shape[0]
    poly = np.array(subject, dtype=np.float64)
    count = np.full(P, 4, dtype=np.int64)
    for e in range(4):
        p0 = clip[:, e]  # [P, 2]
        p1 = clip[:, (e + 1) % 4]
        ex, ey = (p1 - p0)[:, 0:1], (p1 - p0)[:, 1:2]
        k = poly.shape[1]
        idx = np.arange(k)[None, :]
        valid = idx < count[:, None]
        nxt_idx = np.where(idx + 1 < count[:, None], idx + 1, 0)
        nxt = np.take_along_axis(poly, nxt_idx[..., None].repeat(2, axis=2), axis=1)
        # signed distance (× edge length): > 0 left of the edge = inside for CCW clip polygons
        d = ex * (poly[..., 1] - p0[:, None, 1]) - ey * (poly[..., 0] - p0[:, None, 0])
        dn = np.take_along_axis(d, nxt_idx, axis=1)
        keep = valid & (d >= -_ON_LINE_EPS)
        cross = valid & (((d > _ON_LINE_EPS) & (dn < -_ON_LINE_EPS)) | ((d < -_ON_LINE_EPS) & (dn > _ON_LINE_EPS)))
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(cross, d / np.where(cross, d - dn, 1.0), 0.0)
        inter = poly + t[..., None] * (nxt - poly)
        # each vertex emits (itself if inside) then (the crossing on its outgoing edge)
        cand = np.stack([poly, inter], axis=2).reshape(P, 2 * k, 2)
        cand_ok = np.stack([keep, cross], axis=2).reshape(P, 2 * k)
        pos = np.cumsum(cand_ok, axis=1) - 1
        new_count = cand_ok.sum(axis=1)
        # convex ∩ half-plane has at most one more vertex; size by the data so that rounding
        # noise on nearly collinear vertices can never overflow the buffer
        out = np.zeros((P, max(int(new_count.max()), 1), 2))
        r, c = np.nonzero(cand_ok)
        out[r, pos[r, c]] = cand[r, c]
        poly, count = out, new_count
    return poly, count


def rotated_intersection_area(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """Exact intersection areas of rotated rectangles (float64 convex-polygon clipping).

    Args:
        a: ``Tensor[N, 5]`` (cx, cy, length_x, width_y, yaw), yaw counter-clockwise from +x in a
            right-handed 2D frame. b: ``Tensor[M, 5]`` (``[N, 5]`` with ``aligned``).
        aligned: pair ``a[i]`` with ``b[i]`` (returns ``[N]``) instead of all pairs (``[N, M]``).
    Returns:
        intersection areas; pairs whose circumscribed circles do not meet are 0 without clipping.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    if aligned:
        if a.shape[0] != b.shape[0]:
            raise ValueError(f"aligned boxes need the same count, got {a.shape[0]} and {b.shape[0]}")
        ia = np.arange(a.shape[0])
        ib = ia
        out_shape: tuple[int, ...] = (a.shape[0],)
    else:
        ia, ib = (g.ravel() for g in np.meshgrid(np.arange(a.shape[0]), np.arange(b.shape[0]), indexing="ij"))
        out_shape = (a.shape[0], b.shape[0])
    out = np.zeros(ia.shape[0])
    if ia.size == 0:
        return out.reshape(out_shape)
    ra = 0.5 * np.hypot(a[:, 2], a[:, 3])
    rb = 0.5 * np.hypot(b[:, 2], b[:, 3])
    dist2 = (a[ia, 0] - b[ib, 0]) ** 2 + (a[ia, 1] - b[ib, 1]) ** 2
    near = np.nonzero(dist2 < (ra[ia] + rb[ib]) ** 2)[0]
    if near.size:
        ca = rotated_box_corners(a)
        cb = rotated_box_corners(b)
        sa = _ccw(ca, a)
        sb = _ccw(cb, b)
        poly, count = _clip_convex(sa[ia[near]], sb[ib[near]])
        out[near] = np.maximum(polygon_area(poly, count), 0.0)
    return out.reshape(out_shape)


def _ccw(corners: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Corners reordered counter-clockwise even when a size is negative (mirror order then)."""
    flip = (boxes[:, 2] * boxes[:, 3]) < 0
    if flip.any():
        corners = corners.copy()
        corners[flip] = corners[flip][:, ::-1]
    return corners


def rotated_box_area(boxes: np.ndarray) -> np.ndarray:
    """Areas ``Tensor[N]`` of rectangles ``Tensor[N, 5]``, by the same shoelace formula as the
    intersections, so that a box intersected with itself gives exactly its own area."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    return np.abs(polygon_area(_ccw(rotated_box_corners(boxes), boxes)))


def rotated_iou(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """IoU of rotated rectangles ``Tensor[N, 5]`` × ``Tensor[M, 5]`` → ``Tensor[N, M]`` (``[N]`` aligned)."""
    inter = rotated_intersection_area(a, b, aligned=aligned)
    area_a, area_b = rotated_box_area(a), rotated_box_area(b)
    union = area_a + area_b if aligned else area_a[:, None] + area_b[None, :]
    return _safe_ratio(inter, union - inter)


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    ok = num > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, num / np.where(ok, den, 1.0), 0.0)


# ---------------------------------------------------------------------------------------------
# KITTI camera-frame 3D boxes: (x, y, z, h, w, l, ry), (x, y, z) the bottom centre
# ---------------------------------------------------------------------------------------------


def kitti_boxes3d(location: np.ndarray, dims_hwl: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """Stack KITTI fields into ``Tensor[N, 7]`` rows ``(x, y, z, h, w, l, ry)`` (bottom centre)."""
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dims_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1, 1)
    return np.concatenate([loc, dims, ry], axis=1)


def kitti_bev_rects(boxes3d: np.ndarray) -> np.ndarray:
    """Bird's-eye rectangles ``Tensor[N, 5]`` ``(x, z, l, w, −ry)`` of KITTI boxes ``Tensor[N, 7]``.

    In the camera ``(x, z)`` plane the object's length axis ``(cos ry, −sin ry)`` is at angle ``−ry``
    (see the module docstring), so these rectangles have the same footprint as the bottom face of
    :func:`monojsg.geometry.box_corners`.
    """
    b = np.asarray(boxes3d, dtype=np.float64).reshape(-1, 7)
    return np.stack([b[:, 0], b[:, 2], b[:, 5], b[:, 4], -b[:, 6]], axis=1)


def bev_iou(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """Bird's-eye IoU of KITTI boxes ``Tensor[N, 7]`` × ``Tensor[M, 7]`` → ``Tensor[N, M]`` (``[N]`` aligned)."""
    return rotated_iou(kitti_bev_rects(a), kitti_bev_rects(b), aligned=aligned)


def height_overlap(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """Overlap of the vertical extents ``[y − h, y]`` of KITTI boxes (``≥ 0``), ``[N, M]`` or ``[N]``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    ya, ta = a[:, 1], a[:, 1] - a[:, 3]
    yb, tb = b[:, 1], b[:, 1] - b[:, 3]
    if not aligned:
        ya, ta, yb, tb = ya[:, None], ta[:, None], yb[None, :], tb[None, :]
    return np.maximum(np.minimum(ya, yb) - np.maximum(ta, tb), 0.0)


def iou_3d(a: np.ndarray, b: np.ndarray, *, aligned: bool = False) -> np.ndarray:
    """3D IoU of KITTI boxes ``Tensor[N, 7]`` × ``Tensor[M, 7]`` → ``Tensor[N, M]`` (``[N]`` aligned).

    ``BEV intersection × height overlap / (V_a + V_b − intersection)``; volumes are the BEV area times
    the extent ``y − (y − h)`` (computed like the overlap, so identical boxes give exactly 1).
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    ra, rb = kitti_bev_rects(a), kitti_bev_rects(b)
    inter = rotated_intersection_area(ra, rb, aligned=aligned) * height_overlap(a, b, aligned=aligned)
    va = rotated_box_area(ra) * (a[:, 1] - (a[:, 1] - a[:, 3]))
    vb = rotated_box_area(rb) * (b[:, 1] - (b[:, 1] - b[:, 3]))
    union = va + vb if aligned else va[:, None] + vb[None, :]
    return _safe_ratio(inter, union - inter)


__all__ = [
    "box_area_2d",
    "box_intersection_2d",
    "box_ioa_2d",
    "box_iou_2d",
    "bev_iou",
    "height_overlap",
    "iou_3d",
    "kitti_bev_rects",
    "kitti_boxes3d",
    "polygon_area",
    "rotated_box_area",
    "rotated_box_corners",
    "rotated_intersection_area",
    "rotated_iou",
]
