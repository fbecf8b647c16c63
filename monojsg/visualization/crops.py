"""One object's crop with its NOC overlay (the report's galleries)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from monojsg.schema import FrameRecord, rle_to_mask

from .draw import Style, class_colour, draw_points, noc_to_rgb, put_text, text_size
from .frames import decode_image

#: Crop context around the 2D box (fraction of its size per side) and the smallest crop side (px).
CROP_PAD = 0.25
MIN_CROP = 48


def crop_window(box2d: Sequence[float], width: int, height: int) -> tuple[int, int, int, int]:
    """Integer window ``(x1, y1, x2, y2)`` (exclusive ends) around a 2D box, padded and clipped to the image."""
    x1, y1, x2, y2 = (float(v) for v in box2d)
    bw, bh = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    hw = max(bw * (1 + 2 * CROP_PAD), MIN_CROP) / 2
    hh = max(bh * (1 + 2 * CROP_PAD), MIN_CROP) / 2
    a = int(np.clip(np.floor(cx - hw), 0, width - 1))
    b = int(np.clip(np.floor(cy - hh), 0, height - 1))
    c = int(np.clip(np.ceil(cx + hw), a + 1, width))
    d = int(np.clip(np.ceil(cy + hh), b + 1, height))
    return a, b, c, d


def fit_text(text: str, width: int, style: Style, keep_end: bool = False) -> str:
    """``text`` shortened with an ellipsis (at its end, or at its start with ``keep_end``) to ``width`` px."""
    if text_size(text, style.font, style.thickness)[0] <= width:
        return text
    body = text
    while len(body) > 1:
        body = body[1:] if keep_end else body[:-1]
        cand = "..." + body if keep_end else body + "..."
        if text_size(cand, style.font, style.thickness)[0] <= width:
            return cand
    return body


def render_object_crop(
    record: FrameRecord, obj: int, lines: Sequence[str], cell: int = 220, image: np.ndarray | None = None
) -> np.ndarray:
    """The object's neighbourhood with its visible-mask outline and NOC samples (colour = NOC),
    scaled to fit a ``cell × cell`` square, above a caption of ``lines``; BGR ``uint8``.

    A caption line too wide for the cell is cut at its end, except the second (the frame id), which
    keeps its end (``…/1553735853462203`` of a Waymo id). ``image``: the decoded frame, if at hand.
    """
    img = decode_image(record) if image is None else image
    h, w = img.shape[:2]
    x1, y1, x2, y2 = crop_window(record.obj_box2d[obj], w, h)
    crop = img[y1:y2, x1:x2]
    s = min(cell / crop.shape[1], cell / crop.shape[0])
    size = (max(1, int(round(crop.shape[1] * s))), max(1, int(round(crop.shape[0] * s))))
    out = cv2.resize(crop, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    out = (out.astype(np.float32) * 0.6).astype(np.uint8)
    col = class_colour(str(record.obj_class[obj]))
    mask = rle_to_mask(record.obj_mask_rle[obj], h, w)[y1:y2, x1:x2].astype(np.uint8)
    if mask.any():
        m = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, col, 1, cv2.LINE_AA)
    bx = (np.asarray(record.obj_box2d[obj], float) - [x1, y1, x1, y1]) * s
    cv2.rectangle(out, (int(bx[0]), int(bx[1])), (int(bx[2]), int(bx[3])), (200, 200, 200), 1)
    sel = np.asarray(record.noc_obj_index) == obj
    if sel.any():
        uv = (np.asarray(record.noc_uv[sel], float) - [x1, y1]) * s
        out = draw_points(out, uv, noc_to_rgb(record.noc_xyz[sel]), radius=2 if s < 3 else 3)
    canvas = np.full((cell, cell, 3), 24, np.uint8)
    oy, ox = (cell - out.shape[0]) // 2, (cell - out.shape[1]) // 2
    canvas[oy : oy + out.shape[0], ox : ox + out.shape[1]] = out
    style = Style(0.8)
    lh = style.line_height
    cap = np.full((lh * len(lines) + 4, cell, 3), 40, np.uint8)
    for i, line in enumerate(lines):
        line = fit_text(line, cell - 6, style, keep_end=i == 1)
        put_text(cap, line, (3, 2 + (i + 1) * lh - 5), (235, 235, 235), style.font, style.thickness, halo=False)
    return np.concatenate([canvas, cap], axis=0)
