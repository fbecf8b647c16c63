"""The whole model as one static graph for ONNX: detector, decoding, cost volume, refinement.

:class:`ExportableMonoJSG` wraps a trained :class:`~monojsg.models.detector.CenterNet3D` or
:class:`~monojsg.models.monojsg_model.MonoJSG` as ``forward(image, P2) -> tuple of tensors``:

- inputs: ``image`` ``Float[B, 3, H, W]`` — the loader's normalised input image (resized and padded
  to ``data.loader.input_size``, ImageNet mean / std, ``monojsg.datasets``) — and ``P2``
  ``Float[B, 3, 4]`` of that input image;
- **decoding is inside the graph**: 3×3 max-pool peaks, top-K over all classes, each peak's 3D box in
  the input camera frame; with the refinement, the first ``refine.top_k`` proposals of every image
  go through ROI align (``grid_sample``), the candidate grid, the joint cost volume, the refinement
  network and the soft-argmax, and their depth, ``rotation_y`` and bottom centre are replaced
  (as :meth:`MonoJSG.predict`; proposals at or below ``refine.score_threshold`` keep the prior);
- **outside the graph** (numpy, :func:`outputs_to_kitti`): the map back to the original image
  (inverse of the resize / pad / flip affine) and the score threshold — the per-image box counts
  differ, which a static graph does not express.

Outputs (:data:`OUTPUT_NAMES`, all ``[B, k, ...]`` with ``k = max(decode.max_detections, refine.top_k)``
sorted by score): ``score``, ``heat_score``, ``cls`` (int64), ``indices`` (flat peak cell, int64),
``box2d`` (input px), ``center_3d`` (input px), ``dims`` (h, w, l), ``alpha``, ``rotation_y``,
``location`` (bottom centre, input camera frame), ``depth`` (refined) and ``prior_depth`` (the
detector's). The batch size and the input size are fixed at export time.

Every sampling step uses the ``per_image`` layout of :func:`~monojsg.models.roi.sample_points`
(one ``grid_sample`` over the batch), so the graph has no data-dependent control flow.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from monojsg.geometry import KittiObjects

from .decode import proposals_to_kitti
from .detector import CenterNet3D

#: Output tensors of the exported graph, in order.
OUTPUT_NAMES: tuple[str, ...] = ("score", "heat_score", "cls", "indices", "box2d", "center_3d", "dims", "alpha",
                                 "rotation_y", "location", "depth", "prior_depth")  # fmt: skip
#: Inputs of the exported graph.
INPUT_NAMES: tuple[str, ...] = ("image", "P2")
#: ONNX opset of the export (``grid_sample`` needs ≥ 16; tested with onnxruntime 1.32).
DEFAULT_OPSET = 17


class ExportableMonoJSG(nn.Module):
    """``forward(image [B, 3, H, W], P2 [B, 3, 4]) -> tuple`` of :data:`OUTPUT_NAMES` (see the module doc).

    Args:
        model: a detector or MonoJSG in eval mode (``model.cfg`` its :class:`ModelConfig`).
        refine: run the refinement (MonoJSG only; ``False`` gives the detector alone).
    """

    def __init__(self, model: CenterNet3D, refine: bool = True) -> None:
        super().__init__()
        self.model = model
        self.refine = bool(refine and hasattr(model, "refiner"))
        if self.refine:
            rc = model.cfg.refine
            if rc.constraint != "none":
                raise ValueError(f"refine.constraint={rc.constraint!r}: only the learned refinement is exported")
            if rc.test_time_settings() or getattr(model, "test_time_inputs", ()):
                raise ValueError(f"model.refine {rc.test_time_settings()} are diagnostics (test-time inputs that read lidar "
                                 "or labels); export takes the method's own NOC and boxes")

    @property
    def num_detections(self) -> int:
        cfg = self.model.cfg
        return max(cfg.decode.max_detections, cfg.refine.top_k) if self.refine else cfg.decode.max_detections

    def forward(self, image: Tensor, P2: Tensor) -> tuple[Tensor, ...]:
        from .monojsg_model import detection_proposals, with_depth

        m = self.model
        batch = {"image": image, "P2": P2}
        out = CenterNet3D.forward(m, batch)
        k = self.num_detections
        dec = m.decode(out, batch, k=k)
        prior = dec["depth"]
        if self.refine:
            rc = m.cfg.refine
            kk = min(rc.top_k, dec["score"].shape[1])
            props, _ = detection_proposals(dec, kk, score_threshold=None)
            ref = m.refiner(out["features"], out["noc"], P2.float(), props, image=image, per_image=kk)
            refined = ref["depth"].reshape(-1, kk)
            refined = torch.where(dec["score"][:, :kk] > rc.score_threshold, refined, prior[:, :kk])
            dec = with_depth(dec, torch.cat([refined, prior[:, kk:]], dim=1), P2)
        dec["prior_depth"] = prior
        return tuple(dec[name] for name in OUTPUT_NAMES)


def export_onnx(
    model: CenterNet3D,
    path: str | Path,
    input_size: tuple[int, int],
    batch_size: int = 1,
    refine: bool = True,
    opset: int = DEFAULT_OPSET,
) -> ExportableMonoJSG:
    """Trace ``ExportableMonoJSG(model)`` at ``batch_size × 3 × H × W`` and write the ONNX graph to ``path``.

    Uses the TorchScript-based exporter (``dynamo=False``: it needs no ``onnxscript``).
    Returns the wrapper (for a parity check against the written graph).
    """
    import warnings

    h, w = (int(v) for v in input_size)
    wrapper = ExportableMonoJSG(model.eval(), refine=refine).eval()
    image = torch.zeros(batch_size, 3, h, w)
    P2 = torch.tensor([[700.0, 0.0, w / 2, 45.0], [0.0, 700.0, h / 2, 0.2], [0.0, 0.0, 1.0, 0.003]]).expand(batch_size, 3, 4)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer / deprecation chatter; failures still raise
        torch.onnx.export(wrapper, (image, P2.contiguous()), str(tmp), dynamo=False, opset_version=opset,
                          input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES), do_constant_folding=True)  # fmt: skip
    tmp.replace(p)
    return wrapper


def outputs_to_kitti(outputs: dict[str, np.ndarray | Tensor], batch: dict, classes, score_threshold: float) -> list[KittiObjects]:
    """The exported graph's outputs (by name) → per-image :class:`KittiObjects` in the original image.

    ``batch`` needs ``img_affine``, ``flipped`` and ``orig_size`` (the loader's); this is the same
    :func:`~monojsg.models.decode.proposals_to_kitti` as :meth:`CenterNet3D.predict`.
    """
    dec = {k: torch.as_tensor(np.asarray(v)) if not torch.is_tensor(v) else v for k, v in outputs.items()}
    return proposals_to_kitti(dec, batch, classes, score_threshold)
