"""Heading from an image crop of the 2D box (MultiBin on the crop, as in Deep3DBox).

Mousavian et al., *3D Bounding Box Estimation Using Deep Learning and Geometry* (CVPR 2017) predict
the observation angle alpha of an object from a crop of its 2D box: the crop normalises the object's
scale, so a small network learns the local orientation quickly. Here the crop is ROI-aligned from
the (normalised) input image with :func:`~monojsg.models.roi.roi_align` and fed to a small CNN that
outputs the same MonoDLE 12-bin encoding (bin logits, then in-bin residuals) as the dense head.

Why it exists: trained from scratch on the synthetic default (CPU, a few thousand iterations), the
centre-cell heading head stays at chance (cross-entropy ≈ ln 12), and a probe finds no heading
information in the stride-4 features; a CNN on 32×64 crops of the same images reaches ≈ 63 % bin
accuracy (87 % within one bin) on val cars after a minute of training (``docs/training.md``).
``model.heads.heading_roi`` switches it on; it lives under ``heads.`` (frozen with the detector).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .roi import roi_align

#: Crop size (H, W) of the heading ROI: 2:1, the aspect of a car seen from the side.
DEFAULT_HEADING_ROI_SIZE: tuple[int, int] = (32, 64)


def _block(c_in: int, c_out: int, pool: bool) -> list[nn.Module]:
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]
    return layers + ([nn.MaxPool2d(2)] if pool else [])


class RoiHeadingHead(nn.Module):
    """``forward(image, boxes, batch_idx) -> Tensor[N, 2·bins]`` (MonoDLE multi-bin encoding of alpha).

    Args:
        num_bins: heading bins (12, MonoDLE). roi_size: crop ``(H, W)``. channels: conv widths.
    """

    def __init__(self, num_bins: int, roi_size: tuple[int, int] = DEFAULT_HEADING_ROI_SIZE, channels: tuple[int, int, int] = (32, 64, 64)):
        super().__init__()
        self.num_bins = num_bins
        self.roi_size = (int(roi_size[0]), int(roi_size[1]))
        c1, c2, c3 = channels
        self.features = nn.Sequential(*_block(3, c1, True), *_block(c1, c2, True), *_block(c2, c3, False), nn.AdaptiveAvgPool2d((2, 4)))
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c3 * 8, 128), nn.ReLU(inplace=True), nn.Linear(128, 2 * num_bins))

    def forward(self, image: Tensor, boxes: Tensor, batch_idx: Tensor, per_image: int | None = None) -> Tensor:
        """``image [B, 3, H, W]`` (input image), ``boxes [N, 4]`` (x1, y1, x2, y2 input px), ``batch_idx [N]``;
        ``per_image``: image-major layout with that many boxes per image (:func:`~monojsg.models.roi.sample_points`)."""
        if boxes.shape[0] == 0:
            return image.new_zeros((0, 2 * self.num_bins))
        h, w = image.shape[-2:]
        x1 = boxes[:, 0].clamp(0, w - 2)
        y1 = boxes[:, 1].clamp(0, h - 2)
        x2 = torch.maximum(boxes[:, 2].clamp(max=w - 1), x1 + 2)
        y2 = torch.maximum(boxes[:, 3].clamp(max=h - 1), y1 + 2)
        crops = roi_align(image.float(), torch.stack([x1, y1, x2, y2], -1), batch_idx, self.roi_size, stride=1, sampling_ratio=2,
                          per_image=per_image)
        return self.fc(self.features(crops))
