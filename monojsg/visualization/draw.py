"""Drawing primitives on numpy images (BGR ``uint8 [H, W, 3]``, OpenCV's layout).

Pure functions: they take an image and return a new one, so tests can check the pixels they set.
Geometry comes from :mod:`monojsg.geometry` (corner order, edges, front face, projection).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from monojsg.geometry import BOX_EDGES, FRONT_FACE

#: BGR colours per class (ground truth); predictions are drawn in :data:`PRED_COLOUR`.
CLASS_COLOURS: dict[str, tuple[int, int, int]] = {
    "Car": (60, 200, 60),
    "Van": (40, 140, 40),
    "Truck": (40, 110, 40),
    "Pedestrian": (60, 60, 230),
    "Person_sitting": (40, 40, 170),
    "Cyclist": (230, 160, 40),
    "Tram": (170, 120, 30),
    "Misc": (160, 160, 160),
    "DontCare": (110, 110, 110),
}
PRED_COLOUR = (0, 215, 255)  # amber, distinct from every class colour
DEFAULT_COLOUR = (200, 200, 200)
FONT = cv2.FONT_HERSHEY_SIMPLEX
#: Image width (px) at which :class:`Style` has unit scale (KITTI's 1242-px colour images).
REFERENCE_WIDTH = 1242
#: Corners nearer than this (m) are treated as behind the camera and their edges are not drawn.
NEAR_PLANE = 0.1


def class_colour(name: str) -> tuple[int, int, int]:
    return CLASS_COLOURS.get(str(name), DEFAULT_COLOUR)


def noc_to_rgb(noc: np.ndarray) -> np.ndarray:
    """NOC ``[M, 3]`` in [−1, 1] → colours ``uint8 [M, 3]`` in **BGR** order with x→R, y→G, z→B."""
    rgb = np.clip((np.asarray(noc, dtype=np.float64) + 1.0) * 127.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(rgb[:, ::-1])


def object_palette(n: int, seed: int = 7) -> np.ndarray:
    """``n`` distinct, deterministic BGR colours ``uint8 [n, 3]`` (golden-ratio hues)."""
    hues = (np.arange(n) * 0.618033988749895 + seed * 0.1) % 1.0
    hsv = np.stack([hues * 179, np.full(n, 200), np.full(n, 255)], axis=-1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0] if n else np.zeros((0, 3), np.uint8)


def draw_points(image: np.ndarray, uv: np.ndarray, colours: np.ndarray, radius: int = 1) -> np.ndarray:
    """Stamp square dots of half-size ``radius - 1`` at ``uv [M, 2]`` (pixel centres at integers).

    ``colours`` is ``[M, 3]`` or one colour ``[3]``. Points outside the image are dropped.
    """
    out = image.copy()
    h, w = out.shape[:2]
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    cols = np.broadcast_to(np.asarray(colours, dtype=np.uint8), (len(uv), 3))
    c = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    r = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    k = max(int(radius) - 1, 0)
    offs = np.arange(-k, k + 1)
    dr, dc = (a.reshape(-1) for a in np.meshgrid(offs, offs, indexing="ij"))
    # point-major order, so that a later point's whole dot is drawn over an earlier one
    rr = (r[:, None] + dr[None, :]).reshape(-1)
    cc = (c[:, None] + dc[None, :]).reshape(-1)
    cols = np.repeat(cols, len(dr), axis=0)
    ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    out[rr[ok], cc[ok]] = cols[ok]
    return out


def draw_box3d(
    image: np.ndarray,
    corners_uv: np.ndarray,
    corners_z: np.ndarray,
    colour: Sequence[int],
    thickness: int = 2,
    label: str | None = None,
) -> np.ndarray:
    """Projected 3D box wireframe (12 edges) with a cross on the front face and an optional label.

    Args:
        corners_uv: ``[8, 2]`` projected corners (documented corner order); corners_z: ``[8]`` camera z.
    """
    out = image.copy()
    uv = np.asarray(corners_uv, dtype=np.float64)
    z = np.asarray(corners_z, dtype=np.float64)
    if not np.all(np.isfinite(uv)):
        return out
    col = tuple(int(c) for c in colour)
    pts = np.round(uv).astype(np.int64)
    for a, b in BOX_EDGES:
        if z[a] > NEAR_PLANE and z[b] > NEAR_PLANE:
            cv2.line(out, tuple(pts[a]), tuple(pts[b]), col, thickness, cv2.LINE_AA)
    f = FRONT_FACE
    if np.all(z[f] > NEAR_PLANE):  # front-face marker: its two diagonals
        cv2.line(out, tuple(pts[f[0]]), tuple(pts[f[2]]), col, max(1, thickness - 1), cv2.LINE_AA)
        cv2.line(out, tuple(pts[f[1]]), tuple(pts[f[3]]), col, max(1, thickness - 1), cv2.LINE_AA)
    if label and np.any(z > NEAR_PLANE):
        vis = uv[z > NEAR_PLANE]
        x0, y0 = int(vis[:, 0].min()), int(vis[:, 1].min()) - 4
        put_text(out, label, (x0, max(y0, 12)), col, scale=0.45)
    return out


def draw_box2d(image: np.ndarray, box: Sequence[float], colour: Sequence[int], thickness: int = 1) -> np.ndarray:
    out = image.copy()
    x1, y1, x2, y2 = (int(round(v)) for v in box)
    cv2.rectangle(out, (x1, y1), (x2, y2), tuple(int(c) for c in colour), thickness)
    return out


def overlay_masks(
    image: np.ndarray, masks: Sequence[np.ndarray], colours: np.ndarray, alpha: float = 0.4, outline: bool = True
) -> np.ndarray:
    """Blend each bool ``[H, W]`` mask in its colour (``alpha``) and draw its outline."""
    out = image.astype(np.float32)
    for m, col in zip(masks, colours):
        m = np.asarray(m, dtype=bool)
        if not m.any():
            continue
        out[m] = (1 - alpha) * out[m] + alpha * np.asarray(col, dtype=np.float32)
    res = np.clip(out, 0, 255).astype(np.uint8)
    if outline:
        for m, col in zip(masks, colours):
            m8 = np.asarray(m, dtype=np.uint8)
            if m8.any():
                contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                cv2.drawContours(res, contours, -1, tuple(int(c) for c in col), 1)
    return res


def text_size(text: str, scale: float, thickness: int = 1) -> tuple[int, int, int]:
    """``(width, height above the baseline, descent)`` in pixels of ``text`` drawn by :func:`put_text`."""
    (w, h), base = cv2.getTextSize(text, FONT, scale, thickness)
    halo = halo_width(thickness)
    return w + 2 * halo, h + halo, base + halo


def halo_width(thickness: int) -> int:
    return max(1, int(thickness))


def put_text(
    image: np.ndarray, text: str, org: tuple[int, int], colour=(255, 255, 255), scale: float = 0.5,
    thickness: int = 1, halo: bool = True,
) -> None:
    """Text at ``org`` (left end of the baseline) with a dark halo (in place), readable on any background.

    The halo is the same glyphs in black, stamped at offsets of ``halo_width`` pixels, so it is
    registered with the text whatever its length (a thicker black copy is not: OpenCV advances
    each glyph by its stroke width, so a long thick copy drifts to the right of the thin one).
    """
    x, y = int(org[0]), int(org[1])
    if halo:
        r = halo_width(thickness)
        for dx in (-r, 0, r):
            for dy in (-r, 0, r):
                if dx or dy:
                    cv2.putText(image, text, (x + dx, y + dy), FONT, scale, (0, 0, 0), thickness, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), FONT, scale, tuple(int(c) for c in colour), thickness, cv2.LINE_AA)


@dataclass(frozen=True)
class Style:
    """Font scale, text thickness, line widths and dot radius for an image ``width`` pixels wide.

    Sized for KITTI's 1242-px images at ``unit = 1`` and scaled linearly (Waymo's 1920-px FRONT
    images get 1.55×), never below what stays legible on a small image.
    """

    unit: float

    @classmethod
    def for_width(cls, width: int) -> Style:
        return cls(max(float(width) / REFERENCE_WIDTH, 0.45))

    @property
    def font(self) -> float:
        return max(0.42, 0.5 * self.unit)

    @property
    def thickness(self) -> int:
        return max(1, int(round(self.unit)))

    @property
    def line(self) -> int:
        return max(1, int(round(2 * self.unit)))

    @property
    def thin(self) -> int:
        return max(1, int(round(self.unit)))

    @property
    def dot(self) -> int:
        return max(2, int(round(2 * self.unit)))

    @property
    def line_height(self) -> int:
        return text_size("Ag", self.font, self.thickness)[1] + text_size("Ag", self.font, self.thickness)[2] + 4


def wrap_segments(segments: Sequence[str], width: int, scale: float, thickness: int, sep: str = " | ") -> list[str]:
    """Join ``segments`` with ``sep`` into lines no wider than ``width`` px (a segment too long alone is cut)."""
    lines: list[str] = []
    cur = ""
    for seg in segments:
        cand = seg if not cur else cur + sep + seg
        if text_size(cand, scale, thickness)[0] <= width:
            cur = cand
            continue
        if cur:
            lines.append(cur)
        cur = seg
        while text_size(cur, scale, thickness)[0] > width and len(cur) > 4:
            cur = cur[:-2]
            if text_size(cur + "…", scale, thickness)[0] <= width:
                cur = cur + "…"
                break
    if cur:
        lines.append(cur)
    return lines


def header_bar(width: int, lines: Sequence[str | Sequence[str]], style: Style | None = None) -> np.ndarray:
    """A dark bar with ``lines`` of text; a line given as a list of segments is wrapped at ``" | "``
    so that nothing is clipped at the right edge."""
    style = style or Style.for_width(width)
    margin = max(6, int(6 * style.unit))
    out_lines: list[str] = []
    for line in lines:
        segs = [line] if isinstance(line, str) else list(line)
        out_lines += wrap_segments(segs, width - 2 * margin, style.font, style.thickness)
    lh = style.line_height
    bar = np.full((lh * len(out_lines) + margin, width, 3), 32, np.uint8)
    for i, line in enumerate(out_lines):
        asc = text_size(line, style.font, style.thickness)[1]
        put_text(bar, line, (margin, margin // 2 + asc + i * lh), (235, 235, 235), style.font, style.thickness,
                 halo=False)  # fmt: skip
    return bar


def readable(colour: Sequence[int], floor: int = 200) -> tuple[int, int, int]:
    """A class colour brightened (hue kept) until its strongest channel reaches ``floor``, for text."""
    c = np.asarray(colour, dtype=np.float64)
    m = c.max()
    if m >= floor or m <= 0:
        return tuple(int(v) for v in c)
    return tuple(int(round(v)) for v in c * (floor / m))


def rects_overlap(a: Sequence[float], b: Sequence[float]) -> bool:
    """Axis-aligned rectangles ``(x1, y1, x2, y2)`` (inclusive-exclusive) overlap."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def place_labels(
    anchors: np.ndarray, sizes: np.ndarray, image_size: tuple[int, int], gap: int = 2, taken: np.ndarray | None = None
) -> np.ndarray:
    """Non-overlapping positions for text labels, each as near its anchor as possible.

    Args:
        anchors: ``[K, 4]`` boxes (x1, y1, x2, y2) the labels belong to (e.g. the projected 3D box).
        sizes: ``[K, 2]`` label (width, height) in pixels. image_size: ``(width, height)``.
    Returns:
        ``[K, 4]`` label rectangles (x1, y1, x2, y2), pairwise disjoint and inside the image where
        the image is large enough. Labels are placed in the given order (put the most important
        first): above the anchor's top-left, below its bottom-left, then stepping upwards and
        downwards in label-height steps, then sideways; a label that lands away from its anchor
        should get a leader line (:func:`label_leader`). ``taken``: ``[T, 4]`` rectangles already
        occupied (other text) that no label may overlap.
    """
    W, H = image_size
    placed: list[np.ndarray] = [] if taken is None else [np.asarray(t, float) for t in np.reshape(taken, (-1, 4))]
    out = np.zeros((len(anchors), 4))
    for k, ((ax1, ay1, _ax2, ay2), (w, h)) in enumerate(zip(np.asarray(anchors, float), np.asarray(sizes, float))):
        x0 = float(np.clip(ax1, 0, max(W - w, 0)))
        step = h + gap
        cands = [(x0, ay1 - gap - h), (x0, ay2 + gap)]
        for i in range(1, 40):
            cands += [(x0, ay1 - gap - h - i * step), (x0, ay2 + gap + i * step)]
        for i in range(1, 12):
            for dy in (ay1 - gap - h, ay2 + gap):
                cands += [(x0 + i * w / 2, dy), (x0 - i * w / 2, dy)]
        best = None
        for cx, cy in cands:
            cx = float(np.clip(cx, 0, max(W - w, 0)))
            cy = float(np.clip(cy, 0, max(H - h, 0)))
            r = np.array([cx, cy, cx + w, cy + h])
            if not any(rects_overlap(r, p) for p in placed):
                best = r
                break
        if best is None:  # nowhere free: keep the first candidate (only in very crowded pictures)
            cx, cy = cands[0]
            best = np.array([cx, max(cy, 0), cx + w, max(cy, 0) + h])
        placed.append(best)
        out[k] = best
    return out


def label_leader(label: Sequence[float], anchor: Sequence[float]) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """A leader line from a label rectangle to its anchor box, or None when they touch."""
    lx1, ly1, lx2, ly2 = label
    ax1, ay1, ax2, ay2 = anchor
    if lx1 <= ax2 + 1 and ax1 <= lx2 + 1 and ly1 <= ay2 + 3 and ay1 <= ly2 + 3:
        return None
    # from the label edge nearest the anchor to the nearest point of the anchor box
    py = ly2 if ly2 < ay1 else (ly1 if ly1 > ay2 else (ly1 + ly2) / 2)
    px = float(np.clip((ax1 + ax2) / 2, lx1, lx2))
    qx = float(np.clip(px, ax1, ax2))
    qy = float(np.clip(py, ay1, ay2))
    return (int(round(px)), int(round(py))), (int(round(qx)), int(round(qy)))


def draw_labels(
    image: np.ndarray, labels: Sequence[str], anchors: np.ndarray, colours: Sequence[Sequence[int]], style: Style,
    taken: np.ndarray | None = None,
) -> np.ndarray:
    """Draw ``labels`` near their ``anchors [K, 4]`` without overlap (:func:`place_labels`, which also
    keeps them off the ``taken`` rectangles), with leader lines for those that had to move away."""
    out = image.copy()
    if not len(labels):
        return out
    sizes = np.array([text_size(t, style.font, style.thickness)[:2] for t in labels], float)
    sizes[:, 1] += np.array([text_size(t, style.font, style.thickness)[2] for t in labels])
    rects = place_labels(np.asarray(anchors, float), sizes, (out.shape[1], out.shape[0]), taken=taken)
    for r, a, col in zip(rects, anchors, colours):
        col = tuple(int(c) for c in col)
        lead = label_leader(r, a)
        if lead is not None:
            cv2.line(out, lead[0], lead[1], (0, 0, 0), style.thin + 2, cv2.LINE_AA)
            cv2.line(out, lead[0], lead[1], col, style.thin, cv2.LINE_AA)
    for t, r, col in zip(labels, rects, colours):
        asc = text_size(t, style.font, style.thickness)[1]
        put_text(out, t, (int(r[0]) + halo_width(style.thickness), int(r[1]) + asc), readable(col), style.font,
                 style.thickness)  # fmt: skip
    return out


#: Depth (m) a bird's-eye view shows when there is nothing to fit (KITTI's usual labelled range).
BEV_DEFAULT_DEPTH = 70.0
#: The farthest a bird's-eye view reaches (m), so that one wild prediction cannot shrink the scene.
BEV_MAX_DEPTH = 120.0
#: Lateral half-width per metre of depth when the objects need no more (KITTI's usual 60 m × 70 m view).
BEV_HALF_WIDTH_PER_DEPTH = 30.0 / 70.0


def bev_ring_step(depth: float) -> float:
    """Spacing (m) of the range rings for a view ``depth`` metres deep: 3 to 10 rings."""
    return 2.0 if depth <= 10 else 5.0 if depth <= 30 else 10.0


def bev_extent(xz: np.ndarray, default_depth: float = BEV_DEFAULT_DEPTH, max_depth: float = BEV_MAX_DEPTH
               ) -> tuple[tuple[float, float], tuple[float, float], float]:  # fmt: skip
    """``(x_range, z_range, ring_step)`` of a bird's-eye view that holds every point of ``xz [M, 2]``
    (camera-frame x, z of box corners, metres).

    The rings go to the farthest point rounded up to a whole ring step (:func:`bev_ring_step`), the
    depth axis ends 5 % past the last ring (room for its label and the labels above the farthest box),
    and the lateral range is symmetric about the camera: the widest point plus 1 m, at least
    :data:`BEV_HALF_WIDTH_PER_DEPTH` of the depth. Points beyond ``max_depth`` are left out; without
    points the view is ``default_depth`` deep.
    """
    xz = np.asarray(xz, dtype=np.float64).reshape(-1, 2)
    xz = xz[np.isfinite(xz).all(1) & (xz[:, 1] <= max_depth)]
    far = float(xz[:, 1].max()) if len(xz) else default_depth
    far = max(far, 1.0)
    step = bev_ring_step(far)
    rings_to = step * float(np.ceil(far / step - 1e-9))
    z_hi = rings_to * 1.05
    z_lo = min(0.0, float(np.floor(xz[:, 1].min()))) if len(xz) else 0.0
    half = float(np.ceil(max(np.abs(xz[:, 0]).max() + 1.0 if len(xz) else 0.0, BEV_HALF_WIDTH_PER_DEPTH * z_hi)))
    return (-half, half), (z_lo, z_hi), step


class BevCanvas:
    """Bird's-eye view of the rectified camera frame: x right, z forward (up in the picture).

    ``x_range`` / ``z_range`` in metres, ``scale`` pixels per metre, range rings every ``ring_step``
    metres (labelled just inside each ring), text and lines sized by ``style``. Box labels are
    collected and placed without overlap by :meth:`finish`. :func:`bev_extent` fits the ranges to a
    frame's objects.
    """

    def __init__(
        self, x_range=(-30.0, 30.0), z_range=(0.0, 70.0), scale: float = 8.0, style: Style | None = None,
        ring_step: float = 10.0,
    ) -> None:  # fmt: skip
        self.x_range, self.z_range, self.scale = x_range, z_range, scale
        self.style = style or Style(1.0)
        self.width = int(round((x_range[1] - x_range[0]) * scale))
        self.height = int(round((z_range[1] - z_range[0]) * scale))
        self.image = np.full((self.height, self.width, 3), 18, np.uint8)
        self._labels: list[tuple[str, np.ndarray, tuple[int, int, int]]] = []
        origin = self.to_px(np.array([[0.0, 0.0]]))[0]
        self._rings = [k * ring_step for k in range(1, int(np.floor(z_range[1] / ring_step + 1e-9)) + 1)]
        for d in self._rings:
            cv2.circle(self.image, origin.tolist(), int(round(d * scale)), (55, 55, 55), self.style.thin)

    def to_px(self, xz: np.ndarray) -> np.ndarray:
        """``[M, 2]`` (x, z) metres → integer pixel (col, row)."""
        xz = np.asarray(xz, dtype=np.float64).reshape(-1, 2)
        col = (xz[:, 0] - self.x_range[0]) * self.scale
        row = (self.z_range[1] - xz[:, 1]) * self.scale
        return np.stack([col, row], -1).round().astype(np.int64)

    def points(self, xz: np.ndarray, colours, radius: int = 1) -> None:
        px = self.to_px(xz).astype(np.float64)
        self.image = draw_points(self.image, px, colours, radius)

    def box(self, corners: np.ndarray, colour, thickness: int = 2, label: str | None = None) -> None:
        """Footprint of a box from its 8 camera-frame corners ``[8, 3]`` with a heading tick."""
        foot = self.to_px(corners[:4][:, [0, 2]])
        col = tuple(int(c) for c in colour)
        cv2.polylines(self.image, [foot.reshape(-1, 1, 2).astype(np.int32)], True, col, thickness, cv2.LINE_AA)
        centre = corners[:4][:, [0, 2]].mean(0)
        front = corners[FRONT_FACE[:2]][:, [0, 2]].mean(0)  # bottom edge of the front face
        a, b = self.to_px(np.stack([centre, front]))
        cv2.line(self.image, tuple(a), tuple(b), col, thickness, cv2.LINE_AA)
        if label:
            rect = np.array([foot[:, 0].min(), foot[:, 1].min(), foot[:, 0].max(), foot[:, 1].max()], float)
            self._labels.append((label, rect, col))

    def finish(self) -> np.ndarray:
        """The canvas with the range rings' labels (over the boxes, just inside each ring's top) and the
        collected box labels (nearest box first, off the ring labels and each other) drawn."""
        out = self.image.copy()
        style = Style(self.style.unit * 0.8)
        origin = self.to_px(np.array([[0.0, 0.0]]))[0]
        rings = []
        for d in self._rings:
            text = f"{d:g} m"
            w, asc, desc = text_size(text, style.font, style.thin)
            x, top = int(origin[0]) + 4, int(origin[1]) - int(round(d * self.scale)) + 3
            put_text(out, text, (x + halo_width(style.thin), top + asc), (150, 150, 150), style.font, style.thin)
            rings.append([x, top, x + w, top + asc + desc])
        if not self._labels:
            return out
        order = sorted(range(len(self._labels)), key=lambda k: -self._labels[k][1][3])  # largest row = nearest
        labs = [self._labels[k] for k in order]
        return draw_labels(out, [t for t, _, _ in labs], np.stack([r for _, r, _ in labs]),
                           [c for _, _, c in labs], style, taken=np.array(rings, float).reshape(-1, 4))  # fmt: skip
