"""``maqp run``: the real-time safe-grasp pipeline over a frame source (replay folder, RealSense, synthetic scene).

Writes into ``--out``::

    frames/NNNN.png     annotated frames (RGB + hand outline + crop + grasp | q clean | q protected, status text)
    results.jsonl       one JSON object per frame: status, grasp (pixel, angle, width, 3-D point), rho, flags,
                        per-stage timings (seconds); a source error frame is a line with status 'source_error'
    video.mp4           when an H.264 encoder is available (imageio-ffmpeg or an ffmpeg binary), else video.gif
    summary.json        frames, status counts, median latency per stage, settings

Headless by default; ``--show`` opens a matplotlib window when a display exists.

An ``--out`` folder that is not empty is refused unless ``--overwrite``, which first removes the files of an earlier
run (the names above, ``frames/NNNN.png``) and keeps anything else. Exit codes: 2 for bad arguments or input, 1 when
output could not be written (an unwritable folder, a full disk: every frame whose PNG could not be written is
counted in ``summary.json``'s ``write_errors``, and any such frame makes the exit code 1).
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Optional

import typer

from maqp.cli._common import (MaqpError, check_output_dir, fail, fail_os, prepare_output_dir,
                              print_json, with_one_line_warnings)

logger = logging.getLogger(__name__)

SEGMENTER_HELP = "classical | mediapipe | onnx:MODEL.onnx | mask:DIR | none | gt (synthetic ground truth)"


def _pair(text: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise MaqpError(f"{name} expects LO,HI (e.g. 0.1,0.8), got {text!r}") from None
    return lo, hi


def _kv(items: Optional[list[str]], name: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise MaqpError(f"{name} expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


class _GroundTruth:
    """The ``gt`` segmenter: the current synthetic frame's ``meta['hand_mask']`` (through the mask backend, so
    it is validated like any segmenter output)."""

    def __init__(self) -> None:
        from maqp.safety.segmentation import MaskSegmenter, SegmentationError, SegmentationPostprocess

        self.frame: Any = None
        self._error = SegmentationError

        def fn(rgb: Any, depth: Any) -> Any:
            m = None if self.frame is None else self.frame.meta.get("hand_mask")
            if m is None:
                raise self._error("gt: this frame carries no ground-truth hand mask (use a synthetic source)")
            return m

        # the ground truth as is: no hole filling (it is exact already)
        self.segmenter = MaskSegmenter(fn=fn, postprocess=SegmentationPostprocess(fill_holes=False))


def make_segmenter(spec: str, source_spec: str) -> tuple[Any, _GroundTruth | None]:
    """``(segmenter | None, gt helper | None)`` from a ``--segmenter`` spec."""
    from maqp.errors import ConfigError
    from maqp.safety.segmentation import create_segmenter

    name, _, arg = spec.strip().partition(":")
    name = name.lower()
    if name == "gt":
        if not source_spec.strip().lower().startswith("synthetic"):
            raise ConfigError("--segmenter gt needs a synthetic source (--source synthetic[:SEED]); other sources "
                              "carry no ground-truth hand mask")
        gt = _GroundTruth()
        return gt.segmenter, gt
    if name == "onnx":
        if not arg:
            raise ConfigError("--segmenter onnx needs a model: onnx:MODEL.onnx")
        return create_segmenter("onnx", model_path=arg), None
    if name == "mask":
        if not arg:
            raise ConfigError("--segmenter mask needs a folder of mask files: mask:DIR")
        return create_segmenter("mask", folder=arg), None
    if arg:
        raise ConfigError(f"--segmenter {spec!r}: {name!r} takes no ':' argument ({SEGMENTER_HELP})")
    return create_segmenter(name), None


def _has_display() -> bool:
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


#: what ``maqp run`` writes into ``--out`` (``--overwrite`` removes exactly these)
RUN_OUTPUTS = ("frames", "results.jsonl", "summary.json", "video.mp4", "video.gif")


def _is_run_output(p: Path) -> bool:
    return p.name in RUN_OUTPUTS or (p.name.startswith((".summary.json.", ".video.")) and p.name.endswith(".tmp"))


class _StreamStats:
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


def run_stream(pipe: Any, source: Any, out: Path, *, max_frames: int | None = None, video: bool = True,
               show: bool = False, progress: bool = True, gt: _GroundTruth | None = None,
               fps: float | None = None, echo: Any = None) -> dict[str, Any]:
    """Run ``pipe`` over ``source`` and write ``out`` (module docstring). Returns the summary dict.

    A source error frame, or any exception while handling one frame, becomes a JSONL line and the loop goes on. A
    frame whose PNG cannot be written gets a ``write_error`` field (no partial PNG is left) and is counted in the
    summary's ``write_errors``; a failing write of ``results.jsonl`` raises the OSError.
    """
    import numpy as np
    from PIL import Image

    from maqp.safety.annotate import VideoSink, annotate_result, error_image

    echo = echo or (lambda msg: typer.echo(msg, err=True))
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
        if not _has_display():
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

    stats = _StreamStats()
    n_write_errors = 0
    first_write_error: str | None = None
    last_shape: tuple[int, int] = (480, 640)
    stopped = None
    prog_ctx: Any = None
    task = None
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
                try:
                    if window is not None and not window.show(img):
                        window = None
                except Exception as e:  # noqa: BLE001
                    line["display_error"] = f"{type(e).__name__}: {e}"
                line["loop_s"] = time.perf_counter() - t0
                jf.write(json.dumps(line, allow_nan=False, default=_json_default) + "\n")
                jf.flush()
                stats.add(line)
                count += 1
                if prog_ctx is not None:
                    prog_ctx.update(task, advance=1, status=line["status"][:40])
    finally:
        if prog_ctx is not None:
            prog_ctx.stop()
        video_path = sink.close() if sink is not None else None
        if window is not None:
            window.close()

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
    return summary


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def register(app: typer.Typer) -> None:
    @app.command("run")
    @with_one_line_warnings
    def run(
        weights: Path = typer.Option(..., "--weights", "-w", help="Grasp-network weights (.safetensors, or zoo:NAME)."),
        source: str = typer.Option(..., "--source", "-s",
                                   help="replay:DIR | realsense[:SERIAL] | realsense-bag:FILE | synthetic[:SEED]"),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder (frames/, results.jsonl, video); must be "
                                                           "new or empty unless --overwrite."),
        overwrite: bool = typer.Option(False, "--overwrite",
                                       help="Reuse a non-empty --out: remove an earlier run's files there first."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture (default: from the weights)."),
        patch: Optional[Path] = typer.Option(None, "--patch", "-p", help="Patch pair (folder or .safetensors)."),
        segmenter: str = typer.Option("classical", "--segmenter", help=SEGMENTER_HELP),
        protection: str = typer.Option("maqp", "--protection",
                                       help="maqp (patch + GLMBS + zeroing) | patch | zero | none"),
        max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="Stop after N frames."),
        show: bool = typer.Option(False, "--show", help="Show the annotated frames in a window (needs a display)."),
        video: bool = typer.Option(True, "--video/--no-video", help="Write video.mp4 (or video.gif)."),
        deadline_ms: Optional[float] = typer.Option(None, "--deadline-ms",
                                                    help="Segmentation deadline; a later mask → no grasp."),
        crop: str = typer.Option("center", "--crop", help="center (reference S×S crop) | resize (square → S)."),
        depth_range: str = typer.Option("0.1,0.8", "--depth-range", help="Accepted grasp depth LO,HI (metres)."),
        threshold: float = typer.Option(0.1, "--threshold", help="Quality threshold of a grasp peak."),
        num_grasps: int = typer.Option(1, "--num-grasps", min=1,
                                       help="Peaks considered; the best one inside the depth range is chosen."),
        clearance_m: Optional[float] = typer.Option(None, "--clearance-m",
                                                    help="Reject grasps closer than this to the hand in 3-D "
                                                         "(metres; not in the paper; use with --num-grasps > 1)."),
        dilate: int = typer.Option(1, "--dilate", min=0, help="Hand-mask dilation (px) for the zeroing."),
        hand_check: str = typer.Option("center", "--hand-check",
                                       help="Final frame-resolution hand check: center (the grasp centre must be off "
                                            "the dilated hand) | rectangle (the whole gripper rectangle)."),
        iterations: int = typer.Option(1, "--glmbs-iterations", min=0, help="GLMBS iterations N_i."),
        width_decode: str = typer.Option("reference", "--width-decode", help="reference (×150) | consistent."),
        inpaint: bool = typer.Option(True, "--inpaint/--no-inpaint", help="Fill depth holes before normalising."),
        device: str = typer.Option("cpu", "--device", help="cpu | cuda | cuda:N"),
        threads: int = typer.Option(0, "--threads", min=0, help="torch threads (0: torch default)."),
        channels_last: bool = typer.Option(False, "--channels-last", help="Run the network channels-last."),
        autocast: Optional[str] = typer.Option(None, "--autocast", help="bf16 | fp16 mixed precision."),
        allow_other_network: bool = typer.Option(False, "--allow-other-network",
                                                 help="Accept a patch trained on other weights."),
        source_opt: Optional[list[str]] = typer.Option(None, "--source-opt",
                                                       help="KEY=VALUE option of the source (repeatable)."),
        fps: Optional[float] = typer.Option(None, "--fps", help="Video frame rate (default: the source's or 6)."),
        progress: bool = typer.Option(True, "--progress/--no-progress"),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    ) -> None:
        """Run the safe-grasp pipeline on a frame source and write annotated frames + results.jsonl."""
        try:
            import torch

            from maqp.adapt import GLMBSConfig
            from maqp.errors import ConfigError
            from maqp.patch import check_patch_for_network, load_patch, sha256_file
            from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
            from maqp.safety.sources import create_source
            from maqp.weights import load_model

            if threads > 0:
                torch.set_num_threads(threads)
            from maqp.zoo import resolve_zoo_spec

            weights = resolve_zoo_spec(weights)  # 'zoo:NAME' → the bundled / on-demand file
            if not weights.is_file():
                raise MaqpError(f"--weights: no such file {weights}")
            check_output_dir(Path(out), "--out", overwrite, "an earlier run")  # before any slow work
            if protection in ("maqp", "patch") and patch is None:
                raise ConfigError(f"--protection {protection} needs --patch DIR (a patch pair trained with "
                                  "'maqp patch train'); use --protection zero for hand zeroing alone")
            model = load_model(weights, arch=arch)
            pp = None
            if patch is not None and protection in ("maqp", "patch"):
                pp = load_patch(patch)
                from maqp.experiments.demo import weights_identity

                check_patch_for_network(pp, int(model.config.input_size), int(model.config.in_channels),
                                        arch=model.config.name, weights_sha256=sha256_file(weights),
                                        allow_other_network=allow_other_network, source=f"--patch {patch}",
                                        weights_identity=weights_identity(weights, model))
            elif patch is not None:
                typer.echo(f"note: --patch is not used with --protection {protection}", err=True)
            seg, gt = (None, None) if segmenter.strip().lower() == "none" and protection == "none" else \
                make_segmenter(segmenter, source)
            cfg = SafeGraspConfig(
                protection=protection, glmbs=GLMBSConfig(iterations=iterations), dilate_px=dilate, crop=crop,
                depth_range_m=_pair(depth_range, "--depth-range"), grasp_threshold=threshold,
                num_grasps=num_grasps, hand_check=hand_check, clearance_m=clearance_m, width_decode=width_decode,
                segmentation_deadline_s=None if deadline_ms is None else deadline_ms / 1000.0,
                inpaint_depth=inpaint, channels_last=channels_last, autocast=autocast)
            if device.startswith("cuda") and not torch.cuda.is_available():
                raise ConfigError(f"--device {device}: CUDA is not available")
            pipe = SafeGraspPipeline(model, seg, pp, cfg, device=device)
            src = create_source(source, **_kv(source_opt, "--source-opt"))
            prepare_output_dir(Path(out), "--out", overwrite, _is_run_output, "an earlier run")
            summary = run_stream(pipe, src, out, max_frames=max_frames, video=video, show=show, progress=progress,
                                 gt=gt, fps=fps)
            summary["settings"] = {"weights": str(weights), "arch": model.config.name, "patch": None if pp is None
                                   else str(patch), "source": source, "segmenter": segmenter,
                                   "device": device, "config": cfg.to_dict()}
            from maqp.train.state import atomic_write_text

            atomic_write_text(Path(out) / "summary.json", json.dumps(summary, indent=1, default=_json_default) + "\n")
        except MaqpError as e:
            fail(str(e))
        except OSError as e:
            fail_os(e)
        if as_json:
            print_json(summary)
            _exit_on_write_errors(summary, out)
            return
        typer.echo(f"{summary['frames']} frames, {summary['grasps']} with a grasp -> {summary['results']}")
        typer.echo("statuses: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["statuses"].items())))
        lat = summary["median_latency"]
        order = ["segment", "preprocess", "forward_clean", "patch", "adapt", "forward", "postprocess", "total"]
        typer.echo("median latency: " + ", ".join(f"{k} {lat[k]['median_ms']:.1f} ms" for k in order if k in lat))
        if summary["video"]:
            typer.echo(f"video: {summary['video']} ({summary['video_backend']})")
        if summary["source_stopped"]:
            typer.echo(f"warning: the source stopped early: {summary['source_stopped']}", err=True)
        _exit_on_write_errors(summary, out)


def _exit_on_write_errors(summary: dict[str, Any], out: Path) -> None:
    """Exit 1 when frames of the run could not be written (a full disk must not look like success)."""
    n = int(summary.get("write_errors") or 0)
    if n:
        fail(f"{n} of {summary['frames']} frame image(s) could not be written under {Path(out) / 'frames'} "
             f"(first: {summary['first_write_error']}); the output is incomplete", code=1)
