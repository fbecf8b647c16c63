"""Depth-energy curves (paper Fig. 4): how well an object's NOC explain its pixels as its depth moves.

For an object with NOC samples ``noc`` observed at pixels ``p`` the **geometric energy** at a depth
offset Δz is ``E(Δz) = mean‖p − π(P2, R_y·diag(l/2,h/2,w/2)·noc + C(Δz))‖`` where the gravity
centre ``C(Δz)`` slides along its own viewing ray to camera depth ``z + Δz``. With the ground-truth
NOC targets the minimum is at Δz = 0 (to within the quantisation of the samples), which is what
makes the refinement's cost volume informative.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from monojsg.geometry import bottom_centre, gravity_centre, noc_to_camera, project, unproject
from monojsg.schema import FrameRecord

#: Δz range of the paper's Fig. 4 (m) and the default number of samples.
ENERGY_RANGE_M = 1.6
ENERGY_STEPS = 81


def geometric_energy(
    noc: np.ndarray,
    uv: np.ndarray,
    location: np.ndarray,
    dims_hwl: np.ndarray,
    rotation_y: float,
    P2: np.ndarray,
    deltas: np.ndarray,
) -> np.ndarray:
    """``E(Δz)`` for ``deltas [D]`` given ``noc [M, 3]``, pixels ``uv [M, 2]`` and one box; returns ``[D]`` (px)."""
    P2 = np.asarray(P2, dtype=np.float64).reshape(3, 4)
    loc = np.asarray(location, dtype=np.float64)
    dims = np.asarray(dims_hwl, dtype=np.float64)
    c = gravity_centre(loc, dims)
    c_uv, _ = project(c, P2)
    z = c[2] + np.asarray(deltas, dtype=np.float64)  # [D]
    centres = unproject(np.broadcast_to(c_uv, (len(z), 2)), z, P2)  # [D, 3] along the viewing ray
    locs = bottom_centre(centres, np.broadcast_to(dims, (len(z), 3)))
    pts = noc_to_camera(
        np.asarray(noc, dtype=np.float64)[None, :, :],
        locs[:, None, :],
        dims[None, None, :],
        np.full((len(z), 1), rotation_y),
    )  # [D, M, 3]
    proj, _ = project(pts, P2)
    return np.linalg.norm(proj - np.asarray(uv, dtype=np.float64)[None], axis=-1).mean(-1)


def frame_energy_curves(
    record: FrameRecord, deltas: np.ndarray | None = None, classes: Sequence[str] | None = None, min_samples: int = 5
) -> list[dict]:
    """GT energy curves of every object of ``record`` with at least ``min_samples`` NOC samples."""
    deltas = np.linspace(-ENERGY_RANGE_M, ENERGY_RANGE_M, ENERGY_STEPS) if deltas is None else deltas
    out = []
    idx = np.asarray(record.noc_obj_index, dtype=np.int64)
    for i in range(record.num_objects):
        cls = str(record.obj_class[i])
        if cls == "DontCare" or (classes and cls not in classes):
            continue
        sel = idx == i
        if sel.sum() < min_samples:
            continue
        e = geometric_energy(
            record.noc_xyz[sel],
            record.noc_uv[sel],
            record.obj_location[i],
            record.obj_dims_hwl[i],
            float(record.obj_rotation_y[i]),
            record.P2,
            deltas,
        )
        out.append(
            {
                "object": i,
                "class": cls,
                "depth": float(record.obj_location[i][2]),
                "num_samples": int(sel.sum()),
                "deltas": deltas,
                "energy": e,
                "argmin_delta": float(deltas[int(np.argmin(e))]),
            }
        )
    return out


def plot_energy_curves(curves: list[dict], title: str, out_path: str | Path, cols: int = 4) -> Path:
    """One subplot per object: energy vs Δz with the GT depth (Δz = 0) marked; PNG at ``out_path``."""
    import matplotlib

    matplotlib.use("Agg")
    import textwrap

    import matplotlib.pyplot as plt

    if not curves:
        raise ValueError(f"no energy curves to plot for {title!r}")
    n = len(curves)
    cols = min(cols, n)
    rows = (n + cols - 1) // cols
    width = max(3.2 * cols, 4.8)
    fig, axes = plt.subplots(rows, cols, figsize=(width, 2.5 * rows + 0.4), squeeze=False, dpi=90)
    for ax in axes.ravel()[len(curves) :]:
        ax.axis("off")
    for ax, c in zip(axes.ravel(), curves):
        ax.plot(c["deltas"], c["energy"], color="tab:blue", lw=1.5, label="geometric (GT NOC)")
        if "energy_pred" in c:
            ax.plot(c["deltas"], c["energy_pred"], color="tab:orange", lw=1.2, label="predicted NOC")
        ax.axvline(0.0, color="tab:green", ls="--", lw=1, label="GT depth")
        ax.axvline(c["argmin_delta"], color="tab:red", ls=":", lw=1, label="argmin")
        ax.set_title(f"#{c['object']} {c['class']} z={c['depth']:.1f} m (n={c['num_samples']})", fontsize=8)
        ax.set_xlabel("Δz (m)", fontsize=7)
        ax.set_ylabel("mean reprojection error (px)", fontsize=7)
        ax.tick_params(labelsize=6)
    if curves:
        axes.ravel()[0].legend(fontsize=6, loc="upper center")
    fig.suptitle("\n".join(textwrap.wrap(title, int(width * 12))), fontsize=9)  # ≈ 12 characters per inch
    fig.tight_layout()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, metadata={"Software": None})
    plt.close(fig)
    tmp.replace(out)
    return out
