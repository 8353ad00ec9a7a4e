"""``maqp run --record-bag OUT``: the results of every frame as a ROS 2 bag (MCAP storage; optional ``rosbags``).

``OUT`` is a ROS 2 bag folder (``metadata.yaml`` + ``OUT/<name>.mcap``): ``ros2 bag play OUT`` replays it, Foxglove
opens the ``.mcap`` next to the camera bag it came from. Every message is stamped with the input frame's stamp (a
bag source's colour header stamp; otherwise the run's start wall time + the frame's offset) so that the results line
up with the camera topics. All poses and images are in the colour camera's optical frame (``header.frame_id`` =
the input's ``frame_id``, default ``camera_color_optical_frame``; REP 103 optical convention: x right, y down,
z forward; metres).

=============================  ==========================  =============================================================
topic                          type                        content
=============================  ==========================  =============================================================
``/maqp/status``               std_msgs/String             every frame: the status (``ok``, ``grasp_near_hand``, ...,
                                                           ``source_error``) as in results.jsonl
``/maqp/grasp``                geometry_msgs/PoseStamped   frames with status ``ok``: position = the grasp point
                                                           (``point_m``); orientation = a rotation about the optical
                                                           axis, x along the gripper opening, z the approach (along the
                                                           viewing ray) — :func:`maqp.safety.sinks.grasp_quaternion`
``/maqp/grasp/width``          std_msgs/Float32            with each pose: the opening in metres (``width_m``)
``/maqp/grasp/quality``        std_msgs/Float32            with each pose: the protected quality at the centre
``/maqp/hand_mask``            sensor_msgs/Image mono8     the hand mask at frame resolution (255 = hand)
``/maqp/quality``              sensor_msgs/Image 32FC1     the protected quality map put back on the frame (the crop
                                                           square; 0 outside it)
``/maqp/camera_info``          sensor_msgs/CameraInfo      the intrinsics of the frame (when known)
=============================  ==========================  =============================================================

Frames without intrinsics get no pose (``point_m`` is None); the status says ``ok`` all the same.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from maqp.errors import ConfigError
from maqp.safety.sinks import frame_stamp_ns, grasp_quaternion, paste_crop_map, status_of, wall_ns

__all__ = ["RosbagSink", "TOPICS"]

TOPICS = {
    "status": ("/maqp/status", "std_msgs/msg/String"),
    "grasp": ("/maqp/grasp", "geometry_msgs/msg/PoseStamped"),
    "width": ("/maqp/grasp/width", "std_msgs/msg/Float32"),
    "quality_at_grasp": ("/maqp/grasp/quality", "std_msgs/msg/Float32"),
    "hand_mask": ("/maqp/hand_mask", "sensor_msgs/msg/Image"),
    "quality": ("/maqp/quality", "sensor_msgs/msg/Image"),
    "camera_info": ("/maqp/camera_info", "sensor_msgs/msg/CameraInfo"),
}


class RosbagSink:
    """A :class:`~maqp.safety.stream.FrameSink` writing the ROS 2 bag of the module docstring into ``out``.

    out: the bag folder (must not exist). storage: ``'mcap'`` (default) or ``'sqlite3'``. frame_id: used when the
    frame carries none. Raises ConfigError when ``out`` exists or rosbags is missing (at construction, before the
    run starts).
    """

    def __init__(self, out: str | Path, storage: str = "mcap", frame_id: str = "camera_color_optical_frame") -> None:
        from maqp.safety.sources.rosbag import _ros2_typestore, require_rosbags

        require_rosbags()
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.out = Path(out)
        if self.out.exists():
            raise ConfigError(f"--record-bag {self.out}: it exists already; choose a new folder (a ROS 2 bag is "
                              "never overwritten)")
        plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
        if plugin is None:
            raise ConfigError(f"bag storage must be 'mcap' or 'sqlite3', got {storage!r}")
        self.frame_id = frame_id
        self.ts = _ros2_typestore()
        self.base_ns = wall_ns()
        self.counts = {k: 0 for k in TOPICS}
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._w = Writer(self.out, version=9, storage_plugin=plugin)
        self._w.open()
        self._conns = {k: self._w.add_connection(t, mt, typestore=self.ts) for k, (t, mt) in TOPICS.items()}
        self._closed = False

    def _put(self, key: str, msg: Any, stamp: int) -> None:
        self._w.write(self._conns[key], stamp, self.ts.serialize_cdr(msg, TOPICS[key][1]))
        self.counts[key] += 1

    def write(self, frame: Any, result: Any, timings: dict[str, float]) -> None:
        from maqp.safety.sources.rosbag import camera_info_msg, header, image_msg

        ts = self.ts
        stamp = frame_stamp_ns(frame, self.base_ns)
        fid = str((frame.meta or {}).get("frame_id") or self.frame_id)
        self._put("status", ts.types["std_msgs/msg/String"](data=status_of(frame, result)), stamp)
        if frame.ok and frame.intrinsics is not None:
            self._put("camera_info", camera_info_msg(ts, frame.intrinsics, stamp, fid), stamp)
        if result is None:
            return
        g = result.grasp
        if result.ok and g is not None and g.point_m is not None:
            P = ts.types["geometry_msgs/msg/Pose"]
            Point = ts.types["geometry_msgs/msg/Point"]
            Quat = ts.types["geometry_msgs/msg/Quaternion"]
            qx, qy, qz, qw = grasp_quaternion(g.angle)
            pose = P(position=Point(x=float(g.point_m[0]), y=float(g.point_m[1]), z=float(g.point_m[2])),
                     orientation=Quat(x=qx, y=qy, z=qz, w=qw))
            self._put("grasp", ts.types["geometry_msgs/msg/PoseStamped"](header=header(ts, stamp, fid), pose=pose),
                      stamp)
            F32 = ts.types["std_msgs/msg/Float32"]
            self._put("width", F32(data=float(g.width_m) if g.width_m is not None else float("nan")), stamp)
            self._put("quality_at_grasp", F32(data=float(g.quality)), stamp)
        shape = result.frame_shape or frame.shape
        if result.hand_mask is not None:
            m = (np.asarray(result.hand_mask, dtype=bool).astype(np.uint8) * 255)
            self._put("hand_mask", image_msg(ts, m, "mono8", stamp, fid), stamp)
        if result.q_protected is not None and result.geometry is not None and shape is not None:
            q = paste_crop_map(result.q_protected, result.geometry, shape)
            self._put("quality", image_msg(ts, q.astype("<f4"), "32FC1", stamp, fid), stamp)

    def summary(self) -> dict[str, Any]:
        """For the run's summary.json: the bag folder and the message count per topic."""
        return {"record_bag": str(self.out), "messages": {TOPICS[k][0]: n for k, n in self.counts.items()}}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._w.close()
