"""Intel RealSense D4xx frames through pyrealsense2 (``realsense[:SERIAL]``, ``realsense-bag:FILE``).

pyrealsense2 is an optional extra (``pip install 'maqp[realsense]'``; the wheel needs the system ``libusb-1.0``, e.g.
``apt-get install libusb-1.0-0`` on Debian/Ubuntu). It is imported only when a source is opened.

Live camera (spec §5.3): colour ``rgb8`` and depth ``z16`` at ``width×height`` and ``fps`` (default 640×480 at 6 fps,
as in the reference pipeline), the depth aligned to the colour stream with ``rs.align(rs.stream.color)``, converted to
metres with the device's depth scale; the intrinsics come from the colour stream profile.

Recorded file (``bag=``): played back with ``config.enable_device_from_file(bag, repeat_playback=False)``, not in real
time (no frame is dropped), with the streams and depth units recorded in it; the source ends at the end of the file.
librealsense ≥ 2.56 records ROS2 ``.db3`` files; older versions wrote ROS1 ``.bag`` files. Whichever the installed SDK
reads is accepted.

Errors: no pyrealsense2, no camera / an unreadable file -> :class:`~maqp.errors.ConfigError` /
:class:`~maqp.errors.DataError` at ``open()``. A frameset without a colour or depth frame is an error frame. A
timeout yields an error frame; after ``max_timeouts`` consecutive timeouts of a live camera the source raises
DataError (the camera is gone: that is a failure of the source, not of a frame).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError, DataError
from maqp.safety.sources.frame import BaseSource, Frame, error_frame, make_frame

__all__ = ["RealSenseSource", "import_pyrealsense2", "rs_intrinsics_to_intrinsics", "rs_frames_to_frame",
           "INSTALL_HINT"]

INSTALL_HINT = ("install the optional extra: pip install 'maqp[realsense]' (pyrealsense2; on Debian/Ubuntu it also "
                "needs the system library: apt-get install libusb-1.0-0)")


def import_pyrealsense2() -> Any:
    """Import pyrealsense2 or raise ConfigError with the install hint."""
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError as e:
        raise ConfigError(f"the RealSense source needs pyrealsense2, which cannot be imported ({e}): "
                          f"{INSTALL_HINT}") from e
    return rs


def rs_intrinsics_to_intrinsics(ri: Any) -> Intrinsics:
    """``rs.intrinsics`` (attributes ``fx, fy, ppx, ppy, width, height``) -> :class:`Intrinsics`.

    The distortion model is not carried over: the D4xx colour stream reports (inverse) Brown-Conrady with zero
    coefficients, i.e. none.
    """
    return Intrinsics(fx=float(ri.fx), fy=float(ri.fy), cx=float(ri.ppx), cy=float(ri.ppy),
                      width=int(ri.width), height=int(ri.height))


def _frame_array(f: Any) -> np.ndarray:
    return np.asanyarray(f.get_data())


def _stamp_ms(f: Any) -> float | None:
    try:
        return float(f.get_timestamp()) if f else None
    except Exception:  # noqa: BLE001 - a fake / broken frame
        return None


def _stream_fps(f: Any) -> float | None:
    try:
        v = float(f.get_profile().fps())
        return v if v > 0 else None
    except Exception:  # noqa: BLE001 - a fake frame without a profile
        return None


def rs_frames_to_frame(color: Any, depth: Any, depth_scale: float, intrinsics: Intrinsics | None, index: int,
                       color_format: str = "rgb8", t0_ms: float | None = None, source: str = "realsense",
                       max_skew_ms: float | None = None) -> Frame:
    """Convert a colour and a depth frame (pyrealsense2 frames, or anything with ``get_data()`` and
    ``get_timestamp()`` in ms and optionally ``get_frame_number()``) to a :class:`Frame`.

    color: ``(H, W, 3)`` ``rgb8`` / ``bgr8`` (or ``rgba8``/``bgra8``) data; depth: ``(H, W)`` uint16 z16 units,
    multiplied by ``depth_scale`` (metres per unit). A missing (``None`` or falsy) frame, an unsupported colour format
    or unusable data gives an error frame. ``timestamp`` = (frame time − ``t0_ms``) / 1000 s (``t0_ms`` None: the
    colour frame's own time). ``meta``: ``frame_number``, ``device_timestamp_ms``, ``depth_scale``.
    ``max_skew_ms``: colour and depth stamped further apart than this are not one moment (a frameset the SDK's
    syncer paired wrongly, seen in non-real-time playback): an error frame, never a depth from another instant.
    """
    fmt = str(color_format).rsplit(".", 1)[-1].lower()
    ts_ms = None
    for f in (color, depth):
        if f:
            try:
                ts_ms = float(f.get_timestamp())
                break
            except Exception:  # noqa: BLE001 - a fake / broken frame
                pass
    t = 0.0 if ts_ms is None else (ts_ms - (ts_ms if t0_ms is None else t0_ms)) / 1000.0
    name = f"frame {index}"
    meta: dict[str, Any] = {"depth_scale": float(depth_scale)}
    if ts_ms is not None:
        meta["device_timestamp_ms"] = ts_ms
    if color and hasattr(color, "get_frame_number"):
        try:
            meta["frame_number"] = int(color.get_frame_number())
        except Exception:  # noqa: BLE001
            pass
    if not color or not depth:
        missing = " and ".join(n for n, f in (("colour", color), ("depth", depth)) if not f)
        return error_frame(index, t, name, f"the {source} frameset has no {missing} frame", **meta)
    tc, td = _stamp_ms(color), _stamp_ms(depth)
    if max_skew_ms is not None and tc is not None and td is not None and abs(tc - td) > max_skew_ms:
        return error_frame(index, t, name, f"the {source} frameset pairs colour and depth {abs(tc - td):.1f} ms apart "
                           f"(> {max_skew_ms:.1f} ms): not the same moment, frame skipped", **meta)
    if fmt not in ("rgb8", "bgr8", "rgba8", "bgra8"):
        return error_frame(index, t, name, f"unsupported colour format {fmt!r} from {source} (use rgb8)", **meta)
    if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
        return error_frame(index, t, name, f"invalid depth scale {depth_scale!r} from {source}", **meta)
    try:
        rgb = _frame_array(color)
        z = _frame_array(depth)
    except Exception as e:  # noqa: BLE001
        return error_frame(index, t, name, f"cannot read the {source} frame data: {e}", **meta)
    if rgb.ndim == 3 and rgb.shape[2] in (3, 4):
        rgb = rgb[:, :, :3]
        if fmt.startswith("bgr"):
            rgb = rgb[:, :, ::-1]
    rgb = np.array(rgb, dtype=rgb.dtype, copy=True)  # the SDK recycles its buffers
    if np.issubdtype(z.dtype, np.integer):
        dm = z.astype(np.float32) * np.float32(depth_scale)
    else:
        dm = np.asarray(z, np.float32) * np.float32(depth_scale)
    return make_frame(rgb, dm, intrinsics, index, t, name, source=source, **meta)


class RealSenseSource(BaseSource):
    """A RealSense D4xx camera (``serial`` picks one of several; None = the first) or a recorded file (``bag``).

    width, height, fps: the stream settings of a live camera (ignored for a file, whose recorded streams are used).
    align: align depth to colour (needed unless the file already holds aligned depth). timeout_ms: wait per frame.
    max_timeouts: consecutive timeouts of a live camera before DataError. num_frames: stop after this many frames
    (None = endless for a camera, to the end for a file).
    ``intrinsics`` and ``depth_scale`` are known after ``open()``.
    """

    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 6,
                 bag: str | Path | None = None, align: bool = True, timeout_ms: int = 5000, max_timeouts: int = 3,
                 num_frames: int | None = None) -> None:
        for name, v in (("width", width), ("height", height), ("fps", fps), ("timeout_ms", timeout_ms),
                        ("max_timeouts", max_timeouts)):
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ConfigError(f"RealSenseSource: {name} must be a positive integer, got {v!r}")
        if num_frames is not None and (not isinstance(num_frames, int) or num_frames < 0):
            raise ConfigError(f"RealSenseSource: num_frames must be a non-negative integer or None, got {num_frames!r}")
        if bag is not None and serial is not None:
            raise ConfigError("RealSenseSource: give either serial (a live camera) or bag (a recorded file), not both")
        self.serial = None if serial is None else str(serial)
        self.width, self.height, self.fps = width, height, fps
        self.bag = None if bag is None else Path(bag)
        self.align = bool(align)
        self.timeout_ms = timeout_ms
        self.max_timeouts = max_timeouts
        self.num_frames = num_frames
        self.depth_scale: float | None = None
        self._intrinsics: Intrinsics | None = None
        self._pipeline: Any = None
        self._align: Any = None
        self._rs: Any = None
        self._playback: Any = None
        self._color_format = "rgb8"

    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intrinsics

    @property
    def _where(self) -> str:
        if self.bag is not None:
            return f"the recording {str(self.bag)!r}"
        return f"the RealSense camera {self.serial}" if self.serial else "the RealSense camera"

    def _open(self) -> None:
        rs = import_pyrealsense2()
        if self.bag is not None and not self.bag.is_file():
            raise DataError(f"RealSense recording {str(self.bag)!r} does not exist")
        pipeline = rs.pipeline()
        cfg = rs.config()
        if self.bag is not None:
            cfg.enable_device_from_file(str(self.bag), repeat_playback=False)
        else:
            if self.serial:
                cfg.enable_device(self.serial)
            cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
            cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        try:
            if self.bag is not None:
                # switch the playback device to non-real-time before the pipeline starts it: set after start(), the
                # first frameset is often lost (measured: 8 of 20 plays of a 5-frame file)
                cfg.resolve(rs.pipeline_wrapper(pipeline)).get_device().as_playback().set_real_time(False)
            profile = pipeline.start(cfg)
        except RuntimeError as e:
            if self.bag is not None:
                raise DataError(f"cannot play {self._where}: {e}") from e
            raise DataError(f"cannot start {self._where} ({self.width}x{self.height} rgb8 + z16 at {self.fps} fps): "
                            f"{e}. Is it connected (USB 3) and not used by another program?") from e
        try:
            device = profile.get_device()
            if self.bag is not None:
                self._playback = device.as_playback()
                self._playback.set_real_time(False)
            try:
                self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
            except RuntimeError as e:
                raise DataError(f"{self._where} has no depth sensor / depth scale: {e}") from e
            try:
                cprof = profile.get_stream(rs.stream.color).as_video_stream_profile()
                profile.get_stream(rs.stream.depth)
            except RuntimeError as e:
                raise DataError(f"{self._where} lacks a colour or a depth stream: {e}") from e
            self._intrinsics = rs_intrinsics_to_intrinsics(cprof.get_intrinsics())
            self._color_format = str(cprof.format())
        except BaseException:
            pipeline.stop()
            raise
        self._rs = rs
        self._pipeline = pipeline
        self._align = rs.align(rs.stream.color) if self.align else None

    def _close(self) -> None:
        p, self._pipeline = self._pipeline, None
        self._align = None
        self._playback = None
        if p is not None:
            try:
                p.stop()
            except RuntimeError:
                pass

    def _wait_playback(self) -> tuple[bool, Any]:
        """Next frameset of a recording; ``(False, None)`` at its end (playback stopped) or after ``timeout_ms``."""
        rs = self._rs
        waited = 0
        step = min(100, self.timeout_ms)
        while waited < self.timeout_ms:
            ok, fs = self._pipeline.try_wait_for_frames(step)
            if ok:
                return True, fs
            if self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                return False, None
            waited += step
        return False, None

    def _frames(self) -> Iterator[Frame]:
        index = 0
        timeouts = 0
        t0_ms: float | None = None
        while self._pipeline is not None and (self.num_frames is None or index < self.num_frames):
            if self.bag is not None:
                ok, fs = self._wait_playback()
                if not ok:
                    return  # end of the recording
            else:
                ok, fs = self._pipeline.try_wait_for_frames(self.timeout_ms)
            if not ok:
                timeouts += 1
                if timeouts >= self.max_timeouts:
                    raise DataError(f"no frames from {self._where} in {timeouts} × {self.timeout_ms} ms: "
                                    f"is it still connected?")
                yield error_frame(index, index / self.fps, f"frame {index}",
                                  f"timeout: no frame from {self._where} within {self.timeout_ms} ms")
                index += 1
                continue
            timeouts = 0
            try:
                if self._align is not None:
                    fs = self._align.process(fs)
                color, depth = fs.get_color_frame(), fs.get_depth_frame()
            except RuntimeError as e:
                yield error_frame(index, index / self.fps, f"frame {index}",
                                  f"cannot align the frames of {self._where}: {e}")
                index += 1
                continue
            if t0_ms is None:
                try:
                    t0_ms = float((color or depth).get_timestamp())
                except Exception:  # noqa: BLE001
                    t0_ms = None
            fps = _stream_fps(color) or _stream_fps(depth) or float(self.fps)
            frame = rs_frames_to_frame(color, depth, self.depth_scale or 0.0, self._intrinsics, index,
                                       color_format=self._color_format, t0_ms=t0_ms, source=self._where,
                                       max_skew_ms=500.0 / fps)
            yield frame
            index += 1
