"""KITTI labels of a rendered scene: 2D boxes from the render's hit ids, truncation, occlusion, alpha.

- 2D box: the tight extent of the object's visible pixels (pixel centres, KITTI's inclusive
  ``x1 y1 x2 y2`` within ``[0, W−1] × [0, H−1]``).
- truncation: the fraction of the object's full projected silhouette (every front-facing triangle
  rasterised, ignoring occluders) that falls outside the image.
- occlusion: from the visible fraction = visible pixels / pixels of the object alone (its mesh
  ray-cast without the other objects at the same pixel centres as the render), with the thresholds
  of :data:`~monojsg.synth.constants.OCCLUSION_VISIBLE_THRESHOLDS`.
- objects with fewer than ``MIN_VISIBLE_PIXELS`` visible pixels, or whose visible pixels lie in one
  row or one column (a box of zero width or height, :func:`visible_boxes`), get no label; far objects
  drawn as ``DontCare`` get a DontCare line (2D box only, the other fields at KITTI's placeholder
  values) under the same rule.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from monojsg.geometry import KittiObjects, project, ry_to_alpha

from . import constants as C
from .scene import Scene

_SHIFT = 4  # cv2 fixed-point bits for sub-pixel triangle vertices


def silhouette_counts(vertices_cam: np.ndarray, faces: np.ndarray, P: np.ndarray, width: int, height: int) -> tuple[int, int]:
    """Pixels of the unoccluded silhouette of a mesh: ``(total, inside the image)``.

    The raster is clipped to ``[−W, 2W) × [−H, 2H)`` (a larger object counts as truncated by at least
    that much). Only front-facing triangles are drawn (their union is the silhouette of a closed mesh).
    """
    tri = vertices_cam[faces]  # [F, 3, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = -np.linalg.solve(P[:, :3], P[:, 3])
    front = np.sum(normal * (tri.mean(1) - centre), axis=1) < 0
    if not front.any():
        return 0, 0
    uv, _ = project(tri[front], P)  # [F', 3, 2]
    lo = np.floor(uv.reshape(-1, 2).min(0)).astype(np.int64) - 1
    hi = np.ceil(uv.reshape(-1, 2).max(0)).astype(np.int64) + 2
    lo = np.maximum(lo, [-width, -height])
    hi = np.minimum(hi, [2 * width, 2 * height])
    if np.any(hi <= lo):
        return 0, 0
    canvas = np.zeros((int(hi[1] - lo[1]), int(hi[0] - lo[0])), dtype=np.uint8)
    pts = np.round((uv - lo) * (1 << _SHIFT))
    pts = np.clip(pts, -(2**30), 2**30).astype(np.int32)
    for t in pts:
        cv2.fillConvexPoly(canvas, t, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    total = int(canvas.sum(dtype=np.int64))
    x0, y0 = max(0, -int(lo[0])), max(0, -int(lo[1]))
    x1, y1 = min(canvas.shape[1], width - int(lo[0])), min(canvas.shape[0], height - int(lo[1]))
    inside = int(canvas[y0:y1, x0:x1].sum(dtype=np.int64)) if x1 > x0 and y1 > y0 else 0
    return total, inside


def unoccluded_pixels(vertices_cam: np.ndarray, faces: np.ndarray, rays: np.ndarray, P: np.ndarray, width: int, height: int) -> int:
    """Pixels whose centre ray hits the mesh when it is alone in the scene.

    Args:
        rays: ``[H·W, 6]`` float32 pixel rays of the render (origin, direction), row-major.
    """
    uv, _ = project(vertices_cam, P)
    x0, y0 = (int(max(0, np.floor(uv[:, i].min()))) for i in (0, 1))
    x1 = int(min(width - 1, np.ceil(uv[:, 0].max())))
    y1 = int(min(height - 1, np.ceil(uv[:, 1].max())))
    if x1 < x0 or y1 < y0:
        return 0
    sub = rays.reshape(height, width, 6)[y0 : y1 + 1, x0 : x1 + 1].reshape(-1, 6)
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(vertices_cam.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return int(sc.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(sub)), nthreads=1).numpy().sum())


def occlusion_level(visible_fraction: float) -> int:
    t0, t1, t2 = C.OCCLUSION_VISIBLE_THRESHOLDS
    if visible_fraction >= t0:
        return 0
    if visible_fraction >= t1:
        return 1
    if visible_fraction >= t2:
        return 2
    return 3


def visible_boxes(ids: np.ndarray, num_objects: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tight 2D boxes of each object's visible pixels in a render's hit-id image.

    Args:
        ids: ``int [H, W]`` hit ids (−1 sky, 0 ground, ``k + 1`` object ``k``).
        num_objects: K.
    Returns:
        ``boxes float64 [K, 4]`` (x1 y1 x2 y2 of the pixel centres, NaN for objects without pixels),
        ``counts int64 [K]`` visible pixels, and ``labelled bool [K]``: at least
        :data:`~monojsg.synth.constants.MIN_VISIBLE_PIXELS` pixels spanning two rows and two columns,
        so that every written box has positive width and height.
    """
    height, width = ids.shape
    flat = np.asarray(ids).ravel()
    pix = np.flatnonzero(flat > 0)
    k_of = flat[pix] - 1
    keep = k_of < num_objects
    pix, k_of = pix[keep], k_of[keep]
    counts = np.bincount(k_of, minlength=num_objects)[:num_objects].astype(np.int64)
    rows, cols = (pix // width).astype(np.float64), (pix % width).astype(np.float64)
    boxes = np.full((num_objects, 4), np.nan)
    if pix.size:
        for j, (vals, fn) in enumerate(((cols, np.minimum), (rows, np.minimum), (cols, np.maximum), (rows, np.maximum))):
            init = np.inf if fn is np.minimum else -np.inf
            out = np.full(num_objects, init)
            fn.at(out, k_of, vals)
            boxes[:, j] = np.where(counts > 0, out, np.nan)
    with np.errstate(invalid="ignore"):
        labelled = (counts >= C.MIN_VISIBLE_PIXELS) & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return boxes, counts, labelled


def make_labels(
    scene: Scene, vertices_cam: list[np.ndarray], ids: np.ndarray, P: np.ndarray, rays: np.ndarray
) -> tuple[KittiObjects, np.ndarray]:
    """Labels of a frame.

    Args:
        scene: the frame's scene; vertices_cam: per object ``[V_k, 3]`` camera-frame mesh vertices.
        ids: ``[H, W]`` hit ids of the render (−1 sky, 0 ground, ``k + 1`` object ``k``).
        P: ``[3, 4]`` projection of the render. rays: ``[H·W, 6]`` its pixel rays.
    Returns:
        the label objects (real classes first in scene order, then DontCare lines) and ``[K]`` the label
        line of each scene object (−1 when it got none).
    """
    height, width = ids.shape
    K = len(scene.objects)
    boxes, counts, labelled = visible_boxes(ids, K)

    real, dc = [], []
    for k, ob in enumerate(scene.objects):
        if not labelled[k]:
            continue
        box = boxes[k]
        if ob.dont_care:
            dc.append((k, box, 0.0, 0))
            continue
        total, inside = silhouette_counts(vertices_cam[k], ob.mesh.faces, P, width, height)
        trunc = 1.0 - inside / total if total > 0 else 0.0
        alone = unoccluded_pixels(vertices_cam[k], ob.mesh.faces, rays, P, width, height)
        vis = min(1.0, counts[k] / alone) if alone > 0 else 0.0
        real.append((k, box, round(float(np.clip(trunc, 0, 1)), 2), occlusion_level(vis)))

    label_of = np.full(K, -1, dtype=np.int64)
    n = len(real) + len(dc)
    cls = np.empty(n, dtype=object)
    trunc_a, occ_a, alpha = np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n)
    box2d, dims, loc, ry = np.zeros((n, 4)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
    for i, (k, box, tr, oc) in enumerate(real):
        ob = scene.objects[k]
        label_of[k] = i
        cls[i], trunc_a[i], occ_a[i], box2d[i] = ob.cls, tr, oc, box
        dims[i], loc[i], ry[i] = ob.dims_hwl, ob.location, ob.ry
        alpha[i] = float(ry_to_alpha(np.asarray(ob.ry), ob.location[0], ob.location[2]))
    for j, (k, box, _, _) in enumerate(dc):
        i = len(real) + j
        label_of[k] = i
        cls[i], trunc_a[i], occ_a[i], alpha[i], box2d[i] = "DontCare", -1.0, -1, -10.0, box
        dims[i], loc[i], ry[i] = -1.0, -1000.0, -10.0
    objects = KittiObjects(
        cls=cls,
        truncated=trunc_a,
        occluded=occ_a,
        alpha=alpha,
        box2d=box2d,
        dims_hwl=dims,
        location=loc,
        rotation_y=ry,
        score=np.full(n, np.nan),
    )
    return objects, label_of
