"""``maqp run``: the real-time safe-grasp pipeline over a frame source (replay folder, RealSense, synthetic scene).

Writes into ``--out``::

    frames/NNNN.png     annotated frames (RGB + hand outline + crop + grasp | q clean | q protected, status text)
    results.jsonl       one JSON object per frame: status, grasp (pixel, angle, width, 3-D point), rho, flags,
                        per-stage timings (seconds); a source error frame is a line with status 'source_error'
    video.mp4           when an H.264 encoder is available (imageio-ffmpeg or an ffmpeg binary), else video.gif
    summary.json        frames, status counts, median latency per stage, fps and end-to-end latency (median,
                        p95), settings (with the execution variant chosen by --precision and its probe figures,
                        and the temporal-reuse counts)

Headless by default; ``--show`` opens a matplotlib window when a display exists.

An ``--out`` folder that is not empty is refused unless ``--overwrite``, which first removes the files of an earlier
run (the names above, ``frames/NNNN.png``) and keeps anything else. Exit codes: 2 for bad arguments or input, 1 when
output could not be written (an unwritable folder, a full disk: every frame whose PNG could not be written is
counted in ``summary.json``'s ``write_errors``, and any such frame makes the exit code 1).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import (MaqpError, check_output_dir, fail, fail_os, parse_kv, prepare_output_dir,
                              print_json, with_one_line_warnings)

logger = logging.getLogger(__name__)

SEGMENTER_HELP = ("default (= fused) | fused | classical | mediapipe | onnx:MODEL.onnx | mask:DIR | none | gt "
                  "(synthetic ground truth)")


def _pair(text: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise MaqpError(f"{name} expects LO,HI (e.g. 0.1,0.8), got {text!r}") from None
    return lo, hi


def _kv(items: Optional[list[str]], name: str) -> dict[str, Any]:
    return parse_kv(items, name)


def _GroundTruth() -> Any:
    """The ``gt`` segmenter: the current synthetic frame's ``meta['hand_mask']`` (the stream loop sets ``.frame``),
    as is (no hole filling: it is exact already), through the mask backend so it is validated like any segmenter
    output (:class:`maqp.safety.ground_truth.GroundTruthMask`)."""
    from maqp.safety.ground_truth import GroundTruthMask

    return GroundTruthMask(fill_holes=False, what="gt")


def make_segmenter(spec: str, source_spec: str) -> tuple[Any, Any]:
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


#: what ``maqp run`` writes into ``--out`` (``--overwrite`` removes exactly these)
RUN_OUTPUTS = ("frames", "results.jsonl", "summary.json", "video.mp4", "video.gif")


def _is_run_output(p: Path) -> bool:
    return p.name in RUN_OUTPUTS or (p.name.startswith((".summary.json.", ".video.")) and p.name.endswith(".tmp"))


def run_stream(pipe: Any, source: Any, out: Path, *, max_frames: int | None = None, video: bool = True,
               show: bool = False, progress: bool = True, gt: Any = None,
               fps: float | None = None, echo: Any = None, sinks: Sequence[Any] = (),
               overlap: bool = False) -> dict[str, Any]:
    """The stream loop of ``maqp run``: :func:`maqp.safety.stream.run_stream` with messages through typer."""
    from maqp.safety.stream import run_stream as _run_stream

    return _run_stream(pipe, source, out, max_frames=max_frames, video=video, show=show, progress=progress, gt=gt,
                       fps=fps, echo=echo or (lambda msg: typer.echo(msg, err=True)), sinks=sinks, overlap=overlap)


def _json_default(o: Any) -> Any:
    from maqp.safety.stream import json_default

    return json_default(o)


def register(app: typer.Typer) -> None:
    @app.command("run")
    @with_one_line_warnings
    def run(
        weights: Path = typer.Option(..., "--weights", "-w", help="Grasp-network weights (.safetensors, or zoo:NAME)."),
        source: str = typer.Option(..., "--source", "-s",
                                   help="replay:DIR | realsense[:SERIAL] | realsense-bag:FILE | synthetic[:SEED] | "
                                        "rosbag:PATH (ROS 1/2 bag or MCAP; --source-opt color_topic=, "
                                        "depth_topic=, info_topic=, tolerance_s=)"),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder (frames/, results.jsonl, video); must be "
                                                           "new or empty unless --overwrite."),
        overwrite: bool = typer.Option(False, "--overwrite",
                                       help="Reuse a non-empty --out: remove an earlier run's files there first."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture (default: from the weights)."),
        patch: Optional[Path] = typer.Option(None, "--patch", "-p", help="Patch pair (folder or .safetensors)."),
        segmenter: str = typer.Option("default", "--segmenter", help=SEGMENTER_HELP),
        protection: str = typer.Option("maqp", "--protection",
                                       help="maqp (patch + GLMBS + zeroing) | patch | zero | none"),
        max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1, help="Stop after N frames."),
        show: bool = typer.Option(False, "--show", help="Show the annotated frames in a window (needs a display)."),
        video: bool = typer.Option(True, "--video/--no-video", help="Write video.mp4 (or video.gif)."),
        deadline_ms: Optional[float] = typer.Option(None, "--deadline-ms",
                                                    help="Segmentation deadline; a later mask → no grasp."),
        crop: str = typer.Option(D.PIPELINE_CROP, "--crop", help=D.PIPELINE_CROP_HELP),
        depth_range: str = typer.Option(D.ROBOT_DEPTH_RANGE, "--depth-range", help=D.ROBOT_DEPTH_RANGE_HELP),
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
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        channels_last: bool = typer.Option(False, "--channels-last",
                                           help="Run the network channels-last (same as --precision channels_last)."),
        autocast: Optional[str] = typer.Option(None, "--autocast",
                                               help="bf16 | fp16 mixed precision (bf16: as --precision bf16)."),
        precision: str = typer.Option("auto", "--precision", "--backend",
                                      help="auto (measured on this machine once, cached) | fp32 | channels_last | "
                                           "bf16 | bf16_channels_last | compile | compile_channels_last."),
        probe_compile: bool = typer.Option(False, "--probe-compile",
                                           help="Let --precision auto also try torch.compile (first call: minutes)."),
        reprobe: bool = typer.Option(False, "--reprobe", help="Measure --precision auto again, ignoring the cache."),
        reuse_every: int = typer.Option(1, "--reuse-every", min=1,
                                        help="Temporal reuse: run GLMBS at least every K frames and reuse the last "
                                             "adaptation in between while the hand mask stays put (1: every frame)."),
        reuse_iou: float = typer.Option(0.8, "--reuse-iou", min=0.0, max=1.0,
                                        help="Temporal reuse: adapt again when the mask IoU with the last adapted "
                                             "frame's drops below this."),
        reuse_shift: float = typer.Option(4.0, "--reuse-shift-px", min=0.0,
                                          help="Temporal reuse: adapt again when the mask centroid moved more than "
                                               "this (network pixels)."),
        overlap: bool = typer.Option(True, "--overlap/--no-overlap",
                                     help="Segment frame t+1 and write frame t-1 on other threads while the network "
                                          "runs on frame t (same results)."),
        clean_reference: bool = typer.Option(True, "--clean-reference/--no-clean-reference",
                                             help="Also run the unprotected network for the q-clean panel (one more "
                                                  "forward per frame with a hand)."),
        allow_other_network: bool = typer.Option(False, "--allow-other-network",
                                                 help="Accept a patch trained on other weights."),
        source_opt: Optional[list[str]] = typer.Option(None, "--source-opt", metavar="KEY=VALUE",
                                                       help="KEY=VALUE option of the source (repeatable)."),
        fps: Optional[float] = typer.Option(None, "--fps", help="Video frame rate (default: the source's or 6)."),
        progress: bool = typer.Option(True, "--progress/--no-progress",
                                      help="A progress bar over the frames on stderr (stdout keeps --json)."),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
        record_bag: Optional[Path] = typer.Option(
            None, "--record-bag", help="Also write the results as a ROS 2 bag folder (MCAP): /maqp/grasp "
                                       "PoseStamped, /maqp/grasp/width, /maqp/hand_mask, /maqp/quality, /maqp/status "
                                       "on the input's stamps (pip install 'maqp[rosbag]')."),
        rerun: bool = typer.Option(False, "--rerun", help="Stream RGB, depth, hand mask, quality before/after "
                                                          "protection, the grasp and latencies to a spawned Rerun "
                                                          "viewer (pip install 'maqp[rerun]')."),
        rerun_save: Optional[Path] = typer.Option(None, "--rerun-save",
                                                  help="Write that Rerun recording to FILE.rrd."),
    ) -> None:
        """Run the safe-grasp pipeline on a frame source and write annotated frames + results.jsonl."""
        try:
            import torch

            from maqp.adapt import GLMBSConfig
            from maqp.errors import ConfigError
            from maqp.loading import load_network, load_patch
            from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
            from maqp.safety.sources import create_source

            D.apply_threads(threads)
            net = load_network(weights, arch=arch)  # 'zoo:NAME' → the bundled / on-demand file
            weights, model = net.path, net.model
            check_output_dir(Path(out), "--out", overwrite, "an earlier run")  # before any slow work
            if protection in ("maqp", "patch") and patch is None:
                raise ConfigError(f"--protection {protection} needs --patch DIR (a patch pair trained with "
                                  "'maqp patch train'); use --protection zero for hand zeroing alone")
            execution = _choose_execution(model, precision, channels_last, autocast, device, probe_compile, reprobe)
            pp = None
            if patch is not None and protection in ("maqp", "patch"):
                pp = load_patch(patch, net, allow_other_network=allow_other_network, source=f"--patch {patch}")
            elif patch is not None:
                typer.echo(f"note: --patch is not used with --protection {protection}", err=True)
            seg, gt = (None, None) if segmenter.strip().lower() == "none" and protection == "none" else \
                make_segmenter(segmenter, source)
            cfg = SafeGraspConfig(
                protection=protection, glmbs=GLMBSConfig(iterations=iterations), dilate_px=dilate, crop=crop,
                depth_range_m=_pair(depth_range, "--depth-range"), grasp_threshold=threshold,
                num_grasps=num_grasps, hand_check=hand_check, clearance_m=clearance_m, width_decode=width_decode,
                segmentation_deadline_s=None if deadline_ms is None else deadline_ms / 1000.0,
                inpaint_depth=inpaint, channels_last=execution.spec.channels_last,
                autocast=autocast if autocast is not None else execution.spec.autocast,
                compile=execution.spec.compile, clean_reference=clean_reference)
            if device.startswith("cuda") and not torch.cuda.is_available():
                raise ConfigError(f"--device {device}: CUDA is not available")
            temporal = None
            if reuse_every > 1 and protection == "maqp":
                from maqp.safety.temporal import TemporalReuse, TemporalReuseConfig

                temporal = TemporalReuse(TemporalReuseConfig(every_k=reuse_every, min_iou=reuse_iou,
                                                             max_shift_px=reuse_shift))
            pipe = SafeGraspPipeline(model, seg, pp, cfg, device=device, temporal=temporal)
            src = create_source(source, **_kv(source_opt, "--source-opt"))
            prepare_output_dir(Path(out), "--out", overwrite, _is_run_output, "an earlier run")
            from maqp.safety.sinks import make_sinks

            sinks = make_sinks(record_bag, rerun, rerun_save)
            summary = run_stream(pipe, src, out, max_frames=max_frames, video=video, show=show, progress=progress,
                                 gt=gt, fps=fps, sinks=sinks, overlap=overlap)
            if hasattr(src, "report"):  # e.g. a ROS bag's topics and unpaired messages
                summary["source_report"] = src.report()
            if sinks:
                summary["outputs"] = [s.summary() for s in sinks]
            summary["settings"] = {"weights": str(weights), "arch": model.config.name, "patch": None if pp is None
                                   else str(patch), "source": source, "segmenter": segmenter,
                                   "device": device, "config": cfg.to_dict(), "threads": torch.get_num_threads(),
                                   "execution": execution.to_dict(),
                                   "temporal": None if temporal is None else temporal.stats()}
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
        if summary.get("fps"):
            e2e = summary.get("latency_ms") or {}
            typer.echo(f"{summary['fps']:.2f} frames/s, end-to-end latency median {e2e.get('median', 0):.0f} ms "
                       f"(p95 {e2e.get('p95', 0):.0f} ms); execution {summary['settings']['execution']['variant']}")
        tr = summary["settings"].get("temporal")
        if tr:
            typer.echo(f"temporal reuse: GLMBS on {tr['refreshes']} frames, reused on {tr['reuses']}")
        if summary["video"]:
            typer.echo(f"video: {summary['video']} ({summary['video_backend']})")
        if summary["source_stopped"]:
            typer.echo(f"warning: the source stopped early: {summary['source_stopped']}", err=True)
        _exit_on_write_errors(summary, out)


def _choose_execution(model: Any, precision: str, channels_last: bool, autocast: str | None, device: str,
                      probe_compile: bool, reprobe: bool) -> Any:
    """The network's execution variant (``maqp.models.execution``): ``--channels-last`` / ``--autocast`` force
    theirs; ``--precision auto`` on the CPU measures (once per machine and network, cached); on CUDA auto is fp32."""
    from maqp.errors import ConfigError
    from maqp.models.execution import PRECISIONS, choose_execution

    if precision not in PRECISIONS:
        raise ConfigError(f"--precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    if channels_last or autocast is not None:
        if precision != "auto":
            raise ConfigError("--precision NAME and --channels-last/--autocast both choose the execution; give one")
        if autocast not in (None, "bf16", "fp16"):
            raise ConfigError(f"--autocast {autocast!r}: bf16 | fp16")
        precision = ("bf16_channels_last" if channels_last else "bf16") if autocast == "bf16" else \
            ("channels_last" if channels_last else "fp32")
    size = int(model.config.input_size)
    shape = (1, int(model.config.in_channels), size, size)
    if precision == "auto" and not device.startswith("cpu"):
        precision = "fp32"  # the probe measures CPU variants
    choice = choose_execution(model, shape, precision, compile=probe_compile, reprobe=reprobe,
                              progress=lambda msg: None)
    typer.echo(choice.summary(), err=True)
    return choice


def _exit_on_write_errors(summary: dict[str, Any], out: Path) -> None:
    """Exit 1 when frames of the run could not be written (a full disk must not look like success)."""
    n = int(summary.get("write_errors") or 0)
    if n:
        fail(f"{n} of {summary['frames']} frame image(s) could not be written under {Path(out) / 'frames'} "
             f"(first: {summary['first_write_error']}); the output is incomplete", code=1)
