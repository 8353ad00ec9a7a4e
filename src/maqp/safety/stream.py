"""The stream loop of ``maqp run``: a frame source through a :class:`~maqp.safety.pipeline.SafeGraspPipeline`.

:func:`run_stream` writes into ``out``::

    frames/NNNN.png     annotated frames (RGB + hand outline + crop + grasp | q clean | q protected, status text)
    results.jsonl       one JSON object per frame: status, grasp, rho, flags, per-stage timings (seconds); a source
                        error frame is a line with status 'source_error'
    video.mp4           when an H.264 encoder is available (imageio-ffmpeg or an ffmpeg binary), else video.gif

and returns the summary dict (frames, status counts, median latency per stage, ...). Other outputs plug in as
:class:`FrameSink` objects (``run_stream(..., sinks=[...])``): every sink sees every frame, in order, after the
frame's PNG is written, and is closed when the loop ends (also on an exception). A sink that raises on one frame
does not stop the loop: the frame's JSON line gets a ``sink_error`` field and the summary counts ``sink_errors``.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:  # pragma: no cover - typing only
    from maqp.safety.pipeline import SafeGraspResult
    from maqp.safety.sources.frame import Frame

logger = logging.getLogger(__name__)

__all__ = ["FrameSink", "run_stream", "StreamStats", "json_default", "has_display"]


@runtime_checkable
class FrameSink(Protocol):
    """Something that consumes the frames of a stream (a bag recorder, a viewer, a metrics logger, ...).

    ``write(frame, result, timings)`` is called once per frame, in stream order:

    * ``frame``: the :class:`~maqp.safety.sources.frame.Frame` as the source produced it (for a source error frame,
      ``frame.ok`` is False and ``frame.rgb``/``frame.depth`` are None);
    * ``result``: the pipeline's :class:`~maqp.safety.pipeline.SafeGraspResult`, or None when the frame never
      reached the pipeline (a source error frame) or the loop failed on it (status ``loop_error: ...``);
    * ``timings``: seconds per stage (the result's ``timings``: ``segment``, ``forward``, ..., ``total``) plus
      ``loop_s`` so far (source frame received → sink called).

    ``close()`` is called once when the stream ends. A sink must not modify ``frame`` or ``result``.
    """

    def write(self, frame: "Frame", result: "SafeGraspResult | None", timings: dict[str, float]) -> None: ...

    def close(self) -> None: ...


def has_display() -> bool:
    """True when a GUI window can be expected to open (Linux: DISPLAY or WAYLAND_DISPLAY set)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


class _Window:
    """A matplotlib window showing the annotated frames (``--show``)."""

    def __init__(self) -> None:
        import matplotlib

        if matplotlib.get_backend().lower() in ("agg", "pdf", "ps", "svg", "cairo", "template"):
            for backend in ("TkAgg", "QtAgg", "GTK3Agg", "MacOSX"):
                try:
                    matplotlib.use(backend, force=True)
                    break
                except Exception:  # noqa: BLE001 - try the next GUI backend
                    continue
        import matplotlib.pyplot as plt

        if matplotlib.get_backend().lower() in ("agg", "template"):
            raise RuntimeError("no interactive matplotlib backend (install tkinter or PyQt)")
        self.plt = plt
        plt.ion()
        self.fig, self.ax = plt.subplots(figsize=(12, 4.5))
        self.ax.axis("off")
        self.im: Any = None

    def show(self, img: Any) -> bool:
        """Update the window; False once the user closed it."""
        if not self.plt.fignum_exists(self.fig.number):
            return False
        if self.im is None or self.im.get_array().shape != img.shape:
            self.ax.clear()
            self.ax.axis("off")
            self.im = self.ax.imshow(img)
        else:
            self.im.set_data(img)
        self.plt.pause(0.001)
        return True

    def close(self) -> None:
        self.plt.close(self.fig)


class StreamStats:
    """What the summary needs from the frames seen so far, without keeping the frames' JSON lines: the loop runs for
    as long as the camera does, so memory per frame is a few floats (one per timed stage), not a dict."""

    def __init__(self) -> None:
        from array import array

        self._array = array
        self.frames = 0
        self.grasps = 0
        self.statuses: dict[str, int] = {}
        self.timings: dict[str, Any] = {}

    def add(self, line: dict[str, Any]) -> None:
        self.frames += 1
        self.grasps += bool(line.get("ok"))
        key = str(line["status"]).split(":")[0]
        self.statuses[key] = self.statuses.get(key, 0) + 1
        for k, v in (line.get("timings") or {}).items():
            if isinstance(v, (int, float)):
                self.timings.setdefault(k, self._array("d")).append(float(v))

    def median_timings(self) -> dict[str, dict[str, float]]:
        return {k: {"median_ms": 1000 * statistics.median(v), "frames": len(v)} for k, v in self.timings.items()}


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays (anything else: ``str``)."""
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _default_echo(msg: str) -> None:
    print(msg, file=sys.stderr)


def run_stream(pipe: Any, source: Any, out: Path, *, max_frames: int | None = None, video: bool = True,
               show: bool = False, progress: bool = True, gt: Any = None, fps: float | None = None,
               echo: Callable[[str], Any] | None = None, sinks: Sequence[FrameSink] = ()) -> dict[str, Any]:
    """Run ``pipe`` over ``source`` and write ``out`` (module docstring). Returns the summary dict.

    ``pipe(rgb, depth, intrinsics, key=name) -> SafeGraspResult``; ``source`` an iterable context manager of
    :class:`~maqp.safety.sources.frame.Frame`; ``gt``: an object whose ``frame`` attribute is set to the current
    frame before ``pipe`` runs (the ground-truth segmenter of ``maqp run --segmenter gt``); ``sinks``: extra
    :class:`FrameSink` outputs.

    A source error frame, or any exception while handling one frame, becomes a JSONL line and the loop goes on. A
    frame whose PNG cannot be written gets a ``write_error`` field (no partial PNG is left) and is counted in the
    summary's ``write_errors``; a failing write of ``results.jsonl`` raises the OSError.
    """
    import numpy as np
    from PIL import Image

    from maqp.safety.annotate import VideoSink, annotate_result, error_image

    echo = echo or _default_echo
    sinks = list(sinks)
    out = Path(out)
    frames_dir = out / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    results_path = out / "results.jsonl"
    sink = None
    if video:
        rate = fps or getattr(source, "fps", None) or 6.0
        sink = VideoSink(out / "video", fps=float(rate))
        if sink.backend == "gif":
            echo(f"video: {sink.note}")
    window = None
    if show:
        if not has_display():
            echo("--show: no display found (DISPLAY/WAYLAND_DISPLAY unset); running headless")
        else:
            try:
                window = _Window()
            except Exception as e:  # noqa: BLE001 - a missing GUI toolkit must not stop the run
                echo(f"--show: cannot open a window ({e}); running headless")
    total = None
    try:
        total = len(source)
    except TypeError:
        pass
    if max_frames is not None:
        total = max_frames if total is None else min(total, max_frames)

    stats = StreamStats()
    n_write_errors = 0
    first_write_error: str | None = None
    n_sink_errors = 0
    last_shape: tuple[int, int] = (480, 640)
    stopped = None
    prog_ctx: Any = None
    task = None
    video_path = None
    if progress:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        prog_ctx = Progress(TextColumn("maqp run"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                            TextColumn("{task.fields[status]}"), console=Console(stderr=True), transient=True)
        prog_ctx.start()
        task = prog_ctx.add_task("frames", total=total, status="")
    t_start = time.perf_counter()
    try:
        with results_path.open("w") as jf, source:
            it = iter(source)
            count = 0
            while max_frames is None or count < max_frames:
                try:
                    frame = next(it)
                except StopIteration:
                    break
                except Exception as e:  # noqa: BLE001 - a source that dies mid-stream ends the run, recorded
                    stopped = f"{type(e).__name__}: {e}"
                    echo(f"source stopped: {stopped}")
                    break
                t0 = time.perf_counter()
                line: dict[str, Any] = {"frame": count, "index": int(frame.index), "name": str(frame.name),
                                        "timestamp": float(frame.timestamp)}
                img = None
                res = None
                try:
                    if not frame.ok:
                        line.update({"status": "source_error", "ok": False, "grasp": None, "error": frame.error})
                        img = error_image(str(frame.error), last_shape, None, str(frame.name))
                    else:
                        last_shape = frame.shape or last_shape
                        if gt is not None:
                            gt.frame = frame
                        res = pipe(frame.rgb, frame.depth, frame.intrinsics, key=frame.name)
                        line.update(res.to_json())
                        line["source"] = {k: v for k, v in frame.meta.items()
                                          if isinstance(v, (int, float, str, bool)) and not isinstance(v, np.generic)}
                        img = annotate_result(frame.rgb, res, str(frame.name))
                except Exception as e:  # noqa: BLE001 - never a crash of the loop
                    logger.exception("frame %s failed", frame.name)
                    line.update({"status": f"loop_error: {type(e).__name__}: {e}", "ok": False, "grasp": None})
                    img = error_image(line["status"], last_shape, None, str(frame.name))
                    res = None
                fpath = frames_dir / f"{count:04d}.png"
                for target, write in ((fpath, lambda: Image.fromarray(img).save(fpath)),
                                      (out / "video", lambda: sink is not None and sink.add(img, file=fpath))):
                    try:
                        write()
                    except Exception as e:  # noqa: BLE001 - a full disk, a removed folder: counted, the loop goes on
                        line["write_error"] = f"{type(e).__name__}: {e}"
                        n_write_errors += 1
                        if first_write_error is None:
                            first_write_error = \
                                f"{target}: {e.strerror if isinstance(e, OSError) and e.strerror else e}"
                        if target == fpath:
                            fpath.unlink(missing_ok=True)  # no partial PNG
                        break
                if sinks:
                    timings = {k: float(v) for k, v in (getattr(res, "timings", None) or {}).items()
                               if isinstance(v, (int, float))}
                    timings["loop_s"] = time.perf_counter() - t0
                    for s in sinks:
                        try:
                            s.write(frame, res, timings)
                        except Exception as e:  # noqa: BLE001 - one failing sink must not stop the loop
                            logger.exception("sink %r failed on frame %s", s, frame.name)
                            line.setdefault("sink_error", f"{type(s).__name__}: {type(e).__name__}: {e}")
                            n_sink_errors += 1
                try:
                    if window is not None and not window.show(img):
                        window = None
                except Exception as e:  # noqa: BLE001
                    line["display_error"] = f"{type(e).__name__}: {e}"
                line["loop_s"] = time.perf_counter() - t0
                jf.write(json.dumps(line, allow_nan=False, default=json_default) + "\n")
                jf.flush()
                stats.add(line)
                count += 1
                if prog_ctx is not None:
                    prog_ctx.update(task, advance=1, status=line["status"][:40])
    finally:
        if prog_ctx is not None:
            prog_ctx.stop()
        try:
            video_path = sink.close() if sink is not None else None
        finally:
            if window is not None:
                window.close()
            for s in sinks:
                try:
                    s.close()
                except Exception as e:  # noqa: BLE001 - report, close the others
                    logger.exception("closing sink %r failed", s)
                    echo(f"sink {type(s).__name__}: close failed: {type(e).__name__}: {e}")
                    n_sink_errors += 1

    summary = {
        "frames": stats.frames,
        "grasps": stats.grasps,
        "statuses": stats.statuses,
        "median_latency": stats.median_timings(),
        "wall_s": time.perf_counter() - t_start,
        "results": str(results_path),
        "frames_dir": str(frames_dir),
        "video": None if video_path is None else str(video_path),
        "video_backend": None if sink is None else sink.backend,
        "source_stopped": stopped,
        "write_errors": n_write_errors,
        "first_write_error": first_write_error,
    }
    if sinks:
        summary["sink_errors"] = n_sink_errors
    return summary
