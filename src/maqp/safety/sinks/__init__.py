"""Per-frame outputs of ``maqp run`` beyond its own files: :class:`~maqp.safety.stream.FrameSink` plug-ins.

* :class:`~maqp.safety.sinks.rosbag.RosbagSink` (``--record-bag OUT``): the results as a ROS 2 bag (MCAP) —
  grasp pose, width, hand mask, protected quality, status — on the input's timestamps (optional ``rosbags``).
* :class:`~maqp.safety.sinks.rerun.RerunSink` (``--rerun`` / ``--rerun-save FILE.rrd``): RGB, depth, hand mask,
  quality before/after protection, the grasp in 2-D and 3-D, per-stage latency (optional ``rerun-sdk``).

Both only read the frame and the result they are given; shared helpers: :func:`frame_stamp_ns`,
:func:`paste_crop_map`, :func:`grasp_quaternion`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

__all__ = ["frame_stamp_ns", "paste_crop_map", "grasp_quaternion", "status_of", "make_sinks"]


def frame_stamp_ns(frame: Any, base_ns: int) -> int:
    """The frame's time stamp in ns: the source's own (``meta['stamp_ns']``, e.g. a bag's header stamp), else
    ``base_ns`` + the frame's ``timestamp`` (seconds since the stream start)."""
    st = (frame.meta or {}).get("stamp_ns")
    if isinstance(st, (int, np.integer)) and not isinstance(st, bool):
        return int(st)
    return int(base_ns) + int(round(float(frame.timestamp) * 1e9))


def wall_ns() -> int:
    return time.time_ns()


def paste_crop_map(q: np.ndarray, geometry: Any, frame_shape: tuple[int, int]) -> np.ndarray:
    """An S×S map of the network input (``q``) put back on the H×W frame: the crop square ``[top:top+side,
    left:left+side]`` gets ``q`` resized to ``side`` (nearest neighbour), 0 elsewhere. float32 ``(H, W)``."""
    h, w = int(frame_shape[0]), int(frame_shape[1])
    out = np.zeros((h, w), dtype=np.float32)
    q = np.asarray(q, dtype=np.float32)
    s = q.shape[0]
    top, left, side = int(geometry.top), int(geometry.left), int(geometry.side)
    idx = (np.arange(side) * s) // side
    rows = np.arange(top, top + side)
    cols = np.arange(left, left + side)
    rk = (rows >= 0) & (rows < h)
    ck = (cols >= 0) & (cols < w)
    out[np.ix_(rows[rk], cols[ck])] = q[np.ix_(idx[rk], idx[ck])]
    return out


def grasp_quaternion(angle: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of the grasp orientation in the camera's optical frame (REP 103: x right, y down, z forward):
    a rotation about the optical axis z so that the pose's x axis is the gripper's opening direction in the image
    (the image angle is counter-clockwise as displayed, rows downwards, so the rotation is by ``-angle``) and its
    z axis is the approach direction, along the viewing ray."""
    phi = -float(angle)
    return (0.0, 0.0, float(np.sin(phi / 2)), float(np.cos(phi / 2)))


def status_of(frame: Any, result: Any) -> str:
    """The status string of a frame as results.jsonl writes it (``source_error`` / ``loop_error`` without result)."""
    if result is not None:
        return str(result.status)
    return "source_error" if not frame.ok else "loop_error"


def make_sinks(record_bag: Any = None, rerun: bool = False, rerun_save: Any = None) -> list[Any]:
    """The sinks of ``maqp run --record-bag OUT --rerun --rerun-save FILE.rrd`` (ConfigError before the run for a bag
    folder that exists, a missing optional package, a save file not ending in ``.rrd``)."""
    sinks: list[Any] = []
    if record_bag is not None:
        from maqp.safety.sinks.rosbag import RosbagSink

        sinks.append(RosbagSink(record_bag))
    if rerun or rerun_save is not None:
        from maqp.safety.sinks.rerun import RerunSink

        try:
            sinks.append(RerunSink(spawn=rerun, save=rerun_save))
        except BaseException:
            for s in sinks:
                s.close()
            raise
    return sinks
