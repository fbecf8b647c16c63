"""MonoJSG: the proposal detector plus the cost-volume depth refinement (stage 2).

:class:`MonoJSG` *is* a :class:`~monojsg.models.detector.CenterNet3D` (same parameter names, so a
stage-1 checkpoint loads as is and ``freeze_detector`` freezes exactly the detector) with a
:class:`~monojsg.models.refine.DepthRefiner` under ``refiner.``.

- ``forward(batch)``: the detector's outputs plus ``refine_*`` tensors for the proposals — the
  top-K detections (training and inference) and, in training, jittered GT boxes (positives).
- ``loss(outputs, batch)``: all stage-1 terms plus ``refine`` (the Laplacian loss on ẑ_refine over
  the proposals whose best 2D IoU with a GT of their image is ≥ ``refine.iou_threshold``).
- ``predict(batch, outputs)``: KITTI objects in the original image, with the refined depth for the
  top-K proposals (the rest keep the detector's depth); ``predict(..., refine=False)`` is the
  detector alone on the same forward pass.

``MonoJSG(cfg, test_time_inputs=[...])`` plugs controlled inputs of the diagnostics into the
refinement (:mod:`monojsg.models.refine_inputs`); the method has none.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor

from monojsg.geometry import KittiObjects, alpha_to_ry, bottom_centre, unproject

from .config import ModelConfig
from .cost_volume import Proposals, depth_step
from .decode import proposals_to_kitti
from .detector import CenterNet3D
from .losses import gather_at, laplacian_depth_loss, noc_l1
from .matching import match_proposals
from .refine import DepthRefiner
from .refine_inputs import InputHook, RefineInputs, check_test_time_inputs

#: Keys of ``forward``'s output that carry the refinement (all ``Tensor[N, ...]`` over the proposals).
REFINE_KEYS = (
    "refine_depth", "refine_log_sigma", "refine_prior_depth", "refine_step", "refine_batch_idx",
    "refine_box2d", "refine_is_detection", "refine_slot", "refine_target", "refine_valid",
)


def detection_proposals(dec: dict[str, Tensor], top_k: int, score_threshold: float | None = 0.0) -> tuple[Proposals, Tensor]:
    """The first ``top_k`` decoded detections of each image (score > ``score_threshold``) as :class:`Proposals`.

    Args:
        dec: :meth:`CenterNet3D.decode` output (``Tensor[B, k, ...]`` per key, sorted by score).
        score_threshold: ``None`` keeps all ``top_k`` of every image (image-major, ``min(top_k, k)`` each:
            the static layout of the ONNX export).
    Returns:
        the proposals (N in all) and their slot ``b·k + j`` in the flattened decode output ``Tensor[N]``.
    """
    k = dec["score"].shape[1]
    kk = min(top_k, k)
    B = dec["score"].shape[0]
    bidx = torch.arange(B, device=dec["score"].device)[:, None].expand(B, kk)
    sel = None if score_threshold is None else (dec["score"][:, :kk] > score_threshold).reshape(-1)

    def flat(name: str) -> Tensor:
        v = dec[name][:, :kk]
        v = v.reshape(B * kk, *v.shape[2:])
        return v if sel is None else v[sel]

    props = Proposals(
        batch_idx=bidx.reshape(-1) if sel is None else bidx.reshape(-1)[sel],
        box2d=flat("box2d"),
        centre_uv=flat("center_3d"),
        depth=flat("depth"),
        sigma=torch.exp(flat("log_sigma_z")),
        dims=flat("dims"),
        ry=flat("rotation_y"),
        cls=flat("cls"),
        score=flat("score"),
    )
    slot = bidx.reshape(-1) * k + torch.arange(kk, device=bidx.device).repeat(B)
    return props, (slot if sel is None else slot[sel])


def with_depth(dec: dict[str, Tensor], depth: Tensor, P2: Tensor) -> dict[str, Tensor]:
    """The decode dict with ``depth [B, k]`` replaced (e.g. by the refined depth).

    The gravity centre is unprojected from the same projected centre, ``rotation_y`` recomputed from
    the predicted alpha, the bottom centre from the decoded dims; class, dims and 2D box are kept.
    """
    B, k = depth.shape
    P = P2.float().to(depth.device)[:, None].expand(B, k, 3, 4)
    centre = unproject(dec["center_3d"], depth, P)
    return {**dec, "depth": depth, "rotation_y": alpha_to_ry(dec["alpha"], centre[..., 0], centre[..., 2]),
            "location": bottom_centre(centre, dec["dims"])}  # fmt: skip


class MonoJSG(CenterNet3D):
    """The full MonoJSG model (``build_model(cfg)`` with ``cfg.refine.enabled``)."""

    def __init__(self, cfg: ModelConfig, test_time_inputs: Iterable[InputHook] = ()) -> None:
        super().__init__(cfg)
        #: the controlled inputs applied before the cost volume, in order (:mod:`monojsg.models.refine_inputs`)
        self.test_time_inputs = check_test_time_inputs(test_time_inputs)
        requested = cfg.refine.test_time_settings()
        if requested and not self.test_time_inputs:
            raise ValueError(
                f"model.refine {requested} asks for test-time inputs of the diagnostics, and none is plugged in: "
                "build the model with test_time_inputs=monojsg.diagnostics.test_time.from_config(cfg.refine) "
                "(the monojsg commands do)"
            )
        self.refiner = DepthRefiner(cfg.refine, self.feature_channels, feature_stride=cfg.down_ratio, noc_stride=cfg.down_ratio)

    # ------------------------------------------------------------------ proposals
    def _detections(self, out: dict[str, Tensor], batch: dict) -> tuple[dict[str, Tensor], Proposals]:
        """Top-K decoded detections (input frame), as the decode dict and flattened :class:`Proposals`."""
        rc = self.cfg.refine
        k = max(self.cfg.decode.max_detections, rc.top_k)
        dec = self.decode(out, batch, k=k)
        props, slot = detection_proposals(dec, rc.top_k, rc.score_threshold)
        dec["_refine_slot"] = slot
        return dec, props

    def _gt_proposals(self, out: dict[str, Tensor], batch: dict) -> Proposals:
        """Jittered GT boxes (positives), with the detector's σ_z at the GT centre cell (detached)."""
        rc = self.cfg.refine
        mask = batch["mask"].bool()
        bidx = torch.nonzero(mask, as_tuple=True)
        sigma = torch.exp(gather_at(out["log_sigma_z"].detach().float(), batch["indices"])[..., 0])[bidx]
        boxes3d = batch["boxes3d"].float()[bidx]
        dims = batch["dims"].float()[bidx]
        n = dims.shape[0]
        dev = dims.device

        def u(*shape: int) -> Tensor:
            return torch.rand(*shape, device=dev) * 2 - 1

        step = depth_step(sigma, rc.sampling, rc.lam, rc.uniform_step, rc.min_step, rc.max_step)
        depth = batch["depth"].float()[bidx] + u(n) * rc.jitter_depth * (rc.num_candidates / 2) * step
        box = batch["boxes2d"].float()[bidx]
        wh = (box[:, 2:] - box[:, :2]).clamp(min=1.0).repeat(1, 2)
        return Proposals(
            batch_idx=bidx[0],
            box2d=box + u(n, 4) * rc.jitter_box * wh,
            centre_uv=batch["center_3d"].float()[bidx] + u(n, 2) * rc.jitter_uv_px,
            depth=depth,
            sigma=sigma,
            dims=dims * (1 + u(n, 3) * rc.jitter_dims),
            ry=boxes3d[:, 6] + u(n) * rc.jitter_yaw,
            cls=batch["cls_ids"][bidx],
            score=torch.ones(n, device=dev),
        )

    def _match(self, props: Proposals, batch: dict) -> tuple[Tensor, Tensor, Tensor]:
        """Each proposal's best-IoU GT in its image: ``(gt slot [N] (−1: none), depth target [N], valid [N])``.

        ``valid`` is best 2D IoU ≥ ``refine.iou_threshold`` (:func:`~monojsg.models.matching.match_proposals`).
        """
        gi, _, valid = match_proposals(props.box2d.detach(), props.batch_idx, batch["boxes2d"], batch["mask"],
                                       self.cfg.refine.iou_threshold)  # fmt: skip
        target = batch["depth"][props.batch_idx, gi.clamp(min=0)].to(props.depth.dtype)
        return gi, torch.where(gi >= 0, target, torch.zeros_like(target)), valid

    # ------------------------------------------------------------------ forward / loss
    def forward(self, batch: dict) -> dict[str, Tensor]:
        out = super().forward(batch)
        dec, props = self._detections(out, batch)
        n_det = len(props)
        if self.training and self.cfg.refine.gt_jitter and "mask" in batch:
            props = Proposals.cat([props, self._gt_proposals(out, batch)])
        matched = self._match(props, batch) if "mask" in batch and "boxes2d" in batch else None
        inputs = RefineInputs(props, out["noc"], None, *((matched[0], matched[2]) if matched is not None else (None, None)))
        for hook in self.test_time_inputs:  # the diagnostics' controlled inputs (none for the method)
            inputs = hook(inputs, batch)
        props, noc, noc_weight = inputs.proposals, inputs.noc, inputs.noc_weight
        if "noc_map" in batch and "mask" in batch:  # NOC quality at the lidar cells (logged; the curve's x axis)
            out["refine_noc_l1"] = torch.stack(noc_l1(noc.detach(), batch))
            out["head_noc_l1"] = torch.stack(noc_l1(out["noc"].detach(), batch))
        ref = self.refiner(out["features"], noc, batch["P2"].float(), props, image=batch["image"], noc_weight=noc_weight)
        out["refine_depth"] = ref["depth"]
        out["refine_log_sigma"] = ref["log_sigma"]
        out["refine_prior_depth"] = props.depth.detach()
        out["refine_step"] = ref["step"]
        out["refine_batch_idx"] = props.batch_idx
        out["refine_box2d"] = props.box2d.detach()
        out["refine_is_detection"] = torch.arange(len(props), device=props.depth.device) < n_det
        out["refine_slot"] = dec["_refine_slot"]
        if matched is not None:
            _, target, valid = matched
            out["refine_target"] = target
            out["refine_valid"] = valid
        return out

    def loss(self, outputs: dict[str, Tensor], batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """Stage-1 terms plus ``refine`` = ``refine.loss_weight`` × mean Laplacian loss on ẑ_refine (positives)."""
        total, terms = super().loss(outputs, batch)
        if "refine_target" not in outputs:
            raise KeyError("MonoJSG.loss needs a batch with GT (mask, boxes2d, depth) in forward")
        target, valid = outputs["refine_target"], outputs["refine_valid"]
        depth = outputs["refine_depth"]
        lc = self.cfg.loss
        log_sigma = outputs["refine_log_sigma"].clamp(lc.log_sigma_min, lc.log_sigma_max)
        v = valid.to(depth.dtype)
        num = v.sum().clamp(min=1.0)
        per = laplacian_depth_loss(depth, log_sigma, target)
        refine = self.cfg.refine.loss_weight * (per * v).sum() / num
        total = total + refine
        terms["refine"] = refine
        with torch.no_grad():
            det = outputs["refine_is_detection"] & valid
            if det.any():
                terms["refine_det_abs_err_m"] = (depth[det] - target[det]).abs().mean()
                terms["refine_det_prior_abs_err_m"] = (outputs["refine_prior_depth"][det] - target[det]).abs().mean()
            if valid.any():
                terms["refine_abs_err_m"] = ((depth - target).abs() * v).sum() / num
                terms["refine_prior_abs_err_m"] = ((outputs["refine_prior_depth"] - target).abs() * v).sum() / num
            terms["refine_positives"] = v.sum()
            if "refine_noc_l1" in outputs:  # mean |NOC − lidar| of the cost volume's map and of the head's
                for key in ("refine_noc_l1", "head_noc_l1"):
                    s, c = outputs[key]
                    terms[key] = s / c.clamp(min=1.0)
        return total, terms

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict(self, batch: dict, outputs: dict[str, Tensor] | None = None, refine: bool = True) -> list[KittiObjects]:
        """Per-image KITTI objects in the original image; the top-K get the refined depth unless ``refine=False``."""
        if outputs is None:
            outputs = self.forward(batch)
        k = max(self.cfg.decode.max_detections, self.cfg.refine.top_k)
        dec = self.decode(outputs, batch, k=k)
        if refine:
            det = outputs["refine_is_detection"]
            slots = outputs["refine_slot"]
            B = dec["depth"].shape[0]
            depth = dec["depth"].reshape(B * k).clone()
            depth[slots] = outputs["refine_depth"][det].to(depth.dtype)
            dec = with_depth(dec, depth.reshape(B, k), batch["P2"])
        return proposals_to_kitti(dec, batch, self.cfg.classes, self.cfg.decode.score_threshold)
