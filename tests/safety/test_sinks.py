"""``maqp run --record-bag OUT`` and ``--rerun-save FILE.rrd``: the output bag read back (one PoseStamped per ok frame,
in the camera frame, matching results.jsonl, on the input's stamps) and the .rrd read back with its entity paths."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.errors import ConfigError
from maqp.safety.sinks import grasp_quaternion, paste_crop_map

runner = CliRunner()


def _read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([path]) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return out


def _stamp(msg: object) -> int:
    st = msg.header.stamp  # type: ignore[attr-defined]
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def test_grasp_orientation_and_crop_paste() -> None:
    from maqp.safety.pipeline import CropGeometry

    # the opening direction (x axis of the pose) in the optical frame: (cos a, -sin a, 0) for image angle a
    for a in (0.0, 0.5, -1.2):
        x, y, z, w = grasp_quaternion(a)
        ex = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w)])
        np.testing.assert_allclose(ex, [math.cos(a), -math.sin(a), 0.0], atol=1e-12)
    q = np.arange(16, dtype=np.float32).reshape(4, 4)
    full = paste_crop_map(q, CropGeometry(top=1, left=2, side=8, size=4), (10, 12))
    assert full.shape == (10, 12) and full[0].sum() == 0 and full[:, :2].sum() == 0
    np.testing.assert_array_equal(full[1:9:2, 2:10:2], q)


@pytest.mark.slow
def test_record_bag_and_rerun_save_read_back(tmp_path: Path) -> None:
    pytest.importorskip("rosbags", reason="the optional 'rosbags' library is not installed")
    pytest.importorskip("rerun", reason="the optional 'rerun-sdk' is not installed")
    from maqp.safety.sinks.rerun import ENTITY_PATHS
    from maqp.safety.sources.rosbag import write_rgbd_bag

    # the input: a ROS 2 bag of two synthetic frames (with a hand), stamped like a camera driver
    from maqp.safety.sources import create_source

    src = create_source("synthetic:0")
    frames = []
    for i, f in enumerate(src):
        frames.append((f.rgb, f.depth, 1_734_000_000_000_000_000 + i * 100_000_000))
        if i == 1:
            break
    write_rgbd_bag(tmp_path / "in", frames, src.intrinsics, storage="mcap")
    out, bag, rrd = tmp_path / "run", tmp_path / "results_bag", tmp_path / "run.rrd"
    r = runner.invoke(build_app(), ["run", "--weights", "zoo:grconvnet_synth_rgbd_ch16", "--source",
                                    f"rosbag:{tmp_path / 'in'}", "--out", str(out), "--protection", "zero",
                                    "--no-video", "--no-progress", "--threads", "1", "--precision", "fp32",
                                    "--record-bag", str(bag), "--rerun-save", str(rrd)])
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    ok = [x for x in lines if x["status"] == "ok"]
    assert len(lines) == 2 and ok, [x["status"] for x in lines]
    msgs = _read_bag(bag)
    poses = msgs["/maqp/grasp"]
    assert len(poses) == len(ok)
    widths = msgs["/maqp/grasp/width"]
    for (t, p), (tw, wmsg), line in zip(poses, widths, ok):
        assert p.header.frame_id == "camera_color_optical_frame"
        assert t == _stamp(p) == tw == line["source"]["stamp_ns"]  # the input's stamp
        np.testing.assert_allclose([p.pose.position.x, p.pose.position.y, p.pose.position.z],
                                   line["grasp"]["point_m"], rtol=1e-12)
        o = p.pose.orientation
        np.testing.assert_allclose([o.x, o.y, o.z, o.w], grasp_quaternion(line["grasp"]["angle"]), atol=1e-12)
        assert wmsg.data == pytest.approx(line["grasp"]["width_m"], rel=1e-6)  # float32
    status = [m.data for _, m in msgs["/maqp/status"]]
    assert status == [x["status"] for x in lines]
    masks = msgs["/maqp/hand_mask"]
    assert len(masks) == 2 and masks[0][1].encoding == "mono8" and (masks[0][1].height, masks[0][1].width) == \
        tuple(lines[0]["frame_shape"])
    hand = np.asarray(masks[0][1].data).reshape(masks[0][1].height, masks[0][1].width)
    assert int((hand == 255).sum()) == lines[0]["hand_px"]
    qm = msgs["/maqp/quality"][0][1]
    assert qm.encoding == "32FC1"
    qa = np.frombuffer(bytes(qm.data), dtype="<f4")
    assert qa.max() == pytest.approx(lines[0]["q_protected_max"], rel=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outputs"][0]["messages"]["/maqp/grasp"] == len(ok)
    assert summary["source_report"]["unpaired"] == {"color": 0, "depth": 0}
    # the Rerun recording
    from rerun.chunk import RrdReader

    paths = {c.entity_path.lstrip("/") for c in RrdReader(rrd).stream()}
    missing = [p for p in ENTITY_PATHS if p not in paths]
    assert not missing, (missing, sorted(paths))
    assert {"latency/forward_clean", "latency/loop_s"} <= paths


def test_sink_options_fail_before_the_run(tmp_path: Path) -> None:
    pytest.importorskip("rosbags", reason="the optional 'rosbags' library is not installed")
    from maqp.safety.sinks import make_sinks

    (tmp_path / "exists").mkdir()
    with pytest.raises(ConfigError, match="exists already"):
        make_sinks(record_bag=tmp_path / "exists")
    pytest.importorskip("rerun", reason="the optional 'rerun-sdk' is not installed")
    with pytest.raises(ConfigError, match=r"must end in \.rrd"):
        make_sinks(rerun_save=tmp_path / "x.bin")
