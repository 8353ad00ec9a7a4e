"""Camera frame sources for the real-time pipeline (``maqp run --source SPEC``).

>>> from maqp.safety.sources import create_source
>>> with create_source("replay:data/realsense/sugar") as src:
...     for frame in src:
...         if not frame.ok:            # a bad frame never stops the stream: it carries an error message
...             print(frame.error); continue
...         frame.rgb, frame.depth, frame.intrinsics     # uint8 H×W×3, float32 H×W metres (0 = hole), Intrinsics

Sources: :class:`ReplaySource` (``replay:DIR``), :class:`RealSenseSource` (``realsense[:SERIAL]``,
``realsense-bag:FILE``; optional pyrealsense2), :class:`SyntheticLiveSource` (``synthetic[:SEED]``),
:class:`RosbagSource` (``rosbag:PATH``: ROS 1/2 bags and MCAP; optional rosbags). The frame
contract (error frames, depth sanitising, missing intrinsics) is in :mod:`maqp.safety.sources.frame`.
"""

from __future__ import annotations

from typing import Any

from maqp.safety.sources.factory import SCHEMES, create_source
from maqp.safety.sources.frame import BaseSource, Frame, FrameSource, error_frame, make_frame, sanitize_depth

__all__ = ["Frame", "FrameSource", "BaseSource", "create_source", "SCHEMES", "sanitize_depth", "make_frame",
           "error_frame", "ReplaySource", "RealSenseSource", "SyntheticLiveSource", "rs_frames_to_frame",
           "rs_intrinsics_to_intrinsics", "RosbagSource"]

_LAZY = {
    "ReplaySource": "maqp.safety.sources.replay",
    "RealSenseSource": "maqp.safety.sources.realsense",
    "rs_frames_to_frame": "maqp.safety.sources.realsense",
    "rs_intrinsics_to_intrinsics": "maqp.safety.sources.realsense",
    "SyntheticLiveSource": "maqp.safety.sources.synthetic",
    "RosbagSource": "maqp.safety.sources.rosbag",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'maqp.safety.sources' has no attribute {name!r}")
