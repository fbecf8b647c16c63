"""build_noc_targets on synthetic scenes: z-buffer, visible masks and occlusion, ground rule, DontCare."""

from __future__ import annotations

import numpy as np
from monojsg.preprocessing.noc import box_image_polygon, build_noc_targets, ray_box_entry_depth

from monojsg.geometry import (
    KittiObjects,
    camera_to_noc,
    noc_to_camera,
    points_in_boxes,
    project,
)
from monojsg.schema import mask_to_rle, rle_to_mask
from monojsg.schema.codec import rle_from_labels

P2 = np.array([[700.0, 0.0, 320.0, 0.0], [0.0, 700.0, 120.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
H, W = 240, 640


def _objects(rows):
    """rows: (cls, location xyz, dims hwl, ry)."""
    n = len(rows)
    return KittiObjects(
        cls=np.array([r[0] for r in rows], dtype=object), truncated=np.zeros(n), occluded=np.zeros(n, np.int64),
        alpha=np.zeros(n), box2d=np.zeros((n, 4)), dims_hwl=np.array([r[2] for r in rows], dtype=np.float64),
        location=np.array([r[1] for r in rows], dtype=np.float64), rotation_y=np.array([r[3] for r in rows], dtype=np.float64),
        score=np.full(n, np.nan),
    )


def _surface_points(loc, dims, ry, n=4000, seed=0):
    """Points on the visible faces of a box (uniform NOC on the 6 faces)."""
    rng = np.random.default_rng(seed)
    noc = rng.uniform(-1, 1, (n, 3))
    axis = rng.integers(0, 3, n)
    noc[np.arange(n), axis] = rng.choice([-1.0, 1.0], n)
    return noc_to_camera(noc, np.asarray(loc, float), np.asarray(dims, float), np.float64(ry))


def test_ground_points_under_a_box_never_leak():
    loc, dims, ry = [0.5, 1.6, 12.0], [1.5, 1.7, 4.2], 0.3
    objs = _objects([("Car", loc, dims, ry)])
    gx, gz = np.meshgrid(np.linspace(-4, 5, 180), np.linspace(8, 16, 160))
    rng = np.random.default_rng(0)
    ground = np.stack([gx.ravel(), 1.6 + rng.uniform(-0.04, 0.04, gx.size), gz.ravel()], -1)  # road at the box bottom ± 4 cm
    body = _surface_points(loc, dims, ry)
    body = body[camera_to_noc(body, np.array(loc), np.array(dims), np.float64(ry))[:, 1] < 0.7]  # the car above its tyres
    pts = np.concatenate([ground, body])
    _, inside = points_in_boxes(ground, np.array([loc]), np.array([dims]), np.array([ry]), margin=0.1)
    assert inside.sum() > 50  # the enlarged box does reach into the road ...
    t = build_noc_targets(pts, P2, H, W, objs)
    assert t.obj_num_noc[0] > 100
    got = {tuple(np.round(p, 5)) for p in noc_to_camera(t.noc_xyz.astype(np.float64), np.array(loc), np.array(dims),
                                                         np.float64(ry))}
    ground_keys = {tuple(np.round(p, 5)) for p in ground}
    assert not (got & ground_keys)  # ... but no road point becomes a NOC sample
    assert (t.noc_xyz[:, 1] <= 1 - 2 * 0.1 / dims[0] + 1e-5).all()
    # the count over all points obeys the same rule
    assert t.obj_num_lidar_points[0] <= len(body)


def test_visible_masks_occlusion_zbuffer_and_dontcare():
    near = ("Car", [-0.5, 1.6, 8.0], [1.5, 1.6, 3.9], 0.0)
    far = ("Car", [0.5, 1.6, 15.0], [1.5, 1.6, 3.9], 0.2)
    dc = ("DontCare", [0.0, 1.6, 5.0], [1.0, 1.0, 1.0], 0.0)  # would cover both if it counted
    objs = _objects([far, dc, near])
    pts_far = _surface_points(far[1], far[2], far[3], seed=1)
    pts_near = _surface_points(near[1], near[2], near[3], seed=2)
    pts = np.concatenate([pts_far, pts_near])
    t = build_noc_targets(pts, P2, H, W, objs)
    assert not t.masks[1].any() and t.obj_num_noc[1] == 0 and t.obj_mask_rle[1].tolist() == [H * W]
    # the box geometry alone (no lidar): masks from the footprints and the per-pixel order
    m_far, m_dc, m_near = build_noc_targets(np.zeros((0, 3)), P2, H, W, objs).masks
    assert not m_dc.any() and m_near.any() and m_far.any() and not (m_far & m_near).any()
    # far mask = its filled projection minus the near one's
    fill = []
    for o in (far, near):
        poly = box_image_polygon(objs[[0 if o is far else 2]].corners()[0], P2, H, W)
        import cv2

        img = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(img, np.round(poly * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
        fill.append(img.astype(bool))
    assert (fill[0] & fill[1]).any()  # they do overlap
    # far mask = its filled projection minus the near one's (up to footprint-boundary pixels, where the
    # ray of the pixel centre misses the near box and meets the far one)
    assert (m_far <= fill[0]).all() and (m_near <= fill[1]).all()
    assert (m_far ^ (fill[0] & ~fill[1])).sum() <= 0.02 * (fill[0] & fill[1]).sum()
    assert (m_near ^ fill[1]).sum() <= 0.02 * (fill[0] & fill[1]).sum()
    # with lidar, the masks differ from the box geometry only at pixels whose return proves another
    # object visible (far-box points seen through the gaps of the sparse near-box sampling here)
    col = np.floor(t.noc_uv[:, 0] + 0.5).astype(int)
    row = np.floor(t.noc_uv[:, 1] + 0.5).astype(int)
    changed = (t.masks[0] != m_far) | (t.masks[2] != m_near)
    sample_px = np.zeros((H, W), bool)
    sample_px[row, col] = True
    assert (changed <= sample_px).all() and changed.sum() < 0.1 * m_near.sum()
    assert not (t.masks[0] & t.masks[2]).any()
    # RLE consistent with the masks
    for k in range(3):
        np.testing.assert_array_equal(rle_to_mask(t.obj_mask_rle[k], H, W), t.masks[k])
        np.testing.assert_array_equal(t.obj_mask_rle[k], mask_to_rle(t.masks[k]))
    # every sample lies in its object's mask, and objects keep their own points
    for k in (0, 2):
        sel = t.noc_obj_index == k
        assert sel.sum() > 20 and t.masks[k][row[sel], col[sel]].all()
    # z-buffer: one point per pixel, the nearest
    uv, _ = project(t.lidar_xyz.astype(np.float64), P2)
    pix = np.floor(uv[:, 1] + 0.5).astype(int) * W + np.floor(uv[:, 0] + 0.5).astype(int)
    assert len(np.unique(pix)) == len(pix)
    uv_all, _ = project(pts, P2)
    pix_all = np.floor(uv_all[:, 1] + 0.5).astype(int) * W + np.floor(uv_all[:, 0] + 0.5).astype(int)
    ok = (uv_all[:, 0] >= -0.5) & (uv_all[:, 0] < W - 0.5) & (uv_all[:, 1] >= -0.5) & (uv_all[:, 1] < H - 0.5)
    zmin = np.full(H * W, np.inf)
    np.minimum.at(zmin, pix_all[ok], pts[ok, 2])
    np.testing.assert_allclose(t.lidar_xyz[:, 2], zmin[pix].astype(np.float32))
    assert len(pix) == np.isfinite(zmin).sum()


def test_box_behind_and_across_the_camera_plane():
    behind = ("Car", [0.0, 1.6, -6.0], [1.5, 1.6, 3.9], 0.0)
    across = ("Car", [2.0, 1.6, 0.5], [1.5, 1.6, 3.9], 0.1)  # straddles z = 0: near-plane clipped
    t = build_noc_targets(np.zeros((0, 3)), P2, H, W, _objects([behind, across]))
    assert not t.masks[0].any() and t.masks[1].sum() > 1000
    assert t.lidar_xyz.shape == (0, 3) and t.noc_xyz.shape == (0, 3) and t.obj_num_noc.tolist() == [0, 0]
    t = build_noc_targets(np.zeros((0, 3)), P2, H, W, KittiObjects.empty())
    assert t.obj_mask_rle == [] and t.noc_obj_index.dtype == np.int16


def test_rle_from_labels_matches_per_mask_rle():
    rng = np.random.default_rng(0)
    labels = rng.integers(-1, 4, (9, 7))
    labels[:, :2] = -1
    counts = rle_from_labels(labels.T.reshape(-1), 5)
    for k in range(5):
        np.testing.assert_array_equal(counts[k], mask_to_rle(labels == k))


def test_per_pixel_order_beats_the_painter_for_long_objects():
    """A pedestrian in front of a long truck's far part is farther by centre distance, yet visible."""
    truck = ("Truck", [-2.75, 1.6, 16.0], [3.0, 2.5, 16.0], np.pi / 2)  # along z, from z = 8 to 24, x in [-4, -1.5]
    ped = ("Pedestrian", [-1.0, 1.6, 17.0], [1.75, 0.6, 0.8], 0.0)  # beside the truck's side, 17 m > 16.2 m
    objs = _objects([truck, ped])
    ped_pts = _surface_points(ped[1], ped[2], ped[3], seed=3)
    truck_pts = _surface_points(truck[1], truck[2], truck[3], seed=4)
    t = build_noc_targets(np.concatenate([truck_pts, ped_pts]), P2, H, W, objs)
    fills = []
    for k in range(2):
        import cv2

        img = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(img, np.round(box_image_polygon(objs.corners()[k], P2, H, W) * 16).astype(np.int32), 1,
                           lineType=cv2.LINE_8, shift=4)
        fills.append(img.astype(bool))
    overlap = fills[0] & fills[1]
    assert overlap.sum() > 50
    # the painter would give the whole overlap to the truck (nearer by centre); the rays say the pedestrian
    geom = build_noc_targets(np.zeros((0, 3)), P2, H, W, objs)  # box geometry alone
    assert (geom.masks[1] & overlap).sum() > 0.5 * overlap.sum()
    assert t.obj_num_noc[1] > 20
    # oracle: in the overlap, the owner is the box met first by dense sampling along the pixel's ray
    rows, cols = np.nonzero(overlap)
    pick = np.random.default_rng(0).choice(rows.size, 150, replace=False)
    zs = np.arange(0.05, 40, 0.002)
    for r_, c_ in zip(rows[pick], cols[pick]):
        from monojsg.geometry import unproject

        ray = unproject(np.broadcast_to([float(c_), float(r_)], (zs.size, 2)), zs, P2)
        _, inside = points_in_boxes(ray, objs.location, objs.dims_hwl, objs.rotation_y)
        first = [zs[np.argmax(inside[k])] if inside[k].any() else np.inf for k in range(2)]
        expect = int(np.argmin(first)) if np.isfinite(min(first)) else None
        got = geom.visible_owner[r_, c_]
        if expect is not None and abs(first[0] - first[1]) > 0.01:
            assert got == expect, (r_, c_, first, got)
        for k in range(2):  # the analytic entry depth agrees with the sampled one
            d = ray_box_entry_depth(np.array([float(c_)]), np.array([float(r_)]), P2, objs.location[k], objs.dims_hwl[k],
                                    objs.rotation_y[k])[0]
            assert (np.isinf(d) and np.isinf(first[k])) or abs(d - first[k]) < 0.005


def test_lidar_seen_through_a_nearer_box_is_kept():
    """A far car whose returns pass above a near van's bonnet (inside the van's box, outside its body)."""
    van = ("Van", [0.0, 1.6, 9.0], [2.4, 1.9, 5.0], 0.0)
    car = ("Car", [0.3, 1.6, 30.0], [1.5, 1.6, 3.9], 0.0)
    objs = _objects([van, car])
    car_pts = _surface_points(car[1], car[2], car[3], seed=5)
    noc_car = camera_to_noc(car_pts, np.array(car[1]), np.array(car[2]), np.float64(car[3]))
    car_pts = car_pts[noc_car[:, 1] < 0.5]  # the car's upper part, seen above the van's (absent) bonnet
    t_geom = build_noc_targets(np.zeros((0, 3)), P2, H, W, objs)
    assert not t_geom.masks[1].any()  # by box geometry alone, the van's footprint hides the car entirely
    t = build_noc_targets(car_pts, P2, H, W, objs)
    assert t.obj_num_noc[1] > 20 and t.obj_num_noc[0] == 0
    col = np.floor(t.noc_uv[:, 0] + 0.5).astype(int)
    row = np.floor(t.noc_uv[:, 1] + 0.5).astype(int)
    assert t.masks[1][row, col].all() and not (t.masks[0] & t.masks[1]).any()
