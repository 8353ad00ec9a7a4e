"""``rosbag:PATH``: ROS 2 bags (sqlite3, MCAP) written with rosbags, read back as frames and run through ``maqp run``
with the same grasps as the replay folder they came from; bad bags fail with one error naming the file or topic."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

pytest.importorskip("rosbags", reason="the optional 'rosbags' library is not installed (pip install 'maqp[rosbag]')")

from maqp.cli.main import build_app  # noqa: E402
from maqp.data.camera import Intrinsics  # noqa: E402
from maqp.errors import ConfigError, DataError  # noqa: E402
from maqp.safety.sources import create_source  # noqa: E402
from maqp.safety.sources.rosbag import (COMPRESSED, IMAGE, REALSENSE_TOPICS, RosbagSource,  # noqa: E402
                                        _ros2_typestore, image_msg, write_rgbd_bag)

runner = CliRunner()
T0 = 1_734_000_000_000_000_000  # a 2024 stamp, ns


def _frames(n: int = 3, h: int = 48, w: int = 64, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, int]]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        mm = (400 + rng.integers(0, 300, (h, w))).astype(np.uint16)
        mm[::5, ::7] = 0
        out.append((rgb, mm.astype(np.float32) * np.float32(0.001), T0 + i * 33_333_333))
    return out


INTR = Intrinsics(fx=50.0, fy=51.0, cx=31.5, cy=23.5, width=64, height=48)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_generated_bag_round_trips_frames_stamps_and_intrinsics(tmp_path: Path, storage: str) -> None:
    frames = _frames()
    counts = write_rgbd_bag(tmp_path / "bag", frames, INTR, storage=storage)
    assert counts[REALSENSE_TOPICS["color"]] == 3 and counts[REALSENSE_TOPICS["depth"]] == 3
    for path in (tmp_path / "bag", next((tmp_path / "bag").glob("*.db3" if storage == "sqlite3" else "*.mcap"))):
        with create_source(f"rosbag:{path}") as src:
            got = list(src)
        assert len(src) == 3 and len(got) == 3
        assert src.intrinsics == INTR and src.intrinsics_origin == "camera_info"
        assert src.report()["unpaired"] == {"color": 0, "depth": 0}
        for f, (rgb, d, st) in zip(got, frames):
            assert f.ok, f.error
            np.testing.assert_array_equal(f.rgb, rgb)
            np.testing.assert_array_equal(f.depth, d)  # millimetres -> metres exactly as the replay reads a z16 PNG
            assert f.meta["stamp_ns"] == st and f.meta["frame_id"] == "camera_color_optical_frame"
            assert f.timestamp == pytest.approx((st - T0) / 1e9)


def test_bgr8_mono8_and_32fc1_encodings(tmp_path: Path) -> None:
    frames = _frames(2)
    write_rgbd_bag(tmp_path / "bgr", frames, INTR, color_encoding="bgr8", depth_encoding="32FC1")
    got = list(create_source(f"rosbag:{tmp_path / 'bgr'}"))
    np.testing.assert_array_equal(got[0].rgb, frames[0][0])  # bgr8 turned back into RGB
    np.testing.assert_allclose(got[0].depth, frames[0][1], atol=1e-7)  # 32FC1: metres as they are
    write_rgbd_bag(tmp_path / "mono", frames, INTR, color_encoding="mono8")
    f = next(iter(create_source(f"rosbag:{tmp_path / 'mono'}")))
    assert f.ok and f.rgb.shape == (48, 64, 3) and np.array_equal(f.rgb[:, :, 0], f.rgb[:, :, 2])


def test_pairing_by_stamp_counts_unpaired_messages(tmp_path: Path) -> None:
    ts = _ros2_typestore()
    from rosbags.rosbag2 import Writer

    fr = _frames(4)
    with Writer(tmp_path / "b", version=9) as w:
        c = w.add_connection(REALSENSE_TOPICS["color"], IMAGE, typestore=ts)
        d = w.add_connection(REALSENSE_TOPICS["depth"], IMAGE, typestore=ts)
        for i, (rgb, dm, st) in enumerate(fr):
            w.write(c, st, ts.serialize_cdr(image_msg(ts, rgb, "rgb8", st, "cam"), IMAGE))
            if i == 2:
                continue  # colour 2 has no depth
            dst = st + (5_000_000 if i != 3 else 50_000_000)  # depth 3 is 50 ms late: beyond 20 ms
            mm = np.round(dm * 1000).astype("<u2")
            w.write(d, dst, ts.serialize_cdr(image_msg(ts, mm, "16UC1", dst, "cam"), IMAGE))
    with pytest.warns(UserWarning, match="2 colour and 1 depth"):
        src = RosbagSource(tmp_path / "b", intrinsics="d435")
    assert len(src) == 2 and src.unpaired == {"color": 2, "depth": 1}
    got = list(src)
    assert [f.meta["stamp_ns"] for f in got] == [fr[0][2], fr[1][2]]
    assert got[0].meta["depth_stamp_ns"] - got[0].meta["stamp_ns"] == 5_000_000
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert len(RosbagSource(tmp_path / "b", tolerance_s=0.06, intrinsics="d435")) == 3


# ------------------------------------------------------------------------------------------------ bad bags
def _bad_image_bag(path: Path, topics: dict[str, tuple[str, str, np.ndarray]]) -> None:
    ts = _ros2_typestore()
    from rosbags.rosbag2 import Writer

    with Writer(path, version=9) as w:
        for topic, (msgtype, enc, arr) in topics.items():
            conn = w.add_connection(topic, msgtype, typestore=ts)
            if msgtype == IMAGE:
                msg = image_msg(ts, arr, enc, T0, "cam")
            else:
                Cmp = ts.types[COMPRESSED]
                from maqp.safety.sources.rosbag import header

                msg = Cmp(header=header(ts, T0, "cam"), format=enc, data=arr)
            w.write(conn, T0, ts.serialize_cdr(msg, msgtype))


def test_bad_bags_give_one_error_naming_the_file_or_topic(tmp_path: Path) -> None:
    fr = _frames(2)
    write_rgbd_bag(tmp_path / "ok", fr, INTR, storage="mcap")
    with pytest.raises(DataError, match=r"color topic '/nope'.*not in the bag.*/camera/color/image_raw"):
        RosbagSource(tmp_path / "ok", color_topic="/nope")
    with pytest.raises(DataError, match=r"camera-info topic '/x/info'"):
        RosbagSource(tmp_path / "ok", info_topic="/x/info")
    with pytest.raises(DataError, match=r"depth topic '/camera/color/image_raw' has encoding 'rgb8'"):
        RosbagSource(tmp_path / "ok", depth_topic="/camera/color/image_raw")
    # depth without colour
    write_rgbd_bag(tmp_path / "depth_only", fr, INTR, topics={"color": ""})
    with pytest.raises(DataError, match=r"depth topic '/camera/aligned_depth_to_color/image_raw' but no colour"):
        RosbagSource(tmp_path / "depth_only")
    # unknown encodings
    rgb = fr[0][0]
    _bad_image_bag(tmp_path / "yuv", {"/cam/color/image_raw": (IMAGE, "yuv422", rgb[:, :, :2].copy()),
                                      "/cam/depth/image_raw": (IMAGE, "16UC1", np.zeros((48, 64), "<u2"))})
    with pytest.raises(DataError, match=r"no colour image topic.*encoding not understood: '/cam/color/image_raw' \('yuv422'\)"):
        RosbagSource(tmp_path / "yuv")
    with pytest.raises(DataError, match=r"color topic '/cam/color/image_raw' has encoding 'yuv422'"):
        RosbagSource(tmp_path / "yuv", color_topic="/cam/color/image_raw")
    _bad_image_bag(tmp_path / "enc", {"/a/image": (IMAGE, "8UC4", np.zeros((4, 4, 4), np.uint8))})
    with pytest.raises(DataError, match=r"no colour and no depth.*'/a/image' \('8UC4'\)"):
        RosbagSource(tmp_path / "enc")
    # colour and depth of different sizes (depth not aligned to colour)
    _bad_image_bag(tmp_path / "size", {"/c/color/image_raw": (IMAGE, "rgb8", rgb),
                                       "/c/depth/image_rect_raw": (IMAGE, "16UC1", np.zeros((24, 32), "<u2"))})
    with pytest.raises(DataError, match=r"32x24 but colour topic '/c/color/image_raw' is 64x48.*aligned"):
        RosbagSource(tmp_path / "size")
    # truncated files: MCAP and sqlite3, each named
    mcap = next((tmp_path / "ok").glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(DataError, match=r"cut\.mcap"):
        RosbagSource(cut)
    write_rgbd_bag(tmp_path / "sq", fr, INTR, storage="sqlite3")
    db = next((tmp_path / "sq").glob("*.db3"))
    cutdb = tmp_path / "cut.db3"
    cutdb.write_bytes(db.read_bytes()[: db.stat().st_size // 3])
    with pytest.raises(DataError, match=r"cut\.db3"):
        RosbagSource(cutdb)
    garbage = tmp_path / "junk.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 20)
    with pytest.raises(DataError, match=r"junk\.bag"):
        RosbagSource(garbage)
    with pytest.raises(DataError, match="does not exist"):
        create_source(f"rosbag:{tmp_path / 'missing.mcap'}")
    with pytest.raises(ConfigError, match="needs a bag"):
        create_source("rosbag:")


def test_compressed_colour_is_decoded(tmp_path: Path) -> None:
    import io

    rgb = _frames(1)[0][0]
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    _bad_image_bag(tmp_path / "cmp", {"/camera/color/image_raw/compressed": (COMPRESSED, "rgb8; png compressed",
                                                                             np.frombuffer(buf.getvalue(), np.uint8)),
                                      "/camera/aligned_depth_to_color/image_raw": (IMAGE, "16UC1",
                                                                                   np.full((48, 64), 500, "<u2"))})
    with pytest.warns(UserWarning, match="D435 defaults"):
        src = RosbagSource(tmp_path / "cmp")
    f = next(iter(src))
    assert f.ok and np.array_equal(f.rgb, rgb) and f.meta.get("intrinsics_default") == "d435"


# ------------------------------------------------------------------------------------------------ maqp run
def _run(weights: Path, source: str, out: Path, *extra: str) -> list[dict]:
    r = runner.invoke(build_app(), ["run", "--weights", str(weights), "--source", source, "--out", str(out),
                                    "--protection", "zero", "--segmenter", "classical", "--no-video",
                                    "--no-progress", "--threads", "1", *extra])
    assert r.exit_code == 0, r.output
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


def _same_grasps(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b) and a
    for x, y in zip(a, b):
        assert x["status"] == y["status"]
        assert x["grasp"] == y["grasp"]


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory) -> Path:
    from maqp.models import create_model
    from maqp.weights import save_weights

    torch.manual_seed(0)
    model = create_model("grconvnet", in_channels=4, channel_size=8)
    p = tmp_path_factory.mktemp("w") / "tiny.safetensors"
    save_weights(p, model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 8})
    return p


@pytest.mark.slow
def test_run_on_a_generated_bag_gives_the_grasps_of_the_replay(tmp_path: Path, tiny_weights: Path) -> None:
    fr = _frames(2, h=240, w=320, seed=3)
    rep = tmp_path / "replay"
    rep.mkdir()
    for i, (rgb, d, _) in enumerate(fr):
        Image.fromarray(rgb).save(rep / f"{i:02d}-color.png")
        Image.fromarray(np.round(d * 1000).astype(np.uint16)).save(rep / f"{i:02d}-depth.png")
    intr = Intrinsics(fx=300.0, fy=300.0, cx=160.0, cy=120.0, width=320, height=240)
    (rep / "intrinsics.json").write_text(json.dumps(intr.to_dict()))
    write_rgbd_bag(tmp_path / "bag", fr, intr, storage="mcap")
    a = _run(tiny_weights, f"replay:{rep}", tmp_path / "a")
    b = _run(tiny_weights, f"rosbag:{tmp_path / 'bag'}", tmp_path / "b")
    _same_grasps(a, b)
    assert b[0]["source"]["stamp_ns"] == fr[0][2] and b[0]["source"]["frame_id"] == "camera_color_optical_frame"


def test_run_reports_a_bad_bag_in_one_line(tmp_path: Path, tiny_weights: Path) -> None:
    write_rgbd_bag(tmp_path / "bag", _frames(1), INTR, topics={"color": ""})
    r = runner.invoke(build_app(), ["run", "--weights", str(tiny_weights), "--source", f"rosbag:{tmp_path / 'bag'}",
                                    "--out", str(tmp_path / "o"), "--protection", "zero", "--no-progress"])
    assert r.exit_code == 2
    assert "no colour image topic" in r.output and str(tmp_path / "bag") in r.output


@pytest.mark.realdata
@pytest.mark.slow
def test_realsense_frames_as_ros2_and_mcap_bags_give_the_replay_grasps(shared: Path, tmp_path: Path) -> None:
    """The recorded RealSense frames (colour, z16 depth in mm) -> a ROS 2 sqlite3 bag and an MCAP bag with camera
    info -> ``maqp run --source rosbag:`` gives the grasps of ``--source replay:`` on the same frames."""
    replay = shared / "data" / "realsense" / "sugar"
    weights = shared / "weights" / "grconvnet3_cornell_rgbd_ch16.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        src = create_source(f"replay:{replay}")
        frames = [f for f in src][:4]
    assert all(f.ok for f in frames)
    data = [(f.rgb, f.depth, T0 + int(i * 1e9 / 6)) for i, f in enumerate(frames)]
    write_rgbd_bag(tmp_path / "ros2", data, src.intrinsics, storage="sqlite3")
    write_rgbd_bag(tmp_path / "mcap", data, src.intrinsics, storage="mcap")
    ref = _run(weights, f"replay:{replay}", tmp_path / "ref", "--max-frames", "4")
    assert any(x["status"] == "ok" for x in ref)
    for bag in (tmp_path / "ros2", next((tmp_path / "mcap").glob("*.mcap"))):
        got = _run(weights, f"rosbag:{bag}", tmp_path / f"out_{bag.name}")
        _same_grasps(ref, got)


def test_ros1_bag_with_uppercase_camera_info(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    Time, Header = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    Img, Info = ts.types[IMAGE], ts.types["sensor_msgs/msg/CameraInfo"]
    Roi = ts.types["sensor_msgs/msg/RegionOfInterest"]
    fr = _frames(2)
    path = tmp_path / "cell.bag"
    with Writer(path) as w:
        conns = {k: w.add_connection(REALSENSE_TOPICS[k], mt, typestore=ts)
                 for k, mt in (("color", IMAGE), ("depth", IMAGE), ("color_info", "sensor_msgs/msg/CameraInfo"))}
        for i, (rgb, d, st) in enumerate(fr):
            h = Header(seq=i, stamp=Time(sec=st // 10**9, nanosec=st % 10**9), frame_id="camera_color_optical_frame")
            mm = np.round(d * 1000).astype("<u2")
            msgs = {"color": Img(header=h, height=48, width=64, encoding="bgr8", is_bigendian=0, step=64 * 3,
                                 data=np.ascontiguousarray(rgb[:, :, ::-1]).reshape(-1)),
                    "depth": Img(header=h, height=48, width=64, encoding="16UC1", is_bigendian=0, step=128,
                                 data=mm.view(np.uint8).reshape(-1)),
                    "color_info": Info(header=h, height=48, width=64, distortion_model="plumb_bob",
                                       D=np.zeros(5), K=np.array([50.0, 0, 31.5, 0, 51.0, 23.5, 0, 0, 1]),
                                       R=np.eye(3).reshape(-1), P=np.zeros(12), binning_x=0, binning_y=0,
                                       roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))}
            for k, m in msgs.items():
                w.write(conns[k], st, ts.serialize_ros1(m, conns[k].msgtype))
    src = RosbagSource(path)
    got = list(src)
    assert src.intrinsics == INTR and len(got) == 2
    np.testing.assert_array_equal(got[1].rgb, fr[1][0])
    np.testing.assert_array_equal(got[1].depth, fr[1][1])
    assert got[1].meta["stamp_ns"] == fr[1][2]
