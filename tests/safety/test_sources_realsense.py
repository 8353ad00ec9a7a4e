"""RealSense source: the pure rs-frame conversion with fake frames, the missing-SDK error, and (when pyrealsense2 is
importable) a recording built offline with the SDK's software device + recorder, read back through
``RealSenseSource(bag=...)``."""

from __future__ import annotations

import gc
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError, DataError
from maqp.safety.sources import create_source
from maqp.safety.sources.realsense import (RealSenseSource, import_pyrealsense2, rs_frames_to_frame,
                                           rs_intrinsics_to_intrinsics)


class FakeRsFrame:
    """Just the pyrealsense2 frame methods the conversion uses."""

    def __init__(self, data: np.ndarray, ts_ms: float, number: int) -> None:
        self._data, self._ts, self._n = data, ts_ms, number

    def get_data(self) -> np.ndarray:
        return self._data

    def get_timestamp(self) -> float:
        return self._ts

    def get_frame_number(self) -> int:
        return self._n

    def __bool__(self) -> bool:
        return True


def test_rs_frames_to_frame_with_fake_frames() -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    z = np.arange(48, dtype=np.uint16).reshape(6, 8) * 10
    intr = rs_intrinsics_to_intrinsics(SimpleNamespace(fx=5.0, fy=6.0, ppx=3.5, ppy=2.5, width=8, height=6))
    assert intr == Intrinsics(5.0, 6.0, 3.5, 2.5, 8, 6)
    f = rs_frames_to_frame(FakeRsFrame(rgb, 2500.0, 41), FakeRsFrame(z, 2500.0, 41), 0.001, intr, index=3,
                           color_format="format.rgb8", t0_ms=2000.0)
    assert f.ok and f.index == 3 and f.timestamp == pytest.approx(0.5)
    np.testing.assert_array_equal(f.rgb, rgb)
    assert f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth, z * 0.001, rtol=1e-6)
    assert f.depth[0, 0] == 0 and f.intrinsics is intr and f.meta["frame_number"] == 41
    # bgr8 is swapped to RGB; the result does not alias the SDK buffer
    buf = rgb[:, :, ::-1].copy()
    f = rs_frames_to_frame(FakeRsFrame(buf, 0.0, 0), FakeRsFrame(z, 0.0, 0), 0.001, intr, 0, color_format="bgr8")
    np.testing.assert_array_equal(f.rgb, rgb)
    buf[:] = 0
    np.testing.assert_array_equal(f.rgb, rgb)


def test_rs_frames_to_frame_bad_input_gives_error_frames() -> None:
    rgb = np.zeros((6, 8, 3), np.uint8)
    z = np.ones((6, 8), np.uint16)
    f = rs_frames_to_frame(FakeRsFrame(rgb, 0.0, 0), None, 0.001, None, 0)
    assert not f.ok and "no depth frame" in f.error
    f = rs_frames_to_frame(FakeRsFrame(rgb, 0.0, 0), FakeRsFrame(np.ones((3, 4), np.uint16), 0.0, 0), 0.001, None, 1)
    assert not f.ok and f.error.startswith("size mismatch: color 8x6 vs depth 4x3")
    f = rs_frames_to_frame(FakeRsFrame(rgb, 0.0, 0), FakeRsFrame(z, 0.0, 0), 0.001, None, 2, color_format="yuyv")
    assert not f.ok and "yuyv" in f.error
    f = rs_frames_to_frame(FakeRsFrame(rgb, 0.0, 0), FakeRsFrame(z, 0.0, 0), 0.001, None, 3)
    assert f.ok and f.meta["intrinsics_missing"] is True
    # colour and depth from different moments (a mis-paired frameset): an error frame, not a stale depth
    f = rs_frames_to_frame(FakeRsFrame(rgb, 1000.0, 6), FakeRsFrame(z, 1166.7, 7), 0.001, None, 5, max_skew_ms=83.3)
    assert not f.ok and "not the same moment" in f.error and "166.7 ms apart" in f.error
    assert rs_frames_to_frame(FakeRsFrame(rgb, 1000.0, 6), FakeRsFrame(z, 1010.0, 6), 0.001, None, 6,
                              max_skew_ms=83.3).ok
    zf = np.full((6, 8), np.nan, np.float32)
    f = rs_frames_to_frame(FakeRsFrame(rgb, 0.0, 0), FakeRsFrame(zf, 0.0, 0), 1.0, None, 4)
    assert f.ok and f.meta["invalid_depth"] == 48 and not f.depth.any()


def test_missing_pyrealsense2_error_has_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    with pytest.raises(ConfigError, match=r"pip install 'maqp\[realsense\]'.*libusb-1.0-0"):
        import_pyrealsense2()
    src = create_source("realsense:12345")
    assert isinstance(src, RealSenseSource) and src.serial == "12345" and src.intrinsics is None
    with pytest.raises(ConfigError, match="pyrealsense2"):
        src.open()
    with pytest.raises(ConfigError, match="not both"):
        RealSenseSource(serial="1", bag="x.bag")
    with pytest.raises(ConfigError, match="fps"):
        RealSenseSource(fps=0)


class _FakeFrameset:
    def __init__(self, color: Any, depth: Any) -> None:
        self._c, self._d = color, depth

    def get_color_frame(self) -> Any:
        return self._c

    def get_depth_frame(self) -> Any:
        return self._d


class _FakePipeline:
    """Replays a script of ``try_wait_for_frames`` results: a frameset, or None for a timeout."""

    def __init__(self, script: list) -> None:
        self.script = list(script)
        self.stopped = False

    def try_wait_for_frames(self, timeout_ms: int) -> tuple[bool, Any]:
        item = self.script.pop(0)
        return (False, None) if item is None else (True, item)

    def stop(self) -> None:
        self.stopped = True


def _opened_with(src: RealSenseSource, pipeline: _FakePipeline) -> RealSenseSource:
    """A live source wired to a fake pipeline (what ``_open`` sets up with a real camera)."""
    src._pipeline, src.depth_scale, src._is_open = pipeline, 0.001, True
    src._intrinsics = Intrinsics(5, 5, 3.5, 2.5, 8, 6)
    return src


def test_live_loop_timeouts_and_missing_frames_never_crash_until_the_camera_is_gone() -> None:
    rgb, z = np.zeros((6, 8, 3), np.uint8), np.full((6, 8), 500, np.uint16)
    good = _FakeFrameset(FakeRsFrame(rgb, 1000.0, 7), FakeRsFrame(z, 1000.0, 7))
    later = _FakeFrameset(FakeRsFrame(rgb, 1500.0, 10), FakeRsFrame(z, 1500.0, 10))
    no_depth = _FakeFrameset(FakeRsFrame(rgb, 1200.0, 8), None)
    pipe = _FakePipeline([good, None, no_depth, later, None, None, None])
    src = _opened_with(RealSenseSource(align=False, max_timeouts=3), pipe)
    it = iter(src)
    frames = [next(it) for _ in range(4)]
    assert [f.ok for f in frames] == [True, False, False, True]
    assert "timeout" in frames[1].error and "no depth frame" in frames[2].error
    assert frames[3].timestamp == pytest.approx(0.5) and frames[3].depth[0, 0] == pytest.approx(0.5)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert not next(it).ok and not next(it).ok  # two more timeouts are error frames ...
    with pytest.raises(DataError, match="still connected"):  # ... the third in a row means the camera is gone
        next(it)
    src.close()
    assert pipe.stopped
    # num_frames bounds a live stream
    pipe = _FakePipeline([good, later, good])
    src = _opened_with(RealSenseSource(align=False, num_frames=2), pipe)
    assert len(list(src)) == 2 and len(pipe.script) == 1


# ---------------------------------------------------------------------------------------------------- SDK round trip
def _rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        pytest.skip(f"pyrealsense2 is not importable ({e}): pip install 'maqp[realsense]' (+ apt libusb-1.0-0)")
    return rs


def _write_recording(rs: Any, folder: Path, colors: list[np.ndarray], depths: list[np.ndarray], intr: Intrinsics,
                     fps: int = 6) -> Path:
    """Record colour rgb8 + depth z16 frames with a software device (the SDK's own recorder), offline."""
    h, w = depths[0].shape
    ri = rs.intrinsics()
    ri.width, ri.height, ri.fx, ri.fy, ri.ppx, ri.ppy = w, h, intr.fx, intr.fy, intr.cx, intr.cy
    ri.model, ri.coeffs = rs.distortion.none, [0.0] * 5

    def stream(kind: Any, fmt: Any, bpp: int, uid: int) -> Any:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, w, h, fps, bpp, fmt
        vs.intrinsics = ri
        return vs

    path = None
    for ext in (".db3", ".bag"):  # librealsense >= 2.56 records ROS2 .db3, older versions ROS1 .bag
        dev = rs.software_device()
        ds, cs = dev.add_sensor("Depth"), dev.add_sensor("Color")
        dprof = ds.add_video_stream(stream(rs.stream.depth, rs.format.z16, 2, 0))
        cprof = cs.add_video_stream(stream(rs.stream.color, rs.format.rgb8, 3, 1))
        ds.add_read_only_option(rs.option.depth_units, 0.001)
        ext_id = rs.extrinsics()
        ext_id.rotation, ext_id.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        dprof.register_extrinsics_to(cprof, ext_id)
        dev.create_matcher(rs.matchers.default)
        try:
            rec = rs.recorder(str(folder / f"rec{ext}"), dev)
        except RuntimeError as e:
            if "extension" in str(e):
                continue
            raise
        path = folder / f"rec{ext}"
        break
    assert path is not None, "the SDK records neither .db3 nor .bag"
    sync = rs.syncer()
    ds.open(dprof)
    cs.open(cprof)
    ds.start(sync)
    cs.start(sync)
    keep = []
    for i, (c, d) in enumerate(zip(colors, depths)):
        for sensor, prof, arr, bpp in ((ds, dprof, d, 2), (cs, cprof, c, 3)):
            arr = np.ascontiguousarray(arr)
            keep.append(arr)
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride, f.timestamp = arr, bpp, w * bpp, i * 1000.0 / fps
            f.domain, f.frame_number, f.profile = rs.timestamp_domain.hardware_clock, i, prof.as_video_stream_profile()
            sensor.on_video_frame(f)
        sync.wait_for_frames(2000)
    for s in (ds, cs):
        s.stop()
        s.close()
    del rec, ds, cs, dev, sync
    gc.collect()
    return path


def _check_recording(path: Path, colors: list[np.ndarray], depths: list[np.ndarray], intr: Intrinsics,
                     align: bool) -> list:
    src = create_source(f"realsense-bag:{path}", align=align, timeout_ms=2000)
    with src:
        assert src.intrinsics == intr
        assert src.depth_scale == pytest.approx(0.001)
        frames = list(src)
    assert src._pipeline is None  # closed
    n = len(colors)
    assert len(frames) == n  # playback is not in real time: no frame is dropped
    assert [f.meta["frame_number"] for f in frames] == list(range(n))
    # under load the SDK's playback syncer now and then pairs colour k with the depth of another frame: the source
    # must then give an error frame naming the skew, never a depth from another moment
    bad = [f for f in frames if not f.ok]
    assert all("not the same moment" in str(f.error) for f in bad), [f.error for f in bad]
    assert len(bad) <= n // 2, [f.error for f in bad]
    for f in frames:
        if not f.ok:
            continue
        k = f.meta["frame_number"]
        assert f.rgb.shape == colors[k].shape and f.depth.shape == depths[k].shape
        assert f.depth.dtype == np.float32 and f.intrinsics == intr
        np.testing.assert_array_equal(f.rgb, colors[k])
        assert f.timestamp == pytest.approx((k - frames[0].meta["frame_number"]) / 6.0, abs=1e-3)
        metres = depths[k] * 0.001
        if align:  # aligned to colour (identity extrinsics, same intrinsics): the same depths up to resampling
            both = (f.depth > 0) & (depths[k] > 0)
            assert both.mean() > 0.8
            assert np.median(np.abs(f.depth[both] - metres[both])) < 0.002
        else:
            np.testing.assert_allclose(f.depth, metres, rtol=1e-6, atol=1e-7)
            assert np.all(f.depth[depths[k] == 0] == 0)
    return frames


@pytest.mark.realdata
def test_realsense_bag_round_trip_recorded_frames(shared: Path, tmp_path: Path) -> None:
    rs = _rs()
    from PIL import Image

    folder = shared / "data" / "realsense" / "remote"
    names = ["00", "03", "06", "09"]
    colors = [np.asarray(Image.open(folder / f"{n}-color.png").convert("RGB")) for n in names]
    depths = [np.asarray(Image.open(folder / f"{n}-depth.png")).astype(np.uint16) for n in names]
    intr = Intrinsics(612.25, 611.75, 321.5, 238.5, 640, 480)
    path = _write_recording(rs, tmp_path, colors, depths, intr)
    frames = _check_recording(path, colors, depths, intr, align=True)
    assert all((f.depth == 0).any() for f in frames if f.ok)  # holes survive as 0
    _check_recording(path, colors, depths, intr, align=False)


def test_realsense_bag_round_trip_small_generated(tmp_path: Path) -> None:
    rs = _rs()
    rng = np.random.default_rng(5)
    h, w = 48, 64
    colors = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(3)]
    depths = [rng.integers(400, 700, (h, w)).astype(np.uint16) for _ in range(3)]
    for d in depths:
        d[5:9, 10:20] = 0
    intr = Intrinsics(60.0, 61.0, 31.5, 23.5, w, h)
    path = _write_recording(rs, tmp_path, colors, depths, intr)
    _check_recording(path, colors, depths, intr, align=False)
    with pytest.raises(DataError, match="does not exist"):
        RealSenseSource(bag=tmp_path / "missing.db3").open()
    bogus = tmp_path / "bogus.db3"
    bogus.write_bytes(b"not a recording")
    with pytest.raises(DataError, match="bogus.db3"):
        RealSenseSource(bag=bogus).open()
