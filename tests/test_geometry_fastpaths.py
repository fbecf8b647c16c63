"""One copy of each convention (issue 16, point 6): the fast paths live in `monojsg.geometry` (and the RLE
codec in `monojsg.schema.codec`) next to their reference forms, and are tested against them here; the
former copies in preprocessing / evaluation / datasets are gone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from monojsg.geometry import (
    box_corners,
    points_in_boxes,
    points_in_boxes_sparse,
    project,
    project_columns,
    transform_points,
    transform_points_columns,
)
from monojsg.geometry.transforms import MIN_DEPTH
from monojsg.geometry.waymo import kitti_boxes_to_waymo, vehicle_to_camera, waymo_boxes_to_kitti
from monojsg.schema.codec import mask_to_rle, rle_from_labels, rle_to_mask, rle_values_at


def _rigid(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    T = np.eye(4)
    T[:3, :3] = [[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                 [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                 [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]]
    T[:3, 3] = rng.normal(0, 3, 3)
    return T


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_transform_points_columns_matches_transform_points(dtype):
    rng = np.random.default_rng(0)
    for _ in range(5):
        T = _rigid(rng)
        scan = rng.normal(0, 20, (1000, 4)).astype(dtype)  # x y z reflectance, as a velodyne scan
        fast = transform_points_columns(T, scan)
        ref = transform_points(T, scan[:, :3].astype(np.float64))
        assert fast.dtype == np.float64 and fast.shape == (1000, 3) and fast.T.flags.c_contiguous
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)


def test_project_columns_matches_project():
    rng = np.random.default_rng(1)
    P = np.array([[721.5, 0, 609.6, 44.9], [0, 721.5, 172.9, 0.2], [0, 0, 1, 0.0027]])
    pts = rng.normal(0, 10, (3000, 3))
    pts[:10, 2] = -P[2, 3]  # w = 0 exactly: left to the caller
    u, v, w = project_columns(transform_points_columns(np.eye(4), pts), P)
    uv, w_ref = project(pts, P)
    np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-12)
    ok = np.abs(w_ref) >= MIN_DEPTH
    assert (~ok).sum() >= 10
    np.testing.assert_allclose(np.stack([u, v], -1)[ok], uv[ok], rtol=1e-12, atol=1e-9)


def test_points_in_boxes_sparse_matches_the_dense_reference():
    rng = np.random.default_rng(2)
    for trial in range(20):
        K = int(rng.integers(0, 6))
        loc = np.stack([rng.uniform(-8, 8, K), rng.uniform(1, 2, K), rng.uniform(5, 30, K)], 1)
        dims = np.stack([rng.uniform(0.5, 2, K), rng.uniform(0.5, 2, K), rng.uniform(0.5, 5, K)], 1)
        ry = rng.uniform(-math.pi, math.pi, K)
        # points near and on the boxes (some in two boxes when they overlap) plus far ones
        pts = [rng.normal(0, 15, (400, 3))]
        if K:
            pts.append(box_corners(loc, dims, ry).reshape(-1, 3) + rng.normal(0, 0.08, (8 * K, 3)))
            pts.append(loc + rng.normal(0, 1.0, (K, 3)) - [0, 0.5, 0])
        pts = np.concatenate(pts)
        margin = float(rng.choice([0.0, 0.1, 0.5]))
        i, k, noc = points_in_boxes_sparse(pts, loc, dims, ry, margin)
        if K == 0:
            assert i.size == 0
            continue
        noc_ref, inside = points_in_boxes(pts, loc, dims, ry, margin)
        kk, ii = np.nonzero(inside)  # row-major: by box, then point
        np.testing.assert_array_equal(k, kk, err_msg=str(trial))
        np.testing.assert_array_equal(i, ii)
        np.testing.assert_allclose(noc, noc_ref[kk, ii], atol=1e-12)


def test_kitti_boxes_to_waymo_is_the_exact_inverse_for_any_camera():
    rng = np.random.default_rng(3)
    for _ in range(20):
        # camera → vehicle extrinsics with pitch / roll / yaw up to 0.2 rad
        r, p, y = rng.uniform(-0.2, 0.2, 3)
        Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
        Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
        Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
        E = np.eye(4)
        E[:3, :3] = Rz @ Ry @ Rx
        E[:3, 3] = [1.5, 0.1, 2.1]
        T = vehicle_to_camera(E)
        n = 50
        center = np.stack([rng.uniform(5, 60, n), rng.uniform(-10, 10, n), rng.uniform(0, 2, n)], 1)
        size = rng.uniform(0.5, 5, (n, 3))
        heading = rng.uniform(-math.pi, math.pi, n)
        c, s, h = kitti_boxes_to_waymo(*waymo_boxes_to_kitti(center, size, heading, T), T)
        np.testing.assert_allclose(c, center, atol=1e-9)
        np.testing.assert_allclose(s, size, atol=1e-12)
        assert np.abs(np.angle(np.exp(1j * (h - heading)))).max() < 1e-9


def test_rle_one_encoder_and_the_fast_decoder():
    rng = np.random.default_rng(4)
    for trial in range(30):
        H, W = int(rng.integers(1, 30)), int(rng.integers(1, 30))
        labels = rng.integers(-1, 4, (H, W))
        if trial % 5 == 0:
            labels[:] = int(rng.integers(-1, 4))  # an all-one / all-empty image
        rles = rle_from_labels(labels.T.reshape(-1), 4)
        for k in range(4):
            m = labels == k
            assert np.array_equal(mask_to_rle(m), rles[k]), (trial, k)
            assert np.array_equal(rle_to_mask(rles[k], H, W), m)
            idx = rng.integers(0, H * W, 50)
            np.testing.assert_array_equal(rle_values_at(rles[k], idx), m.T.reshape(-1)[idx])


def test_the_former_copies_are_gone():
    import monojsg.preprocessing.kitti.pipeline as pipeline
    import monojsg.preprocessing.noc as noc
    from monojsg.datasets import targets

    import monojsg.evaluation.waymo.convert as convert
    from monojsg.schema import codec

    assert not hasattr(pipeline, "lidar_to_camera_fast")
    assert noc.rle_from_labels is codec.rle_from_labels and not hasattr(noc, "_claim_by_boxes")
    assert not hasattr(targets, "_rle_values_at") and targets.rle_values_at is codec.rle_values_at
    assert convert.kitti_boxes_to_waymo is kitti_boxes_to_waymo


def test_noc_in_box_rule_is_the_dense_rule_with_the_ground_band():
    """The one in-box loop of the NOC targets (claim and count) against the dense reference."""
    from monojsg.preprocessing.noc import _points_in_objects

    rng = np.random.default_rng(5)
    overlaps = 0
    for trial in range(10):
        K = 5
        loc = np.stack([rng.uniform(-3, 3, K), np.full(K, 1.7), rng.uniform(8, 14, K)], 1)  # overlapping boxes
        dims = np.stack([rng.uniform(1, 2, K), rng.uniform(1, 2, K), rng.uniform(2, 5, K)], 1)
        ry = rng.uniform(-math.pi, math.pi, K)
        pts = np.concatenate([rng.normal(0, 10, (300, 3)), np.repeat(loc, 40, 0) + rng.normal(0, 1.5, (200, 3)) - [0, 0.8, 0]])
        elig = np.flatnonzero(rng.random(K) < 0.8)
        margin, gc = 0.1, 0.1
        noc, inside = points_in_boxes(pts, loc, dims, ry, margin)
        ground = (dims[:, 0] / 2)[:, None] * (1 - noc[..., 1]) >= gc  # h/2 · (1 − noc_y): height above the bottom
        rule = inside & ground & np.isin(np.arange(K), elig)[:, None]
        i, k, got = _points_in_objects(pts, loc, dims, ry, elig, margin, gc, exclusive=False)
        kk, ii = np.nonzero(rule)
        np.testing.assert_array_equal(k, kk, err_msg=str(trial))
        np.testing.assert_array_equal(i, ii)
        np.testing.assert_allclose(got, noc[kk, ii], atol=1e-12)
        i, k, _ = _points_in_objects(pts, loc, dims, ry, elig, margin, gc, exclusive=True)
        owner = np.where(rule.any(0), rule.argmax(0), -1)  # the lowest object index containing each point
        assert np.array_equal(np.sort(i), np.flatnonzero(owner >= 0)) and np.array_equal(owner[i], k)
        overlaps += int((rule.sum(0) >= 2).sum())
    assert overlaps > 0  # points in two boxes were exercised


def test_clip_box_near_plane():
    from monojsg.geometry import clip_box_near_plane

    corners = box_corners(np.array([[0.0, 1.0, 1.0], [0.0, 1.0, 20.0]]), np.array([[1.5, 1.6, 4.0]] * 2),
                          np.array([0.3, 0.3]))
    verts, valid = clip_box_near_plane(corners, 0.05)
    assert verts.shape == (2, 20, 3) and valid[1, :8].all() and not valid[1, 8:].any()
    crossing = valid[0, 8:]
    assert 0 < crossing.sum() < 12 and 0 < valid[0, :8].sum() < 8
    np.testing.assert_allclose(verts[0, 8:][crossing, 2], 0.05)
    assert (verts[0][valid[0]][:, 2] >= 0.05 - 1e-12).all()
