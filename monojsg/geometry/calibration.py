"""KITTI object-benchmark calibration files (``training/calib/XXXXXX.txt``), parsed by key.

A file holds lines ``KEY: v1 v2 ...``: ``P0..P3`` (3×4), ``R0_rect`` (3×3), ``Tr_velo_to_cam`` and
``Tr_imu_to_velo`` (3×4). Blank lines and unknown keys are tolerated; ``R_rect`` / ``Tr_velo_cam``
(the spellings of some KITTI tools) are accepted as aliases. The raw ``calib_cam_to_cam.txt``
variants of the raw-data recordings are out of scope.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataFormatError, read_text_file

_SIZES = {"P0": 12, "P1": 12, "P2": 12, "P3": 12, "R0_rect": 9, "Tr_velo_to_cam": 12, "Tr_imu_to_velo": 12}
_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_REQUIRED = ("P2",)


def _to4x4(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


@dataclass(frozen=True)
class KittiCalibration:
    """Calibration of one frame. All matrices float64.

    Attributes:
        P2: ``[3, 4]`` left colour camera projection (rectified frame → image).
        R0_rect: ``[3, 3]`` rectifying rotation (camera-0 → rectified camera-0).
        Tr_velo_to_cam: ``[3, 4]`` velodyne → (unrectified) camera-0.
        P: all ``P0..P3`` found, by name.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    P: dict[str, np.ndarray]

    @property
    def lidar_to_cam(self) -> np.ndarray:
        """``[4, 4]`` velodyne → rectified camera: ``R0_rect · Tr_velo_to_cam`` (both as 4×4)."""
        return _to4x4(self.R0_rect) @ _to4x4(self.Tr_velo_to_cam)

    def to_text(self) -> str:
        """Serialise in the official file layout (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo)."""
        rows = []
        for k in ("P0", "P1", "P2", "P3"):
            m = self.P.get(k, self.P2 if k == "P2" else None)
            if m is not None:
                rows.append(f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).reshape(-1)))
        rows.append("R0_rect: " + " ".join(f"{v:.12e}" for v in self.R0_rect.reshape(-1)))
        rows.append("Tr_velo_to_cam: " + " ".join(f"{v:.12e}" for v in self.Tr_velo_to_cam.reshape(-1)))
        imu = self.P.get("Tr_imu_to_velo")
        if imu is not None:
            rows.append("Tr_imu_to_velo: " + " ".join(f"{v:.12e}" for v in imu.reshape(-1)))
        return "\n".join(rows) + "\n"


def parse_kitti_calib_text(text: str, path: str | Path | None = None, *, require_lidar: bool = False) -> KittiCalibration:
    """Parse the text of a calibration file; errors name ``path`` and the line."""
    found: dict[str, np.ndarray] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if ":" not in line:
            raise DataFormatError(path, f"expected 'KEY: values', got {line[:40]!r}", lineno)
        key, _, rest = line.partition(":")
        key = _ALIASES.get(key.strip(), key.strip())
        if key not in _SIZES:
            continue  # extra keys are tolerated
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise DataFormatError(path, f"{key}: non-numeric value in {rest.strip()[:60]!r}", lineno) from None
        if values.size != _SIZES[key]:
            raise DataFormatError(path, f"{key}: expected {_SIZES[key]} numbers, got {values.size}", lineno)
        if not np.all(np.isfinite(values)):
            raise DataFormatError(path, f"{key}: non-finite value", lineno)
        found[key] = values.reshape(3, 3) if key == "R0_rect" else values.reshape(3, 4)
    for key in _REQUIRED:
        if key not in found:
            raise DataFormatError(path, f"missing {key}")
    if require_lidar and "Tr_velo_to_cam" not in found:
        raise DataFormatError(path, "missing Tr_velo_to_cam")
    P2 = found["P2"]
    if abs(P2[2, 0]) > 1e-9 or abs(P2[2, 1]) > 1e-9 or abs(P2[0, 1]) > 1e-6 or abs(P2[1, 0]) > 1e-9:
        raise DataFormatError(path, "P2 is not of the rectified KITTI form [[fu,0,cu,tx],[0,fv,cv,ty],[0,0,1,tz]]")
    return KittiCalibration(
        P2=P2,
        R0_rect=found.get("R0_rect", np.eye(3)),
        Tr_velo_to_cam=found.get("Tr_velo_to_cam", np.zeros((3, 4))),
        P={k: v for k, v in found.items() if k.startswith("P") or k == "Tr_imu_to_velo"},
    )


def read_kitti_calib(path: str | Path, *, require_lidar: bool = False) -> KittiCalibration:
    """Read and parse ``path``; a missing or undecodable file raises :class:`DataFormatError`."""
    p, text = read_text_file(path, "calibration")
    return parse_kitti_calib_text(text, p, require_lidar=require_lidar)
