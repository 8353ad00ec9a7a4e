"""``maqp.safety.stream``: the stream loop's sink interface (every sink sees every frame, in order, and is closed;
a failing sink is recorded, not fatal)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maqp.safety.sources import error_frame, make_frame
from maqp.safety.stream import FrameSink, run_stream


class _Src(list):
    def __enter__(self):
        return self

    def __exit__(self, *a):
        pass


class _Result:
    """The part of a SafeGraspResult the loop reads."""

    def __init__(self, key):
        self.key = key
        self.timings = {"segment": 0.001, "total": 0.002}
        self.status = "ok"

    def to_json(self):
        return {"status": "no_grasp", "ok": False, "grasp": None, "timings": self.timings}


def _frames(n):
    rgb = np.zeros((60, 80, 3), np.uint8)
    depth = np.full((60, 80), 0.5, np.float32)
    return [make_frame(rgb, depth, None, i, i / 6, f"f{i}") for i in range(n)]


class _Recorder:
    def __init__(self):
        self.seen, self.closed = [], 0

    def write(self, frame, result, timings):
        self.seen.append((frame.name, None if result is None else getattr(result, "key", result.status),
                          dict(timings)))

    def close(self):
        self.closed += 1


def test_every_sink_sees_every_frame_in_order_and_is_closed(tmp_path, monkeypatch):
    import maqp.safety.annotate as annotate

    monkeypatch.setattr(annotate, "annotate_result", lambda rgb, res, name: np.zeros((4, 4, 3), np.uint8))
    frames = _frames(3)
    frames.insert(1, error_frame(1, 0.1, "bad", "camera dropped a frame"))
    a, b = _Recorder(), _Recorder()
    assert isinstance(a, FrameSink)
    summary = run_stream(lambda rgb, d, k, key=None: _Result(key), _Src(frames), tmp_path, video=False,
                         progress=False, sinks=[a, b])
    assert [s[:2] for s in a.seen] == [("f0", "f0"), ("bad", None), ("f1", "f1"), ("f2", "f2")]
    assert a.seen == b.seen and a.closed == b.closed == 1
    assert a.seen[0][2]["segment"] == 0.001 and a.seen[0][2]["loop_s"] >= 0 and a.seen[1][2].keys() == {"loop_s"}
    assert summary["frames"] == 4 and summary["sink_errors"] == 0


def test_a_failing_sink_is_recorded_and_the_loop_goes_on(tmp_path, monkeypatch):
    import maqp.safety.annotate as annotate

    monkeypatch.setattr(annotate, "annotate_result", lambda rgb, res, name: np.zeros((4, 4, 3), np.uint8))

    class Bad(_Recorder):
        def write(self, frame, result, timings):
            if frame.name == "f1":
                raise OSError("disk full")
            super().write(frame, result, timings)

    bad, good = Bad(), _Recorder()
    summary = run_stream(lambda rgb, d, k, key=None: _Result(key), _Src(_frames(3)), tmp_path, video=False,
                         progress=False, sinks=[bad, good])
    lines = [json.loads(x) for x in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert [s[0] for s in good.seen] == ["f0", "f1", "f2"] and [s[0] for s in bad.seen] == ["f0", "f2"]
    assert "disk full" in lines[1]["sink_error"] and "sink_error" not in lines[0]
    assert summary["sink_errors"] == 1 and bad.closed == good.closed == 1


def test_the_cli_keeps_run_stream():
    from maqp.cli import run as cli_run

    assert callable(cli_run.run_stream)


def _lines(path):
    return [json.loads(x) for x in (path / "results.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_overlap_gives_the_same_lines_in_the_same_order(tmp_path):
    """Segmenting ahead on one thread and writing behind on another changes no result, no order, no status."""
    import threading

    import torch

    from maqp.cli.run import make_segmenter
    from maqp.data.synth import SyntheticConfig
    from maqp.models import create_model
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
    from maqp.safety.sources import create_source

    torch.manual_seed(0)
    net = create_model("ggcnn2", in_channels=4)
    threads = set()
    rec = _Recorder()
    out = {}
    for mode in (False, True):
        seg, gt = make_segmenter("gt", "synthetic:3")
        inner = seg.segment_result

        def spy(rgb, depth, key=None, _inner=inner, _mode=mode):
            threads.add((_mode, threading.current_thread().name))
            return _inner(rgb, depth, key=key)

        seg.segment_result = spy
        pipe = SafeGraspPipeline(net, seg, None, SafeGraspConfig(protection="zero", input_size=96))
        src = create_source("synthetic:3", num_frames=4,
                            config=SyntheticConfig(width=160, height=120, hand_placements=(0.5, 0.5, 0.0)))
        d = tmp_path / str(mode)
        summary = run_stream(pipe, src, d, video=False, progress=False, gt=gt, overlap=mode,
                             sinks=[rec] if mode else ())
        out[mode] = _lines(d)
        assert summary["frames"] == 4 and summary["overlap"] is mode and summary["fps"] > 0
        assert summary["latency_ms"]["median"] > 0
        assert pipe.segmenter is seg  # restored
    keys = ("frame", "name", "status", "grasp", "flags", "rho")
    assert [{k: x.get(k) for k in keys} for x in out[True]] == [{k: x.get(k) for k in keys} for x in out[False]]
    assert all(x["latency_s"] > 0 for x in out[True])
    assert [s[0] for s in rec.seen] == [x["name"] for x in out[True]] and rec.closed == 1
    assert {n for m, n in threads if m} == {"maqp-prefetch"} and {n for m, n in threads if not m} == {"MainThread"}


def test_overlap_records_a_source_that_dies_and_a_failing_segmenter(tmp_path):
    class Dying(_Src):
        def __iter__(self):
            yield from list.__iter__(self)
            raise OSError("camera unplugged")

    class Pipe:
        def __init__(self):
            self.segmenter = self.seg

        @staticmethod
        def seg(rgb, depth):
            raise RuntimeError("no mask")

        def __call__(self, rgb, depth, intr, key=None):
            try:
                self.segmenter.segment(rgb, depth)
            except RuntimeError as e:
                return _Result(f"{key}: {e}")
            return _Result(key)

    import maqp.safety.annotate as annotate

    rec = _Recorder()
    orig = annotate.annotate_result
    annotate.annotate_result = lambda rgb, res, name: np.zeros((4, 4, 3), np.uint8)
    try:
        summary = run_stream(Pipe(), Dying(_frames(3)), tmp_path, video=False, progress=False, overlap=True,
                             sinks=[rec])
    finally:
        annotate.annotate_result = orig
    assert summary["frames"] == 3 and "camera unplugged" in summary["source_stopped"]
    assert [s[1] for s in rec.seen] == ["f0: no mask", "f1: no mask", "f2: no mask"]


def test_a_mask_segmented_ahead_keeps_its_confidence_and_error():
    """Overlap must not bypass the pipeline's checks: a low confidence still fails closed, an error still fails."""
    import torch

    from maqp.models import create_model
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
    from maqp.safety.stream import _Ready

    torch.manual_seed(0)
    net = create_model("ggcnn2", in_channels=4)
    rgb, depth = np.zeros((120, 160, 3), np.uint8), np.full((120, 160), 0.5, np.float32)
    mask = np.zeros((120, 160), bool)
    mask[50:70, 70:90] = True
    cfg = SafeGraspConfig(protection="zero", input_size=96, min_mask_confidence=0.3)
    low = SafeGraspPipeline(net, _Ready((mask, 0.1), None, 0.01), None, cfg)(rgb, depth)
    assert low.status == "low_mask_confidence" and low.grasp is None
    ok = SafeGraspPipeline(net, _Ready((mask, 0.9), None, 0.01), None, cfg)(rgb, depth)
    assert ok.flags["mask_confidence"] == 0.9 and not ok.status.startswith("low")
    err = SafeGraspPipeline(net, _Ready(None, RuntimeError("backend died"), 0.01), None, cfg)(rgb, depth)
    assert err.status.startswith("segmentation_failed") and "backend died" in err.status
    late = SafeGraspPipeline(net, _Ready((mask, None), None, 0.5), None,
                             SafeGraspConfig(protection="zero", input_size=96, segmentation_deadline_s=0.1))(rgb, depth)
    assert late.status == "segmentation_timeout"  # the deadline sees the segmentation's own time, not the wait
