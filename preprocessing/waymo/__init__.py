"""Waymo Open Dataset → monojsg shards (v2 Parquet with pyarrow + numpy; v1 TFRecord without TensorFlow).

Public API::

    preprocess_waymo(root_path, out_dir, split, fmt="v2", frame_stride=1, workers=1, resume=False,
                     on_error="fail", backend="local", ...) -> summary dict
    SegmentReader(root, split, segment).frames(stride)   # v2 → CameraFrame
    iter_segment_frames(path)                            # v1 → CameraFrame
    convert_frame(frame, split) -> FrameRecord

The synthetic v2 writer (a Waymo default to try ``preprocess waymo`` on) is
``monojsg.synth.waymo``. See ``docs/waymo.md``.
"""

from .frame import CameraCalibration, CameraFrame, WaymoLabels, convert_frame, frame_objects
from .job import SegmentSource, WaymoJobError, plan_segments, preprocess_waymo
from .v1 import decode_frame, iter_segment_frames
from .v2 import SegmentReader, WaymoSegmentError

__all__ = [
    "CameraCalibration",
    "CameraFrame",
    "SegmentReader",
    "SegmentSource",
    "WaymoJobError",
    "WaymoLabels",
    "WaymoSegmentError",
    "convert_frame",
    "decode_frame",
    "frame_objects",
    "iter_segment_frames",
    "plan_segments",
    "preprocess_waymo",
]
