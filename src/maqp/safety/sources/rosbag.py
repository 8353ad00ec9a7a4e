"""ROS bags as a frame source, without a ROS install (``rosbag:PATH``; optional extra ``rosbag``: ``rosbags``).

Reads ROS 1 ``.bag`` files, ROS 2 bags (a folder with ``metadata.yaml``, sqlite3 ``.db3`` or MCAP storage) and bare
``.db3`` / ``.mcap`` files through :class:`rosbags.highlevel.AnyReader`.

Topics
------
``color_topic``, ``depth_topic`` and ``info_topic`` choose them; each one left out is found by type:

* colour: a ``sensor_msgs/Image`` with encoding ``rgb8``, ``bgr8``, ``mono8`` (or ``rgba8``/``bgra8``), or a
  ``sensor_msgs/CompressedImage`` (JPEG/PNG) that is not ``compressedDepth``. Several candidates: a topic named like
  the RealSense driver's colour stream (``.../color/image_raw``) wins; a tie is a ConfigError listing them.
* depth: a ``sensor_msgs/Image`` with encoding ``16UC1`` / ``mono16`` (integer units × ``depth_scale``, default
  0.001: millimetres as the RealSense driver publishes them) or ``32FC1`` (metres), or a ``compressedDepth`` PNG.
  ``.../aligned_depth_to_color/image_raw`` wins over other depth topics: the pipeline needs depth aligned to colour,
  and a depth image of another size than the colour image is refused when the source is created.
* camera info: the ``sensor_msgs/CameraInfo`` next to the colour topic (``.../color/camera_info``), else the one of
  the depth topic, else one of the colour image's size. Intrinsics are ``K``'s fx, fy, cx, cy (first message). No
  camera info (or an all-zero ``K``): the ``intrinsics`` argument (as :func:`~maqp.safety.sources.replay.
  resolve_intrinsics`), else the D435 defaults with a warning and ``meta['intrinsics_default'] = 'd435'``.

Pairing
-------
Colour and depth messages are paired by header stamp: each colour message takes the nearest depth message within
``tolerance_s`` (default 0.02 s, below half a frame at 30 fps; the RealSense driver stamps an aligned pair
identically) that no earlier colour message took. Messages without a partner are skipped, counted in
:attr:`RosbagSource.unpaired` (``{'color': n, 'depth': m}``), reported by a warning and in :meth:`report`.

Frames carry ``meta['stamp_ns']`` (the colour header stamp, integer nanoseconds), ``meta['depth_stamp_ns']``,
``meta['frame_id']`` (the colour optical frame: ``camera_color_optical_frame``), and ``timestamp`` is seconds since
the first colour stamp of the bag.

Errors
------
A bag that does not exist, cannot be opened or is truncated, a topic that is missing or of the wrong type, an
unknown encoding, depth without a colour topic (or the reverse) and colour/depth of different sizes are raised when
the source is created, as :class:`~maqp.errors.DataError` / :class:`~maqp.errors.ConfigError` naming the file or
topic. A single message that cannot be decoded mid-stream is an error frame (the stream goes on).

:func:`write_rgbd_bag` writes frames as a ROS 2 bag (sqlite3 or MCAP) with the RealSense driver's topic names, e.g.
to turn a replay folder into a bag (``scripts/replay_to_rosbag.py``).
"""

from __future__ import annotations

import bisect
import io
import math
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError, DataError
from maqp.safety.sources.frame import BaseSource, Frame, error_frame, make_frame

__all__ = ["RosbagSource", "write_rgbd_bag", "REALSENSE_TOPICS", "COLOR_ENCODINGS", "DEPTH_ENCODINGS",
           "require_rosbags"]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"

#: colour encodings -> (channels, channel order to RGB)
COLOR_ENCODINGS: dict[str, tuple[int, tuple[int, ...] | None]] = {
    "rgb8": (3, None), "bgr8": (3, (2, 1, 0)), "mono8": (1, None), "rgba8": (4, (0, 1, 2)), "bgra8": (4, (2, 1, 0)),
}
#: depth encodings -> numpy dtype (little-endian) and whether the values are integer units (× depth_scale)
DEPTH_ENCODINGS: dict[str, tuple[str, bool]] = {"16uc1": ("<u2", True), "mono16": ("<u2", True),
                                                "32fc1": ("<f4", False)}

#: the topic names of the RealSense ROS driver (realsense2_camera, ``align_depth`` on), used by :func:`write_rgbd_bag`
REALSENSE_TOPICS = {
    "color": "/camera/color/image_raw",
    "color_info": "/camera/color/camera_info",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "depth_info": "/camera/aligned_depth_to_color/camera_info",
}
COLOR_FRAME_ID = "camera_color_optical_frame"


def require_rosbags() -> Any:
    """Import ``rosbags`` or raise ConfigError saying how to install it."""
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ConfigError("ROS bags need the optional 'rosbags' library: pip install 'maqp[rosbag]' "
                          f"(or pip install rosbags) — {e}") from e
    return AnyReader


def _stamp_ns(msg: Any) -> int:
    st = msg.header.stamp
    sec = getattr(st, "sec", None)
    if sec is None:  # ROS 1 typestores name them secs/nsecs in some versions
        sec, nsec = getattr(st, "secs", 0), getattr(st, "nsecs", 0)
    else:
        nsec = getattr(st, "nanosec", getattr(st, "nsec", 0))
    return int(sec) * 1_000_000_000 + int(nsec)


def _kind_of_image(msg: Any, msgtype: str) -> tuple[str | None, str]:
    """``('color' | 'depth' | None, encoding/format)`` of a first message."""
    if msgtype == COMPRESSED:
        fmt = str(msg.format)
        return ("depth" if "compresseddepth" in fmt.lower() else "color"), fmt
    enc = str(msg.encoding)
    if enc.lower() in COLOR_ENCODINGS:
        return "color", enc
    if enc.lower() in DEPTH_ENCODINGS:
        return "depth", enc
    return None, enc


def _rank(topic: str, kind: str) -> int:
    t = topic.lower()
    if kind == "color":
        return (0 if "color" in t or "colour" in t or "rgb" in t else 2) + (0 if t.endswith("image_raw") else 1)
    return (0 if "aligned_depth_to_color" in t else 2) + (0 if t.endswith("image_raw") else 1)


class RosbagSource(BaseSource):
    """Frames from a ROS 1 / ROS 2 bag (topics, pairing, intrinsics and errors: module docstring).

    path: the bag (``.bag``, a ROS 2 bag folder, ``.db3``, ``.mcap``). color_topic / depth_topic / info_topic: the
    topics (None: found by type). tolerance_s: the colour/depth pairing tolerance (seconds). depth_scale: metres
    per integer depth unit (16UC1). intrinsics: used when the bag has no camera info (``'none'``, ``'d435'``, a dict,
    a JSON path); given explicitly it overrides the camera info.
    """

    def __init__(self, path: str | Path, color_topic: str | None = None, depth_topic: str | None = None,
                 info_topic: str | None = None, tolerance_s: float = 0.02, depth_scale: float = 0.001,
                 intrinsics: Intrinsics | dict | str | Path | None = None) -> None:
        self.path = Path(path)
        if not (isinstance(tolerance_s, (int, float)) and math.isfinite(tolerance_s) and tolerance_s >= 0):
            raise ConfigError(f"tolerance_s must be a non-negative number of seconds, got {tolerance_s!r}")
        if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
            raise ConfigError(f"depth_scale must be a positive number of metres per unit, got {depth_scale!r}")
        self.tolerance_ns = int(round(float(tolerance_s) * 1e9))
        self.depth_scale = float(depth_scale)
        if not self.path.exists():
            raise DataError(f"ROS bag {str(self.path)!r} does not exist")
        self._AnyReader = require_rosbags()
        self._reader: Any = None
        self._scan(color_topic, depth_topic, info_topic, intrinsics)

    # ------------------------------------------------------------------ opening and scanning
    def _open_reader(self) -> Any:
        from rosbags.typesys import Stores, get_typestore

        default = get_typestore(Stores.ROS2_HUMBLE)
        try:
            reader = self._AnyReader([self.path], default_typestore=default)
            reader.open()
        except Exception as e:  # noqa: BLE001 - rosbags raises many types for corrupt / truncated files
            raise DataError(f"cannot open the ROS bag {str(self.path)!r} (corrupt, truncated or not a bag?): "
                            f"{type(e).__name__}: {e}") from None
        return reader

    def _first(self, reader: Any, conn: Any) -> Any:
        try:
            for c, _, raw in reader.messages(connections=[conn]):
                return reader.deserialize(raw, c.msgtype)
        except Exception as e:  # noqa: BLE001
            raise DataError(f"ROS bag {str(self.path)!r}: cannot read topic {conn.topic!r}: "
                            f"{type(e).__name__}: {e}") from None
        return None

    def _scan(self, color_topic: str | None, depth_topic: str | None, info_topic: str | None,
              intrinsics: Any) -> None:
        reader = self._open_reader()
        try:
            self._scan_with(reader, color_topic, depth_topic, info_topic, intrinsics)
        finally:
            reader.close()

    def _topic_list(self, reader: Any) -> str:
        return ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"

    def _pick(self, reader: Any, name: str | None, kind: str, firsts: dict[str, tuple[Any, Any]]) -> Any:
        where = f"ROS bag {str(self.path)!r}"
        opt = f"{kind}_topic"
        if name is not None:
            conns = [c for c in reader.connections if c.topic == name]
            if not conns:
                raise DataError(f"{where}: {kind} topic {name!r} (--source-opt {opt}=...) is not in the bag; "
                                f"topics: {self._topic_list(reader)}")
            c = conns[0]
            if c.msgtype not in (IMAGE, COMPRESSED):
                raise DataError(f"{where}: {kind} topic {name!r} is a {c.msgtype}, not a sensor_msgs/Image or "
                                "sensor_msgs/CompressedImage")
            msg = firsts[c.topic][1] if c.topic in firsts else self._first(reader, c)
            if msg is None:
                raise DataError(f"{where}: {kind} topic {name!r} has no message")
            k, enc = _kind_of_image(msg, c.msgtype)
            if k != kind:
                known = sorted(COLOR_ENCODINGS) if kind == "color" else sorted(DEPTH_ENCODINGS)
                raise DataError(f"{where}: {kind} topic {name!r} has encoding {enc!r}; {kind} encodings "
                                f"understood: {', '.join(known)}")
            return c
        cands = [c for t, (c, m) in firsts.items() if _kind_of_image(m, c.msgtype)[0] == kind]
        if not cands:
            return None
        cands.sort(key=lambda c: (_rank(c.topic, kind), c.topic))
        if len(cands) > 1 and _rank(cands[0].topic, kind) == _rank(cands[1].topic, kind):
            raise ConfigError(f"{where}: several {kind} topics ({', '.join(c.topic for c in cands)}); choose one "
                              f"with --source-opt {opt}=TOPIC")
        return cands[0]

    def _scan_with(self, reader: Any, color_topic: str | None, depth_topic: str | None, info_topic: str | None,
                   intrinsics: Any) -> None:
        where = f"ROS bag {str(self.path)!r}"
        firsts: dict[str, tuple[Any, Any]] = {}
        for c in reader.connections:
            if c.msgtype in (IMAGE, COMPRESSED) and c.topic not in firsts:
                m = self._first(reader, c)
                if m is not None:
                    firsts[c.topic] = (c, m)
        self.color = self._pick(reader, color_topic, "color", firsts)
        self.depth = self._pick(reader, depth_topic, "depth", firsts)
        unknown = [f"{t!r} ({_kind_of_image(m, c.msgtype)[1]!r})" for t, (c, m) in firsts.items()
                   if _kind_of_image(m, c.msgtype)[0] is None]
        why = (f"; image topics with an encoding not understood: {', '.join(unknown)} (colour: "
               f"{', '.join(COLOR_ENCODINGS)}; depth: 16UC1, mono16, 32FC1)" if unknown else "")
        if self.color is None and self.depth is None:
            raise DataError(f"{where} holds no colour and no depth image topic" +
                            (why or f"; topics: {self._topic_list(reader)}"))
        if self.color is None:
            raise DataError(f"{where}: depth topic {self.depth.topic!r} but no colour image topic (sensor_msgs/Image "
                            f"{'/'.join(COLOR_ENCODINGS)} or CompressedImage)" +
                            (why or f"; topics: {self._topic_list(reader)}"))
        if self.depth is None:
            raise DataError(f"{where}: colour topic {self.color.topic!r} but no depth image topic (sensor_msgs/Image "
                            "16UC1/32FC1, aligned to colour)" + (why or f"; topics: {self._topic_list(reader)}"))
        self.color_topic, self.depth_topic = self.color.topic, self.depth.topic
        c0 = firsts[self.color_topic][1] if self.color_topic in firsts else self._first(reader, self.color)
        d0 = firsts[self.depth_topic][1] if self.depth_topic in firsts else self._first(reader, self.depth)
        if self.color.msgtype == IMAGE and self.depth.msgtype == IMAGE and \
                (int(c0.width), int(c0.height)) != (int(d0.width), int(d0.height)):
            raise DataError(f"{where}: depth topic {self.depth_topic!r} is {d0.width}x{d0.height} but colour topic "
                            f"{self.color_topic!r} is {c0.width}x{c0.height}: the pipeline needs depth aligned to "
                            "colour (RealSense driver: align_depth.enable:=true, topic "
                            "/camera/aligned_depth_to_color/image_raw)")
        self.frame_id = str(c0.header.frame_id) or COLOR_FRAME_ID
        # ---- intrinsics
        self.info_topic: str | None = None
        info_intr: Intrinsics | None = None
        infos = [c for c in reader.connections if c.msgtype == CAMERA_INFO]
        if info_topic is not None:
            sel = [c for c in infos if c.topic == info_topic]
            if not sel:
                raise DataError(f"{where}: camera-info topic {info_topic!r} (--source-opt info_topic=...) is not a "
                                f"sensor_msgs/CameraInfo topic of the bag; topics: {self._topic_list(reader)}")
            infos = sel
        else:
            def ns(t: str) -> str:
                return t.rsplit("/", 1)[0]

            infos.sort(key=lambda c: (0 if ns(c.topic) == ns(self.color_topic) else
                                      1 if ns(c.topic) == ns(self.depth_topic) else 2, c.topic))
        for c in infos:
            m = self._first(reader, c)
            if m is None:
                continue
            k = np.asarray(getattr(m, "k", getattr(m, "K", np.zeros(9))), dtype=np.float64).reshape(-1)
            if k.size != 9 or k[0] <= 0 or k[4] <= 0:
                if info_topic is not None:
                    raise DataError(f"{where}: camera-info topic {c.topic!r} has no calibration (K = {k.tolist()})")
                continue
            try:
                cand = Intrinsics(fx=float(k[0]), fy=float(k[4]), cx=float(k[2]), cy=float(k[5]),
                                  width=int(m.width), height=int(m.height))
            except Exception as e:  # noqa: BLE001
                raise DataError(f"{where}: camera-info topic {c.topic!r}: bad intrinsics: {e}") from None
            if info_topic is None and c0 is not None and self.color.msgtype == IMAGE and \
                    (cand.width, cand.height) != (int(c0.width), int(c0.height)):
                continue  # another stream's calibration
            self.info_topic, info_intr = c.topic, cand
            break
        from maqp.safety.sources.replay import resolve_intrinsics

        if intrinsics is not None:
            self._intrinsics, self.intrinsics_origin = resolve_intrinsics(intrinsics)
        elif info_intr is not None:
            self._intrinsics, self.intrinsics_origin = info_intr, "camera_info"
        else:
            self._intrinsics, self.intrinsics_origin = resolve_intrinsics(None)
            warnings.warn(f"{where} has no calibrated sensor_msgs/CameraInfo next to {self.color_topic!r}: using the "
                          f"RealSense D435 defaults {self._intrinsics.to_dict()}", stacklevel=3)
        # ---- stamps and pairing (pass 1: every colour and depth header)
        cs: list[int] = []
        ds: list[int] = []
        try:
            for c, _, raw in reader.messages(connections=[self.color, self.depth]):
                m = reader.deserialize(raw, c.msgtype)
                (cs if c.topic == self.color_topic else ds).append(_stamp_ns(m))
        except Exception as e:  # noqa: BLE001 - a truncated chunk / database page shows up here
            raise DataError(f"cannot read the ROS bag {str(self.path)!r} to its end (truncated or corrupt?): "
                            f"{type(e).__name__}: {e}") from None
        self._pairs = self._pair(cs, ds)
        self.n_color, self.n_depth = len(cs), len(ds)
        self.unpaired = {"color": len(cs) - len(self._pairs), "depth": len(ds) - len(self._pairs)}
        self._t0 = min(cs) if cs else 0
        if not self._pairs:
            raise DataError(f"{where}: no colour message of {self.color_topic!r} ({len(cs)}) has a depth message of "
                            f"{self.depth_topic!r} ({len(ds)}) within {self.tolerance_ns / 1e9:g} s; raise "
                            "--source-opt tolerance_s=SECONDS or check the topics")
        if self.unpaired["color"] or self.unpaired["depth"]:
            warnings.warn(f"{where}: skipping {self.unpaired['color']} colour and {self.unpaired['depth']} depth "
                          f"message(s) without a partner within {self.tolerance_ns / 1e9:g} s", stacklevel=3)

    def _pair(self, cs: list[int], ds: list[int]) -> dict[int, int]:
        """colour message number -> depth message number (nearest unused within the tolerance)."""
        order = sorted(range(len(ds)), key=lambda j: ds[j])
        sd = [ds[j] for j in order]
        used: set[int] = set()
        out: dict[int, int] = {}
        for i in sorted(range(len(cs)), key=lambda i: cs[i]):
            t = cs[i]
            lo = bisect.bisect_left(sd, t - self.tolerance_ns)
            hi = bisect.bisect_right(sd, t + self.tolerance_ns)
            best = None
            for k in range(lo, hi):
                j = order[k]
                if j in used:
                    continue
                if best is None or abs(sd[k] - t) < abs(ds[best] - t):
                    best = j
            if best is not None:
                used.add(best)
                out[i] = best
        return out

    # ------------------------------------------------------------------ the source protocol
    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intrinsics

    def __len__(self) -> int:
        return len(self._pairs)

    def report(self) -> dict[str, Any]:
        """What the summary of a run says about the bag: topics, counts, unpaired messages."""
        return {"bag": str(self.path), "color_topic": self.color_topic, "depth_topic": self.depth_topic,
                "info_topic": self.info_topic, "intrinsics": self.intrinsics_origin, "frame_id": self.frame_id,
                "color_messages": self.n_color, "depth_messages": self.n_depth, "pairs": len(self._pairs),
                "unpaired": dict(self.unpaired), "tolerance_s": self.tolerance_ns / 1e9}

    def _open(self) -> None:
        self._reader = self._open_reader()
        by_topic = {c.topic: c for c in self._reader.connections}
        self._conns = [by_topic[self.color_topic], by_topic[self.depth_topic]]

    def _close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def _decode_color(self, msg: Any, msgtype: str) -> np.ndarray:
        if msgtype == COMPRESSED:
            from PIL import Image

            with Image.open(io.BytesIO(bytes(msg.data))) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        enc = str(msg.encoding).lower()
        if enc not in COLOR_ENCODINGS:
            raise DataError(f"colour topic {self.color_topic!r}: unknown encoding {msg.encoding!r} "
                            f"(understood: {', '.join(COLOR_ENCODINGS)})")
        ch, order = COLOR_ENCODINGS[enc]
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        buf = np.asarray(msg.data, dtype=np.uint8)
        if step < w * ch or buf.size < h * step:
            raise DataError(f"colour topic {self.color_topic!r}: {buf.size} bytes for a {w}x{h} {msg.encoding} image "
                            f"with step {step}")
        a = buf[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
        if order is not None:
            a = a[:, :, list(order)]
        return np.ascontiguousarray(a[:, :, 0] if ch == 1 else a)

    def _decode_depth(self, msg: Any, msgtype: str) -> np.ndarray:
        if msgtype == COMPRESSED:  # compressed_depth_image_transport: a 12-byte header, then a 16-bit PNG
            from PIL import Image

            data = bytes(msg.data)
            start = data.find(b"\x89PNG")
            if start < 0:
                raise DataError(f"depth topic {self.depth_topic!r}: format {msg.format!r} is not a PNG "
                                "compressedDepth image")
            with Image.open(io.BytesIO(data[start:])) as im:
                return np.asarray(im, dtype=np.float32) * np.float32(self.depth_scale)
        enc = str(msg.encoding).lower()
        if enc not in DEPTH_ENCODINGS:
            raise DataError(f"depth topic {self.depth_topic!r}: unknown encoding {msg.encoding!r} "
                            "(understood: 16UC1 / mono16 in depth_scale units, 32FC1 in metres)")
        dt, integer = DEPTH_ENCODINGS[enc]
        dtype = np.dtype(dt).newbyteorder(">" if int(msg.is_bigendian) else "<")
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        buf = np.asarray(msg.data, dtype=np.uint8)
        if step < w * dtype.itemsize or buf.size < h * step:
            raise DataError(f"depth topic {self.depth_topic!r}: {buf.size} bytes for a {w}x{h} {msg.encoding} image "
                            f"with step {step}")
        rows = buf[: h * step].reshape(h, step)[:, : w * dtype.itemsize]
        a = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
        if integer:
            return a.astype(np.float32) * np.float32(self.depth_scale)
        return a.astype(np.float32)

    def _frames(self) -> Iterator[Frame]:
        reader = self._reader
        want_d = {j: i for i, j in self._pairs.items()}
        pend_c: dict[int, tuple[Any, str]] = {}
        pend_d: dict[int, tuple[Any, str]] = {}
        nc = nd = 0
        index = 0
        base = {"bag": str(self.path), "color_topic": self.color_topic, "depth_topic": self.depth_topic}
        if self.intrinsics_origin == "default":
            base["intrinsics_default"] = "d435"
        for c, _, raw in reader.messages(connections=self._conns):
            if c.topic == self.color_topic:
                i, nc = nc, nc + 1
                if i not in self._pairs:
                    continue
                pend_c[i] = (raw, c.msgtype)
            else:
                j, nd = nd, nd + 1
                if j not in want_d:
                    continue
                i = want_d[j]
                pend_d[i] = (raw, c.msgtype)
            if i not in pend_c or i not in pend_d:
                continue
            (craw, ctype), (draw, dtype) = pend_c.pop(i), pend_d.pop(i)
            name = f"{self.path.name}#{i}"
            try:
                cm = reader.deserialize(craw, ctype)
                dm = reader.deserialize(draw, dtype)
                stamp, dstamp = _stamp_ns(cm), _stamp_ns(dm)
                ts = (stamp - self._t0) / 1e9
                meta = dict(base, stamp_ns=stamp, depth_stamp_ns=dstamp,
                            frame_id=str(cm.header.frame_id) or self.frame_id)
                rgb = self._decode_color(cm, ctype)
                depth = self._decode_depth(dm, dtype)
            except Exception as e:  # noqa: BLE001 - one bad message is an error frame, the stream goes on
                msg = str(e) if isinstance(e, DataError) else f"{type(e).__name__}: {e}"
                yield error_frame(index, 0.0, name, f"ROS bag {str(self.path)!r}, colour message {i}: {msg}", **base)
                index += 1
                continue
            yield make_frame(rgb, depth, self._intrinsics, index, ts, name,
                             source=f"{self.color_topic} / {self.depth_topic} in {str(self.path)!r}",
                             allow_scale_intrinsics=self.intrinsics_origin == "default", **meta)
            index += 1


# ==================================================================================================== writing
def _ros2_typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def header(ts: Any, stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/Header`` of the ROS 2 typestore ``ts``."""
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
                  frame_id=frame_id)


def image_msg(ts: Any, arr: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Any:
    """A ``sensor_msgs/Image`` holding ``arr`` (H×W or H×W×C, little-endian) with ``encoding``."""
    a = np.ascontiguousarray(arr)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    h, w = a.shape[:2]
    Image = ts.types[IMAGE]
    return Image(header=header(ts, stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
                 step=int(a.strides[0]), data=np.frombuffer(a.tobytes(), dtype=np.uint8))


def camera_info_msg(ts: Any, intr: Intrinsics, stamp_ns: int, frame_id: str) -> Any:
    """A ``sensor_msgs/CameraInfo`` (plumb_bob, no distortion) of ``intr``."""
    CameraInfo = ts.types[CAMERA_INFO]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    k = np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], dtype=np.float64)
    p = np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], dtype=np.float64)
    return CameraInfo(header=header(ts, stamp_ns, frame_id), height=int(intr.height), width=int(intr.width),
                      distortion_model="plumb_bob", d=np.zeros(5, dtype=np.float64), k=k,
                      r=np.eye(3, dtype=np.float64).reshape(-1), p=p, binning_x=0, binning_y=0,
                      roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def write_rgbd_bag(out: str | Path, frames: Iterable[tuple[np.ndarray, np.ndarray, int]],
                   intrinsics: Intrinsics | None, storage: str = "sqlite3", depth_encoding: str = "16UC1",
                   color_encoding: str = "rgb8", topics: dict[str, str] | None = None,
                   frame_id: str = COLOR_FRAME_ID) -> dict[str, int]:
    """Write RGB-D frames as a ROS 2 bag folder ``out`` (``storage`` ``'sqlite3'`` or ``'mcap'``).

    frames: ``(rgb uint8 H×W×3, depth float metres H×W, stamp_ns)``. depth_encoding ``16UC1`` (millimetres, as the
    RealSense driver) or ``32FC1`` (metres); color_encoding ``rgb8`` / ``bgr8`` / ``mono8``. topics: the keys of
    :data:`REALSENSE_TOPICS` (a topic mapped to ``''`` is left out). ``intrinsics`` None: no camera info. Returns
    the message count per topic. ``out`` must not exist (rosbags never overwrites).
    """
    require_rosbags()
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}.get(storage.lower())
    if plugin is None:
        raise ConfigError(f"storage must be 'sqlite3' or 'mcap', got {storage!r}")
    if depth_encoding.lower() not in ("16uc1", "32fc1"):
        raise ConfigError(f"depth_encoding must be 16UC1 or 32FC1, got {depth_encoding!r}")
    if color_encoding.lower() not in ("rgb8", "bgr8", "mono8"):
        raise ConfigError(f"color_encoding must be rgb8, bgr8 or mono8, got {color_encoding!r}")
    tp = dict(REALSENSE_TOPICS)
    tp.update(topics or {})
    ts = _ros2_typestore()
    counts: dict[str, int] = {}
    with Writer(Path(out), version=9, storage_plugin=plugin) as w:
        conns = {}
        for key, msgtype in (("color", IMAGE), ("depth", IMAGE), ("color_info", CAMERA_INFO),
                             ("depth_info", CAMERA_INFO)):
            if tp.get(key) and (intrinsics is not None or not key.endswith("info")):
                conns[key] = w.add_connection(tp[key], msgtype, typestore=ts)
        for rgb, depth_m, stamp in frames:
            stamp = int(stamp)
            rgb = np.asarray(rgb, dtype=np.uint8)
            enc = color_encoding.lower()
            c_arr = rgb[:, :, ::-1] if enc == "bgr8" else rgb.mean(axis=2).round().astype(np.uint8) \
                if enc == "mono8" else rgb
            d = np.asarray(depth_m, dtype=np.float32)
            d_arr = np.clip(np.round(np.nan_to_num(d) * 1000.0), 0, 65535).astype("<u2") \
                if depth_encoding.lower() == "16uc1" else d.astype("<f4")
            msgs = [("color", image_msg(ts, c_arr, enc, stamp, frame_id), IMAGE),
                    ("depth", image_msg(ts, d_arr, depth_encoding.upper(), stamp, frame_id), IMAGE)]
            if intrinsics is not None:
                msgs += [("color_info", camera_info_msg(ts, intrinsics, stamp, frame_id), CAMERA_INFO),
                         ("depth_info", camera_info_msg(ts, intrinsics, stamp, frame_id), CAMERA_INFO)]
            for key, msg, mt in msgs:
                if key in conns:
                    w.write(conns[key], stamp, ts.serialize_cdr(msg, mt))
                    counts[tp[key]] = counts.get(tp[key], 0) + 1
    return counts
