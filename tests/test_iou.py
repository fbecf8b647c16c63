"""monojsg.geometry.iou: hand-computed overlaps, the KITTI conventions, and an independent check of
the camera-frame handedness against ``box_corners`` / ``points_in_boxes``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monojsg.geometry import box_corners, points_in_boxes
from monojsg.geometry.iou import (
    bev_iou,
    box_ioa_2d,
    box_iou_2d,
    box_iou_2d_torch,
    iou_3d,
    kitti_bev_rects,
    kitti_boxes3d,
    rotated_box_corners,
    rotated_intersection_area,
    rotated_iou,
)


def test_box_iou_2d_devkit_convention_no_plus_one():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[5.0, 5.0, 15.0, 15.0], [10.0, 0.0, 20.0, 10.0], [0.0, 0.0, 10.0, 10.0], [2.0, 2.0, 4.0, 4.0]])
    iou = box_iou_2d(a, b)
    assert iou.shape == (1, 4)
    np.testing.assert_allclose(iou[0], [25 / 175, 0.0, 1.0, 4 / 100])  # touching edges → 0 (iw = 0)
    np.testing.assert_allclose(box_ioa_2d(b, a)[:, 0], [0.25, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(box_iou_2d(b, b[[1, 0, 3, 2]], aligned=True), [25 / 175, 25 / 175, 0.04, 0.04])


def test_box_iou_2d_torch_twin_matches_numpy():
    import torch

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (40, 2))
    a = np.concatenate([xy, xy + rng.uniform(0.5, 30, (40, 2))], 1)
    b = np.concatenate([a[:10], a[10:30] + rng.normal(0, 5, (20, 4)), [[0.0, 0.0, 10.0, 10.0], [10.0, 0.0, 20.0, 10.0]]])
    got = box_iou_2d_torch(torch.as_tensor(a), torch.as_tensor(b))
    assert got.dtype == torch.float64 and got.shape == (40, 32)
    np.testing.assert_allclose(got.numpy(), box_iou_2d(a, b), rtol=0, atol=1e-12)
    got32 = box_iou_2d_torch(torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b))  # b follows a's dtype
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.numpy(), box_iou_2d(a, b), atol=1e-5)


def test_rotated_hand_computed():
    sq = [0.0, 0.0, 2.0, 2.0, 0.0]
    boxes = np.array(
        [
            sq,
            [0.0, 0.0, 2.0, 2.0, math.pi / 4],  # octagon 8(√2 − 1)
            [1.0, 1.0, 2.0, 2.0, 0.0],  # quarter overlap
            [5.0, 5.0, 1.0, 1.0, 0.3],  # disjoint
            [0.0, 0.0, 1.0, 1.0, 0.7],  # contained (circumradius 0.71 < 1)
            [0.0, 0.0, 4.0, 0.5, math.pi / 2],  # a 0.5 × 4 bar across, overlap 0.5 × 2
        ]
    )
    inter = rotated_intersection_area(boxes[:1], boxes)[0]
    np.testing.assert_allclose(inter, [4.0, 8 * (math.sqrt(2) - 1), 1.0, 0.0, 1.0, 1.0], atol=1e-12)
    iou = rotated_iou(boxes[:1], boxes)[0]
    np.testing.assert_allclose(iou, [1.0, 8 * (math.sqrt(2) - 1) / (8 - 8 * (math.sqrt(2) - 1)), 1 / 7, 0, 0.25, 1 / 5])
    # a rotated small square cut by the first quadrant keeps exactly a quarter (90° symmetry)
    np.testing.assert_allclose(rotated_intersection_area(boxes[2:3], boxes[4:5])[0, 0], 0.25, atol=1e-12)
    # symmetry and aligned == diagonal of pairwise
    full = rotated_iou(boxes, boxes)
    np.testing.assert_allclose(full, full.T, atol=1e-12)
    np.testing.assert_allclose(rotated_iou(boxes, boxes[::-1], aligned=True), np.diag(full[:, ::-1]))


def test_identical_boxes_give_exactly_one():
    rng = np.random.default_rng(3)
    boxes = np.column_stack(
        [rng.normal(0, 30, 200), rng.uniform(0, 70, 200), rng.uniform(0.3, 5, 200), rng.uniform(0.3, 2.5, 200), rng.uniform(-4, 4, 200)]
    )
    assert np.all(rotated_iou(boxes, boxes, aligned=True) == 1.0)
    b3 = kitti_boxes3d(rng.normal(0, 10, (50, 3)), rng.uniform(0.5, 4, (50, 3)), rng.uniform(-4, 4, 50))
    assert np.all(iou_3d(b3, b3, aligned=True) == 1.0)
    assert np.all(bev_iou(b3, b3, aligned=True) == 1.0)


def test_rotated_against_rasterisation():
    a = np.array([[0.3, -0.2, 3.0, 1.2, 0.4]])
    b = np.array([[1.1, 0.4, 2.0, 1.6, -0.9]])
    # independent estimate: count grid points inside both rectangles (box-frame test)
    xs = np.linspace(-4, 4, 1601)
    gx, gy = np.meshgrid(xs, xs)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)

    def inside(box):
        c, s = math.cos(box[4]), math.sin(box[4])
        d = pts - box[:2]
        u, v = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
        return (np.abs(u) <= box[2] / 2) & (np.abs(v) <= box[3] / 2)

    cell = (xs[1] - xs[0]) ** 2
    est = (inside(a[0]) & inside(b[0])).sum() * cell
    assert rotated_intersection_area(a, b)[0, 0] == pytest.approx(est, rel=5e-3)


def test_kitti_bev_footprint_matches_box_corners():
    rng = np.random.default_rng(1)
    loc, dims, ry = rng.normal(0, 5, (20, 3)), rng.uniform(0.5, 4, (20, 3)), rng.uniform(-math.pi, math.pi, 20)
    bottom = box_corners(loc, dims, ry)[:, :4][:, :, [0, 2]]  # bottom face in the (x, z) plane
    rect = rotated_box_corners(kitti_bev_rects(kitti_boxes3d(loc, dims, ry)))
    # same four points (order may differ): every rectangle corner coincides with a box corner
    d = np.abs(bottom[:, :, None, :] - rect[:, None, :, :]).sum(-1).min(axis=1)
    assert d.max() < 1e-12


def test_iou_3d_against_points_in_boxes():
    # a car and a shifted, rotated, vertically offset car; the estimate uses only the geometry
    # contract's points_in_boxes (so the BEV sign of rotation_y is checked independently)
    loc = np.array([[1.0, 1.6, 20.0], [1.6, 1.3, 20.9]])
    dims = np.array([[1.5, 1.7, 4.0], [1.4, 1.8, 4.3]])
    ry = np.array([0.35, -0.25])
    boxes = kitti_boxes3d(loc, dims, ry)
    g = np.linspace(-4, 4, 161)
    gx, gy, gz = np.meshgrid(g + 1.3, np.linspace(-1.5, 2.0, 71), g + 20.4, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    _, inside = points_in_boxes(pts, loc, dims, ry)
    est = (inside[0] & inside[1]).sum() / (inside[0] | inside[1]).sum()
    val = iou_3d(boxes[:1], boxes[1:])[0, 0]
    assert 0.2 < val < 0.8
    assert val == pytest.approx(est, abs=0.01)
    # the mirrored-angle convention (+ry in the x–z plane) would give a clearly different value
    wrong = boxes.copy()
    wrong[:, 6] *= -1  # same centres, opposite rotation sense
    assert abs(bev_iou(wrong[:1], wrong[1:])[0, 0] - bev_iou(boxes[:1], boxes[1:])[0, 0]) > 0.02
    # height: same footprint, vertical extents [0.0, 1.0] and [0.5, 1.5] → 0.5 / 1.5
    b = kitti_boxes3d([[0, 1.0, 10], [0, 1.5, 10]], [[1, 2, 4], [1, 2, 4]], [0.3, 0.3])
    assert iou_3d(b[:1], b[1:])[0, 0] == pytest.approx(1 / 3)
    assert bev_iou(b[:1], b[1:])[0, 0] == pytest.approx(1.0)
    far = kitti_boxes3d([[0, 1.0, 10], [0, 3.5, 10]], [[1, 2, 4], [1, 2, 4]], [0.3, 0.3])
    assert iou_3d(far[:1], far[1:])[0, 0] == 0.0


def test_empty_inputs():
    assert rotated_iou(np.zeros((0, 5)), np.zeros((3, 5))).shape == (0, 3)
    assert iou_3d(np.zeros((2, 7)), np.zeros((0, 7))).shape == (2, 0)
    assert box_iou_2d(np.zeros((0, 4)), np.zeros((0, 4))).shape == (0, 0)
