"""Typed configuration of the models (plain dataclasses; YAML / ``--set`` handling lives in ``monojsg.train``).

Every loss term and weight has its own named field so it can be set from a config file and is
logged under the same name. Defaults are the paper's / MonoDLE's where those say something, and
say where they come from otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from monojsg.geometry import KITTI_CLASS_MEAN_HWL

#: Detected classes, in heatmap-channel order (the batch contract's C = 3).
DEFAULT_CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")

#: Class-mean dimensions ``(h, w, l)`` in metres, the prior of the dims head: the project's one table
#: (:data:`monojsg.geometry.KITTI_CLASS_MEAN_HWL`, KITTI train-set means as in MonoDLE).
DEFAULT_CLASS_MEAN_DIMS: dict[str, tuple[float, float, float]] = {c: KITTI_CLASS_MEAN_HWL[c] for c in DEFAULT_CLASSES}


@dataclass
class BackboneConfig:
    """DLA backbone + DLA-up / IDA-up neck (plain convolutions instead of DCNv2).

    ``levels`` / ``channels`` default to DLA-34 (Yu et al., CVPR 2018; ``dla34`` in ucbdrive/dla).
    ``pretrained``: a local ImageNet DLA-34 state dict (``dla34-ba72cf86.pth`` naming); never downloaded.
    """

    name: str = "dla34"
    levels: tuple[int, ...] = (1, 1, 1, 2, 2, 1)
    channels: tuple[int, ...] = (16, 32, 64, 128, 256, 512)
    pretrained: str | None = None


@dataclass
class HeadConfig:
    """CenterNet heads: 3×3 conv (``head_conv`` channels) → ReLU → 1×1 conv on the stride-4 features."""

    head_conv: int = 256
    #: CenterNet's heatmap bias initialisation −log((1 − π)/π) with π = 0.1 (Zhou et al. 2019).
    heatmap_bias: float = -2.19
    num_heading_bins: int = 12  # MonoDLE
    #: predict the heading from a crop of each 2D box (Deep3DBox-style :class:`RoiHeadingHead`) instead
    #: of at the centre cell; the synthetic configs switch it on (docs/training.md).
    heading_roi: bool = False
    heading_roi_size: tuple[int, int] = (32, 64)  # crop (H, W), input pixels resampled
    #: training: relative noise on the GT 2D boxes the crops are taken from (decoded boxes are not exact)
    heading_roi_jitter: float = 0.05
    #: NOC head outputs 3 NOC channels + 1 log-scale of the reprojection error (uncertainty-weighted loss).
    noc_uncertainty: bool = True


@dataclass
class LossConfig:
    """Stage-1 loss weights; each term is logged as ``loss/<name>`` next to its weight."""

    heatmap: float = 1.0  # penalty-reduced focal loss (CenterNet, α = 2, β = 4)
    offset_3d: float = 1.0  # L1, projected 3D centre sub-pixel offset
    size_2d: float = 1.0  # L1, 2D box size (stride-4 units)
    offset_2d: float = 1.0  # L1, 2D box centre offset
    depth: float = 1.0  # Laplacian: √2/σ·|ẑ − z*| + log σ (paper Eq. 3 / MonoDLE)
    dims: float = 1.0  # L1 on the log-ratio to the class mean
    heading_cls: float = 1.0  # 12-bin cross-entropy
    heading_res: float = 1.0  # L1 on the in-bin residual at the GT bin
    #: supervise the heading on every visible-mask cell of an object (``fg_obj``), not only at its
    #: centre cell (FCOS3D-style dense supervision). False → MonoDLE's centre-only loss. Dense is the
    #: default: trained from scratch on the synthetic default, the centre-only heading classifier
    #: stayed at chance (cross-entropy ≈ ln 12) for 1400 iterations (docs/training.md).
    heading_dense: bool = True
    noc: float = 10.0  # L1 to lidar NOC (the official code's weight 10)
    noc_reproj: float = 1.0  # reprojection L1 (stride-4 px units) on visible cells without lidar
    focal_alpha: float = 2.0
    focal_beta: float = 4.0
    log_sigma_min: float = -10.0  # clamp of the predicted log σ (official code: [−10, 10])
    log_sigma_max: float = 10.0


@dataclass
class DecodeConfig:
    """Peak extraction and score composition at inference."""

    max_detections: int = 50  # top-K over all classes
    score_threshold: float = 0.01  # on the heatmap score (the detection confidence)
    pool_size: int = 3  # 3×3 max-pool pseudo-NMS (CenterNet)
    #: multiply the heatmap score by the depth confidence exp(−σ_z) (GUPNet-style); False → heatmap only.
    depth_confidence: bool = True


@dataclass
class RefineConfig:
    """Stage 2: the joint semantic + geometric cost-volume depth refinement (paper Sec. 4; issue 6).

    See ``docs/refinement.md``. The defaults are the paper's where it states them (D = 32, adaptive
    spacing ``Δz = λ·σ_z``, 2D-IoU filter 0.5, Laplacian loss); the rest say where they come from.
    """

    enabled: bool = False
    #: number of depth candidates D (paper Table 6: 32 best of 8 / 32).
    num_candidates: int = 32
    #: ``adaptive``: Δz = λ·σ_z per proposal (paper); ``uniform``: Δz = ``uniform_step`` (Table 6 ablation).
    sampling: str = "adaptive"
    #: λ of Δz = λ·σ_z. The paper gives no value and the official code has none; 0.1 spans
    #: ±1.6 σ_z with D = 32 (a Laplacian holds 80 % of its mass within ±1.6 σ).
    lam: float = 0.1
    #: fixed spacing (m) of the uniform mode (official code: 0.2 m).
    uniform_step: float = 0.1
    #: clamp of the adaptive spacing (m): keeps the grid finite for over- / under-confident σ_z.
    min_step: float = 0.01
    max_step: float = 0.5
    #: ROI-align output size (H, W) of each proposal (official code: 14 × 14).
    roi_size: tuple[int, int] = (14, 14)
    #: bilinear sub-samples per ROI bin and axis (RoIAlign ``sampling_ratio``); 1 = bin centre only.
    sampling_ratio: int = 1
    #: cost-volume features (paper Table 5): ``geo`` | ``geo+photo`` | ``geo+semantic`` | ``all``.
    features: str = "geo+semantic"
    #: semantic channels C after a 1×1 projection of the 64-channel detector features.
    semantic_channels: int = 16
    #: two more cost-volume channels, constant per proposal: log of the ROI's width and height in
    #: feature cells. The geometric features are divided by the ROI size (the paper's normalisation),
    #: which hides how many cells a car covers, and the NOC grid's quantisation bias (about a
    #: quarter cell at each edge) depends on that. Not in the paper; no measured gain so far
    #: (docs/refinement.md).
    roi_scale_input: bool = False
    #: three more cost-volume channels: ``p̂_i − p`` in candidate steps and the alignment score
    #: ``exp(−‖·‖²/2)`` (times the NOC confidence, e.g. the lidar cells with ``noc_source: lidar``)
    #: (``cost_volume.step_residual``; the paper's raw p, p̂ change by a few thousandths per step,
    #: which the network does not learn to read: ``monojsg diagnose refine-net``). Not in the paper.
    residual_input: bool = False
    #: channels of the 2D / 3D convolutions of the refinement network.
    hidden_channels: int = 32
    num_conv2d: int = 2
    num_conv3d: int = 2
    #: mirror-symmetric kernels: the refined depth is exactly invariant to a horizontal flip.
    mirror_symmetric: bool = True
    #: depth by constraint without the network (paper Table 4): ``none`` (use the network) |
    #: ``sparse-geo`` | ``dense-geo`` | ``jsg-constraint``.
    constraint: str = "none"
    #: weight of the semantic term in the ``jsg-constraint`` energy (geometric term weight 1).
    jsg_semantic_weight: float = 1.0
    #: proposals per image at inference and in training (top-K detections; official stage 2: 20).
    top_k: int = 20
    #: minimum detection score of a proposal.
    score_threshold: float = 0.0
    #: proposals per refinement-network chunk (memory bound; 0 = all at once).
    chunk_size: int = 0
    #: proposals whose best 2D IoU with a GT is below this are left out of the loss (paper: 0.5).
    iou_threshold: float = 0.5
    #: add jittered GT boxes as positives in training (official code: yes).
    gt_jitter: bool = True
    #: GT-jitter depth noise: uniform in ±``jitter_depth``·(D/2)·Δz, i.e. a fraction of the grid's half-range.
    jitter_depth: float = 0.8
    jitter_uv_px: float = 2.0  # projected-centre noise (input px)
    jitter_dims: float = 0.05  # relative dimension noise
    jitter_yaw: float = 0.1  # radians
    jitter_box: float = 0.05  # 2D-box corner noise, fraction of its size
    #: detach the proposal geometry (NOC, dims, yaw, depth, σ_z) so that the refinement loss only
    #: trains the refinement network and F (official code: detached).
    detach_geometry: bool = True
    #: refinement loss weight (Laplacian √2/σ·|ẑ_refine − z*| + log σ).
    loss_weight: float = 1.0
    #: NOC map of the cost volume: ``predicted`` (the NOC head; the method) or ``lidar`` — a
    #: DIAGNOSTIC that uses lidar at test time: the shard's lidar NOC where a lidar target exists, the
    #: head's elsewhere (``monojsg.diagnostics.noc_source``; ``monojsg diagnose refine-curve``).
    noc_source: str = "predicted"
    #: diagnostic: Gaussian σ added to each NOC component of the cost volume's map.
    noc_noise: float = 0.0
    #: diagnostic: share of the cost volume's NOC cells replaced by a uniform value in [−1, 1]³.
    noc_dropout: float = 0.0
    #: proposal geometry of the cost volume: ``predicted`` (the detector's dims, yaw, projected
    #: centre; the method) or ``gt`` — a DIAGNOSTIC that uses labels at test time: the matched GT's
    #: (2D IoU ≥ ``iou_threshold``) (``monojsg.diagnostics.box_source``; ``monojsg diagnose refine-curve``).
    box_source: str = "predicted"

    #: The keys above that ask for a test-time input of the diagnostics (``monojsg.models.refine_inputs``),
    #: with the value of the method (the default).
    TEST_TIME_KEYS: ClassVar[tuple[str, ...]] = ("noc_source", "noc_noise", "noc_dropout", "box_source")

    def test_time_settings(self) -> dict[str, Any]:
        """The test-time-input keys set away from the method's default (``{}`` for the method itself)."""
        return {k: getattr(self, k) for k in self.TEST_TIME_KEYS if getattr(self, k) != getattr(type(self), k)}


@dataclass
class ModelConfig:
    """The whole model: ``build_model(cfg)`` returns the stage-1 detector, or MonoJSG when ``refine.enabled``."""

    classes: tuple[str, ...] = DEFAULT_CLASSES
    class_mean_dims: dict[str, tuple[float, float, float]] = field(
        default_factory=lambda: dict(DEFAULT_CLASS_MEAN_DIMS)
    )
    down_ratio: int = 4  # output stride (batch contract)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    #: stage-1 checkpoint (``monojsg train`` ``last.pt`` or a bare state dict) loaded before training.
    init_from: str | None = None
    #: parameter-name prefixes to freeze (``requires_grad = False``); ``freeze_detector: true`` freezes
    #: every stage-1 parameter (:data:`monojsg.models.detector.DETECTOR_PREFIXES`).
    freeze_prefixes: tuple[str, ...] = ()
    freeze_detector: bool = False

    def mean_dims_table(self) -> list[tuple[float, float, float]]:
        """Class means in heatmap-channel order; raises a clear error for a class without a mean."""
        missing = [c for c in self.classes if c not in self.class_mean_dims]
        if missing:
            raise ValueError(f"model.class_mean_dims has no entry for {missing}")
        return [tuple(float(v) for v in self.class_mean_dims[c]) for c in self.classes]
