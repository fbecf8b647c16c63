"""Can the refinement *network* learn depth from a perfect geometric cue? (issue 19)

``monojsg diagnose refine-net`` trains :class:`~monojsg.models.refine.DepthRefiner` alone, without
a detector, on random cars whose NOC map is exact: every cell's NOC puts it on its own viewing ray
at the true pose, so the NOC placed at the true depth reproject exactly onto their pixels. The
proposals get the true dims, yaw and projected centre and a depth prior drawn inside the candidate
grid. Everything the network needs is in the cost volume, so a network that cannot bring the
median depth error far below the prior's here will not read depth from the NOC on real data
either. It runs in about 40 s a variant on one CPU thread and answers in the network's terms what
``diagnose refine-curve`` (hours of stage-2 training) measures on a detector.

Scenes: the synthetic default's input (1242×375 scaled by 1/3 → 416×128, KITTI P2 scaled alike),
cars (KITTI mean dims ± 10 %) at depths in [8, 40] m, x in [−6, 6] m on the ground, any yaw. The
NOC map is at the head's stride 4 and dense (the fronto-parallel plane through the centre, so the
cue is exact at every cell, background cells of the ROI included).
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import replace
from typing import Any

import torch

from monojsg.geometry import (
    KITTI_CLASS_MEAN_HWL,
    camera_to_noc,
    gravity_centre,
    project,
    project_box_corners,
    unproject,
)
from monojsg.models.config import RefineConfig
from monojsg.models.cost_volume import Proposals, depth_step
from monojsg.models.losses import laplacian_depth_loss
from monojsg.models.refine import DepthRefiner

#: KITTI P2 (training/calib/000000.txt) scaled by 1/3: the synthetic default's 416×128 input.
P2_THIRD = [[240.5126, 0.0, 203.1864, 14.95243], [0.0, 240.5126, 57.618, 0.0721264], [0.0, 0.0, 1.0, 0.002745884]]
INPUT_HW = (128, 416)
STRIDE = 4
#: KITTI camera height above the ground (m), the y of a box's bottom centre on flat ground.
CAMERA_HEIGHT_M = 1.65


def random_scenes(n: int, generator: torch.Generator, feature_channels: int = 8) -> dict[str, torch.Tensor]:
    """``n`` one-car images: ``noc_map [n, 3, 32, 104]``, ``features [n, C, 32, 104]``, ``P2 [n, 3, 4]``,
    and the truth ``box2d [n, 4]``, ``centre_uv [n, 2]``, ``depth [n]``, ``dims [n, 3]``, ``ry [n]``."""
    g = generator
    P = torch.tensor(P2_THIRD, dtype=torch.float32)
    Hn, Wn = INPUT_HW[0] // STRIDE, INPUT_HW[1] // STRIDE
    ys, xs = torch.meshgrid(torch.arange(Hn, dtype=torch.float32), torch.arange(Wn, dtype=torch.float32), indexing="ij")
    cell_uv = torch.stack([STRIDE * xs + (STRIDE - 1) / 2, STRIDE * ys + (STRIDE - 1) / 2], -1)
    mean = torch.tensor(KITTI_CLASS_MEAN_HWL["Car"], dtype=torch.float32)
    out: dict[str, list[torch.Tensor]] = {k: [] for k in ("noc_map", "box2d", "centre_uv", "depth", "dims", "ry")}
    while len(out["depth"]) < n:
        u = torch.rand(5, generator=g)
        z = 8.0 + 32.0 * u[0]
        dims = mean * (1 + 0.1 * (2 * torch.rand(3, generator=g) - 1))
        loc = torch.stack([(12.0 * u[1] - 6.0) * z / 40.0, torch.tensor(CAMERA_HEIGHT_M), z])
        ry = (2 * u[2] - 1) * math.pi
        corners, _ = project_box_corners(loc, dims, ry, P)
        box = torch.cat([corners.min(0).values, corners.max(0).values])
        if box[0] < 0 or box[2] > INPUT_HW[1] - 1 or box[1] < 0 or box[3] > INPUT_HW[0] - 1:
            continue  # keep the whole car in the image
        centre = gravity_centre(loc, dims)
        uv_c, _ = project(centre, P)
        pts = unproject(cell_uv, torch.full((Hn, Wn), float(centre[2])), P)
        out["noc_map"].append(camera_to_noc(pts, loc, dims, ry).permute(2, 0, 1))
        for k, v in (("box2d", box), ("centre_uv", uv_c), ("depth", centre[2]), ("dims", dims), ("ry", ry)):
            out[k].append(torch.as_tensor(v, dtype=torch.float32))
    res = {k: torch.stack(v) for k, v in out.items()}
    feats = torch.randn(n, feature_channels, Hn, Wn, generator=g)
    res["features"] = torch.nn.functional.avg_pool2d(feats, 3, 1, 1)
    res["P2"] = P[None].expand(n, 3, 4).contiguous()
    return res


def _proposals(sc: dict[str, torch.Tensor], idx: torch.Tensor, cfg: RefineConfig, sigma: float,
               generator: torch.Generator, spread: float) -> tuple[Proposals, torch.Tensor]:
    """Proposals for scenes ``idx`` (batch index = position in ``idx``) with priors inside the grid."""
    n = len(idx)
    sig = torch.full((n,), float(sigma))
    step = depth_step(sig, cfg.sampling, cfg.lam, cfg.uniform_step, cfg.min_step, cfg.max_step)
    off = (2 * torch.rand(n, generator=generator) - 1) * spread * (cfg.num_candidates / 2) * step
    props = Proposals(
        batch_idx=torch.arange(n), box2d=sc["box2d"][idx], centre_uv=sc["centre_uv"][idx],
        depth=sc["depth"][idx] + off, sigma=sig, dims=sc["dims"][idx],
        ry=sc["ry"][idx], cls=torch.zeros(n, dtype=torch.long), score=torch.ones(n),
    )  # fmt: skip
    return props, sc["depth"][idx]


def degrade(sc: dict[str, torch.Tensor], coverage: float, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Keep the exact NOC on the car's own cells (``|NOC| ≤ 1``), of which a random share ``coverage``
    of the rows (lidar scan lines), and put uniform values in [−1, 1]³ elsewhere, as lidar covers
    part of a car and the head's NOC fills the rest; the kept cells are ``valid [n, 1, h, w]``."""
    n, _, h, w = sc["noc_map"].shape
    inside = (sc["noc_map"].abs() <= 1).all(1, keepdim=True)
    rows = torch.rand((n, 1, h, 1), generator=generator) < coverage
    valid = inside & rows
    junk = torch.rand(sc["noc_map"].shape, generator=generator) * 2 - 1
    return {**sc, "noc_map": torch.where(valid, sc["noc_map"], junk), "valid": valid.float()}


def learn_perfect_cue(cfg: RefineConfig, steps: int = 200, batch: int = 24, train_scenes: int = 192,
                      test_scenes: int = 96, lr: float = 2e-3, sigma: float = 2.0, spread: float = 0.8,
                      coverage: float | None = None, seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """Train the refiner of ``cfg`` on perfect-cue scenes; median |Δz| on held-out scenes before / after.

    ``sigma`` is every proposal's σ_z (the adaptive grid's Δz = λσ); priors are uniform within
    ±``spread`` of the grid's half-range. With ``coverage`` the exact NOC stay on the car's cells of
    that share of the rows only (:func:`degrade`), and the refiner gets them as its ``noc_weight``. Returns the
    figures (and ``seconds``).
    """
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    cfg = replace(cfg, enabled=True, constraint="none", detach_geometry=True)
    tr = random_scenes(train_scenes, g)
    te = random_scenes(test_scenes, g)
    if coverage is not None:
        tr, te = degrade(tr, coverage, g), degrade(te, coverage, g)
    ref = DepthRefiner(cfg, feature_channels=tr["features"].shape[1], feature_stride=STRIDE, noc_stride=STRIDE)
    opt = torch.optim.Adam(ref.parameters(), lr=lr)
    t0 = time.perf_counter()
    ref.train()
    for _ in range(steps):
        idx = torch.randint(0, train_scenes, (batch,), generator=g)
        props, target = _proposals(tr, idx, cfg, sigma, g, spread)
        out = ref(tr["features"][idx], tr["noc_map"][idx], tr["P2"][idx], props,
                  noc_weight=tr["valid"][idx] if "valid" in tr else None)  # fmt: skip
        loss = laplacian_depth_loss(out["depth"], out["log_sigma"], target).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    ref.eval()
    idx = torch.arange(test_scenes)
    props, target = _proposals(te, idx, cfg, sigma, torch.Generator().manual_seed(seed + 1), spread)
    with torch.no_grad():
        out = ref(te["features"], te["noc_map"], te["P2"], props, noc_weight=te.get("valid"))
    before = (props.depth - target).abs().tolist()
    after = (out["depth"] - target).abs().tolist()
    m0, m1 = statistics.median(before), statistics.median(after)
    return {"steps": steps, "batch": batch, "coverage": coverage, "median_abs_err_before_m": m0, "median_abs_err_after_m": m1,
            "median_rel_change": (m1 - m0) / m0, "frac_improved": sum(a < b for a, b in zip(after, before)) / len(after),
            "seconds": time.perf_counter() - t0}  # fmt: skip
