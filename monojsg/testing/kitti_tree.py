"""KITTI trees of any size made from a few real frames, for the tests and the preprocessing benchmark."""

from __future__ import annotations

import shutil
from collections.abc import Iterable
from pathlib import Path

from monojsg.preprocessing.kitti.pipeline import IMAGE_EXTENSIONS, resolve_root

#: The KITTI object folders of a frame and their file suffix (None: the image's own).
KITTI_PARTS = {"image_2": None, "calib": ".txt", "label_2": ".txt", "velodyne": ".bin"}


def repeated_kitti_tree(
    src_root: str | Path,
    dst: str | Path,
    frames: int,
    *,
    folder: str = "training",
    parts: Iterable[str] = tuple(KITTI_PARTS),
    copy: bool = False,
) -> list[str]:
    """A KITTI tree of ``frames`` frames under ``dst/folder`` whose files link to (or copy) the frames of
    ``src_root/training`` cyclically, in sorted order; returns the new frame ids ``000000, 000001, …``.

    Args:
        src_root: a KITTI root (``training/`` in it or in ``object/``), e.g. the 8 real samples.
        parts: the folders to make (of :data:`KITTI_PARTS`). copy: copy the files instead of symlinking.
    """
    src = Path(resolve_root(src_root)) / "training"
    images = sorted(p for p in (src / "image_2").iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    if not images:
        raise FileNotFoundError(f"{src / 'image_2'}: no images to repeat")
    ids = [f"{i:06d}" for i in range(frames)]
    for sub in parts:
        ext = KITTI_PARTS[sub]
        d = Path(dst) / folder / sub
        d.mkdir(parents=True, exist_ok=True)
        for i, fid in enumerate(ids):
            img = images[i % len(images)]
            source = (img if ext is None else src / sub / f"{img.stem}{ext}").resolve()
            target = d / f"{fid}{img.suffix if ext is None else ext}"
            shutil.copyfile(source, target) if copy else target.symlink_to(source)
    return ids
