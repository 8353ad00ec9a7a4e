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

import contextlib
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


def segment_call(seg: Any, rgb: Any, depth: Any, key: Any) -> tuple[Any, float | None]:
    """Call a segmenter the way :class:`~maqp.safety.pipeline.SafeGraspPipeline` does: ``(mask, confidence)``
    (``HandSegmenter.segment_result`` with the key, any ``segment(rgb, depth)``, or a callable; None = no
    confidence)."""
    from maqp.safety.segmentation import HandSegmenter

    if isinstance(seg, HandSegmenter):
        r = seg.segment_result(rgb, depth, key=key)
        return r.mask, r.confidence
    if hasattr(seg, "segment"):
        return seg.segment(rgb, depth), None
    return seg(rgb, depth), None


class _Ready:
    """The segmenter the pipeline sees for one frame in overlap mode: the mask and confidence computed ahead (or
    the error), and the segmentation's own duration (``measured_s``, what the pipeline's deadline is checked
    against). The pipeline validates the mask and applies its confidence floor exactly as without overlap."""

    def __init__(self, result: tuple[Any, float | None] | None, error: BaseException | None, seconds: float) -> None:
        self.result, self.error, self.measured_s = result, error, seconds

    def segment_result(self, rgb: Any, depth: Any, key: Any = None) -> Any:
        from types import SimpleNamespace

        if self.error is not None:
            raise self.error
        assert self.result is not None
        return SimpleNamespace(mask=self.result[0], confidence=self.result[1])

    def segment(self, rgb: Any, depth: Any) -> Any:
        return self.segment_result(rgb, depth).mask


_END = object()


class _Prefetch:
    """A thread that reads the source and segments each good frame ahead of the network (``ahead`` frames at most,
    so memory stays bounded). Yields ``(frame | _END | exception, received_s, ready | None)`` in stream order."""

    def __init__(self, it: Any, segment: Callable[[Any], Any] | None, ahead: int = 1) -> None:
        import queue
        import threading

        self._q: Any = queue.Queue(maxsize=max(1, ahead))
        self._stop = threading.Event()
        self._it, self._segment = it, segment
        self._thread = threading.Thread(target=self._work, name="maqp-prefetch", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        import queue

        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                frame = next(self._it)
            except StopIteration:
                self._put((_END, 0.0, None))
                return
            except Exception as e:  # noqa: BLE001 - handed to the loop, which records it
                self._put((e, 0.0, None))
                return
            received = time.perf_counter()
            ready = None
            if self._segment is not None and frame.ok:
                t = time.perf_counter()
                mask, err = None, None
                try:
                    mask = self._segment(frame)
                except Exception as e:  # noqa: BLE001 - the pipeline turns it into segmentation_failed
                    err = e
                ready = _Ready(mask, err, time.perf_counter() - t)
            if not self._put((frame, received, ready)):
                return

    def get(self) -> tuple[Any, float, _Ready | None]:
        return self._q.get()

    def close(self) -> None:
        import queue

        self._stop.set()
        while True:  # unblock a put
            try:
                self._q.get_nowait()
            except queue.Empty:
                break
        self._thread.join(timeout=10)


class _Writer:
    """A thread that runs ``fn(*args)`` jobs in order (the annotation, PNG, video and JSON line of each frame) while
    the loop goes on with the next frame. The first exception is re-raised by :meth:`close` (and stops the jobs)."""

    def __init__(self, ahead: int = 2) -> None:
        import queue
        import threading

        self._q: Any = queue.Queue(maxsize=max(1, ahead))
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="maqp-writer", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            if self.error is None:
                try:
                    job[0](*job[1:])
                except BaseException as e:  # noqa: BLE001 - re-raised in the loop's thread
                    self.error = e

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        if self.error is not None:
            raise self.error
        self._q.put((fn, *args))

    def close(self) -> None:
        self._q.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error


def run_stream(pipe: Any, source: Any, out: Path, *, max_frames: int | None = None, video: bool = True,
               show: bool = False, progress: bool = True, gt: Any = None, fps: float | None = None,
               echo: Callable[[str], Any] | None = None, sinks: Sequence[FrameSink] = (),
               overlap: bool = False) -> dict[str, Any]:
    """Run ``pipe`` over ``source`` and write ``out`` (module docstring). Returns the summary dict.

    ``pipe(rgb, depth, intrinsics, key=name) -> SafeGraspResult``; ``source`` an iterable context manager of
    :class:`~maqp.safety.sources.frame.Frame`; ``gt``: an object whose ``frame`` attribute is set to the current
    frame before it is segmented (the ground-truth segmenter of ``maqp run --segmenter gt``); ``sinks``: extra
    :class:`FrameSink` outputs.

    ``overlap``: three stages on three threads — the source is read and frame t+1 segmented (with ``pipe``'s own
    ``segmenter``) while the network runs on frame t, and frame t-1 is annotated and written meanwhile; the order
    of frames, lines and sink calls is unchanged, and so is every result (the pipeline sees the same mask; its
    segmentation deadline is checked against the segmentation's own duration). Without it, one stage after the
    other, as before.

    Every line carries ``latency_s``: frame received from the source → pipeline result (the grasp); the summary
    adds ``fps`` (frames / wall time) and the latency's median and 95th percentile.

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
    latencies: list[float] = []
    counts = {"write_errors": 0, "sink_errors": 0}
    first_write_error: list[str] = []
    last_shape: list[tuple[int, int]] = [(480, 640)]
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

    def emit(jf: Any, count: int, frame: Any, res: Any, line: dict[str, Any], t0: float) -> None:
        """Annotate, write the PNG / video frame, call the sinks, write the JSON line (in order)."""
        nonlocal window
        try:
            if line.get("status") == "source_error":
                img = error_image(str(frame.error), last_shape[0], None, str(frame.name))
            elif res is not None:
                img = annotate_result(frame.rgb, res, str(frame.name))
            else:
                img = error_image(line["status"], last_shape[0], None, str(frame.name))
        except Exception as e:  # noqa: BLE001 - never a crash of the loop
            logger.exception("frame %s: annotation failed", frame.name)
            line.update({"status": f"loop_error: {type(e).__name__}: {e}", "ok": False, "grasp": None})
            img = error_image(line["status"], last_shape[0], None, str(frame.name))
            res = None
        fpath = frames_dir / f"{count:04d}.png"
        for target, write in ((fpath, lambda: Image.fromarray(img).save(fpath)),
                              (out / "video", lambda: sink is not None and sink.add(img, file=fpath))):
            try:
                write()
            except Exception as e:  # noqa: BLE001 - a full disk, a removed folder: counted, the loop goes on
                line["write_error"] = f"{type(e).__name__}: {e}"
                counts["write_errors"] += 1
                if not first_write_error:
                    first_write_error.append(
                        f"{target}: {e.strerror if isinstance(e, OSError) and e.strerror else e}")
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
                    counts["sink_errors"] += 1
        try:
            if window is not None and not window.show(img):
                window = None
        except Exception as e:  # noqa: BLE001
            line["display_error"] = f"{type(e).__name__}: {e}"
        line["loop_s"] = time.perf_counter() - t0
        jf.write(json.dumps(line, allow_nan=False, default=json_default) + "\n")
        jf.flush()
        stats.add(line)
        if prog_ctx is not None:
            prog_ctx.update(task, advance=1, status=line["status"][:40])

    seg = getattr(pipe, "segmenter", None) if overlap else None

    def segment_ahead(frame: Any) -> Any:
        if gt is not None:
            gt.frame = frame
        return segment_call(seg, frame.rgb, frame.depth, frame.name)

    t_start = time.perf_counter()
    prefetch: _Prefetch | None = None
    writer: _Writer | None = None
    try:
        with results_path.open("w") as jf, source:
            it = iter(source)
            if overlap:
                prefetch = _Prefetch(it, segment_ahead if seg is not None else None, ahead=1)
                writer = _Writer(ahead=2) if window is None else None  # GUI calls stay on this thread
            count = 0
            while max_frames is None or count < max_frames:
                ready = None
                if prefetch is not None:
                    item, received, ready = prefetch.get()
                    if item is _END:
                        break
                    if isinstance(item, BaseException):
                        stopped = f"{type(item).__name__}: {item}"
                        echo(f"source stopped: {stopped}")
                        break
                    frame = item
                else:
                    try:
                        frame = next(it)
                    except StopIteration:
                        break
                    except Exception as e:  # noqa: BLE001 - a source that dies mid-stream ends the run, recorded
                        stopped = f"{type(e).__name__}: {e}"
                        echo(f"source stopped: {stopped}")
                        break
                    received = time.perf_counter()
                t0 = time.perf_counter()
                line: dict[str, Any] = {"frame": count, "index": int(frame.index), "name": str(frame.name),
                                        "timestamp": float(frame.timestamp)}
                res = None
                try:
                    if not frame.ok:
                        line.update({"status": "source_error", "ok": False, "grasp": None, "error": frame.error})
                    else:
                        last_shape[0] = frame.shape or last_shape[0]
                        if ready is not None:
                            pipe.segmenter = ready
                            try:
                                res = pipe(frame.rgb, frame.depth, frame.intrinsics, key=frame.name)
                            finally:
                                pipe.segmenter = seg
                        else:
                            if gt is not None:
                                gt.frame = frame
                            res = pipe(frame.rgb, frame.depth, frame.intrinsics, key=frame.name)
                        line.update(res.to_json())
                        line["source"] = {k: v for k, v in frame.meta.items()
                                          if isinstance(v, (int, float, str, bool)) and not isinstance(v, np.generic)}
                except Exception as e:  # noqa: BLE001 - never a crash of the loop
                    logger.exception("frame %s failed", frame.name)
                    line.update({"status": f"loop_error: {type(e).__name__}: {e}", "ok": False, "grasp": None})
                    res = None
                line["latency_s"] = time.perf_counter() - received
                latencies.append(line["latency_s"])
                if writer is not None:
                    writer.submit(emit, jf, count, frame, res, line, t0)
                else:
                    emit(jf, count, frame, res, line, t0)
                count += 1
            if writer is not None:
                w, writer = writer, None
                w.close()  # the last frames' outputs; re-raises a failed results.jsonl write
    except BaseException:
        if writer is not None:  # the loop failed: results.jsonl is closed, the pending lines are lost
            with contextlib.suppress(BaseException):
                writer.close()
        raise
    finally:
        if prefetch is not None:
            prefetch.close()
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
                    counts["sink_errors"] += 1

    wall = time.perf_counter() - t_start
    lat = sorted(latencies)
    summary = {
        "frames": stats.frames,
        "grasps": stats.grasps,
        "statuses": stats.statuses,
        "median_latency": stats.median_timings(),
        "wall_s": wall,
        "fps": stats.frames / wall if wall > 0 else None,
        "latency_ms": None if not lat else {"median": 1000 * statistics.median(lat),
                                            "p95": 1000 * lat[min(len(lat) - 1, int(0.95 * len(lat)))]},
        "overlap": bool(overlap),
        "results": str(results_path),
        "frames_dir": str(frames_dir),
        "video": None if video_path is None else str(video_path),
        "video_backend": None if sink is None else sink.backend,
        "source_stopped": stopped,
        "write_errors": counts["write_errors"],
        "first_write_error": first_write_error[0] if first_write_error else None,
    }
    if sinks:
        summary["sink_errors"] = counts["sink_errors"]
    return summary
