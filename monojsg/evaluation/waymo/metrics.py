"""Waymo 3D detection AP / APH (LEVEL_1, LEVEL_2, by range) and camera-only LET-AP / APH / APL.

A numpy reimplementation of the official metric (``waymo_open_dataset/metrics``:
``detection_metrics.cc``, ``matcher.cc``, ``metrics_utils.cc``, ``breakdown_generator.cc``, ``iou.cc``
and the configs of ``tools/compute_detection{,_let}_metrics_main.cc``). The protocol, rule by rule:

1. Ground truth: boxes with ``num_lidar_points ≤ 0`` are removed; a box without a labelled level
   (``difficulty`` 0) is LEVEL_2 iff ``num_lidar_points ≤ 5``, else LEVEL_1; a labelled level is kept.
2. Breakdowns: OBJECT_TYPE (one shard per type) and RANGE (type × [0, 30), [30, 50), [50, ∞) m by
   the 3D norm of each box's own centre in the vehicle frame — predictions and GT binned alike).
   Matching is done **per breakdown shard**: in a range shard only the predictions and GT of that
   shard are matched with each other.
3. Per frame, per shard and per score cut-off (0.00, 0.01, …, 0.99, 1.00; a prediction is kept if
   ``score ≥ cut-off`` in float32), a Hungarian assignment maximising the sum of the quantised IoUs
   ``round(IoU·10⁶)`` over the pairs that *can match* (same type, IoU ≥ the type's threshold — 3D:
   vehicle 0.7, pedestrian / sign / cyclist 0.5; LET: 0.5 / 0.3, and a longitudinal affinity > 0).
4. Counting: a matched prediction is a TP at every level — also when its GT is LEVEL_2 and the level
   is LEVEL_1 —, an unmatched prediction an FP, an unmatched GT an FN only if its level ≤ the
   evaluated level. APH weights each TP by the heading accuracy ``1 − |Δθ|/π``; LET-APL by the
   longitudinal affinity. Counts are summed over frames.
5. AP: per cut-off ``p = TP/(TP+FP)`` (1 where the recall is 0), ``r = TP/(TP+FN)``; the P/R points
   are made monotone, filled every 0.05 of recall, and integrated with trapezoids
   (``ComputeMeanAveragePrecision``), in float32 like the C++.

The per-cut-off re-matching is done exactly but cheaply: the graph of pairs that can match splits
into connected components; a component with one edge is matched at every cut-off where its
prediction survives, and every larger component is solved by :func:`max_weight_assignment` once per
distinct set of surviving predictions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from monojsg.geometry.waymo import LEVEL_2_MAX_POINTS, detection_level

from .assignment import max_weight_assignment
from .iou import CAMERA_LOCATION, heading_accuracy, iou_3d_pairwise, let_align, longitudinal_affinity
from .tables import TYPE_CODES, TYPE_NAMES, BoxTable

#: ``kMaxIoU`` of iou.cc: IoUs are quantised to integers for the Hungarian matcher.
MAX_IOU_QUANT = 1_000_000
#: ``kDetectionLevel2NumPointsThreshold`` of compute_detection_metrics_main.cc (defined with the rule).
LEVEL2_MAX_POINTS = LEVEL_2_MAX_POINTS
#: breakdown_generator.cc ``kNearRange`` / ``kMidRange`` (m).
RANGE_EDGES = (30.0, 50.0)
RANGE_NAMES = ("RANGE_[0,30)", "RANGE_[30,50)", "RANGE_[50,+inf)")
#: Standard 3D detection thresholds (compute_detection_metrics_main.cc) and LET ones (…_let_…).
IOU_3D = {"VEHICLE": 0.7, "PEDESTRIAN": 0.5, "SIGN": 0.5, "CYCLIST": 0.5}
IOU_LET = {"VEHICLE": 0.5, "PEDESTRIAN": 0.3, "SIGN": 0.3, "CYCLIST": 0.3}
_NUM_TYPE_SLOTS = 5  # type codes 0..4


def official_score_cutoffs() -> np.ndarray:
    """``[101]`` float32: ``i · 0.01`` for i < 100 (computed in double, stored as float), then 1.0."""
    return np.array([i * 0.01 for i in range(100)] + [1.0], dtype=np.float64).astype(np.float32)


@dataclass(frozen=True)
class WaymoEvalConfig:
    """What to compute. Use :meth:`detection` (3D AP/APH) or :meth:`let` (camera-only LET)."""

    mode: str = "3d"  # "3d" | "let"
    iou_thresholds: dict[str, float] = field(default_factory=lambda: dict(IOU_3D))
    types: tuple[str, ...] = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
    levels: tuple[int, ...] = (1, 2)
    recall_delta: float = 0.05  # metrics.proto desired_recall_delta
    level2_max_points: int = LEVEL2_MAX_POINTS
    sensor_location: tuple[float, float, float] = CAMERA_LOCATION
    let_tolerance_percentage: float = 0.1
    let_min_tolerance_m: float = 0.5
    #: ascending score cut-offs; None = the official 0.00, 0.01, …, 1.00 (stored as float32)
    score_cutoffs: tuple[float, ...] | None = None

    def cutoffs(self) -> np.ndarray:
        if self.score_cutoffs is None:
            return official_score_cutoffs()
        return np.asarray(self.score_cutoffs, dtype=np.float64).astype(np.float32)

    @classmethod
    def detection(cls, vehicle_iou: float = 0.7, **kw) -> WaymoEvalConfig:
        th = dict(IOU_3D)
        th["VEHICLE"] = vehicle_iou
        return cls(mode="3d", iou_thresholds=th, **kw)

    @classmethod
    def let(cls, vehicle_iou: float = 0.5, **kw) -> WaymoEvalConfig:
        th = dict(IOU_LET)
        th["VEHICLE"] = vehicle_iou
        return cls(mode="let", iou_thresholds=th, levels=(2,), **kw)

    @classmethod
    def for_mode(cls, mode: str, vehicle_iou: float | None = None) -> WaymoEvalConfig:
        """:meth:`detection` (``"3d"``, vehicle IoU 0.7 by default) or :meth:`let` (``"let"``, 0.5)."""
        if mode == "3d":
            return cls.detection(0.7 if vehicle_iou is None else vehicle_iou)
        if mode == "let":
            return cls.let(0.5 if vehicle_iou is None else vehicle_iou)
        raise ValueError(f"mode must be '3d' or 'let', got {mode!r}")

    @property
    def point_counts(self) -> str:
        """The GT point counts the protocol reads (:func:`~.convert.load_shards_and_results`): the
        camera-only LET tool the top lidar's, 3D AP every lidar's."""
        return "top" if self.mode == "let" else "lidar"

    def validate(self) -> None:
        if self.mode not in ("3d", "let"):
            raise ValueError(f"mode must be '3d' or 'let', got {self.mode!r}")
        for t, v in self.iou_thresholds.items():
            if t not in TYPE_CODES:
                raise ValueError(f"unknown type {t!r} in iou_thresholds")
            if not 0.0 < v <= 1.0:
                raise ValueError(f"IoU threshold of {t} must be in (0, 1], got {v}")
        for t in self.types:
            if t not in TYPE_CODES:
                raise ValueError(f"unknown type {t!r}")
        c = self.cutoffs()
        if len(c) == 0 or np.any(np.diff(c) < 0):
            raise ValueError("score_cutoffs must be a non-empty ascending sequence")


@dataclass
class WaymoEvalResult:
    """Metrics keyed ``VEHICLE_LEVEL_1`` and ``VEHICLE_LEVEL_1/RANGE_[0,30)`` … (0–1 scale).

    ``metrics[key]`` = ``{"AP", "APH"}`` (+ ``"APL"`` in LET mode); ``counts[key]`` = numbers of GT
    (at that level) and predictions of the shard; ``curves[key]`` the P/R points per cut-off.
    """

    mode: str
    config: WaymoEvalConfig
    metrics: dict[str, dict[str, float]]
    counts: dict[str, dict[str, int]]
    curves: dict[str, dict[str, list[float]]]
    num_frames: int

    def to_dict(self) -> dict[str, dict[str, float]]:
        return {k: dict(v) for k, v in self.metrics.items()}

    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=1)
        if path is not None:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_name(p.name + ".tmp")
            tmp.write_text(text + "\n")
            tmp.replace(p)
        return text

    def headline(self) -> dict[str, float]:
        """Vehicle LEVEL_1 / LEVEL_2 overall AP and APH (the paper's table cells)."""
        out = {}
        for lvl in self.config.levels:
            m = self.metrics.get(f"VEHICLE_LEVEL_{lvl}")
            if m:
                for name, v in m.items():
                    out[f"VEHICLE_L{lvl}_{name}"] = v
        return out

    def format_report(self) -> str:
        names = ["AP", "APH"] + (["APL"] if self.mode == "let" else [])
        cols = ["Overall", "0-30m", "30-50m", "50m-inf"]
        cw = 8 * len(names)
        th = ", ".join(f"{t} {self.config.iou_thresholds[t]:g}" for t in self.config.types)
        title = "Waymo 3D detection" if self.mode == "3d" else "Waymo camera-only LET-3D detection"
        lines = [f"{title} — IoU {th}; {self.num_frames} frames; values in % (JSON: 0–1)"]
        lines.append(f"{'':24s}" + "".join(f"{c:<{cw}s}" for c in cols) + "  #GT     #pred")
        lines.append(f"{'':24s}" + "".join("".join(f"{n:<8s}" for n in names) for _ in cols))
        for t in self.config.types:
            for lvl in self.config.levels:
                key = f"{t}_LEVEL_{lvl}"
                row = f"{key:24s}"
                for sub in [key] + [f"{key}/{r}" for r in RANGE_NAMES]:
                    m = self.metrics[sub]
                    row += "".join(f"{100 * m[n]:<8.2f}" for n in names)
                c = self.counts[key]
                row += f"  {c['num_gt']:<7d} {c['num_pred']}"
                lines.append(row)
        return "\n".join(lines)


# --- the protocol -----------------------------------------------------------------------------------


def effective_levels(num_lidar_points: np.ndarray, difficulty: np.ndarray, max_points: int = LEVEL2_MAX_POINTS) -> np.ndarray:
    """The detection level ``[N]`` int8: a labelled 1 / 2 is kept, 0 (unlabelled) becomes 2 iff
    ``num_lidar_points ≤ max_points`` else 1 — :func:`monojsg.geometry.waymo.detection_level`, the one
    rule shared with the preprocessing."""
    return detection_level(num_lidar_points, difficulty, max_points)


def prepare_ground_truth(gt: BoxTable, config: WaymoEvalConfig) -> BoxTable:
    """Drop GT without lidar points; store the effective level in ``difficulty``."""
    keep = gt.num_lidar_points > 0
    out = gt.subset(keep)
    out.difficulty = effective_levels(out.num_lidar_points, out.difficulty, config.level2_max_points)
    return out


def range_bins(center: np.ndarray) -> np.ndarray:
    """Range shard ``[N]`` (0, 1, 2) by the 3D norm of the vehicle-frame centre."""
    r = np.sqrt((np.asarray(center, dtype=np.float64) ** 2).sum(-1))
    return np.where(r < RANGE_EDGES[0], 0, np.where(r < RANGE_EDGES[1], 1, 2)).astype(np.int64)


def _frame_codes(gt: BoxTable, pred: BoxTable) -> tuple[np.ndarray, np.ndarray, int]:
    seg = np.concatenate([gt.segment.astype(object), pred.segment.astype(object)])
    ts = np.concatenate([gt.timestamp_micros, pred.timestamp_micros]).astype(np.int64)
    if len(seg) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), 0
    _, seg_code = np.unique(seg.astype(str), return_inverse=True)
    key = np.stack([seg_code.astype(np.int64), ts], 1)
    _, frame = np.unique(key, axis=0, return_inverse=True)
    frame = frame.reshape(-1).astype(np.int64)
    return frame[: len(gt)], frame[len(gt) :], int(frame.max()) + 1


def _quantize(x32: np.ndarray) -> np.ndarray:
    """``std::round(float · kMaxIoU)`` with the float32 product (round half away from zero)."""
    prod = (x32.astype(np.float32) * np.float32(MAX_IOU_QUANT)).astype(np.float64)
    return np.floor(prod + 0.5).astype(np.int64)


@dataclass
class _Edges:
    """Pairs that can match: prediction / GT index, weight, heading accuracy, longitudinal affinity."""

    pred: np.ndarray
    gt: np.ndarray
    weight: np.ndarray
    ha: np.ndarray
    la: np.ndarray


def _candidate_edges(gt: BoxTable, pred: BoxTable, frame_gt, frame_pd, config: WaymoEvalConfig) -> _Edges:
    """All same-frame, same-type pairs that pass the match criterion (vectorised)."""
    empty = _Edges(*(np.zeros(0, np.int64),) * 3, np.zeros(0, np.float32), np.zeros(0, np.float32))
    if len(gt) == 0 or len(pred) == 0:
        return empty
    gk_g = frame_gt * _NUM_TYPE_SLOTS + gt.type.astype(np.int64)
    gk_p = frame_pd * _NUM_TYPE_SLOTS + pred.type.astype(np.int64)
    og = np.argsort(gk_g, kind="stable")
    groups, g_start, g_count = np.unique(gk_g[og], return_index=True, return_counts=True)
    pos = np.clip(np.searchsorted(groups, gk_p), 0, len(groups) - 1)
    has = groups[pos] == gk_p
    cnt = np.where(has, g_count[pos], 0)
    start = np.where(has, g_start[pos], 0)
    total = int(cnt.sum())
    if total == 0:
        return empty
    pi = np.repeat(np.arange(len(pred)), cnt)
    off = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    gi = og[np.repeat(start, cnt) + off]

    pc, gc = pred.center[pi], gt.center[gi]
    if config.mode == "let":
        pc_cmp, gc_cmp = let_align(pc, gc, config.sensor_location)
    else:
        pc_cmp, gc_cmp = pc, gc
    ps, gs = pred.size[pi], gt.size[gi]
    # cheap exact pre-filter: circumscribed circles in BEV and the vertical extents must touch
    rp = 0.5 * np.hypot(ps[:, 0], ps[:, 1])
    rg = 0.5 * np.hypot(gs[:, 0], gs[:, 1])
    d2 = ((pc_cmp[:, :2] - gc_cmp[:, :2]) ** 2).sum(1)
    near = d2 <= (rp + rg) ** 2 * (1 + 1e-9) + 1e-12
    near &= np.abs(pc_cmp[:, 2] - gc_cmp[:, 2]) <= 0.5 * (ps[:, 2] + gs[:, 2]) * (1 + 1e-9) + 1e-12
    pi, gi, pc, gc, pc_cmp, gc_cmp = pi[near], gi[near], pc[near], gc[near], pc_cmp[near], gc_cmp[near]
    a = np.concatenate([pc_cmp, pred.size[pi], pred.heading[pi, None]], 1)
    b = np.concatenate([gc_cmp, gt.size[gi], gt.heading[gi, None]], 1)
    iou32 = iou_3d_pairwise(a, b).astype(np.float32)
    thr = np.zeros(_NUM_TYPE_SLOTS, np.float32)
    for name, v in config.iou_thresholds.items():
        thr[TYPE_CODES[name]] = np.float32(v)
    ok = iou32 >= thr[gt.type[gi].astype(np.int64)]
    if config.mode == "let":
        la = longitudinal_affinity(pc, gc, config.sensor_location, config.let_tolerance_percentage, config.let_min_tolerance_m)
        ok &= la > 0
        weight = _quantize(iou32 * la)
    else:
        la = np.ones(len(pi), np.float32)
        weight = _quantize(iou32)
    pi, gi = pi[ok], gi[ok]
    return _Edges(
        pred=pi,
        gt=gi,
        weight=weight[ok],
        ha=heading_accuracy(pred.heading[pi], gt.heading[gi]),
        la=la[ok],
    )


def _components(ep: np.ndarray, eg: np.ndarray, num_pred: int) -> np.ndarray:
    """Connected-component label ``[E]`` of each edge of the bipartite graph (label propagation)."""
    if len(ep) == 0:
        return np.zeros(0, np.int64)
    nodes, inv = np.unique(np.concatenate([ep, eg + num_pred]), return_inverse=True)
    u, v = inv[: len(ep)], inv[len(ep) :]
    label = np.arange(len(nodes))
    while True:
        m = np.minimum(label[u], label[v])
        new = label.copy()
        np.minimum.at(new, u, m)
        np.minimum.at(new, v, m)
        new = new[new]  # pointer jumping
        if np.array_equal(new, label):
            break
        label = new
    return label[u]


@dataclass
class _Accum:
    """Per-shard, per-cut-off sums of one breakdown."""

    tp: np.ndarray  # [S, C]
    tp_l1: np.ndarray  # TPs whose GT is LEVEL_1
    ha: np.ndarray
    la: np.ndarray
    npred: np.ndarray  # [S, C] predictions kept at the cut-off
    ngt: np.ndarray  # [S, 3] GT per level (index 1, 2; index 0 unused)


def _match_breakdown(
    edges: _Edges,
    edge_mask: np.ndarray,
    pred_shard: np.ndarray,
    gt_shard: np.ndarray,
    gt_level: np.ndarray,
    k_pred: np.ndarray,
    num_shards: int,
    num_cutoffs: int,
) -> _Accum:
    ep, eg = edges.pred[edge_mask], edges.gt[edge_mask]
    w, ha, la = edges.weight[edge_mask], edges.ha[edge_mask], edges.la[edge_mask]
    comp = _components(ep, eg, len(k_pred))
    # events: the pair (ep, eg) is matched for cut-off indices [lo, hi)
    ev_edge: list[np.ndarray] = []
    ev_lo: list[np.ndarray] = []
    ev_hi: list[np.ndarray] = []
    if len(ep):
        _, cinv, csize = np.unique(comp, return_inverse=True, return_counts=True)
        single = csize[cinv] == 1
        idx = np.flatnonzero(single)
        ev_edge.append(idx)
        ev_lo.append(np.zeros(len(idx), np.int64))
        ev_hi.append(k_pred[ep[idx]])
        multi = np.flatnonzero(~single)
        if len(multi):
            order = multi[np.argsort(cinv[multi], kind="stable")]
            cuts = np.flatnonzero(np.diff(cinv[order])) + 1
            me, mlo, mhi = [], [], []
            for grp in np.split(order, cuts):
                _solve_component(grp, ep, eg, w, k_pred, me, mlo, mhi)
            if me:
                ev_edge.append(np.asarray(me, np.int64))
                ev_lo.append(np.asarray(mlo, np.int64))
                ev_hi.append(np.asarray(mhi, np.int64))
    S, C = num_shards, num_cutoffs
    e = np.concatenate(ev_edge) if ev_edge else np.zeros(0, np.int64)
    lo = np.concatenate(ev_lo) if ev_lo else np.zeros(0, np.int64)
    hi = np.concatenate(ev_hi) if ev_hi else np.zeros(0, np.int64)
    keep = hi > lo
    e, lo, hi = e[keep], lo[keep], hi[keep]
    s = gt_shard[eg[e]]
    l1 = (gt_level[eg[e]] == 1).astype(np.float64)

    def ranged(values: np.ndarray) -> np.ndarray:
        diff = np.zeros((S, C + 1))
        np.add.at(diff, (s, lo), values)
        np.add.at(diff, (s, hi), -values)
        return np.cumsum(diff, axis=1)[:, :C]

    ones = np.ones(len(e))
    tp = np.rint(ranged(ones)).astype(np.int64)
    tp_l1 = np.rint(ranged(l1)).astype(np.int64)
    ha_sum = ranged(ha[e].astype(np.float64))
    la_sum = ranged(la[e].astype(np.float64))
    # predictions kept at cut-off c: those with k_pred > c
    kp = np.zeros((S, C + 1), np.int64)
    np.add.at(kp, (pred_shard, k_pred), 1)
    npred = np.cumsum(kp[:, ::-1], axis=1)[:, ::-1][:, 1:]  # sum over k > c
    ngt = np.zeros((S, 3), np.int64)
    np.add.at(ngt, (gt_shard, gt_level.astype(np.int64)), 1)
    return _Accum(tp=tp, tp_l1=tp_l1, ha=ha_sum, la=la_sum, npred=npred, ngt=ngt)


def _solve_component(grp, ep, eg, w, k_pred, out_edge, out_lo, out_hi) -> None:
    """Match one connected component at each distinct set of surviving predictions."""
    preds, pi = np.unique(ep[grp], return_inverse=True)
    gts, gi = np.unique(eg[grp], return_inverse=True)
    weight = np.zeros((len(preds), len(gts)), np.int64)
    edge_id = np.full((len(preds), len(gts)), -1, np.int64)
    weight[pi, gi] = w[grp]
    edge_id[pi, gi] = grp
    kp = k_pred[preds]
    levels = np.unique(kp[kp > 0])[::-1]  # descending: fewer predictions survive at higher cut-offs
    for n, kk in enumerate(levels):
        lo = int(levels[n + 1]) if n + 1 < len(levels) else 0
        rows = np.flatnonzero(kp >= kk)
        cols = max_weight_assignment(weight[rows])
        for r, c in zip(rows, cols):
            if c >= 0 and edge_id[r, c] >= 0:
                out_edge.append(int(edge_id[r, c]))
                out_lo.append(lo)
                out_hi.append(int(kk))


# --- AP -----------------------------------------------------------------------------------------------


def precision_recall(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, weighted_tp: np.ndarray | None = None):
    """Per cut-off ``(precision, recall)`` float32 as ``ToDetectionMetrics`` computes them.

    ``weighted_tp`` (sum of heading accuracies or longitudinal affinities) replaces the TP count in
    the precision's numerator; the recall always uses the TP count. Precision is 1 where recall is 0.
    """
    tp = np.asarray(tp, np.int64)
    num = np.asarray(tp if weighted_tp is None else weighted_tp, np.float64).astype(np.float32)
    tpfp = (tp + np.asarray(fp, np.int64)).astype(np.float32)
    tpfn = (tp + np.asarray(fn, np.int64)).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(tpfp > 0, num / np.where(tpfp > 0, tpfp, np.float32(1)), np.float32(0)).astype(np.float32)
        r = np.where(tpfn > 0, tp.astype(np.float32) / np.where(tpfn > 0, tpfn, np.float32(1)), np.float32(0)).astype(np.float32)
    p = np.where(r == 0, np.float32(1), p).astype(np.float32)
    return p, r


def average_precision(precisions: np.ndarray, recalls: np.ndarray, recall_delta: float = 0.05) -> float:
    """Area under the P/R curve as ``ComputeMeanAveragePrecision`` (metrics_utils.cc), float32.

    Points are keyed by recall (best precision per recall; recall 0 ↦ 1), swept from high to low
    recall keeping the running maximum precision, with filler points every ``recall_delta`` where
    consecutive recalls are farther apart; the precision at recall 0 is replaced by the next one;
    trapezoidal integration (products in double, the sum stored in a float).
    """
    f32 = np.float32
    if len(precisions) == 0:
        return 0.0
    rp: dict[float, np.float32] = {f32(0.0): f32(1.0)}
    for p, r in zip(np.asarray(precisions, np.float32), np.asarray(recalls, np.float32)):
        rp[f32(r)] = max(rp.get(f32(r), f32(0.0)), f32(p))
    keys = sorted(rp)
    delta = f32(recall_delta)
    bound = f32(delta + f32(1e-6))
    last = f32(keys[0])
    pmax = f32(0.0)
    pts: list[list[np.float32]] = []
    for r in reversed(keys):
        while f32(last - r) > bound:
            last = f32(last - delta)
            pts.append([pmax, last])
        pmax = max(rp[r], pmax)
        pts.append([pmax, f32(r)])
        last = f32(r)
    if len(pts) < 2:
        return 0.0
    pts[-1][0] = pts[-2][0]
    ap = f32(0.0)
    for i in range(1, len(pts)):
        term = 0.5 * float(f32(pts[i - 1][1] - pts[i][1])) * float(f32(pts[i - 1][0] + pts[i][0]))
        ap = f32(float(ap) + term)
    return float(ap)


# --- entry point ------------------------------------------------------------------------------------


def evaluate_waymo(gt: BoxTable, pred: BoxTable, config: WaymoEvalConfig | None = None) -> WaymoEvalResult:
    """Evaluate predictions against ground truth (both in the vehicle frame, any number of frames).

    Args:
        gt: ground truth (``num_lidar_points``, ``difficulty`` used as described in the module doc).
        pred: predictions (``score`` used).
        config: :meth:`WaymoEvalConfig.detection` (default) or :meth:`WaymoEvalConfig.let`.
    Returns:
        :class:`WaymoEvalResult`.
    """
    cfg = config or WaymoEvalConfig.detection()
    cfg.validate()
    gt = prepare_ground_truth(gt, cfg)
    frame_gt, frame_pd, num_frames = _frame_codes(gt, pred)
    cutoffs = cfg.cutoffs()
    C = len(cutoffs)
    k_pred = np.searchsorted(cutoffs, pred.score.astype(np.float32), side="right").astype(np.int64)
    edges = _candidate_edges(gt, pred, frame_gt, frame_pd, cfg)

    type_p, type_g = pred.type.astype(np.int64), gt.type.astype(np.int64)
    bin_p, bin_g = range_bins(pred.center), range_bins(gt.center)
    level = gt.difficulty.astype(np.int64)
    by_type = _match_breakdown(
        edges, np.ones(len(edges.pred), bool), type_p, type_g, level, k_pred, _NUM_TYPE_SLOTS, C
    )
    same_bin = bin_p[edges.pred] == bin_g[edges.gt]
    by_range = _match_breakdown(
        edges, same_bin, type_p * 3 + bin_p, type_g * 3 + bin_g, level, k_pred, _NUM_TYPE_SLOTS * 3, C
    )

    metrics: dict[str, dict[str, float]] = {}
    counts: dict[str, dict[str, int]] = {}
    curves: dict[str, dict[str, list[float]]] = {}
    for t in cfg.types:
        code = TYPE_CODES[t]
        for lvl in cfg.levels:
            key = f"{t}_LEVEL_{lvl}"
            shards = [(key, by_type, code)] + [(f"{key}/{RANGE_NAMES[b]}", by_range, code * 3 + b) for b in range(3)]
            for name, acc, s in shards:
                tp = acc.tp[s]
                fp = acc.npred[s] - tp
                if lvl == 1:
                    ngt = int(acc.ngt[s, 1])
                    fn = ngt - acc.tp_l1[s]
                else:
                    ngt = int(acc.ngt[s, 1] + acc.ngt[s, 2])
                    fn = ngt - tp
                p, r = precision_recall(tp, fp, fn)
                ph, rh = precision_recall(tp, fp, fn, acc.ha[s])
                m = {"AP": average_precision(p, r, cfg.recall_delta), "APH": average_precision(ph, rh, cfg.recall_delta)}
                cv = {"precision": p.tolist(), "recall": r.tolist(), "precision_ha": ph.tolist()}
                if cfg.mode == "let":
                    pl, rl = precision_recall(tp, fp, fn, acc.la[s])
                    m["APL"] = average_precision(pl, rl, cfg.recall_delta)
                    cv["precision_la"] = pl.tolist()
                metrics[name] = m
                counts[name] = {"num_gt": ngt, "num_pred": int(acc.npred[s, 0])}
                curves[name] = cv
    return WaymoEvalResult(
        mode=cfg.mode, config=cfg, metrics=metrics, counts=counts, curves=curves, num_frames=num_frames
    )


def metric_names(config: WaymoEvalConfig) -> list[str]:
    """The JSON keys a result holds for ``config``."""
    out = []
    for t in config.types:
        for lvl in config.levels:
            key = f"{t}_LEVEL_{lvl}"
            out += [key] + [f"{key}/{r}" for r in RANGE_NAMES]
    return out


__all__ = [
    "IOU_3D",
    "IOU_LET",
    "RANGE_NAMES",
    "TYPE_NAMES",
    "WaymoEvalConfig",
    "WaymoEvalResult",
    "average_precision",
    "effective_levels",
    "evaluate_waymo",
    "metric_names",
    "official_score_cutoffs",
    "precision_recall",
    "prepare_ground_truth",
    "range_bins",
]
