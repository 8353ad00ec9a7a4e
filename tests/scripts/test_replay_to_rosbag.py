"""``scripts/replay_to_rosbag.py``: a replay folder becomes a ROS 2 bag that ``rosbag:`` reads back frame for frame."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests._scripts import script_module

pytest.importorskip("rosbags", reason="the optional 'rosbags' library is not installed")


def test_replay_folder_to_bag_round_trip(tmp_path: Path, monkeypatch) -> None:
    from maqp.safety.sources import create_source

    rep = tmp_path / "rep"
    rep.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        Image.fromarray(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(rep / f"{i}-color.png")
        Image.fromarray((300 + rng.integers(0, 500, (48, 64))).astype(np.uint16)).save(rep / f"{i}-depth.png")
    (rep / "intrinsics.json").write_text(json.dumps({"fx": 50, "fy": 50, "cx": 32, "cy": 24, "width": 64,
                                                     "height": 48}))
    monkeypatch.setattr(sys, "argv", ["replay_to_rosbag.py", str(rep), str(tmp_path / "bag"), "--fps", "30"])
    with script_module("scripts/replay_to_rosbag.py") as mod:
        mod.main()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = list(create_source(f"replay:{rep}"))
    src = create_source(f"rosbag:{tmp_path / 'bag'}")
    b = list(src)
    assert src.intrinsics.fx == 50 and len(b) == 2
    assert b[1].meta["stamp_ns"] - b[0].meta["stamp_ns"] == round(1e9 / 30)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.rgb, y.rgb)
        np.testing.assert_array_equal(x.depth, y.depth)
