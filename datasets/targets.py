"""One shard frame → one training sample: decode, resize / pad, flip, and every target of the batch contract.

The whole image-space chain is one 3×3 affine ``A = R · F`` (``F`` the optional mirror of the
original image, ``R`` the resize of :func:`monojsg.geometry.image_affine`; padding right / bottom
is the identity). The 3D side is mirrored once with :mod:`monojsg.geometry.flip` and projected
with ``P_in = R · flip_projection(P2, W)``, so ``project(X', P_in) = A · project(X, P2)`` holds for
every box, NOC sample and mask pixel by construction (tested in ``tests/test_datasets.py``).

The sample is a dict of torch tensors (plus ``frame_id``) with the per-sample shapes of the batch
contract (``docs/loader.md``); :func:`monojsg.datasets.collate` stacks them.
"""

from __future__ import annotations

import math
import mmap
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from monojsg.geometry import (
    KittiObjects,
    apply_image_affine_to_boxes2d,
    apply_image_affine_to_P,
    apply_image_affine_to_uv,
    encode_heading,
    flip_noc,
    flip_projection,
    flip_uv,
    gravity_centre,
    image_affine,
    project,
)
from monojsg.geometry.flip import image_flip_matrix
from monojsg.schema import FrameRecord
from monojsg.schema.codec import rle_values_at

from .config import OUTPUT_STRIDE, PHOTOMETRIC_RANGE, LoaderConfig

#: Columns the loader reads (``lidar_xyz``, the largest optional column, is never read).
LOADER_COLUMNS = (
    "dataset",
    "split",
    "frame_id",
    "image",
    "image_format",
    "image_height",
    "image_width",
    "P2",
    "lidar_to_cam",
    "obj_class",
    "obj_truncated",
    "obj_occluded",
    "obj_alpha",
    "obj_box2d",
    "obj_dims_hwl",
    "obj_location",
    "obj_rotation_y",
    "obj_num_noc",
    "obj_num_lidar_points",
    "obj_mask_rle",
    "noc_obj_index",
    "noc_uv",
    "noc_xyz",
    "noc_depth",
)


class SampleError(ValueError):
    """A frame cannot be turned into a sample; the loader adds the shard and frame to the message."""


# --- image --------------------------------------------------------------------------------------


#: OpenCV ≥ 4.10 decodes straight to RGB (no BGR → RGB pass).
_IMREAD_RGB = getattr(cv2, "IMREAD_COLOR_RGB", None)


def decode_image(data: bytes, height: int, width: int) -> np.ndarray:
    """Stored image bytes → RGB ``uint8 [H, W, 3]``; checks the size recorded in the row.

    Raises:
        SampleError if the bytes do not decode or the size differs from ``(height, width)``.
    """
    if not data:
        raise SampleError("empty image bytes")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _IMREAD_RGB or cv2.IMREAD_COLOR)
    if img is None:
        raise SampleError(f"image bytes ({len(data)} B) cannot be decoded")
    if img.shape[0] != height or img.shape[1] != width:
        raise SampleError(f"decoded image is {img.shape[1]}x{img.shape[0]}, row says {width}x{height}")
    return img if _IMREAD_RGB else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def fit_scale(height: int, width: int, cfg: LoaderConfig) -> tuple[int, int, float, float]:
    """Resized content size ``(Hr, Wr)`` and the exact per-axis scales ``(Wr / W, Hr / H)``.

    ``s = min(H_in / H, W_in / W)`` (≤ 1 unless ``cfg.allow_upscale``); the content is then
    padded right / bottom to ``cfg.input_size``.
    """
    h_in, w_in = cfg.input_size
    s = min(h_in / height, w_in / width)
    if not cfg.allow_upscale:
        s = min(s, 1.0)
    hr = min(h_in, max(1, int(round(height * s))))
    wr = min(w_in, max(1, int(round(width * s))))
    return hr, wr, wr / width, hr / height


def resize_image(img: np.ndarray, hr: int, wr: int) -> np.ndarray:
    """``cv2.resize`` (area for shrinking, bilinear for enlarging); pixel centres as :func:`image_affine`."""
    if img.shape[0] == hr and img.shape[1] == wr:
        return img
    shrink = hr < img.shape[0] or wr < img.shape[1]
    return cv2.resize(img, (wr, hr), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def pad_image(img: np.ndarray, cfg: LoaderConfig, flip: bool = False) -> np.ndarray:
    """RGB ``uint8 [Hr, Wr, 3]`` → ``uint8 [3, H_in, W_in]`` padded right / bottom with zeros.

    ``flip`` mirrors the content while it is written (``cv2.flip`` = ``monojsg.geometry.flip_image``,
    tested), which saves a full-image copy.
    """
    h_in, w_in = cfg.input_size
    out = np.zeros((3, h_in, w_in), dtype=np.uint8)
    hr, wr = img.shape[:2]
    for c, ch in enumerate(cv2.split(img)):
        if flip:
            cv2.flip(ch, 1, dst=out[c, :hr, :wr])
        else:
            out[c, :hr, :wr] = ch
    return out


def normalize_into(img: np.ndarray, cfg: LoaderConfig, out: np.ndarray | None = None, flip: bool = False) -> np.ndarray:
    """RGB ``uint8 [Hr, Wr, 3]`` → ImageNet-normalised ``float32 [3, H_in, W_in]``.

    One SIMD pass per channel (``cv2.addWeighted`` with a float destination) into ``out[:, :Hr, :Wr]``;
    a new ``out`` is zero-initialised, so its padding is 0 (the mean colour). A given ``out`` must
    have its padding zeroed by the caller (the batch collator writes straight into the batch).
    """
    h_in, w_in = cfg.input_size
    if out is None:
        out = np.zeros((3, h_in, w_in), dtype=np.float32)
    hr, wr = img.shape[:2]
    for c, ch in enumerate(cv2.split(img)):
        if flip:
            ch = cv2.flip(ch, 1)
        scale = 1.0 / (255.0 * cfg.std[c])
        bias = -cfg.mean[c] / cfg.std[c]
        cv2.addWeighted(ch, scale, ch, 0.0, bias, dst=out[c, :hr, :wr], dtype=cv2.CV_32F)
    return out


def content_size(img_affine: torch.Tensor, orig_size: torch.Tensor) -> torch.Tensor:
    """``(Hr, Wr)`` ``int64 [B, 2]`` of the resized content, from ``img_affine [B, 3, 3]`` and ``orig_size [B, 2]``."""
    scale = torch.stack([img_affine[:, 1, 1].abs(), img_affine[:, 0, 0].abs()], -1)
    return torch.round(scale * orig_size.to(scale.dtype)).long()


def _empty_cpu_float(shape: tuple[int, ...]) -> torch.Tensor:
    """An uninitialised ``float32`` CPU tensor backed by an anonymous mapping advised for huge pages.

    A fresh 47 MB batch costs ~1 page fault per 4 KiB; with transparent huge pages ("madvise"
    mode, the common default) that cost halves (measured 2.6 → 1.8 ms per KITTI sample).
    """
    nbytes = math.prod(shape) * 4
    try:
        buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        if hasattr(mmap, "MADV_HUGEPAGE"):
            buf.madvise(mmap.MADV_HUGEPAGE)
    except (OSError, ValueError, AttributeError):
        return torch.empty(shape, dtype=torch.float32)
    return torch.from_numpy(np.frombuffer(buf, dtype=np.float32).reshape(shape))


def normalize_batch(images: torch.Tensor, content_hw: torch.Tensor, cfg: LoaderConfig, backend: str = "auto") -> torch.Tensor:
    """Padded ``uint8 [B, 3, H_in, W_in]`` → ImageNet-normalised ``float32``; padding (outside ``content_hw``) = 0.

    On the CPU one ``cv2`` pass per channel over the content only; on another device (a GPU after a
    4× smaller transfer) the same arithmetic with torch ops (``backend="torch"`` forces those).
    """
    B, _, h_in, w_in = images.shape
    hw = content_hw.tolist()
    if backend == "cv2" or (backend == "auto" and images.device.type == "cpu"):
        out = _empty_cpu_float((B, 3, h_in, w_in))
        src, dst = images.numpy(), out.numpy()
        for b, (hr, wr) in enumerate(hw):
            dst[b, :, hr:, :] = 0
            dst[b, :, :hr, wr:] = 0
            for c in range(3):
                scale = 1.0 / (255.0 * cfg.std[c])
                bias = -cfg.mean[c] / cfg.std[c]
                ch = src[b, c, :hr, :wr]
                cv2.addWeighted(ch, scale, ch, 0.0, bias, dst=dst[b, c, :hr, :wr], dtype=cv2.CV_32F)
        return out
    scale = torch.tensor([1.0 / (255.0 * s) for s in cfg.std], device=images.device).view(1, 3, 1, 1)
    bias = torch.tensor([-m / s for m, s in zip(cfg.mean, cfg.std)], device=images.device).view(1, 3, 1, 1)
    x = torch.addcmul(bias, images.to(torch.float32), scale)
    ys = torch.arange(h_in, device=images.device).view(1, 1, h_in, 1)
    xs = torch.arange(w_in, device=images.device).view(1, 1, 1, w_in)
    hwt = content_hw.to(images.device)
    inside = (ys < hwt[:, 0].view(B, 1, 1, 1)) & (xs < hwt[:, 1].view(B, 1, 1, 1))
    return x.mul_(inside)


def photometric_jitter(img: np.ndarray, rng: np.random.Generator, strength: float = PHOTOMETRIC_RANGE) -> np.ndarray:
    """Random brightness, contrast and saturation, each by a factor in ``[1 − strength, 1 + strength]``."""
    b, c, s = rng.uniform(1 - strength, 1 + strength, size=3)
    x = img.astype(np.float32) * np.float32(b)
    mean = x.mean()
    x = (x - mean) * np.float32(c) + mean
    grey = x @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    x = (x - grey[..., None]) * np.float32(s) + grey[..., None]
    return np.clip(x, 0, 255).astype(np.uint8)


# --- CenterNet heatmap ----------------------------------------------------------------------------


def gaussian_radius(height: np.ndarray, width: np.ndarray, min_overlap: float) -> np.ndarray:
    """CenterNet's Gaussian radius (the CornerNet rule as CenterNet ships it) for boxes ``[N]`` (h, w).

    The smallest of the three radii for which a box with both corners displaced (inwards,
    outwards, or one of each) keeps IoU ≥ ``min_overlap`` with the original.
    """
    h, w, m = np.asarray(height, np.float64), np.asarray(width, np.float64), float(min_overlap)
    b1 = h + w
    c1 = w * h * (1 - m) / (1 + m)
    r1 = (b1 + np.sqrt(np.maximum(b1**2 - 4 * c1, 0))) / 2
    b2 = 2 * (h + w)
    c2 = (1 - m) * w * h
    r2 = (b2 + np.sqrt(np.maximum(b2**2 - 16 * c2, 0))) / 2
    a3 = 4 * m
    b3 = -2 * m * (h + w)
    c3 = (m - 1) * w * h
    r3 = (b3 + np.sqrt(np.maximum(b3**2 - 4 * a3 * c3, 0))) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def draw_gaussian(heatmap: np.ndarray, cx: int, cy: int, radius: int) -> None:
    """Max-merge a Gaussian (σ = (2r + 1) / 6, peak 1 at ``(cx, cy)``) into ``heatmap [H, W]`` in place."""
    r = int(radius)
    sigma = (2 * r + 1) / 6
    ax = np.arange(-r, r + 1, dtype=np.float32)
    g1 = np.exp(-(ax**2) / (2 * sigma * sigma))
    h, w = heatmap.shape
    x0, x1 = max(0, cx - r), min(w, cx + r + 1)
    y0, y1 = max(0, cy - r), min(h, cy + r + 1)
    if x0 >= x1 or y0 >= y1:
        return
    patch = np.outer(g1[y0 - cy + r : y1 - cy + r], g1[x0 - cx + r : x1 - cx + r])
    np.maximum(heatmap[y0:y1, x0:x1], patch, out=heatmap[y0:y1, x0:x1])


# --- the augmented frame ----------------------------------------------------------------------


@dataclass
class FrameView:
    """A frame after decode, optional flip and resize / pad — everything in *input* image terms.

    Attributes:
        content: RGB ``uint8 [Hr, Wr, 3]``, the resized image *before* the mirror (``image`` is the
            mirrored one when ``flipped``; the loader mirrors while padding). Resizing and
            mirroring commute exactly here because ``Wr = s·W`` (pixel centres at integers).
        P2: ``[3, 4]`` projection of the input image. img_affine: ``[3, 3]`` original → input.
        objects: :class:`KittiObjects` in the input camera frame (flipped if ``flipped``), 2D boxes in input px.
        noc_uv: ``[M, 2]`` NOC sample positions (input px). noc_xyz: ``[M, 3]`` (flipped if ``flipped``).
        noc_obj_index: ``[M]`` index into ``objects``. noc_depth: ``[M]`` camera z (m).
        mask_rle: per object, the visible mask's RLE counts at the *original* resolution.
    """

    frame_id: str
    content: np.ndarray
    P2: np.ndarray
    img_affine: np.ndarray
    orig_size: tuple[int, int]
    flipped: bool
    objects: KittiObjects
    noc_uv: np.ndarray
    noc_xyz: np.ndarray
    noc_obj_index: np.ndarray
    noc_depth: np.ndarray
    mask_rle: list[np.ndarray]

    @property
    def image(self) -> np.ndarray:
        """RGB ``uint8 [Hr, Wr, 3]`` of the input image (mirrored if ``flipped``), unpadded."""
        return cv2.flip(self.content, 1) if self.flipped else self.content


#: Transport dtype of the object-slot maps (``max_objects`` ≤ 32767, checked).
_SLOT_DTYPE = np.int16


def finish_batch(batch: dict[str, Any], cfg: LoaderConfig) -> dict[str, Any]:
    """A collated batch in transport form (``TargetBuilder(normalize=False)``) → the batch contract.

    Normalises the ``uint8`` image (:func:`normalize_batch`, on the batch's device) and widens
    ``noc_obj`` / ``fg_obj`` to ``int64`` and ``noc_mask`` to ``float32``. A batch already in
    contract form is returned unchanged.
    """
    img = batch.get("image")
    if torch.is_tensor(img) and img.dtype == torch.uint8 and "img_affine" in batch:
        hw = content_size(batch["img_affine"].cpu(), batch["orig_size"].cpu())
        batch["image"] = normalize_batch(img, hw, cfg)
    for k, dtype in (("noc_obj", torch.int64), ("fg_obj", torch.int64), ("noc_mask", torch.float32)):
        v = batch.get(k)
        if torch.is_tensor(v) and v.dtype != dtype:
            batch[k] = v.to(dtype)
    return batch


class TargetBuilder:
    """``FrameRecord`` → sample dict of the batch contract (reusable outside the stream).

    ``builder(record, flip=None, rng=None)``: ``flip`` forces the mirror; otherwise, when an
    ``rng`` is given, it is drawn with ``cfg.flip_prob`` (and the photometric jitter, if on, uses
    the same ``rng``). Without an rng nothing random happens (evaluation).

    With ``normalize=False`` the sample is in *transport form*: ``image`` is the padded RGB
    ``uint8 [3, H_in, W_in]`` (a quarter of the bytes), ``noc_obj`` / ``fg_obj`` are ``int16`` and
    ``noc_mask`` is ``uint8`` (lossless; shared memory between processes costs ~2 ms per MB here);
    :func:`finish_batch` turns a collated batch into the contract (what
    :class:`monojsg.datasets.ShardLoader` does, on the GPU when given one).
    """

    def __init__(self, cfg: LoaderConfig | None = None, normalize: bool = True) -> None:
        self.cfg = cfg or LoaderConfig()
        self.normalize = normalize
        if self.cfg.max_objects > np.iinfo(_SLOT_DTYPE).max:
            raise ValueError(f"max_objects {self.cfg.max_objects} exceeds {np.iinfo(_SLOT_DTYPE).max}")
        self._class_ids = {c: i for i, c in enumerate(self.cfg.classes)}

    # -- step 1: geometry-consistent augmentation -------------------------------------------
    def augment(self, record: FrameRecord, flip: bool | None = None, rng: np.random.Generator | None = None) -> FrameView:
        cfg = self.cfg
        H, W = int(record.image_height), int(record.image_width)
        img = decode_image(record.image, H, W)
        if flip is None:
            flip = bool(rng is not None and cfg.flip_prob > 0 and rng.random() < cfg.flip_prob)
        hr, wr, sx, sy = fit_scale(H, W, cfg)
        R = image_affine(sx, sy)
        P = np.asarray(record.P2, np.float64).reshape(3, 4)
        objects = record.objects()
        uv = np.asarray(record.noc_uv, np.float64).reshape(-1, 2)
        noc = np.asarray(record.noc_xyz, np.float64).reshape(-1, 3)
        A = R
        if flip:  # the image itself is mirrored when it is padded (pad_image / normalize_into)
            P = flip_projection(P, W)
            objects = objects.flipped(W)
            uv = flip_uv(uv, W)
            noc = flip_noc(noc)
            A = R @ image_flip_matrix(W)
        img = resize_image(img, hr, wr)
        if rng is not None and cfg.photometric:
            img = photometric_jitter(img, rng)
        objects.box2d = apply_image_affine_to_boxes2d(objects.box2d, R)
        return FrameView(
            frame_id=str(record.frame_id),
            content=img,
            P2=apply_image_affine_to_P(P, R),
            img_affine=A,
            orig_size=(H, W),
            flipped=flip,
            objects=objects,
            noc_uv=apply_image_affine_to_uv(uv, R),
            noc_xyz=noc,
            noc_obj_index=np.asarray(record.noc_obj_index, np.int64),
            noc_depth=np.asarray(record.noc_depth, np.float64),
            mask_rle=list(record.obj_mask_rle),
        )

    # -- step 2: which objects are trained --------------------------------------------------
    def select_objects(self, view: FrameView) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the trained objects (nearest first, at most K) and their projected gravity centres.

        Kept: class in ``cfg.classes``; gravity-centre z in ``cfg.depth_range``; 2D box height ≥
        ``cfg.min_box_height`` (input px); visible-mask area ≥ ``cfg.min_visible_pixels``; the
        projected gravity centre inside the (resized, unpadded) image content.
        """
        cfg = self.cfg
        ob = view.objects
        n = len(ob)
        if n == 0:
            return np.zeros(0, np.int64), np.zeros((0, 2))
        centre = gravity_centre(ob.location, ob.dims_hwl)
        uv, _ = project(centre, view.P2)
        z = centre[:, 2]
        hr, wr = view.content.shape[:2]
        keep = np.array([c in self._class_ids for c in ob.cls], dtype=bool)
        keep &= (z > cfg.depth_range[0]) & (z < cfg.depth_range[1])
        keep &= (ob.box2d[:, 3] - ob.box2d[:, 1]) >= cfg.min_box_height
        keep &= (uv[:, 0] >= -0.5) & (uv[:, 0] < wr - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < hr - 0.5)
        if cfg.min_visible_pixels > 0:
            area = np.array([int(np.asarray(c, np.int64)[1::2].sum()) for c in view.mask_rle])
            keep &= area >= cfg.min_visible_pixels
        idx = np.flatnonzero(keep)
        idx = idx[np.argsort(z[idx], kind="stable")][: cfg.max_objects]
        return idx, uv[idx]

    # -- step 3: the targets ---------------------------------------------------------------
    def targets(self, view: FrameView) -> dict[str, Any]:
        cfg = self.cfg
        K = cfg.max_objects
        Ho, Wo = cfg.output_size
        C = len(cfg.classes)
        ob = view.objects
        idx, c3d = self.select_objects(view)
        k = len(idx)

        heatmap = np.zeros((C, Ho, Wo), np.float32)
        cls_ids = np.zeros(K, np.int64)
        indices = np.zeros(K, np.int64)
        mask = np.zeros(K, bool)
        offset_3d = np.zeros((K, 2), np.float32)
        size_2d = np.zeros((K, 2), np.float32)
        offset_2d = np.zeros((K, 2), np.float32)
        depth = np.zeros(K, np.float32)
        dims = np.zeros((K, 3), np.float32)
        heading_bin = np.zeros(K, np.int64)
        heading_res = np.zeros(K, np.float32)
        boxes3d = np.zeros((K, 7), np.float32)
        boxes2d = np.zeros((K, 4), np.float32)
        center_3d = np.zeros((K, 2), np.float32)

        if k:
            s = OUTPUT_STRIDE
            ctr = np.floor(c3d / s).astype(np.int64)
            ctr[:, 0] = ctr[:, 0].clip(0, Wo - 1)
            ctr[:, 1] = ctr[:, 1].clip(0, Ho - 1)
            b2 = ob.box2d[idx]
            wh = np.stack([b2[:, 2] - b2[:, 0], b2[:, 3] - b2[:, 1]], -1) / s
            c2d = np.stack([(b2[:, 0] + b2[:, 2]) / 2, (b2[:, 1] + b2[:, 3]) / 2], -1)
            cls = np.array([self._class_ids[c] for c in ob.cls[idx]], np.int64)
            centre = gravity_centre(ob.location[idx], ob.dims_hwl[idx])
            hb, hres = encode_heading(ob.alpha[idx])
            radius = np.maximum(0, gaussian_radius(wh[:, 1], wh[:, 0], cfg.min_overlap).astype(np.int64))
            for j in range(k):
                draw_gaussian(heatmap[cls[j]], int(ctr[j, 0]), int(ctr[j, 1]), int(radius[j]))
            sl = slice(0, k)
            mask[sl] = True
            cls_ids[sl] = cls
            indices[sl] = ctr[:, 1] * Wo + ctr[:, 0]
            offset_3d[sl] = c3d / s - ctr
            size_2d[sl] = wh
            offset_2d[sl] = c2d / s - ctr
            depth[sl] = centre[:, 2]
            dims[sl] = ob.dims_hwl[idx]
            heading_bin[sl] = hb
            heading_res[sl] = hres
            boxes3d[sl] = np.concatenate([ob.location[idx], ob.dims_hwl[idx], ob.rotation_y[idx, None]], -1)
            boxes2d[sl] = b2
            center_3d[sl] = c3d

        noc_map, noc_mask, noc_obj = self._noc_maps(view, idx)
        fg_obj = self._fg_map(view, idx)
        return {
            "image": torch.from_numpy(
                normalize_into(view.content, cfg, flip=view.flipped) if self.normalize else pad_image(view.content, cfg, view.flipped)
            ),
            "frame_id": view.frame_id,
            "P2": torch.from_numpy(view.P2.astype(np.float32)),
            "img_affine": torch.from_numpy(np.asarray(view.img_affine, np.float64)),
            "orig_size": torch.tensor(view.orig_size, dtype=torch.int64),
            "flipped": torch.tensor(view.flipped),
            "heatmap": torch.from_numpy(heatmap),
            "mask": torch.from_numpy(mask),
            "cls_ids": torch.from_numpy(cls_ids),
            "indices": torch.from_numpy(indices),
            "offset_3d": torch.from_numpy(offset_3d),
            "size_2d": torch.from_numpy(size_2d),
            "offset_2d": torch.from_numpy(offset_2d),
            "depth": torch.from_numpy(depth),
            "dims": torch.from_numpy(dims),
            "heading_bin": torch.from_numpy(heading_bin),
            "heading_res": torch.from_numpy(heading_res),
            "boxes3d": torch.from_numpy(boxes3d),
            "boxes2d": torch.from_numpy(boxes2d),
            "center_3d": torch.from_numpy(center_3d),
            "noc_map": torch.from_numpy(noc_map),
            "noc_mask": torch.from_numpy(noc_mask if self.normalize else noc_mask.astype(np.uint8)),
            "noc_obj": torch.from_numpy(noc_obj if self.normalize else noc_obj.astype(_SLOT_DTYPE)),
            "fg_obj": torch.from_numpy(fg_obj if self.normalize else fg_obj.astype(_SLOT_DTYPE)),
            "num_objects": torch.tensor(k, dtype=torch.int64),
        }

    def _noc_maps(self, view: FrameView, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell-mean NOC of the winning object (the one owning the cell's nearest lidar sample)."""
        s = self.cfg.noc_stride
        Hn, Wn = self.cfg.noc_size
        noc_map = np.zeros((3, Hn, Wn), np.float32)
        noc_mask = np.zeros((1, Hn, Wn), np.float32)
        noc_obj = np.full((Hn, Wn), -1, np.int64)
        if len(idx) == 0 or len(view.noc_obj_index) == 0:
            return noc_map, noc_mask, noc_obj
        slot = np.full(len(view.objects), -1, np.int64)
        slot[idx] = np.arange(len(idx))
        o = slot[view.noc_obj_index]
        pix = np.floor(view.noc_uv + 0.5).astype(np.int64)  # pixel index of each sample
        cx, cy = pix[:, 0] // s, pix[:, 1] // s
        ok = (o >= 0) & (cx >= 0) & (cx < Wn) & (cy >= 0) & (cy < Hn)
        if not ok.any():
            return noc_map, noc_mask, noc_obj
        o, cell, d, noc = o[ok], cy[ok] * Wn + cx[ok], view.noc_depth[ok], view.noc_xyz[ok]
        order = np.lexsort((d, cell))  # by cell, nearest sample first
        cs, os_, ns = cell[order], o[order], noc[order]
        first = np.ones(len(cs), bool)
        first[1:] = cs[1:] != cs[:-1]
        group = np.cumsum(first) - 1  # compact cell id per sample
        cells = cs[first]
        sel = os_ == os_[first][group]  # samples of the cell's winning object
        cnt = np.bincount(group[sel], minlength=len(cells))
        mean = np.stack([np.bincount(group[sel], weights=ns[sel, c], minlength=len(cells)) for c in range(3)]) / cnt
        noc_map.reshape(3, -1)[:, cells] = mean
        noc_mask.reshape(-1)[cells] = 1.0
        noc_obj.reshape(-1)[cells] = os_[first]
        return noc_map, noc_mask, noc_obj

    def _fg_map(self, view: FrameView, idx: np.ndarray) -> np.ndarray:
        """Object index of the visible mask at each NOC cell centre (nearest object wins), −1 background.

        The input pixel containing the cell centre ``(s·x + (s−1)/2, s·y + (s−1)/2)`` is mapped back
        to the original image with ``img_affine⁻¹`` (which undoes the flip too, nearest pixel) and
        looked up in the RLE masks (flipping the mask as an image and sampling the input pixel gives
        the same answer, ties included). ``img_affine`` is a per-axis scale + shift, so the lookup
        grid is separable: one original column per cell column, one original row per cell row.
        """
        s = self.cfg.noc_stride
        Hn, Wn = self.cfg.noc_size
        fg = np.full((Hn, Wn), -1, np.int64)
        if len(idx) == 0:
            return fg
        H, W = view.orig_size
        A_inv = np.linalg.inv(view.img_affine)
        pix_x = np.floor(s * np.arange(Wn) + (s - 1) / 2 + 0.5)
        pix_y = np.floor(s * np.arange(Hn) + (s - 1) / 2 + 0.5)
        zx, zy = np.zeros(Wn), np.zeros(Hn)
        col = np.floor(apply_image_affine_to_uv(np.stack([pix_x, zx], -1), A_inv)[:, 0] + 0.5).astype(np.int64)
        row = np.floor(apply_image_affine_to_uv(np.stack([zy, pix_y], -1), A_inv)[:, 1] + 0.5).astype(np.int64)
        col_ok = (col >= 0) & (col < W)
        row_ok = (row >= 0) & (row < H)
        ob = view.objects
        z = gravity_centre(ob.location[idx], ob.dims_hwl[idx])[:, 2]
        for j in np.argsort(-z, kind="stable"):  # far to near: nearer masks overwrite
            counts = np.asarray(view.mask_rle[idx[j]], np.int64)
            if counts.size == 0:
                continue
            ends = np.cumsum(counts)
            if ends[-1] != H * W:
                raise SampleError(f"visible mask of object {idx[j]} has RLE sum {ends[-1]}, expected {H}x{W}")
            runs = np.flatnonzero(counts[1::2] > 0) * 2 + 1
            if runs.size == 0:
                continue
            start, stop = ends[runs] - counts[runs], ends[runs] - 1  # first / last flat index of each run
            c_lo, c_hi = start[0] // H, stop[-1] // H
            wraps = (start // H) != (stop // H)
            r_lo, r_hi = (0, H - 1) if wraps.any() else (int((start % H).min()), int((stop % H).max()))
            xs = np.flatnonzero(col_ok & (col >= c_lo) & (col <= c_hi))
            ys = np.flatnonzero(row_ok & (row >= r_lo) & (row <= r_hi))
            if xs.size == 0 or ys.size == 0:
                continue
            hit = rle_values_at(counts, col[xs][None, :] * H + row[ys][:, None])
            sub = fg[np.ix_(ys, xs)]
            sub[hit] = j
            fg[np.ix_(ys, xs)] = sub
        return fg

    def __call__(self, record: FrameRecord, flip: bool | None = None, rng: np.random.Generator | None = None) -> dict[str, Any]:
        return self.targets(self.augment(record, flip=flip, rng=rng))
