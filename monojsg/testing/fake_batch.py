"""Geometrically exact in-memory batches in the loader's batch contract, for tests and benchmarks.

:func:`make_fake_batch` places random cuboid objects on a ground plane in front of a KITTI-like
camera, renders them by ray casting (each visible pixel coloured by the object's NOC, so the image
carries the information the heads must predict), and builds every target of the batch contract
(``datasets/``): heatmaps with the CenterNet radius rule, per-object regression targets, NOC maps
at the cell centres (exact ray–box intersections), visible-object masks and a random "lidar"
subset. It uses only :mod:`monojsg.geometry`; nothing is read from disk.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from monojsg.geometry import (
    camera_to_noc,
    encode_heading,
    gravity_centre,
    half_extents,
    project,
    project_box_corners,
    rotation_y,
    ry_to_alpha,
    unproject,
)
from monojsg.models.config import DEFAULT_CLASS_MEAN_DIMS, DEFAULT_CLASSES

#: KITTI P2 of sequence 0000 (training/calib/000000.txt) at 1242×375; scaled to the requested size.
KITTI_P2 = np.array(
    [[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]]
)
KITTI_SIZE = (375, 1242)  # (H, W)
CAMERA_HEIGHT = 1.65  # m above the ground (KITTI camera mounting)
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406])
IMAGENET_STD = np.array([0.229, 0.224, 0.225])
#: pixels per ray-casting chunk (bounds the memory of full-resolution batches)
_RAY_CHUNK = 32768


def gaussian_radius(height: float, width: float, min_overlap: float = 0.7) -> float:
    """CenterNet's Gaussian radius (the CornerNet formula as CenterNet ships it)."""
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heat: np.ndarray, cx: int, cy: int, radius: int) -> None:
    """Max-splat a Gaussian of ``radius`` (σ = (2r+1)/6) at integer ``(cx, cy)`` into ``heat [H, W]``."""
    d = 2 * radius + 1
    sigma = d / 6
    ys, xs = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    h, w = heat.shape
    l, r = min(cx, radius), min(w - cx, radius + 1)
    t, b = min(cy, radius), min(h - cy, radius + 1)
    if l + r <= 0 or t + b <= 0:
        return
    region = heat[cy - t : cy + b, cx - l : cx + r]
    np.maximum(region, g[radius - t : radius + b, radius - l : radius + r], out=region)


def ray_box_hits(uv: np.ndarray, P: np.ndarray, loc: np.ndarray, dims: np.ndarray, ry: np.ndarray):
    """Nearest box hit by the viewing ray of each pixel.

    Args:
        uv: ``[N, 2]`` pixel positions. P: ``[3, 4]``. loc / dims: ``[M, 3]``, ry: ``[M]`` boxes.
    Returns:
        ``obj [N]`` (index of the nearest hit box, −1 none), ``noc [N, 3]`` of the hit point, ``z [N]``.
    """
    n = uv.shape[0]
    if len(loc) == 0:
        return np.full(n, -1), np.zeros((n, 3)), np.full(n, np.inf)
    if n > _RAY_CHUNK:  # bound the [N, M, 3] temporaries
        parts = [ray_box_hits(uv[i : i + _RAY_CHUNK], P, loc, dims, ry) for i in range(0, n, _RAY_CHUNK)]
        return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))
    a = unproject(uv, np.zeros(n), P)  # ray point at z = 0, [N, 3]
    d = unproject(uv, np.ones(n), P) - a  # direction per unit z
    c = gravity_centre(loc, dims)  # [M, 3]
    R = rotation_y(ry)  # [M, 3, 3]
    half = half_extents(dims)  # [M, 3]
    la = np.einsum("mji,nmj->nmi", R, a[:, None, :] - c[None]) / half[None]  # [N, M, 3]
    ld = np.einsum("mji,nj->nmi", R, d) / half[None]
    ld = np.where(np.abs(ld) < 1e-12, 1e-12, ld)
    t1 = (-1 - la) / ld
    t2 = (1 - la) / ld
    tnear = np.minimum(t1, t2).max(-1)
    tfar = np.maximum(t1, t2).min(-1)
    hit = (tnear <= tfar) & (tnear > 0.1)
    tz = np.where(hit, tnear, np.inf)
    obj = tz.argmin(1)
    zbest = tz[np.arange(n), obj]
    obj = np.where(np.isfinite(zbest), obj, -1)
    pts = a + np.where(np.isfinite(zbest), zbest, 0)[:, None] * d
    noc = np.zeros((n, 3))
    ok = obj >= 0
    if ok.any():
        noc[ok] = camera_to_noc(pts[ok], loc[obj[ok]], dims[obj[ok]], ry[obj[ok]])
    return obj, np.clip(noc, -1, 1), zbest


def _sample_objects(rng: np.random.Generator, P: np.ndarray, size: tuple[int, int], n: int, classes):
    h_in, w_in = size
    cls_ids, locs, dims, rys = [], [], [], []
    for _ in range(50 * n):
        if len(cls_ids) == n:
            break
        c = int(rng.choice(len(classes), p=[0.7, 0.15, 0.15] if len(classes) == 3 else None))
        mean = np.array(DEFAULT_CLASS_MEAN_DIMS[classes[c]])
        dm = mean * rng.uniform(0.9, 1.1, 3)
        z = rng.uniform(6.0, 35.0)
        x = rng.uniform(-0.45, 0.45) * z
        loc = np.array([x, CAMERA_HEIGHT, z])
        ry = rng.uniform(-math.pi, math.pi)
        uv, _ = project(gravity_centre(loc, dm), P)
        if not (2 <= uv[0] < w_in - 2 and 2 <= uv[1] < h_in - 2):
            continue
        if any(np.hypot(*(loc[[0, 2]] - q[[0, 2]])) < 1.2 * (dm[2] + d[2]) / 2 + 0.5 for q, d in zip(locs, dims)):
            continue
        cls_ids.append(c)
        locs.append(loc)
        dims.append(dm)
        rys.append(ry)
    return np.array(cls_ids, dtype=np.int64), np.array(locs).reshape(-1, 3), np.array(dims).reshape(-1, 3), np.array(rys)


def make_fake_batch(
    batch_size: int = 2,
    height: int = 64,
    width: int = 128,
    max_objects: int = 8,
    objects_per_image: int = 3,
    seed: int = 0,
    lidar_fraction: float = 0.3,
    classes: tuple[str, ...] = DEFAULT_CLASSES,
    stride: int = 4,
    flip: tuple[bool, ...] | None = None,
) -> dict:
    """A collated batch in the loader's contract (``datasets/``), with exact targets.

    The "original" image is taken to be the input image (``img_affine`` identity, or the mirror
    ``u ↦ W−1−u`` for images listed as flipped in ``flip``: their boxes are generated in the
    original frame and mirrored with the geometry module, like the loader's augmentation).
    """
    from monojsg.geometry import flip_boxes3d, flip_projection
    from monojsg.geometry.flip import image_flip_matrix

    rng = np.random.default_rng(seed)
    flip = tuple(flip) if flip is not None else (False,) * batch_size
    s_u, s_v = width / KITTI_SIZE[1], height / KITTI_SIZE[0]
    P_orig = np.diag([s_u, s_v, 1.0]) @ KITTI_P2
    ho, wo = height // stride, width // stride
    nc = len(classes)
    out = {
        "image": np.zeros((batch_size, 3, height, width), np.float32),
        "heatmap": np.zeros((batch_size, nc, ho, wo), np.float32),
        "mask": np.zeros((batch_size, max_objects), bool),
        "cls_ids": np.zeros((batch_size, max_objects), np.int64),
        "indices": np.zeros((batch_size, max_objects), np.int64),
        "offset_3d": np.zeros((batch_size, max_objects, 2), np.float32),
        "size_2d": np.zeros((batch_size, max_objects, 2), np.float32),
        "offset_2d": np.zeros((batch_size, max_objects, 2), np.float32),
        "depth": np.zeros((batch_size, max_objects), np.float32),
        "dims": np.zeros((batch_size, max_objects, 3), np.float32),
        "heading_bin": np.zeros((batch_size, max_objects), np.int64),
        "heading_res": np.zeros((batch_size, max_objects), np.float32),
        "boxes3d": np.zeros((batch_size, max_objects, 7), np.float32),
        "boxes2d": np.zeros((batch_size, max_objects, 4), np.float32),
        "center_3d": np.zeros((batch_size, max_objects, 2), np.float32),
        "noc_map": np.zeros((batch_size, 3, ho, wo), np.float32),
        "noc_mask": np.zeros((batch_size, 1, ho, wo), np.float32),
        "noc_obj": np.full((batch_size, ho, wo), -1, np.int64),
        "fg_obj": np.full((batch_size, ho, wo), -1, np.int64),
        "num_objects": np.zeros(batch_size, np.int64),
        "P2": np.zeros((batch_size, 3, 4), np.float32),
        "img_affine": np.zeros((batch_size, 3, 3), np.float64),
    }
    for b in range(batch_size):
        cls, loc, dims, ry = _sample_objects(rng, P_orig, (height, width), objects_per_image, classes)
        P = P_orig
        A = np.eye(3)
        if flip[b]:
            P = flip_projection(P_orig, width)
            A = image_flip_matrix(width)
            loc, ry, _ = flip_boxes3d(loc, ry)
        out["P2"][b] = P
        out["img_affine"][b] = A
        order = np.argsort(loc[:, 2]) if len(loc) else np.zeros(0, np.int64)
        cls, loc, dims, ry = cls[order], loc[order], dims[order], ry[order]
        n = min(len(cls), max_objects)
        # image: background gradient + NOC-coloured objects, ImageNet-normalised
        vv, uu = np.mgrid[0:height, 0:width]
        pix = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64)
        obj, noc, _ = ray_box_hits(pix, P, loc[:n], dims[:n], ry[:n])
        rgb = np.empty((height * width, 3))
        rgb[:] = 0.35 + 0.3 * (vv.ravel() / height)[:, None]
        fgp = obj >= 0
        rgb[fgp] = 0.5 + 0.45 * noc[fgp] * np.array([1.0, 1.0, 1.0]) * (0.6 + 0.4 * (cls[obj[fgp]][:, None] == 0))
        rgb += rng.normal(0, 0.02, rgb.shape)
        out["image"][b] = ((rgb - IMAGENET_MEAN) / IMAGENET_STD).T.reshape(3, height, width)
        # NOC maps at the cell centres
        cy, cx = np.mgrid[0:ho, 0:wo]
        cuv = np.stack([stride * cx.ravel() + (stride - 1) / 2, stride * cy.ravel() + (stride - 1) / 2], -1)
        cobj, cnoc, _ = ray_box_hits(cuv.astype(np.float64), P, loc[:n], dims[:n], ry[:n])
        out["fg_obj"][b] = cobj.reshape(ho, wo)
        lid = (cobj >= 0) & (rng.random(cobj.shape) < lidar_fraction)
        out["noc_mask"][b, 0] = lid.reshape(ho, wo)
        out["noc_obj"][b] = np.where(lid, cobj, -1).reshape(ho, wo)
        out["noc_map"][b] = np.where(lid[:, None], cnoc, 0).T.reshape(3, ho, wo)
        # per-object targets
        for k in range(n):
            c3, _ = project(gravity_centre(loc[k], dims[k]), P)
            uvc, _ = project_box_corners(loc[k], dims[k], ry[k], P)
            x1, y1 = np.clip(uvc.min(0), 0, [width - 1, height - 1])
            x2, y2 = np.clip(uvc.max(0), 0, [width - 1, height - 1])
            ctr = np.floor(c3 / stride).astype(np.int64)
            ctr = np.clip(ctr, 0, [wo - 1, ho - 1])
            w2, h2 = (x2 - x1) / stride, (y2 - y1) / stride
            radius = max(0, int(gaussian_radius(h2, w2)))
            draw_gaussian(out["heatmap"][b, cls[k]], int(ctr[0]), int(ctr[1]), radius)
            out["heatmap"][b, cls[k], ctr[1], ctr[0]] = 1.0
            alpha = ry_to_alpha(ry[k], loc[k, 0], loc[k, 2])
            hb, hr = encode_heading(np.array([alpha]))
            out["mask"][b, k] = True
            out["cls_ids"][b, k] = cls[k]
            out["indices"][b, k] = ctr[1] * wo + ctr[0]
            out["offset_3d"][b, k] = c3 / stride - ctr
            out["size_2d"][b, k] = (w2, h2)
            out["offset_2d"][b, k] = np.array([(x1 + x2) / 2, (y1 + y2) / 2]) / stride - ctr
            out["depth"][b, k] = gravity_centre(loc[k], dims[k])[2]
            out["dims"][b, k] = dims[k]
            out["heading_bin"][b, k] = hb[0]
            out["heading_res"][b, k] = hr[0]
            out["boxes3d"][b, k] = np.concatenate([loc[k], dims[k], [ry[k]]])
            out["boxes2d"][b, k] = (x1, y1, x2, y2)
            out["center_3d"][b, k] = c3
        out["num_objects"][b] = n
    batch = {k: torch.from_numpy(v) for k, v in out.items()}
    batch["frame_id"] = [f"fake_{seed:04d}_{b}" for b in range(batch_size)]
    batch["orig_size"] = torch.tensor([[height, width]] * batch_size, dtype=torch.int64)
    batch["flipped"] = torch.tensor(flip, dtype=torch.bool)
    return batch


def fake_batch_ground_truth(batch: dict, classes: tuple[str, ...] = DEFAULT_CLASSES):
    """The objects of a :func:`make_fake_batch` batch as per-image ``KittiObjects`` in the original image."""
    from monojsg.geometry import KittiObjects, flip_boxes2d, flip_boxes3d

    gts = []
    for b in range(batch["image"].shape[0]):
        m = batch["mask"][b].numpy()
        box3 = batch["boxes3d"][b].numpy()[m].astype(np.float64)
        box2 = batch["boxes2d"][b].numpy()[m].astype(np.float64)
        loc, ry = box3[:, 0:3], box3[:, 6]
        if bool(batch["flipped"][b]):
            loc, ry, _ = flip_boxes3d(loc, ry)
            box2 = flip_boxes2d(box2, int(batch["orig_size"][b, 1]))
        n = int(m.sum())
        gts.append(
            KittiObjects(
                cls=np.asarray([classes[i] for i in batch["cls_ids"][b].numpy()[m]], dtype=object),
                truncated=np.zeros(n),
                occluded=np.zeros(n, dtype=np.int64),
                alpha=ry_to_alpha(ry, loc[:, 0], loc[:, 2]),
                box2d=box2,
                dims_hwl=box3[:, 3:6],
                location=loc,
                rotation_y=ry,
                score=np.full(n, np.nan),
            )
        )
    return gts


class FakeBatchLoader:
    """A deterministic stream of :func:`make_fake_batch` batches with the loader's resume protocol.

    ``num_batches`` per epoch; batch ``i`` of epoch ``e`` on ``rank`` is seeded by ``(seed, rank, e, i)``
    (or, with ``fixed=True``, cycles through ``num_batches`` fixed batches every epoch). Implements
    ``set_epoch``, ``state_dict`` and ``load_state_dict`` (batches consumed in the current epoch).
    """

    def __init__(self, num_batches: int = 4, seed: int = 0, rank: int = 0, fixed: bool = False, **batch_kwargs) -> None:
        self.num_batches = num_batches
        self.seed = seed
        self.rank = rank
        self.fixed = fixed
        self.batch_kwargs = batch_kwargs
        self.epoch = 0
        self.position = 0

    def set_epoch(self, epoch: int) -> None:
        if epoch != self.epoch:
            self.position = 0
        self.epoch = epoch

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "position": self.position}

    def load_state_dict(self, state: dict) -> None:
        self.epoch = int(state["epoch"])
        self.position = int(state["position"])

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self):
        while self.position < self.num_batches:
            i = self.position
            e = 0 if self.fixed else self.epoch
            seed = (self.seed * 1_000_003 + self.rank * 10_007 + e * 101 + i) % (2**31)
            self.position += 1
            yield make_fake_batch(seed=seed, **self.batch_kwargs)
        self.position = 0
        self.epoch += 1
