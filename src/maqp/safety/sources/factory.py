"""``create_source(spec, **kw)``: the frame-source spec strings of ``maqp run --source``.

==========================  ==========================================================================
spec                        source
==========================  ==========================================================================
``replay:DIR``              :class:`ReplaySource` over the folder ``DIR`` (recorded colour + depth files)
``realsense``               :class:`RealSenseSource`, the first connected RealSense D4xx
``realsense:SERIAL``        :class:`RealSenseSource` of the camera with that serial number
``realsense-bag:FILE``      :class:`RealSenseSource` playing back a recording (``.bag`` / ``.db3``)
``synthetic``               :class:`SyntheticLiveSource`, seed 0
``synthetic:SEED``          :class:`SyntheticLiveSource` with that (non-negative integer) seed
``rosbag:PATH``             :class:`~maqp.safety.sources.rosbag.RosbagSource`: a ROS 1 ``.bag``, a ROS 2 bag
                            folder, a ``.db3`` or ``.mcap`` file (optional ``rosbags``; no ROS install)
==========================  ==========================================================================

Keyword arguments go to the source's constructor; one it does not take is a ConfigError naming it and listing the
accepted ones. Paths may contain ``:`` (only the first ``:`` separates the scheme).
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, Callable

from maqp.errors import ConfigError, DataError

__all__ = ["create_source", "SCHEMES"]

#: scheme -> one-line description (for help texts and error messages).
SCHEMES = {
    "replay": "replay:DIR — recorded NAME-color.png + NAME-depth.png frames in DIR",
    "realsense": "realsense[:SERIAL] — a live RealSense D4xx camera (needs pyrealsense2)",
    "realsense-bag": "realsense-bag:FILE — play back a RealSense recording (.bag/.db3; needs pyrealsense2)",
    "synthetic": "synthetic[:SEED] — a synthetic tabletop scene with a moving hand",
    "rosbag": "rosbag:PATH — colour + aligned depth + CameraInfo topics of a ROS 1/2 bag (.bag, bag folder, .db3, "
              ".mcap; needs rosbags)",
}


def _call(cls: Callable[..., Any], spec: str, args: dict[str, Any], kw: dict[str, Any]) -> Any:
    params = inspect.signature(cls).parameters
    bad = [k for k in kw if k not in params or k in args]
    if bad:
        accepted = [p for p in params if p not in args]
        raise ConfigError(f"source {spec!r}: unknown option(s) {', '.join(map(repr, bad))}; "
                          f"{cls.__name__} accepts {', '.join(accepted)}")
    return cls(**args, **kw)


def create_source(spec: str, **kw: Any) -> Any:
    """Build a frame source from a spec string (table in the module docstring); ``kw`` go to its constructor.

    Raises ConfigError for an unknown scheme, a malformed argument or an unknown option, DataError for a replay folder
    or recording that does not exist.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"source spec must be a non-empty string like 'replay:DIR', got {spec!r}")
    spec = spec.strip()
    scheme, sep, arg = spec.partition(":")
    scheme = scheme.lower()
    if scheme == "replay":
        from maqp.safety.sources.replay import ReplaySource

        if not arg:
            raise ConfigError("source 'replay' needs a folder: replay:DIR")
        if not Path(arg).is_dir():
            raise DataError(f"source {spec!r}: the replay folder {arg!r} does not exist or is not a folder")
        return _call(ReplaySource, spec, {"folder": arg}, kw)
    if scheme == "realsense":
        from maqp.safety.sources.realsense import RealSenseSource

        return _call(RealSenseSource, spec, {"serial": arg or None}, kw)
    if scheme == "realsense-bag":
        from maqp.safety.sources.realsense import RealSenseSource

        if not arg:
            raise ConfigError("source 'realsense-bag' needs a file: realsense-bag:FILE.bag")
        if not Path(arg).is_file():
            raise DataError(f"source {spec!r}: the recording {arg!r} does not exist")
        return _call(RealSenseSource, spec, {"bag": arg}, kw)
    if scheme == "synthetic":
        from maqp.safety.sources.synthetic import SyntheticLiveSource

        seed = 0
        if arg:
            try:
                seed = int(arg)
            except ValueError:
                raise ConfigError(f"source {spec!r}: the seed must be a non-negative integer, got {arg!r}") from None
            if seed < 0:
                raise ConfigError(f"source {spec!r}: the seed must be a non-negative integer, got {seed}")
        return _call(SyntheticLiveSource, spec, {"seed": seed}, kw)
    if scheme == "rosbag":
        from maqp.safety.sources.rosbag import RosbagSource

        if not arg:
            raise ConfigError("source 'rosbag' needs a bag: rosbag:FILE.bag | rosbag:BAG_FOLDER | rosbag:FILE.mcap")
        if not Path(arg).exists():
            raise DataError(f"source {spec!r}: the ROS bag {arg!r} does not exist")
        return _call(RosbagSource, spec, {"path": arg}, kw)
    hint = ""
    if not sep and Path(spec).is_dir():
        hint = f" (to replay that folder, write 'replay:{spec}')"
    elif not sep and Path(spec).is_file() and Path(spec).suffix.lower() in (".bag", ".db3"):
        hint = f" (to play back that recording, write 'realsense-bag:{spec}')"
    raise ConfigError(f"unknown frame source {spec!r}{hint}; use one of: " + "; ".join(SCHEMES.values()))
