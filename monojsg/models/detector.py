"""The stage-1 proposal detector: CenterNet on DLA-34 with depth uncertainty and a dense NOC branch."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from monojsg.geometry import KittiObjects

from .config import ModelConfig
from .decode import decode_proposals, proposals_to_kitti
from .dla import DLASeg, load_pretrained_dla
from .heads import CenterNetHeads
from .losses import focal_loss, gather_at, laplacian_depth_loss, masked_mean, multibin_loss, noc_losses, object_cells

#: Parameter-name prefixes of the stage-1 detector (``model.freeze_detector`` freezes these).
DETECTOR_PREFIXES: tuple[str, ...] = ("backbone.", "heads.")

#: Depth-logit clamp: depth = exp(−x) = 1/sigmoid(x) − 1 stays within [exp(−6), exp(10)] ⊃ [0.0025 m, 400 m].
_DEPTH_LOGIT_RANGE = (-6.0, 10.0)


class CenterNet3D(nn.Module):
    """Monocular 3D CenterNet (MonoJSG's proposal stage).

    ``forward(batch) -> dict`` with (``B`` images, stride-4 maps ``h × w``):

    - ``features`` ``Tensor[B, 64, h, w]`` — the neck's last-layer features (used by the refinement);
    - ``heatmap`` ``[B, C, h, w]`` logits; ``offset_3d``, ``size_2d``, ``offset_2d`` ``[B, 2, h, w]``;
    - ``depth`` ``[B, 1, h, w]`` metres (camera z of the gravity centre), ``log_sigma_z`` ``[B, 1, h, w]``
      (clamped to ``loss.log_sigma_min/max``);
    - ``dims`` ``[B, 3, h, w]`` log-ratio to the class mean (h, w, l); ``heading`` ``[B, 2·bins, h, w]``;
    - ``noc`` ``[B, 3, h, w]``, ``noc_log_scale`` ``[B, 1, h, w]`` (when ``heads.noc_uncertainty``).
    """

    detector_prefixes = DETECTOR_PREFIXES

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.down_ratio != 4:
            raise ValueError("the DLA-up neck produces stride-4 features; model.down_ratio must be 4")
        self.backbone = DLASeg(cfg.backbone.levels, cfg.backbone.channels)
        self.heads = CenterNetHeads(self.backbone.out_channels, len(cfg.classes), cfg.heads)
        self.register_buffer("mean_dims", torch.tensor(cfg.mean_dims_table(), dtype=torch.float32), persistent=False)

    @property
    def feature_channels(self) -> int:
        return self.backbone.out_channels

    def load_backbone_pretrained(self, state: dict[str, Tensor], source: str = "state dict") -> dict[str, list[str]]:
        """ImageNet DLA weights (published naming) into the backbone; see :func:`load_pretrained_dla`."""
        return load_pretrained_dla(self.backbone.base, state, source)

    def forward(self, batch: dict) -> dict[str, Tensor]:
        feats = self.backbone(batch["image"])
        raw = self.heads(feats)
        lo, hi = self.cfg.loss.log_sigma_min, self.cfg.loss.log_sigma_max
        out = {
            "features": feats,
            "heatmap": raw["heatmap"],
            "offset_3d": raw["offset_3d"],
            "size_2d": raw["size_2d"],
            "offset_2d": raw["offset_2d"],
            "depth": torch.exp(-raw["depth"].clamp(*_DEPTH_LOGIT_RANGE)),
            "log_sigma_z": raw["depth_logstd"].clamp(lo, hi),
            "dims": raw["dims"],
            "noc": raw["noc"][:, :3],
        }
        if "heading" in raw:
            out["heading"] = raw["heading"]
        if self.cfg.heads.noc_uncertainty:
            out["noc_log_scale"] = raw["noc"][:, 3:4]
        return out

    # ------------------------------------------------------------------ losses
    def loss(self, outputs: dict[str, Tensor], batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """Stage-1 losses: ``(total, {name: weighted term})``; names match ``ModelConfig.loss`` fields."""
        lc = self.cfg.loss
        mask = batch["mask"].bool()
        idx = batch["indices"]
        m = mask.unsqueeze(-1)

        def at(name: str) -> Tensor:
            return gather_at(outputs[name].float(), idx)

        terms: dict[str, Tensor] = {}
        terms["heatmap"] = focal_loss(outputs["heatmap"], batch["heatmap"], lc.focal_alpha, lc.focal_beta)
        terms["offset_3d"] = masked_mean((at("offset_3d") - batch["offset_3d"]).abs(), m)
        terms["size_2d"] = masked_mean((at("size_2d") - batch["size_2d"]).abs(), m)
        terms["offset_2d"] = masked_mean((at("offset_2d") - batch["offset_2d"]).abs(), m)
        depth = at("depth")[..., 0]
        log_sigma = at("log_sigma_z")[..., 0]
        terms["depth"] = masked_mean(laplacian_depth_loss(depth, log_sigma, batch["depth"].float()), mask)
        cls = batch["cls_ids"].clamp(0, len(self.cfg.classes) - 1)
        mean = self.mean_dims[cls]  # [B, K, 3]
        dims_target = torch.log(batch["dims"].float().clamp(min=1e-3) / mean)
        terms["dims"] = masked_mean((at("dims") - dims_target).abs(), m)
        if self.cfg.heads.heading_roi:
            terms["heading_cls"], terms["heading_res"] = self._heading_roi_loss(batch)
        else:
            terms["heading_cls"], terms["heading_res"] = self._heading_loss(outputs["heading"].float(), batch)
        noc_lidar, noc_reproj = noc_losses(
            outputs["noc"].float(),
            outputs["noc_log_scale"].float() if "noc_log_scale" in outputs else None,
            batch,
            (lc.log_sigma_min, lc.log_sigma_max),
        )
        terms["noc"] = noc_lidar
        terms["noc_reproj"] = noc_reproj
        weighted = {name: getattr(lc, name) * value for name, value in terms.items()}
        total = torch.stack(list(weighted.values())).sum()
        # Logged only: mean absolute depth error at the GT centres (m).
        weighted["depth_abs_err_m"] = masked_mean((depth - batch["depth"].float()).abs(), mask).detach()
        return total, weighted

    def _heading_loss(self, heading_map: Tensor, batch: dict) -> tuple[Tensor, Tensor]:
        """MonoDLE multi-bin heading loss: ``(cross-entropy, L1 on the GT bin's residual)``.

        At the centre cells, plus (``loss.heading_dense``) at every other visible-mask cell of the
        object (``fg_obj``; a cell that is some object's centre keeps that object's target), all
        cells weighted alike. Targets are the object's ``heading_bin`` /
        ``heading_res`` (alpha of the box centre) wherever the cell lies on the object.
        """
        mask = batch["mask"].bool()
        hbin, hres = batch["heading_bin"], batch["heading_res"]
        logits = gather_at(heading_map, batch["indices"])[mask]  # [N, 2·nb]
        tbin, tres = hbin[mask], hres[mask]
        if self.cfg.loss.heading_dense and "fg_obj" in batch:
            h, w = heading_map.shape[-2:]
            bi, yi, xi, oi = object_cells(batch["fg_obj"], mask, (h, w))
            # a centre cell keeps its own object's target (it may lie on a nearer object's mask)
            centre = torch.zeros(mask.shape[0], h * w, dtype=torch.bool, device=mask.device)
            bm, km = torch.nonzero(mask, as_tuple=True)
            centre[bm, batch["indices"][bm, km].clamp(0, h * w - 1)] = True
            keep = ~centre[bi, yi * w + xi]
            bi, yi, xi, oi = bi[keep], yi[keep], xi[keep], oi[keep]
            logits = torch.cat([logits, heading_map[bi, :, yi, xi]])
            tbin, tres = torch.cat([tbin, hbin[bi, oi]]), torch.cat([tres, hres[bi, oi]])
        if logits.shape[0] == 0:
            zero = heading_map.sum() * 0.0
            return zero, zero
        return multibin_loss(logits, tbin, tres)

    def _heading_roi_loss(self, batch: dict) -> tuple[Tensor, Tensor]:
        """The multi-bin loss of :class:`RoiHeadingHead` on crops of the GT 2D boxes (jittered in training)."""
        mask = batch["mask"].bool()
        bi, ki = torch.nonzero(mask, as_tuple=True)
        boxes = batch["boxes2d"].float()[bi, ki]
        if self.training and self.cfg.heads.heading_roi_jitter > 0 and boxes.shape[0]:
            wh = (boxes[:, 2:] - boxes[:, :2]).clamp(min=1.0).repeat(1, 2)
            boxes = boxes + (torch.rand_like(boxes) * 2 - 1) * self.cfg.heads.heading_roi_jitter * wh
        logits = self.heads.heading_roi(batch["image"], boxes, bi)
        if logits.shape[0] == 0:
            zero = sum(p.sum() for p in self.heads.heading_roi.parameters()) * 0.0
            return zero, zero
        return multibin_loss(logits, batch["heading_bin"][bi, ki], batch["heading_res"][bi, ki])

    # ------------------------------------------------------------------ inference
    def decode(self, outputs: dict[str, Tensor], batch: dict, k: int | None = None) -> dict[str, Tensor]:
        """:func:`~monojsg.models.decode.decode_proposals` with this model's heading source."""
        heading_fn = None
        if self.cfg.heads.heading_roi:
            image = batch["image"]

            def heading_fn(box2d: Tensor) -> Tensor:
                b, kk = box2d.shape[:2]
                bidx = torch.arange(b, device=box2d.device).repeat_interleave(kk)
                return self.heads.heading_roi(image, box2d.reshape(b * kk, 4), bidx, per_image=kk).reshape(b, kk, -1)

        return decode_proposals(outputs, batch, self.cfg, k=k, heading_fn=heading_fn)

    @torch.no_grad()
    def predict(self, batch: dict, outputs: dict[str, Tensor] | None = None) -> list[KittiObjects]:
        """Per-image detections in the **original** image coordinates (see :mod:`monojsg.models.decode`)."""
        if outputs is None:
            outputs = self.forward(batch)
        proposals = self.decode(outputs, batch)
        return proposals_to_kitti(proposals, batch, self.cfg.classes, self.cfg.decode.score_threshold)
