"""A bounded soak of the stream loop (issue 21 item 6): ``MAQP_SOAK_FRAMES`` frames (2,000 in CI, 10,000 with
``make soak``) of a moving hand through ``run_stream`` with the full protection; resident memory must not grow by
5 % or more after the warm-up, and p50/p99 latency are reported (``benchmarks/soak_stream.py`` prints the same)."""

from __future__ import annotations

import os

import pytest

from tests._scripts import script_module

FRAMES = int(os.environ.get("MAQP_SOAK_FRAMES", "2000"))


@pytest.fixture(scope="module")
def bench():
    with script_module("benchmarks/soak_stream.py") as mod:
        yield mod


@pytest.mark.slow
def test_stream_soak_memory_does_not_grow(bench, tmp_path, capsys):
    r = bench.soak(FRAMES, "tiny", warmup=200, out=tmp_path / "soak")
    with capsys.disabled():
        print(f"\nsoak {FRAMES} frames: RSS {r['rss_base_mb']} -> {r['rss_end_mb']} MB ({100 * r['growth']:+.2f} %), "
              f"pipeline p50 {r['pipeline_ms']['p50']:.1f} / p99 {r['pipeline_ms']['p99']:.1f} ms ({r['cpu']})")
    assert r["frames"] == FRAMES
    assert sum(r["statuses"].values()) == FRAMES
    assert r["statuses"].get("ok", 0) > FRAMES // 2 and r["grasps"] == r["statuses"]["ok"]
    assert len(list((tmp_path / "soak" / "frames").glob("*.png"))) == FRAMES
    assert r["growth"] < 0.05, r["rss_mb"]
    assert r["pipeline_ms"]["p50"] <= r["pipeline_ms"]["p99"]


def test_moving_hand_source_moves_and_vanishes(bench):
    src = bench.MovingHandSource(120)
    areas = [int(src.hand(i).sum()) for i in range(120)]
    assert min(areas) == 0 and max(areas) > 100
    c = [src.hand(i).nonzero()[1].mean() for i in (0, 27, 54)]
    assert c[0] < c[1] < c[2]  # sweeps left to right, then back
    frames = list(src)
    assert len(frames) == 120 and all(f.ok for f in frames)
