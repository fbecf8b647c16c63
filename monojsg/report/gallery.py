"""Gallery crops: decode only the frames of the objects shown (random access by manifest index)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from monojsg.schema import ShardReader
from monojsg.visualization.crops import render_object_crop
from monojsg.visualization.frames import contact_sheet, decode_image

#: The columns a crop needs (the image, the object's box and mask, the NOC samples).
CROP_COLUMNS = ("image", "image_format", "image_height", "image_width", "obj_class", "obj_box2d", "obj_mask_rle",
                "noc_obj_index", "noc_uv", "noc_xyz")  # fmt: skip
CELL = 220


@dataclass
class GalleryItem:
    path: str  # relative to the report folder
    frame_id: str
    frame_index: int
    object: int
    caption: list[str]
    command: str  # the viz command that opens the frame


def caption_lines(row: dict) -> list[str]:
    """``#object class depth n=NOC``, the frame id, and the suspicion reason (if any)."""
    lines = [f"#{row['object']} {row['class']} {row['depth']:.1f} m  n={row['num_noc']}", f"{row['frame_id']}"]
    if row.get("suspicion_reason"):
        lines.append(str(row["suspicion_reason"]))
    return lines


def render_gallery(
    root: str | Path, rows: list[dict], out_dir: Path, rel_dir: str, prefix: str, sheet_cols: int = 6
) -> tuple[list[GalleryItem], str | None]:
    """Crops of ``rows`` (gallery entries of :class:`~monojsg.report.aggregate.SetAggregates`) as PNGs
    under ``out_dir / rel_dir``, plus a contact sheet ``<prefix>_sheet.png``; returns the items and the
    sheet's relative path (None when there are no rows)."""
    if not rows:
        return [], None
    reader = ShardReader(root, columns=CROP_COLUMNS)
    folder = out_dir / rel_dir
    folder.mkdir(parents=True, exist_ok=True)
    items: list[GalleryItem] = []
    pics: dict[int, np.ndarray] = {}
    order = sorted(range(len(rows)), key=lambda k: (rows[k]["frame_index"], rows[k]["object"]))
    cache: tuple[int, np.ndarray] | None = None
    for k in order:
        row = rows[k]
        fi = int(row["frame_index"])
        rec = reader[fi]
        if rec.frame_id != row["frame_id"]:  # the shard set changed since the tables were written
            raise RuntimeError(f"{root}: frame {fi} is {rec.frame_id}, expected {row['frame_id']}")
        if cache is None or cache[0] != fi:
            cache = (fi, decode_image(rec))
        lines = caption_lines(row)
        pic = render_object_crop(rec, int(row["object"]), lines[:2], cell=CELL, image=cache[1])
        name = f"{prefix}_{k:02d}.png"
        cv2.imwrite(str(folder / name), pic, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        pics[k] = pic
        cmd = f"monojsg viz noc {root} --frame-id {row['frame_id']} --out-dir viz"
        items.append(GalleryItem(f"{rel_dir}/{name}", row["frame_id"], fi, int(row["object"]), lines, cmd))
    reader.close()
    items.sort(key=lambda it: int(it.path.rsplit("_", 1)[1].split(".")[0]))
    ordered = [pics[k] for k in range(len(rows))]
    cols = min(sheet_cols, len(ordered))
    sheet = contact_sheet(ordered, (len(ordered) + cols - 1) // cols, cols, cell_width=CELL)
    sheet_name = f"{prefix}_sheet.png"
    cv2.imwrite(str(folder / sheet_name), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    return items, f"{rel_dir}/{sheet_name}"
