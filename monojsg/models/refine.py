"""The refinement network and the depth refiner (MonoJSG Sec. 4; see ``docs/refinement.md``).

``DepthRefiner`` takes the detector's last-layer features ``F``, its predicted NOC map, the input
image (photometric ablation), ``P2`` and the proposals, and returns the candidate grid, the
softmax over candidates, the refined depth

    ẑ_refine = ẑ + Σ_i Δz · σ_i · (i − D/2)        (a sum — not the official code's mean, §7 B2)

and its Laplacian uncertainty. With ``constraint`` ≠ ``none`` the depth is instead the argmin of a
constraint energy over the same candidates, without the network (paper Table 4).

Mirror symmetry (``mirror_symmetric``): every convolution kernel is symmetrised along the image-u
axis (anti-symmetrised on the two cost-volume channels that change sign under a flip, the u
components of p and p̂), and the head sees only H×W-pooled features, so a horizontally flipped
input gives exactly the same refined depth — flip augmentation then costs the network nothing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import RefineConfig
from .cost_volume import (
    CONSTRAINT_MODES,
    FEATURE_SETS,
    SAMPLING_MODES,
    Proposals,
    argmin_depth,
    assemble_cost_volume,
    candidate_centres,
    candidate_depths,
    candidate_offsets,
    depth_step,
    geometric_energy,
    normalise_uv,
    odd_channels,
    project_noc_candidates,
    roi_scale_channels,
    semantic_energy,
    sparse_box_energy,
    step_residual,
)
from .roi import roi_align, roi_bin_centres, sample_points


class MirrorConv(nn.Module):
    """A 2D / 3D convolution whose kernel is mirror-symmetric along the last (image-u) axis.

    Input channels listed in ``odd_inputs`` change sign under the mirror; their kernel slices are made
    anti-symmetric, so the output is an even (sign-preserving) field: ``conv(mirror(x)) = mirror(conv(x))``.
    """

    def __init__(self, conv: nn.Conv2d | nn.Conv3d, symmetric: bool = True, odd_inputs: list[int] | None = None):
        super().__init__()
        self.conv = conv
        self.symmetric = symmetric
        sign = torch.ones(conv.in_channels)
        for c in odd_inputs or []:
            sign[c] = -1.0
        self.register_buffer("sign", sign, persistent=False)

    def weight(self) -> Tensor:
        w = self.conv.weight
        if not self.symmetric:
            return w
        shape = (1, -1) + (1,) * (w.dim() - 2)
        return 0.5 * (w + w.flip(-1) * self.sign.reshape(shape))

    def forward(self, x: Tensor) -> Tensor:
        c = self.conv
        fn = F.conv2d if isinstance(c, nn.Conv2d) else F.conv3d
        return fn(x, self.weight(), c.bias, c.stride, c.padding, c.dilation, c.groups)


def _full(x: Tensor) -> Tensor:
    """Half-precision tensors (autocast outputs) to float32; float32 / float64 unchanged."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


class RefinementNet(nn.Module):
    """Cost volume ``[N, Cin, D, H, W]`` → candidate logits ``[N, D]`` and a log-scale ``[N]``.

    2D convolutions over space (shared over D), a 2×2 average pool, 3D convolutions over (D, H, W),
    average pooling over H, W, and fully connected layers per candidate (→ softmax over D) plus a
    global one for the refined depth's log σ (in units of Δz).
    """

    def __init__(self, in_channels: int, cfg: RefineConfig, odd_inputs: list[int]):
        super().__init__()
        m = cfg.hidden_channels
        sym = cfg.mirror_symmetric
        layers2d: list[nn.Module] = []
        c = in_channels
        for k in range(max(cfg.num_conv2d, 1)):
            conv = nn.Conv2d(c, m, 3, padding=1, bias=False)
            layers2d += [MirrorConv(conv, sym, odd_inputs if k == 0 else None), _norm(m), nn.ReLU(inplace=True)]
            c = m
        self.conv2d = nn.Sequential(*layers2d)
        self.pool2d = nn.AvgPool2d(2, ceil_mode=True) if min(cfg.roi_size) >= 4 else nn.Identity()
        layers3d: list[nn.Module] = []
        for _ in range(cfg.num_conv3d):
            layers3d += [MirrorConv(nn.Conv3d(m, m, 3, padding=1, bias=False), sym), _norm(m), nn.ReLU(inplace=True)]
        self.conv3d = nn.Sequential(*layers3d)
        self.fc = nn.Sequential(nn.Linear(m, m), nn.ReLU(inplace=True), nn.Linear(m, 1))
        self.sigma_fc = nn.Sequential(nn.Linear(2 * m, m), nn.ReLU(inplace=True), nn.Linear(m, 1))
        nn.init.zeros_(self.fc[-1].weight)  # start from a uniform distribution over candidates
        nn.init.zeros_(self.fc[-1].bias)

    def forward(self, volume: Tensor) -> tuple[Tensor, Tensor]:
        N, Cin, D, H, W = volume.shape
        x = volume.permute(0, 2, 1, 3, 4).reshape(N * D, Cin, H, W)
        x = self.pool2d(self.conv2d(x))
        h, w = x.shape[-2:]
        x = x.reshape(N, D, -1, h, w).permute(0, 2, 1, 3, 4)  # [N, M, D, h, w]
        x = self.conv3d(x)
        pooled = x.mean(dim=(-1, -2))  # [N, M, D]
        logits = self.fc(pooled.transpose(1, 2))[..., 0]  # [N, D]
        glob = torch.cat([pooled.mean(-1), pooled.amax(-1)], dim=1)
        log_scale = self.sigma_fc(glob)[:, 0]
        return logits, log_scale


class DepthRefiner(nn.Module):
    """Everything of stage 2 after the detector: ROI align, candidates, cost volume, network / constraint.

    Args:
        cfg: :class:`RefineConfig`.
        feature_channels: channels of the detector's last-layer features (64 for DLA-34).
        feature_stride: their stride (4). noc_stride: the NOC map's stride (4).
    """

    def __init__(self, cfg: RefineConfig, feature_channels: int = 64, feature_stride: int = 4, noc_stride: int = 4):
        super().__init__()
        if cfg.sampling not in SAMPLING_MODES:
            raise ValueError(f"refine.sampling must be one of {SAMPLING_MODES}, got {cfg.sampling!r}")
        if cfg.features not in FEATURE_SETS:
            raise ValueError(f"refine.features must be one of {FEATURE_SETS}, got {cfg.features!r}")
        if cfg.constraint not in CONSTRAINT_MODES:
            raise ValueError(f"refine.constraint must be one of {CONSTRAINT_MODES}, got {cfg.constraint!r}")
        if cfg.num_candidates < 2:
            raise ValueError("refine.num_candidates must be ≥ 2")
        self.cfg = cfg
        self.feature_stride = feature_stride
        self.noc_stride = noc_stride
        self.use_semantic = cfg.features in ("geo+semantic", "all")
        self.use_photo = cfg.features in ("geo+photo", "all")
        c = 0
        if self.use_semantic:
            self.proj = nn.Conv2d(feature_channels, cfg.semantic_channels, 1)
            c += cfg.semantic_channels
        if self.use_photo:
            c += 3
        self.feat_channels = c
        extra = (2 if cfg.roi_scale_input else 0) + (3 if cfg.residual_input else 0)
        odd = odd_channels(c) + ([2 * (c + 2) + (2 if cfg.roi_scale_input else 0)] if cfg.residual_input else [])
        self.net = RefinementNet(2 * (c + 2) + extra, cfg, odd)

    # -- pieces ------------------------------------------------------------------------------

    def candidates(self, proposals: Proposals) -> tuple[Tensor, Tensor]:
        """``(Δz [N], z_cand [N, D])``."""
        cfg = self.cfg
        step = depth_step(proposals.sigma, cfg.sampling, cfg.lam, cfg.uniform_step, cfg.min_step, cfg.max_step)
        return step, candidate_depths(proposals.depth, step, cfg.num_candidates)

    def geometry(self, noc_map: Tensor, P2: Tensor, proposals: Proposals, z_cand: Tensor,
                 per_image: int | None = None) -> dict[str, Tensor]:
        """ROI pixel positions ``p``, ROI NOC and their projections ``p̂`` at every candidate."""
        cfg = self.cfg
        boxes = proposals.box2d
        p = roi_bin_centres(boxes, cfg.roi_size)  # [N, H, W, 2]
        noc = roi_align(noc_map, boxes, proposals.batch_idx, cfg.roi_size, self.noc_stride, cfg.sampling_ratio,
                        per_image=per_image)
        noc = noc.permute(0, 2, 3, 1)  # [N, H, W, 3]
        P = P2[proposals.batch_idx].to(noc.dtype)
        centres = candidate_centres(proposals.centre_uv, z_cand, P)
        phat = project_noc_candidates(noc, centres, proposals.dims, proposals.ry, P)  # [N, D, H, W, 2]
        return {
            "p": p,
            "phat": phat,
            "p_n": normalise_uv(p, proposals.centre_uv, boxes),
            "phat_n": normalise_uv(phat, proposals.centre_uv, boxes),
            "noc": noc,
            "P": P,
        }

    def sample_features(self, fmap: Tensor, stride: int, proposals: Proposals, geo: dict[str, Tensor],
                        per_image: int | None = None) -> tuple[Tensor, Tensor]:
        """``F(p)`` by ROI align ``[N, C, H, W]`` and ``F(p̂_i)`` ``[N, C, D, H, W]`` (both bilinear, differentiable)."""
        cfg = self.cfg
        fp = roi_align(fmap, proposals.box2d, proposals.batch_idx, cfg.roi_size, stride, cfg.sampling_ratio,
                       per_image=per_image)
        fq = sample_points(fmap, geo["phat"], proposals.batch_idx, stride, per_image=per_image)
        return fp, fq

    # -- forward -----------------------------------------------------------------------------

    def forward(
        self,
        features: Tensor,
        noc_map: Tensor,
        P2: Tensor,
        proposals: Proposals,
        image: Tensor | None = None,
        noc_weight: Tensor | None = None,
        per_image: int | None = None,
    ) -> dict[str, Tensor]:
        """Refine the proposals' depths.

        Args:
            features: ``Tensor[B, C, Hf, Wf]`` detector features at ``feature_stride``.
            noc_map: ``Tensor[B, 3, Hn, Wn]`` predicted NOC at ``noc_stride``.
            P2: ``Tensor[B, 3, 4]`` of the input image.
            proposals: :class:`Proposals` (N in all).
            image: ``Tensor[B, 3, H_in, W_in]`` (needed for the photometric features).
            noc_weight: optional ``Tensor[B, 1, Hn, Wn]`` NOC confidence in [0, 1]: it weights the constraint
                energies and, with ``refine.residual_input``, the alignment score channel.
            per_image: the proposals are image-major, exactly this many per image (the top-K of each
                image): every sampling is one ``grid_sample`` over the batch and the network runs
                unchunked — a static graph (ONNX export), the same values.
        Returns:
            ``step [N]``, ``z_cand [N, D]``, ``depth [N]`` (refined), ``log_sigma [N]`` (of the refined depth, m),
            and ``prob [N, D]`` (network) or ``energy [N, D]`` (constraint modes).
        """
        cfg = self.cfg
        if cfg.detach_geometry:
            proposals = proposals.detach()
            noc_map = noc_map.detach()
        dev = proposals.depth.device.type
        with torch.autocast(dev, enabled=False):  # candidates and geometry in float32 under autocast
            step, z_cand = self.candidates(proposals)
        n = len(proposals)
        out: dict[str, Tensor] = {"step": step, "z_cand": z_cand}
        if cfg.constraint != "none":
            with torch.autocast(dev, enabled=False):
                out["energy"] = self._constraint_energy(_full(features), _full(noc_map), _full(P2), proposals, z_cand,
                                                        noc_weight)  # fmt: skip
            out["depth"] = argmin_depth(out["energy"], z_cand)
            out["log_sigma"] = torch.log(proposals.sigma.clamp(min=1e-3))
            return out
        if n == 0:
            D = cfg.num_candidates
            z = proposals.depth
            return {**out, "prob": z.new_zeros((0, D)), "depth": z.clone(), "log_sigma": z.clone()}
        maps: list[tuple[Tensor, int]] = []
        if self.use_semantic:
            maps.append((self.proj(features), self.feature_stride))
        if self.use_photo:
            if image is None:
                raise ValueError("refine.features includes 'photo' but no image was given")
            maps.append((image, 1))
        chunk = cfg.chunk_size if cfg.chunk_size > 0 and per_image is None else n
        logits_all, scale_all = [], []
        for start in range(0, n, chunk):
            sub = proposals[start : start + chunk]
            with torch.autocast(dev, enabled=False):
                geo = self.geometry(_full(noc_map), _full(P2), sub, z_cand[start : start + chunk], per_image)
            fps, fqs = [], []
            for fmap, stride in maps:
                fp, fq = self.sample_features(fmap, stride, sub, geo, per_image)
                fps.append(fp)
                fqs.append(fq)
            feat_p = torch.cat(fps, 1) if fps else None
            feat_q = torch.cat(fqs, 1) if fqs else None
            volume = assemble_cost_volume(feat_p, feat_q, geo["p_n"], geo["phat_n"])
            if cfg.roi_scale_input:
                volume = torch.cat([volume, roi_scale_channels(sub.box2d, self.noc_stride, volume)], dim=1)
            if cfg.residual_input:
                w = self._roi_weight(noc_weight, sub, per_image)
                res = step_residual(geo["p_n"], geo["phat_n"], step[start : start + chunk], sub.depth, cfg.num_candidates, w)
                volume = torch.cat([volume, res.to(volume.dtype)], dim=1)
            logits, log_scale = self.net(volume)
            logits_all.append(logits)
            scale_all.append(log_scale)
        logits = _full(torch.cat(logits_all))
        prob = logits.softmax(dim=1)
        offsets = candidate_offsets(cfg.num_candidates, step)
        delta = (step[:, None] * prob * offsets[None]).sum(dim=1)  # Σ_i Δz·σ_i·(i − D/2)
        out["prob"] = prob
        out["depth"] = proposals.depth + delta
        out["log_sigma"] = torch.log(step.clamp(min=1e-6)) + _full(torch.cat(scale_all))
        return out

    def _roi_weight(self, noc_weight: Tensor | None, props: Proposals, per_image: int | None) -> Tensor | None:
        """The ROI-aligned NOC confidence ``[N, H, W]`` (None without one)."""
        if noc_weight is None:
            return None
        w = roi_align(noc_weight.float(), props.box2d, props.batch_idx, self.cfg.roi_size, self.noc_stride,
                      self.cfg.sampling_ratio, per_image=per_image)  # fmt: skip
        return w[:, 0]

    def _constraint_energy(
        self,
        features: Tensor,
        noc_map: Tensor,
        P2: Tensor,
        proposals: Proposals,
        z_cand: Tensor,
        noc_weight: Tensor | None,
    ) -> Tensor:
        cfg = self.cfg
        P = P2[proposals.batch_idx].to(z_cand.dtype)
        if cfg.constraint == "sparse-geo":
            return sparse_box_energy(proposals, z_cand, P)
        geo = self.geometry(noc_map, P2, proposals, z_cand)
        weight = None
        if noc_weight is not None:
            weight = roi_align(noc_weight, proposals.box2d, proposals.batch_idx, cfg.roi_size, self.noc_stride)[:, 0]
        energy = geometric_energy(geo["p_n"], geo["phat_n"], weight)
        if cfg.constraint == "jsg-constraint":
            fp, fq = self.sample_features(features, self.feature_stride, proposals, geo)
            energy = energy + cfg.jsg_semantic_weight * semantic_energy(fp, fq, weight)
        return energy
