"""CenterNet-style prediction heads on the stride-4 feature map.

Every head is 3×3 conv → ReLU → 1×1 conv (CenterNet). Raw outputs, channel counts and how they are
decoded (the decoding is in :mod:`monojsg.models.decode` and the losses, not here):

============  ==========  =============================================================
head          channels    meaning
============  ==========  =============================================================
heatmap       C           class centre logits (sigmoid); bias −2.19
offset_3d     2           sub-cell offset of the projected 3D gravity centre
size_2d       2           2D box (w, h) in stride-4 units
offset_2d     2           2D box centre − integer peak, stride-4 units
depth         1           z = 1/sigmoid(x) − 1 (CenterNet inverse sigmoid)
depth_logstd  1           log σ_z of the Laplacian depth likelihood
dims          3           log(dims / class mean), (h, w, l)
heading       2·bins      bin logits then in-bin residuals (MonoDLE, 12 bins over alpha); with
                          ``heading_roi`` a :class:`RoiHeadingHead` on 2D-box crops instead
noc           3 (+1)      NOC (x along length, y along height, z along width) (+ log-scale of
                          the reprojection error when ``noc_uncertainty``)
============  ==========  =============================================================
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import HeadConfig
from .heading_roi import RoiHeadingHead


class _Head(nn.Sequential):
    """3×3 conv → ReLU → 1×1 conv whose output conv runs in float32 under autocast.

    The regressed quantities (depth logit, offsets, dims, NOC) then keep float32 resolution: in bf16
    a depth logit near −3.7 (40 m) has a step of 1/64, i.e. 1.6 % of the depth. The hidden 3×3 conv,
    which holds the cost, stays in the autocast dtype. Parameter names are those of the plain
    ``nn.Sequential`` (``0.weight``, ``2.weight``), so older checkpoints load unchanged.
    """

    def forward(self, x: Tensor) -> Tensor:
        h = self[1](self[0](x))
        if torch.is_autocast_enabled(h.device.type):
            with torch.autocast(h.device.type, enabled=False):
                return self[2](h.float())
        return self[2](h)


def _head(in_ch: int, mid: int, out_ch: int, bias: float = 0.0, out_std: float = 0.001) -> nn.Sequential:
    """3×3 conv → ReLU → 1×1 conv. The hidden conv is Kaiming-initialised and only the output conv
    gets CenterNet's N(0, 0.001): with CenterNet's small init on *both* convs the hidden ReLUs die
    within a few hundred AdamW steps at the paper's learning rate, and the head then outputs a constant
    (observed for the heading head on the synthetic default)."""
    head = _Head(nn.Conv2d(in_ch, mid, 3, padding=1, bias=True), nn.ReLU(inplace=True), nn.Conv2d(mid, out_ch, 1))
    nn.init.kaiming_normal_(head[0].weight, nonlinearity="relu")
    nn.init.zeros_(head[0].bias)
    nn.init.normal_(head[-1].weight, std=out_std)
    nn.init.constant_(head[-1].bias, bias)
    return head


class CenterNetHeads(nn.Module):
    """All stage-1 heads; ``forward(features) -> dict[name, Tensor[B, ch, H/4, W/4]]``."""

    def __init__(self, in_channels: int, num_classes: int, cfg: HeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        mid = cfg.head_conv
        self.heatmap = _head(in_channels, mid, num_classes, bias=cfg.heatmap_bias)
        self.offset_3d = _head(in_channels, mid, 2)
        self.size_2d = _head(in_channels, mid, 2)
        self.offset_2d = _head(in_channels, mid, 2)
        # Depth: bias so that the initial depth 1/sigmoid(b) − 1 ≈ 20 m, a mid-range KITTI depth.
        self.depth = _head(in_channels, mid, 1, bias=-3.0)
        self.depth_logstd = _head(in_channels, mid, 1)
        self.dims = _head(in_channels, mid, 3)
        if cfg.heading_roi:  # heading from 2D-box crops of the image (called by the detector, not here)
            self.heading_roi = RoiHeadingHead(cfg.num_heading_bins, cfg.heading_roi_size)
        else:
            self.heading = _head(in_channels, mid, 2 * cfg.num_heading_bins)
        self.noc = _head(in_channels, mid, 4 if cfg.noc_uncertainty else 3)
        self.names = ["heatmap", "offset_3d", "size_2d", "offset_2d", "depth", "depth_logstd", "dims", "heading", "noc"]
        if cfg.heading_roi:
            self.names.remove("heading")

    def forward(self, features: Tensor) -> dict[str, Tensor]:
        return {name: getattr(self, name)(features) for name in self.names}
