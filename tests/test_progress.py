"""maqp.progress: one line per phase off a terminal (with its size), nothing when off, --json quiet off a terminal."""

from __future__ import annotations

import io

from maqp.progress import Progress, phase_callback, progress_mode


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_lines_mode_says_start_size_and_end_once(monkeypatch):
    buf = io.StringIO()
    p = Progress(stream=buf, every_s=3600)
    assert p.mode == "lines"
    p.start("preparing", None)
    p.finish("preparing")
    p.finish("preparing")  # idempotent
    cb = p.callback("O-ACC", 3)
    for k in (1, 2, 3):
        cb(k)
    p.log("a log line")
    p.close()
    lines = buf.getvalue().splitlines()
    assert lines[0] == "preparing: started"
    assert lines[1].startswith("preparing: done in ")
    assert lines[2] == "O-ACC: started (0/3)"
    assert lines[3].startswith("O-ACC: done 3/3 in ")
    assert lines[4] == "a log line" and len(lines) == 5


def test_lines_mode_reports_a_long_phase_periodically(monkeypatch):
    import maqp.progress as mp

    now = [0.0]
    monkeypatch.setattr(mp.time, "monotonic", lambda: now[0])
    buf = io.StringIO()
    p = Progress(stream=buf, every_s=30)
    p.start("train", 100)
    for k in range(1, 101):
        now[0] += 1.0  # one second per step
        p.update("train", k, "loss 0.1")
    lines = buf.getvalue().splitlines()
    assert lines[0] == "train: started (0/100)"
    assert lines[1].startswith("train: 30/100 (30 %), 30s, about 1m10s left, loss 0.1"), lines
    assert len(lines) == 4  # at 30, 60 and 90 s


def test_off_and_json_modes():
    assert progress_mode(False) == "off"
    buf = io.StringIO()
    p = Progress.for_cli(True, as_json=True, stream=buf)
    assert p.mode == "off"  # a log file of a --json run gets no progress lines
    phase_callback(p)("x", 1, 1)
    assert buf.getvalue() == ""
    assert Progress.for_cli(True, as_json=True, stream=_Tty()).mode in ("rich", "lines")


def test_rich_mode_on_a_terminal_draws_the_phase():
    buf = _Tty()
    p = Progress(stream=buf)
    assert p.mode == "rich"
    p.start("final evaluation (8 images × 2 scales × 1 positions)", 16)
    p.update("final evaluation (8 images × 2 scales × 1 positions)", 16)
    p.close()
    assert "final evaluation (8 images" in buf.getvalue() and "16/16" in buf.getvalue()
