"""Depth candidates, their 2D–3D geometry, the joint semantic + geometric cost volume and the
constraint energies (MonoJSG, Lian et al. CVPR 2022, Sec. 4 and Table 4).

For a proposal with projected gravity centre ``(u_o, v_o)``, depth ``ẑ``, uncertainty ``σ_z``,
dimensions and yaw, and ROI-aligned NOC ``n(p)`` at the ROI's pixel positions ``p``:

- candidates ``z_i = ẑ + Δz·(i − D/2)``, ``i = 0 … D−1``, ``Δz = λ·σ_z`` (adaptive) or fixed (uniform);
- the gravity centre at candidate ``i`` moves along the viewing ray of ``(u_o, v_o)``:
  ``c_i = unproject((u_o, v_o), z_i, P2)``;
- ``p̂_i = π(P2, noc_to_camera(n(p), c_i, dims, ry))``;
- geometric features ``(p − (u_o, v_o)) / (w_roi, h_roi)`` and the same for ``p̂_i`` (one unit);
- the cost volume ``[F(p), F(p̂_i), p, p̂_i]`` → ``Tensor[N, 2(C+2), D, H, W]``.

All geometry goes through :mod:`monojsg.geometry` (differentiable on tensors).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from monojsg.geometry import bottom_centre, noc_to_camera, project, project_box_corners, unproject

#: Constraint modes of the paper's Table 4 (``none`` = the learned network).
CONSTRAINT_MODES = ("none", "sparse-geo", "dense-geo", "jsg-constraint")
#: Sampling modes of Table 6.
SAMPLING_MODES = ("uniform", "adaptive")
#: Cost-volume feature sets of Table 5.
FEATURE_SETS = ("geo", "geo+photo", "geo+semantic", "all")


@dataclass
class Proposals:
    """Proposals of a batch, flattened over images (struct of tensors, input-image frame).

    Shapes: ``batch_idx [N]`` (int64), ``box2d [N, 4]`` (x1 y1 x2 y2, input px), ``centre_uv [N, 2]``
    (projected gravity centre, input px), ``depth [N]`` (camera z of the gravity centre, m),
    ``sigma [N]`` (depth uncertainty σ_z, m), ``dims [N, 3]`` (h, w, l), ``ry [N]`` (rotation_y in the
    input image's camera frame), ``cls [N]`` (int64), ``score [N]``.
    """

    batch_idx: Tensor
    box2d: Tensor
    centre_uv: Tensor
    depth: Tensor
    sigma: Tensor
    dims: Tensor
    ry: Tensor
    cls: Tensor
    score: Tensor

    def __len__(self) -> int:
        return int(self.batch_idx.shape[0])

    def __getitem__(self, item) -> Proposals:
        return Proposals(**{f.name: getattr(self, f.name)[item] for f in fields(self)})

    @staticmethod
    def cat(parts: list[Proposals]) -> Proposals:
        return Proposals(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(Proposals)})

    def detach(self) -> Proposals:
        return Proposals(**{f.name: getattr(self, f.name).detach() for f in fields(self)})


def candidate_offsets(num_candidates: int, like: Tensor) -> Tensor:
    """``(i − D/2)`` for ``i = 0 … D−1`` — the paper's index offsets, ``Tensor[D]``."""
    return torch.arange(num_candidates, device=like.device, dtype=like.dtype) - num_candidates / 2.0


def depth_step(
    sigma: Tensor,
    sampling: str,
    lam: float,
    uniform_step: float,
    min_step: float = 0.0,
    max_step: float = float("inf"),
) -> Tensor:
    """Candidate spacing ``Δz`` ``Tensor[N]``: ``λ·σ_z`` clamped to ``[min_step, max_step]`` (adaptive) or fixed."""
    if sampling == "adaptive":
        return (lam * sigma).clamp(min=min_step, max=max_step)
    if sampling == "uniform":
        return torch.full_like(sigma, float(uniform_step))
    raise ValueError(f"refine.sampling must be one of {SAMPLING_MODES}, got {sampling!r}")


def candidate_depths(depth: Tensor, step: Tensor, num_candidates: int) -> Tensor:
    """``z_i = ẑ + Δz·(i − D/2)``: ``Tensor[N, D]``."""
    return depth[:, None] + step[:, None] * candidate_offsets(num_candidates, depth)[None]


def candidate_centres(centre_uv: Tensor, z_cand: Tensor, P: Tensor) -> Tensor:
    """Gravity centres ``Tensor[N, D, 3]`` on the viewing ray of ``centre_uv [N, 2]`` at depths ``z_cand [N, D]``.

    ``P`` is ``Tensor[N, 3, 4]`` (each proposal's image projection).
    """
    uv = centre_uv[:, None, :].expand(-1, z_cand.shape[1], -1)
    return unproject(uv, z_cand, P[:, None])


def project_noc_candidates(noc: Tensor, centres: Tensor, dims: Tensor, ry: Tensor, P: Tensor) -> Tensor:
    """Project ROI NOC placed at every candidate centre: ``p̂ Tensor[N, D, H, W, 2]`` (input px).

    Args:
        noc: ``Tensor[N, H, W, 3]``; centres: ``Tensor[N, D, 3]`` gravity centres; dims ``[N, 3]`` (h, w, l);
        ry ``[N]``; P ``[N, 3, 4]``.
    """
    loc = bottom_centre(centres, dims[:, None, :].expand_as(centres))  # [N, D, 3]
    pts = noc_to_camera(
        noc[:, None],  # [N, 1, H, W, 3]
        loc[:, :, None, None, :],
        dims[:, None, None, None, :],
        ry[:, None, None, None],
    )  # [N, D, H, W, 3]
    uv, _ = project(pts, P[:, None, None, None])
    return uv


def normalise_uv(uv: Tensor, centre_uv: Tensor, box2d: Tensor) -> Tensor:
    """Geometric features ``(uv − (u_o, v_o)) / (w_roi, h_roi)`` for ``uv [N, ..., 2]``; same shape."""
    wh = (box2d[:, 2:4] - box2d[:, 0:2]).clamp(min=1.0)
    shape = (uv.shape[0],) + (1,) * (uv.dim() - 2) + (2,)
    return (uv - centre_uv.reshape(shape)) / wh.reshape(shape)


def assemble_cost_volume(feat_p: Tensor | None, feat_phat: Tensor | None, p_n: Tensor, phat_n: Tensor) -> Tensor:
    """Concatenate ``[F(p), F(p̂), p, p̂]`` into ``Tensor[N, 2(C+2), D, H, W]``.

    Args:
        feat_p: ``Tensor[N, C, H, W]`` or None (``geo`` only); feat_phat: ``Tensor[N, C, D, H, W]`` or None.
        p_n: ``Tensor[N, H, W, 2]`` normalised ROI pixel positions; phat_n: ``Tensor[N, D, H, W, 2]``.
    """
    D = phat_n.shape[1]
    p_c = p_n.permute(0, 3, 1, 2)[:, :, None].expand(-1, -1, D, -1, -1)  # [N, 2, D, H, W]
    phat_c = phat_n.permute(0, 4, 1, 2, 3)  # [N, 2, D, H, W]
    parts = []
    if feat_p is not None:
        parts += [feat_p[:, :, None].expand(-1, -1, D, -1, -1), feat_phat]
    parts += [p_c, phat_c]
    return torch.cat(parts, dim=1)


def roi_scale_channels(box2d: Tensor, stride: int, like: Tensor) -> Tensor:
    """``log(w / stride), log(h / stride)`` of each ROI broadcast to ``Tensor[N, 2, D, H, W]`` (``like``'s shape).

    Both are unchanged by a horizontal flip (even channels).
    """
    wh = (box2d[:, 2:4] - box2d[:, 0:2]).clamp(min=1.0) / float(stride)
    N, _, D, H, W = like.shape
    return torch.log(wh).to(like.dtype)[:, :, None, None, None].expand(N, 2, D, H, W)


def step_residual(p_n: Tensor, phat_n: Tensor, step: Tensor, depth: Tensor, num_candidates: int,
                  weight: Tensor | None = None) -> Tensor:  # fmt: skip
    """The geometric residual in candidate steps and its alignment score: ``Tensor[N, 3, D, H, W]``.

    A depth change of Δz scales the projection about the centre by about Δz / ẑ, which moves the
    ROI's edge (``|p_n| = 0.5``) by ``0.5·Δz/ẑ`` normalised units. Dividing ``p̂_i − p`` by that gives
    ``r``, which reads about ``i − i*`` at the ROI's edge (clamped to ±D). The third channel is the
    score ``exp(−‖r‖²/2)``, times ``weight [N, H, W]`` (the NOC confidence) when given: 1 where a bin's
    NOC lands on its own pixel, about 0 where it does not or has no confidence, so a mean over the
    ROI is a robust energy that NOC outliers do not dominate. The raw ``p̂_i − p`` of the paper's
    cost volume varies by a few thousandths per step, which a network must first learn to amplify.
    """
    unit = (0.5 * step / depth.clamp(min=1e-3)).clamp(min=1e-6)  # [N]
    r = ((phat_n - p_n[:, None]) / unit.reshape(-1, 1, 1, 1, 1)).clamp(-num_candidates, num_candidates)
    score = torch.exp(-0.5 * (r * r).sum(-1, keepdim=True))  # [N, D, H, W, 1]
    if weight is not None:
        score = score * weight[:, None, :, :, None]
    return torch.cat([r, score], dim=-1).permute(0, 4, 1, 2, 3)


def odd_channels(num_feature_channels: int) -> list[int]:
    """Cost-volume channels that change sign under a horizontal flip (the u components of p and p̂)."""
    c2 = 2 * num_feature_channels
    return [c2, c2 + 2]


# --- constraint energies (Table 4): depth without the network ---------------------------------


def geometric_energy(p_n: Tensor, phat_n: Tensor, weight: Tensor | None = None) -> Tensor:
    """Dense pixel energy ``mean_p ‖p − p̂_i‖`` (normalised units) per candidate: ``Tensor[N, D]``.

    ``weight`` ``Tensor[N, H, W]`` (e.g. the NOC confidence) makes it a weighted mean.
    """
    err = (phat_n - p_n[:, None]).norm(dim=-1)  # [N, D, H, W]
    if weight is None:
        return err.mean(dim=(-1, -2))
    w = weight[:, None]
    return (err * w).sum(dim=(-1, -2)) / w.sum(dim=(-1, -2)).clamp(min=1e-6)


def semantic_energy(feat_p: Tensor, feat_phat: Tensor, weight: Tensor | None = None) -> Tensor:
    """``mean_p ‖f(p) − f(p̂_i)‖`` with channel-L2-normalised features ``f``: ``Tensor[N, D]`` (in [0, 2])."""
    fp = torch.nn.functional.normalize(feat_p, dim=1)[:, :, None]  # [N, C, 1, H, W]
    fq = torch.nn.functional.normalize(feat_phat, dim=1)  # [N, C, D, H, W]
    err = (fq - fp).norm(dim=1)  # [N, D, H, W]
    if weight is None:
        return err.mean(dim=(-1, -2))
    w = weight[:, None]
    return (err * w).sum(dim=(-1, -2)) / w.sum(dim=(-1, -2)).clamp(min=1e-6)


def sparse_box_energy(proposals: Proposals, z_cand: Tensor, P: Tensor) -> Tensor:
    """Sparse geometric energy: the 8 box corners at each candidate vs the proposal's 2D box.

    The detector has no corner-keypoint head, so the sparse 2D–3D constraint uses the four edges of the
    predicted 2D box as the observed keypoint evidence: the tight 2D extent of the 8 projected corners
    at candidate ``i`` is compared with the predicted box, ``|Δx1| + |Δy1| + |Δx2| + |Δy2|`` divided by
    the box's width + height. Returns ``Tensor[N, D]``.
    """
    centres = candidate_centres(proposals.centre_uv, z_cand, P)  # [N, D, 3]
    D = z_cand.shape[1]
    dims = proposals.dims[:, None].expand(-1, D, -1)
    loc = bottom_centre(centres, dims)
    uv, _ = project_box_corners(loc, dims, proposals.ry[:, None].expand(-1, D), P[:, None, None])  # [N, D, 8, 2]
    lo = uv.min(dim=-2).values
    hi = uv.max(dim=-2).values
    ext = torch.cat([lo, hi], dim=-1)  # [N, D, 4]
    box = proposals.box2d[:, None]
    scale = (box[..., 2] - box[..., 0] + box[..., 3] - box[..., 1]).clamp(min=1.0)
    return (ext - box).abs().sum(-1) / scale


def argmin_depth(energy: Tensor, z_cand: Tensor) -> Tensor:
    """Depth of the minimal-energy candidate: ``Tensor[N]``."""
    idx = energy.argmin(dim=1, keepdim=True)
    return z_cand.gather(1, idx)[:, 0]
