"""KITTI object-benchmark files: label / result lines and velodyne scans.

Label lines have 15 fields (results add a 16th, the score)::

    type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]

``x y z`` is the box's **bottom centre** in the rectified camera frame; ``h w l`` its height,
width, length (m); ``alpha`` the observation angle (``ry − atan2(x, z)``, see
:func:`monojsg.geometry.boxes.ry_to_alpha`). Velodyne files are float32 ``x y z reflectance``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from .boxes import box_corners
from .errors import DataFormatError, read_text_file
from .flip import flip_boxes2d, flip_boxes3d

#: The classes of the KITTI object benchmark's label files (devkit ``readme.txt``).
KITTI_CLASSES = ("Car", "Van", "Truck", "Pedestrian", "Person_sitting", "Cyclist", "Tram", "Misc", "DontCare")

#: Mean box dimensions ``(h, w, l)`` in metres per KITTI class, over the KITTI object training labels:
#: Car / Pedestrian / Cyclist are MonoDLE's ``cls_mean_size`` (KITTI train split, to 8 decimals); the
#: other classes are KITTI training-set means, rounded. The one table of class sizes: the detector's
#: dimension prior, the synthetic scenes and the test fixtures all read it.
KITTI_CLASS_MEAN_HWL: dict[str, tuple[float, float, float]] = {
    "Car": (1.52563191, 1.62856740, 3.88311640),
    "Pedestrian": (1.76255119, 0.66068622, 0.84422524),
    "Cyclist": (1.73698127, 0.59706367, 1.76282397),
    "Van": (2.18, 1.90, 5.07),
    "Person_sitting": (1.27, 0.59, 0.80),
    "Truck": (3.25, 2.59, 10.1),
    "Tram": (3.53, 2.54, 16.1),
    "Misc": (1.91, 1.51, 3.58),
}


@dataclass
class KittiObjects:
    """Per-object fields of one frame as struct-of-arrays (detectron2 ``Instances`` style).

    Shapes: ``cls [N]`` (str), ``truncated [N]``, ``occluded [N]`` (int), ``alpha [N]``,
    ``box2d [N, 4]`` (x1 y1 x2 y2), ``dims_hwl [N, 3]``, ``location [N, 3]`` (bottom centre),
    ``rotation_y [N]``, ``score [N]`` (NaN for ground truth). All float64 except ``cls`` / ``occluded``.
    """

    cls: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    box2d: np.ndarray
    dims_hwl: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray

    @classmethod
    def empty(cls) -> KittiObjects:
        return cls(
            cls=np.zeros(0, dtype=object),
            truncated=np.zeros(0),
            occluded=np.zeros(0, dtype=np.int64),
            alpha=np.zeros(0),
            box2d=np.zeros((0, 4)),
            dims_hwl=np.zeros((0, 3)),
            location=np.zeros((0, 3)),
            rotation_y=np.zeros(0),
            score=np.zeros(0),
        )

    def __len__(self) -> int:
        return int(self.cls.shape[0])

    def __getitem__(self, item) -> KittiObjects:
        return KittiObjects(**{f.name: getattr(self, f.name)[item] for f in fields(self)})

    @staticmethod
    def concat(parts: Sequence[KittiObjects]) -> KittiObjects:
        if not parts:
            return KittiObjects.empty()
        return KittiObjects(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(KittiObjects)})

    def corners(self) -> np.ndarray:
        """``[N, 8, 3]`` box corners in the documented order (rectified camera frame)."""
        return box_corners(self.location, self.dims_hwl, self.rotation_y)

    def flipped(self, width: int) -> KittiObjects:
        """The same objects in the horizontally flipped image of width ``width``."""
        loc, ry, alpha = flip_boxes3d(self.location, self.rotation_y, self.alpha)
        return KittiObjects(
            cls=self.cls.copy(),
            truncated=self.truncated.copy(),
            occluded=self.occluded.copy(),
            alpha=alpha,
            box2d=flip_boxes2d(self.box2d, width),
            dims_hwl=self.dims_hwl.copy(),
            location=loc,
            rotation_y=ry,
            score=self.score.copy(),
        )


def parse_kitti_label_lines(
    lines: Iterable[str], path: str | Path | None = None, *, with_score: bool | None = False
) -> KittiObjects:
    """Parse label (15 fields) or result (16 fields) lines.

    Args:
        with_score: ``False`` labels (15 fields; a 16th is tolerated and read as the score),
            ``True`` results (16 fields required), ``None`` either.
    Raises:
        DataFormatError naming ``path`` and the 1-based line for a wrong field count or a non-number.
    """
    rows: list[list[float]] = []
    names: list[str] = []
    for lineno, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        parts = line.split()
        n = len(parts)
        if with_score is True and n != 16:
            raise DataFormatError(path, f"expected 16 fields (result line with score), got {n}", lineno)
        if with_score is not True and n not in (15, 16):
            raise DataFormatError(path, f"expected 15 fields (or 16 with a score), got {n}", lineno)
        try:
            vals = [float(v) for v in parts[1:]]
        except ValueError:
            bad = next(v for v in parts[1:] if not _is_float(v))
            raise DataFormatError(path, f"non-numeric field {bad!r}", lineno) from None
        if not all(np.isfinite(vals)):
            raise DataFormatError(path, "non-finite field", lineno)
        if n == 15:
            vals.append(np.nan)
        names.append(parts[0])
        rows.append(vals)
    if not rows:
        return KittiObjects.empty()
    a = np.asarray(rows, dtype=np.float64)
    return KittiObjects(
        cls=np.asarray(names, dtype=object),
        truncated=a[:, 0],
        occluded=a[:, 1].astype(np.int64),
        alpha=a[:, 2],
        box2d=a[:, 3:7],
        dims_hwl=a[:, 7:10],
        location=a[:, 10:13],
        rotation_y=a[:, 13],
        score=a[:, 14],
    )


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_kitti_label(path: str | Path, *, with_score: bool | None = False) -> KittiObjects:
    """Read a ``label_2`` (or, with ``with_score=True``, a result) file."""
    p, text = read_text_file(path, "label")
    return parse_kitti_label_lines(text.splitlines(), p, with_score=with_score)


def format_kitti_lines(objects: KittiObjects, *, with_score: bool | None = None) -> list[str]:
    """KITTI lines for ``objects`` (the shared result exporter).

    With a score (``with_score`` True, or None and scores present) the result format
    ``Car -1 -1 alpha x1 y1 x2 y2 h w l x y z ry score`` is used by callers that set truncated /
    occluded to -1; values are written with 2 decimals for geometry (as the official labels) and
    4 for angles and scores.
    """
    out = []
    for i in range(len(objects)):
        s = objects.score[i]
        has_score = (not np.isnan(s)) if with_score is None else with_score
        b, d, loc = objects.box2d[i], objects.dims_hwl[i], objects.location[i]
        trunc = objects.truncated[i]
        trunc_s = f"{trunc:.2f}" if trunc != -1 else "-1"
        line = (
            f"{objects.cls[i]} {trunc_s} {int(objects.occluded[i])} {objects.alpha[i]:.4f} "
            f"{b[0]:.2f} {b[1]:.2f} {b[2]:.2f} {b[3]:.2f} {d[0]:.2f} {d[1]:.2f} {d[2]:.2f} "
            f"{loc[0]:.2f} {loc[1]:.2f} {loc[2]:.2f} {objects.rotation_y[i]:.4f}"
        )
        if has_score:
            line += f" {s:.4f}"
        out.append(line)
    return out


def result_file_name(frame_id: str) -> str:
    """The name of a frame's KITTI result file: ``<frame_id>.txt``, the ``/`` of a Waymo frame id
    (``<segment>/<timestamp>``) written as ``_``, so that a run's result files sit in one folder."""
    return f"{str(frame_id).replace('/', '_')}.txt"


def write_kitti_label(path: str | Path, objects: KittiObjects, *, with_score: bool | None = None) -> None:
    """Write ``objects`` to ``path`` atomically (temporary name, then rename)."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    lines = format_kitti_lines(objects, with_score=with_score)
    tmp.write_text("".join(line + "\n" for line in lines))
    tmp.replace(p)


def read_split_file(path: str | Path) -> list[str]:
    """Frame ids of a split file (``ImageSets/val.txt``): one id per line, blank lines ignored.

    A trailing ``.txt`` is dropped (lists of result files work too); a line with more than one
    token raises :class:`DataFormatError` naming the file and line.
    """
    p, text = read_text_file(path, "split")
    return parse_split_text(text, p)


def parse_split_text(text: str, path: str | Path | None = None) -> list[str]:
    """:func:`read_split_file` on text already read (``path`` names it in errors)."""
    ids = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        tok = raw.strip()
        if not tok:
            continue
        if len(tok.split()) != 1:
            raise DataFormatError(path, f"expected one frame id per line, got {tok[:40]!r}", lineno)
        ids.append(tok[: -len(".txt")] if tok.endswith(".txt") else tok)
    return ids


def read_velodyne(path: str | Path) -> np.ndarray:
    """``[N, 4]`` float32 (x, y, z, reflectance) in the velodyne frame (x forward, y left, z up)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise DataFormatError(p, "velodyne file not found") from None
    return parse_velodyne_bytes(raw, p)


def parse_velodyne_bytes(raw: bytes, path: str | Path | None = None) -> np.ndarray:
    """:func:`read_velodyne` on bytes already read (``path`` names it in errors); a read-only view."""
    if len(raw) % 16 != 0:
        raise DataFormatError(path, f"size {len(raw)} bytes is not a multiple of 16 (4 float32 per point)")
    return np.frombuffer(raw, dtype=np.float32).reshape(-1, 4)


def write_velodyne(path: str | Path, points: np.ndarray) -> None:
    """Write ``[N, 4]`` float32 points atomically."""
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    np.ascontiguousarray(points, dtype=np.float32).tofile(tmp)
    tmp.replace(p)
