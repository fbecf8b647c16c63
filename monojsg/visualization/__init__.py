"""Visual sanity checks of NOC targets, masks, boxes and depth-energy curves (``monojsg viz``).

Depends only on :mod:`monojsg.geometry` and :mod:`monojsg.schema` (plus OpenCV, matplotlib,
open3d, trimesh); never on torch models.
"""

from .crops import render_object_crop
from .draw import BevCanvas, Style, draw_box3d, draw_labels, draw_points, noc_to_rgb, overlay_masks, place_labels
from .energy import frame_energy_curves, geometric_energy, plot_energy_curves
from .export3d import export_frame_glb, export_frame_ply, frame_point_cloud
from .frames import contact_sheet, decode_image, render_frame

__all__ = [
    "BevCanvas",
    "Style",
    "contact_sheet",
    "decode_image",
    "draw_box3d",
    "draw_labels",
    "draw_points",
    "export_frame_glb",
    "export_frame_ply",
    "frame_energy_curves",
    "frame_point_cloud",
    "geometric_energy",
    "noc_to_rgb",
    "overlay_masks",
    "place_labels",
    "plot_energy_curves",
    "render_frame",
    "render_object_crop",
]
