"""Synthetic KITTI-format scenes: ray-cast camera images and a simulated HDL-64E scan.

The embedded default dataset: :func:`generate_kitti` writes ``D/training/{image_2,calib,label_2,
velodyne,planes}`` and ``D/ImageSets`` in the exact KITTI object-benchmark format, so the same
``preprocess kitti`` path, loaders, training and evaluation run on it. See ``docs/synth.md``.
:mod:`monojsg.synth.waymo` writes synthetic Waymo v2 segments (exact v2 schema, known points and
boxes) for ``preprocess waymo`` (``docs/waymo.md``).
"""

from .generate import format_summary, generate_kitti, synth_frame, synthetic_calibration

__all__ = ["format_summary", "generate_kitti", "synth_frame", "synthetic_calibration"]
