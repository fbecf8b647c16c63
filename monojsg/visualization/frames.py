"""Per-frame sanity pictures of the supervision written by ``monojsg preprocess``.

:func:`render_frame` composes, for one :class:`~monojsg.schema.FrameRecord`:

(a) the image darkened, with every NOC sample as a dot coloured by its (x, y, z) → (R, G, B);
(b) the image with the visible masks as translucent fills with outlines, the 3D boxes as projected
    wireframes (a cross marks the front face) and class labels; predictions in amber;
(c) a bird's-eye view: lidar points (grey), box footprints with heading ticks, NOC samples coloured
    per object.
A header names the frame and counts objects per class and NOC samples.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import cv2
import numpy as np

from monojsg.geometry import KittiObjects, noc_to_camera, project_box_corners
from monojsg.schema import FrameRecord, rle_to_mask

from .draw import (
    NEAR_PLANE,
    PRED_COLOUR,
    BevCanvas,
    Style,
    bev_extent,
    class_colour,
    draw_box3d,
    draw_labels,
    draw_points,
    header_bar,
    noc_to_rgb,
    object_palette,
    overlay_masks,
)


def decode_image(record: FrameRecord) -> np.ndarray:
    """The frame's stored image bytes → BGR ``uint8 [H, W, 3]``."""
    buf = np.frombuffer(record.image, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"frame {record.frame_id}: stored image bytes do not decode as {record.image_format}")
    return img


def _selected(record: FrameRecord, classes: Sequence[str] | None) -> np.ndarray:
    cls = np.asarray(record.obj_class, dtype=object)
    keep = cls != "DontCare"
    if classes:
        keep &= np.isin(cls, list(classes))
    return np.flatnonzero(keep)


def render_frame(
    record: FrameRecord,
    predictions: KittiObjects | None = None,
    classes: Sequence[str] | None = None,
    bev: BevCanvas | None = None,
    hidden_predictions: int = 0,
    text_scale: float = 1.0,
    index_labels: bool = False,
) -> np.ndarray:
    """Compose the sanity picture of one frame; returns BGR ``uint8``.

    Text, line widths and dots scale with the image width (:class:`~.draw.Style`), times
    ``text_scale`` (a picture to be shown smaller, e.g. in a contact sheet, is drawn with
    proportionally larger text so that it stays legible there); labels are placed without overlap
    (nearest object first) with leader lines where they had to move. The bird's-eye view fits the
    drawn boxes (:func:`~.draw.bev_extent`) unless ``bev`` is given. ``index_labels``: boxes are
    labelled ``#i`` only and the header lists each object (``#i class depth n=NOC``) instead of the
    legend (for contact sheets: :data:`SHEET_LEGEND`). ``hidden_predictions`` (predictions dropped
    by a score threshold) is named in the header.
    """
    img = decode_image(record)
    h, w = img.shape[:2]
    base = Style.for_width(w)
    style = Style(base.unit * float(text_scale))
    P2 = np.asarray(record.P2, dtype=np.float64).reshape(3, 4)
    objs = record.objects()
    sel = _selected(record, classes)
    palette = object_palette(max(record.num_objects, 1))

    # (a) NOC dots on a darkened image
    noc_idx = np.asarray(record.noc_obj_index, dtype=np.int64)
    keep_noc = np.isin(noc_idx, sel)
    panel_a = (img.astype(np.float32) * 0.35).astype(np.uint8)
    panel_a = draw_points(panel_a, record.noc_uv[keep_noc], noc_to_rgb(record.noc_xyz[keep_noc]), radius=style.dot)

    # (b) masks + boxes (+ predictions), then every label at once, placed without overlap
    masks = [rle_to_mask(record.obj_mask_rle[i], h, w) for i in sel]
    panel_b = overlay_masks(img, masks, palette[sel])
    labels: list[tuple[float, str, np.ndarray, tuple[int, int, int]]] = []  # (priority, text, anchor, colour)
    if len(sel):
        uv, z = project_box_corners(objs.location[sel], objs.dims_hwl[sel], objs.rotation_y[sel], P2)
        for j, i in enumerate(sel):
            col = class_colour(objs.cls[i])
            panel_b = draw_box3d(panel_b, uv[j], z[j], col, style.line)
            anchor = _anchor(uv[j], z[j], w, h)
            if anchor is not None:
                text = f"#{i}" if index_labels else _object_text(record, i)
                labels.append((float(objs.location[i, 2]), text, anchor, col))
    if predictions is not None and len(predictions):
        puv, pz = project_box_corners(predictions.location, predictions.dims_hwl, predictions.rotation_y, P2)
        for j in range(len(predictions)):
            panel_b = draw_box3d(panel_b, puv[j], pz[j], PRED_COLOUR, style.thin)
            anchor = _anchor(puv[j], pz[j], w, h)
            if anchor is not None and np.isfinite(predictions.score[j]):
                text = f"{predictions.cls[j]} {predictions.score[j]:.2f}"
                labels.append((1e6 + float(predictions.location[j, 2]), text, anchor, PRED_COLOUR))
    labels.sort(key=lambda t: t[0])
    panel_b = draw_labels(panel_b, [t for _, t, _, _ in labels], np.array([a for _, _, a, _ in labels]).reshape(-1, 4),
                          [c for _, _, _, c in labels], style)  # fmt: skip

    # (c) bird's-eye view, its range fitted to the boxes drawn
    if bev is None:
        xz = [objs[sel].corners()[:, :4][..., [0, 2]].reshape(-1, 2)] if len(sel) else []
        if predictions is not None and len(predictions):
            xz.append(predictions.corners()[:, :4][..., [0, 2]].reshape(-1, 2))
        x_range, z_range, ring = bev_extent(np.concatenate(xz) if xz else np.zeros((0, 2)))
        bev = BevCanvas(x_range, z_range, scale=2 * h / (z_range[1] - z_range[0]), style=style, ring_step=ring)
    canvas = bev
    if record.lidar_xyz is not None and len(record.lidar_xyz):
        canvas.points(np.asarray(record.lidar_xyz)[:, [0, 2]], np.array([150, 150, 150], np.uint8),
                      max(1, base.dot - 1))  # fmt: skip
    if keep_noc.any():
        canvas.points(_noc_cam_xz(record, keep_noc), palette[noc_idx[keep_noc]], style.dot)
    if len(sel):
        corners = objs[sel].corners()
        for j, i in enumerate(sel):
            canvas.box(corners[j], class_colour(objs.cls[i]), style.line, f"#{i}" if index_labels else f"#{i} {objs.cls[i]}")
    if predictions is not None and len(predictions):
        for c in predictions.corners():
            canvas.box(c, PRED_COLOUR, style.thin)
    bev_full = canvas.finish()
    bev_img = cv2.resize(
        bev_full, (int(round(canvas.width * 2 * h / canvas.height)), 2 * h), interpolation=cv2.INTER_AREA
    )

    counts = Counter(str(c) for c in np.asarray(record.obj_class)[sel])
    count_txt = ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "no objects"
    left = np.concatenate([panel_a, panel_b], axis=0)
    body = np.concatenate([left, bev_img], axis=1)
    first = [f"{record.dataset} {record.split} frame {record.frame_id}", count_txt, f"NOC samples {int(keep_noc.sum())}"]
    if predictions is not None:
        first.append(f"{len(predictions)} predictions drawn (amber)")
        if hidden_predictions:
            first.append(f"{hidden_predictions} below the score threshold hidden")
    second = [_object_text(record, i) for i in sel] if index_labels else LEGEND
    header = header_bar(body.shape[1], [first, second] if second else [first], style)
    return np.concatenate([header, body], axis=0)


#: What the three panels of :func:`render_frame` show (the header's second line).
LEGEND = ["top: NOC samples, colour = NOC (x, y, z) -> (R, G, B)",
          "middle: visible masks + 3D boxes (X = front face), labels #object class depth n=NOC samples",
          "right: bird's-eye view (lidar grey, NOC by object)"]  # fmt: skip
#: The legend of a contact sheet of pictures drawn with ``index_labels`` (once, above the sheet).
SHEET_LEGEND = [*LEGEND[:1], "middle: visible masks + 3D boxes (X = front face), labelled #object",
                "right: bird's-eye view (lidar grey, NOC by object)",
                "each header lists #object class depth n=NOC samples"]  # fmt: skip


def _object_text(record: FrameRecord, i: int) -> str:
    """``#i class depth n=NOC`` of object ``i``: the label of its box, or its entry in a sheet's header."""
    z = float(np.asarray(record.obj_location).reshape(-1, 3)[i, 2])
    return f"#{i} {record.obj_class[i]} {z:.1f}m n={int(record.obj_num_noc[i])}"


def _anchor(uv: np.ndarray, z: np.ndarray, w: int, h: int) -> np.ndarray | None:
    """Image-clipped extent ``[4]`` of a projected box's corners in front of the camera (None if none)."""
    ok = (z > NEAR_PLANE) & np.isfinite(uv).all(-1)
    if not ok.any():
        return None
    p = uv[ok]
    x1, y1 = np.clip(p.min(0), 0, [w - 1, h - 1])
    x2, y2 = np.clip(p.max(0), 0, [w - 1, h - 1])
    if x2 <= x1 and (p[:, 0].max() < 0 or p[:, 0].min() > w - 1):
        return None
    return np.array([x1, y1, x2, y2], float)


def _noc_cam_xz(record: FrameRecord, keep: np.ndarray) -> np.ndarray:
    """Camera-frame (x, z) of the kept NOC samples, recovered through their boxes."""
    idx = np.asarray(record.noc_obj_index, dtype=np.int64)[keep]
    loc = np.asarray(record.obj_location).reshape(-1, 3)[idx]
    dims = np.asarray(record.obj_dims_hwl).reshape(-1, 3)[idx]
    ry = np.asarray(record.obj_rotation_y)[idx]
    pts = noc_to_camera(np.asarray(record.noc_xyz, dtype=np.float64)[keep], loc, dims, ry)
    return pts[:, [0, 2]]


def sheet_text_scale(picture_width: int, cell_width: int) -> float:
    """The ``text_scale`` of :func:`render_frame` for a picture ``picture_width`` px wide that a contact
    sheet shows ``cell_width`` px wide: its text then has the picture's own size on the sheet."""
    return max(1.0, picture_width / max(cell_width, 1))


def contact_sheet(
    images: Sequence[np.ndarray], rows: int, cols: int, cell_width: int = 900, legend: Sequence[str] | None = None
) -> np.ndarray:
    """Tile pictures into a ``rows × cols`` grid, each resized to ``cell_width`` wide, under a header bar
    of ``legend`` (wrapped to the sheet's width) when given."""
    cells = []
    for im in images[: rows * cols]:
        s = cell_width / im.shape[1]
        cells.append(cv2.resize(im, (cell_width, int(round(im.shape[0] * s))), interpolation=cv2.INTER_AREA))
    if not cells:
        raise ValueError("no pictures to tile")
    ch = max(c.shape[0] for c in cells)
    blank = np.zeros((ch, cell_width, 3), np.uint8)
    cells = [np.pad(c, ((0, ch - c.shape[0]), (0, 0), (0, 0))) for c in cells]
    cells += [blank] * (rows * cols - len(cells))
    sheet = np.concatenate([np.concatenate(cells[r * cols : (r + 1) * cols], axis=1) for r in range(rows)], axis=0)
    if legend:
        sheet = np.concatenate([header_bar(sheet.shape[1], [list(legend)], Style(1.0)), sheet], axis=0)
    return sheet
