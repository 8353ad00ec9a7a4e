"""``maqp.safety.stream``: the stream loop's sink interface (every sink sees every frame, in order, and is closed;
a failing sink is recorded, not fatal)."""

from __future__ import annotations

import json

import numpy as np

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
        self.seen.append((frame.name, None if result is None else result.key, dict(timings)))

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
