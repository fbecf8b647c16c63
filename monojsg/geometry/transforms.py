"""Frames and projections: lidar → rectified camera → image, and image-plane affine maps.

Conventions (see ``monojsg.geometry`` for the diagram):

- Points are row vectors in the last axis: ``Tensor[..., 3]``; a transform ``T`` (4×4) maps
  ``p ↦ T[:3, :3] @ p + T[:3, 3]``.
- Image coordinates ``(u, v)`` are continuous, **pixel centres at integer coordinates**: pixel
  ``(row r, col c)`` covers ``[c - 0.5, c + 0.5) × [r - 0.5, r + 0.5)`` and its index is
  ``floor(u + 0.5)`` — OpenCV's convention. A left-right mirror of a ``W``-wide image maps
  ``u ↦ W - 1 - u``; a ``cv2.resize`` by ``s`` maps ``u ↦ s·(u + 0.5) - 0.5``.
- ``P2`` is KITTI's 3×4 projection of the left colour camera, applied to points in the
  *rectified* camera-0 frame.
"""

from __future__ import annotations

import numpy as np

from ._backend import is_torch, ns, stack

# Depth below which a point is treated as behind the camera (m). Projections divide by z.
MIN_DEPTH = 1e-3


def _affine_rows(q: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(R @ q + t[:, None])`` ``[k, N]`` for coordinate rows ``q [3, N]`` (contiguous), as k·3 fused
    row operations: no BLAS call, so it is as fast single-threaded as BLAS and does not suffer BLAS
    thread oversubscription on a loaded machine (a multi-threaded ``[120k, 3] @ [3, 3]`` was
    measured 10× slower there)."""
    dtype = np.result_type(q.dtype, R.dtype)
    out = np.empty((R.shape[0], q.shape[1]), dtype=dtype)
    for i in range(R.shape[0]):
        out[i] = q[0] * R[i, 0] + q[1] * R[i, 1] + q[2] * R[i, 2] + t[i]
    return out


def _affine_np(points, R, t):
    """``points @ R.T + t`` for numpy ``points [..., 3]`` and one ``R [k, 3]``, ``t [k]`` (row operations
    over a contiguous transposed copy, :func:`_affine_rows`)."""
    pts = np.asarray(points)
    flat = pts.reshape(-1, 3)
    out = np.ascontiguousarray(_affine_rows(np.ascontiguousarray(flat.T), R, t).T)
    return out.reshape(*pts.shape[:-1], R.shape[0])


def transform_points_columns(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Fast path of :func:`transform_points` for numpy: ``[N, 3]`` points (any float dtype) → float64
    ``[N, 3]`` returned as the transpose of a contiguous ``[3, N]`` array, so each coordinate is a
    contiguous row (what :func:`project_columns` and the z-buffer read without a copy). Same values
    as ``transform_points(T, points)`` (tested)."""
    q = np.ascontiguousarray(np.asarray(points)[:, :3].T, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    return _affine_rows(q, T[:3, :3], T[:3, 3]).T


def project_columns(points: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fast path of :func:`project` for numpy ``points [N, 3]`` and one ``P [3, 4]``: ``u [N]``,
    ``v [N]``, ``w [N]`` as separate contiguous arrays (free of a copy when ``points`` is an ``[N, 3]``
    view of a contiguous ``[3, N]`` array, as :func:`transform_points_columns` returns).

    Unlike :func:`project`, ``u, v`` are the plain quotient: where ``|w| < MIN_DEPTH`` (behind or at
    the camera) they are whatever the division gives (±inf / NaN, no warning); elsewhere they equal
    ``project(points, P)`` (tested).
    """
    P = np.asarray(P, dtype=np.float64)
    h = _affine_rows(np.ascontiguousarray(np.asarray(points, dtype=np.float64).T), P[:, :3], P[:, 3])
    with np.errstate(divide="ignore", invalid="ignore"):
        return h[0] / h[2], h[1] / h[2], h[2]


def rotation_y(ry):
    """Rotation about the camera y axis (down), KITTI's ``rotation_y`` convention.

    ``R_y(θ) = [[cos θ, 0, sin θ], [0, 1, 0], [-sin θ, 0, cos θ]]``, so the object x axis
    (its length / heading) points along ``(cos θ, 0, -sin θ)`` in the camera frame.

    Args:
        ry: ``Tensor[...]`` angles in radians.
    Returns:
        ``Tensor[..., 3, 3]``.
    """
    mod = ns(ry)
    c, s = mod.cos(ry), mod.sin(ry)
    o, z = c * 0 + 1, c * 0
    return stack([stack([c, z, s]), stack([z, o, z]), stack([-s, z, c])], axis=-2)


def transform_points(T, points):
    """Apply a rigid / affine 4×4 transform: ``Tensor[..., 4, 4]`` × ``Tensor[..., 3]`` → ``Tensor[..., 3]``."""
    mod = ns(T, points)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if mod is np and np.ndim(T) == 2:  # fast path, same result as the einsum (to rounding)
        return _affine_np(points, np.asarray(R), np.asarray(t))
    return mod.einsum("...ij,...j->...i", R, points) + t


def project(points, P):
    """Project camera-frame points with a 3×4 matrix.

    Args:
        points: ``Tensor[..., 3]`` in the rectified camera frame.
        P: ``Tensor[..., 3, 4]`` (broadcast against the points' leading axes).
    Returns:
        ``uv`` ``Tensor[..., 2]`` and the homogeneous depth ``w = P[2] · (x, y, z, 1)``
        ``Tensor[...]`` (for KITTI's P2 ``w = z + P2[2, 3]`` with ``P2[2, 3]`` ≈ 0.0027 m, so use
        ``points[..., 2]`` when the camera z is wanted).
    """
    mod = ns(points, P)
    R = P[..., :, :3]
    t = P[..., :, 3]
    if mod is np and np.ndim(P) == 2:  # fast path, same result as the einsum (to rounding)
        h = _affine_np(points, np.asarray(R), np.asarray(t))
    else:
        h = mod.einsum("...ij,...j->...i", R, points) + t
    w = h[..., 2]
    if is_torch(w):
        safe = mod.where(w.abs() < MIN_DEPTH, mod.full_like(w, MIN_DEPTH), w)
    else:
        safe = mod.where(mod.abs(w) < MIN_DEPTH, MIN_DEPTH, w)
    uv = h[..., :2] / safe[..., None]
    return uv, w


def unproject(uv, depth, P):
    """Back-project pixels at camera depth ``z`` with a KITTI-form projection matrix.

    ``P`` must have the KITTI structure ``[[fu, 0, cu, tx], [0, fv, cv, ty], [0, 0, 1, tz]]``
    (any rectified pinhole camera; the translations model the stereo baseline).

    Args:
        uv: ``Tensor[..., 2]`` image coordinates.
        depth: ``Tensor[...]`` camera-frame z (not the homogeneous w).
        P: ``Tensor[..., 3, 4]``.
    Returns:
        ``Tensor[..., 3]`` points in the rectified camera frame; ``project(unproject(uv, z, P), P)``
        returns ``uv``.
    """
    fu, fv = P[..., 0, 0], P[..., 1, 1]
    cu, cv = P[..., 0, 2], P[..., 1, 2]
    tx, ty, tz = P[..., 0, 3], P[..., 1, 3], P[..., 2, 3]
    w = depth + tz
    x = (uv[..., 0] * w - cu * depth - tx) / fu
    y = (uv[..., 1] * w - cv * depth - ty) / fv
    return stack([x, y, depth])


def image_affine(scale_x: float, scale_y: float, shift_x: float = 0.0, shift_y: float = 0.0):
    """3×3 affine map of image coordinates for a resize by ``(scale_x, scale_y)`` then a shift.

    Pixel centres follow ``cv2.resize``: ``u' = scale_x · (u + 0.5) - 0.5 + shift_x``.
    Padding on the right / bottom is the identity; padding ``k`` pixels on the left is a shift of ``k``.
    """
    return np.array(
        [
            [scale_x, 0.0, 0.5 * scale_x - 0.5 + shift_x],
            [0.0, scale_y, 0.5 * scale_y - 0.5 + shift_y],
            [0.0, 0.0, 1.0],
        ]
    )


def apply_image_affine_to_P(P, A):
    """The projection matrix of the transformed image: ``P' = A @ P`` (``Tensor[..., 3, 4]``)."""
    mod = ns(P, A)
    if mod.__name__ == "torch" and not is_torch(A):
        A = mod.as_tensor(A, dtype=P.dtype, device=P.device)
    return A @ P


def apply_image_affine_to_uv(uv, A):
    """Map image points ``Tensor[..., 2]`` through the 3×3 affine ``A``."""
    mod = ns(uv, A)
    if mod.__name__ == "torch" and not is_torch(A):
        A = mod.as_tensor(A, dtype=uv.dtype, device=uv.device)
    return mod.einsum("ij,...j->...i", A[:2, :2], uv) + A[:2, 2]


def apply_image_affine_to_boxes2d(boxes, A):
    """Map axis-aligned boxes ``Tensor[..., 4]`` (x1, y1, x2, y2) through a scale+shift affine ``A``."""
    lo = apply_image_affine_to_uv(boxes[..., 0:2], A)
    hi = apply_image_affine_to_uv(boxes[..., 2:4], A)
    return ns(boxes).concatenate([lo, hi], -1) if ns(boxes).__name__ == "numpy" else ns(boxes).cat([lo, hi], -1)
