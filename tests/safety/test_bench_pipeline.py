"""Smoke test of ``benchmarks/bench_pipeline.py``: its paired statistics and grasp agreement (the sections
themselves take minutes on real networks; their output is in results/pipeline)."""

from __future__ import annotations

import pytest

from tests._scripts import script_module


def test_paired_helpers():
    with script_module("benchmarks/bench_pipeline.py") as bp:
        m = bp._mcnemar([True, True, False, False], [True, False, False, True])
        assert m["only_per_frame"] == 1 and m["only_reuse"] == 1 and m["p_exact"] == 1.0
        assert bp._mcnemar([False] * 3, [False] * 3)["p_exact"] == 1.0
        g = {"row": 10, "col": 20, "angle": 0.5, "width_px": 30.0}
        a = [{"status": "ok", "grasp": g}, {"status": "no_grasp", "grasp": None}]
        b = [{"status": "ok", "grasp": {**g, "col": 22, "angle": 0.4}}, {"status": "no_grasp", "grasp": None}]
        ag = bp._agreement(a, b)
        assert ag["same_status"] == 2 and ag["both_grasp"] == 1 and ag["max_pixel_diff"] == 2
        assert ag["identical_pixel"] == 0 and ag["max_angle_diff"] == pytest.approx(0.1)
