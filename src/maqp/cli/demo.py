"""``maqp demo``: the main job on the built-in default, offline (:mod:`maqp.experiments.demo`)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail, print_json

STAGE_LABELS = {
    "train_patch": "training a patch",
    "oacc": "O-ACC, hand-free scenes",
    "qacc": "Q-ACC of the patch",
    "hands": "hand scenes: none / zero / maqp",
    "report": "writing the report",
}


def _stages(display: Any) -> Any:
    """``progress(stage, done, total)`` of :func:`maqp.experiments.demo.demo` driving ``display`` (a phase per
    stage, named by :data:`STAGE_LABELS`)."""
    from maqp.progress import phase_callback

    cb = phase_callback(display)
    display.start("preparing", None, info="loading torch, the network, the patch and the scenes")

    def stage(name: str, done: int, total: Optional[int]) -> None:
        display.finish("preparing")
        cb(STAGE_LABELS.get(name, name), done, total)

    return stage


def _print_summary(res: Any, out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    from maqp.experiments.report import format_summary

    s = res.summary
    net = s["network"]
    t = Table(title=f"maqp demo — {net.get('name')} ({net.get('arch')}), {s['config']['dataset']}",
              show_header=False)
    t.add_column("quantity")
    t.add_column("value")
    for k, v in format_summary(s):
        t.add_row(k, v)
    con = Console()
    con.print(t)
    con.print(f"report: {out / 'index.md'} (+ index.html, fig_patch.png, fig_quality.png, summary.json); "
              f"{s.get('total_wall_s', s['wall_s']):.0f} s")


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo_cmd(
        model: Optional[str] = typer.Option(None, "--model", "-m",
                                            help="Bundled zoo model (default: the preferred one with a bundled "
                                                 "patch: GR-ConvNet, else GG-CNN2)."),
        weights: Optional[Path] = typer.Option(None, "--weights", "-w",
                                               help="A network file (.safetensors) instead of the zoo; needs "
                                                    "--patch or --train-patch-steps."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture of --weights (default: from "
                                                                       "its sidecar)."),
        patch: Optional[Path] = typer.Option(None, "--patch", "-p",
                                             help="Patch pair (folder with patch.safetensors, or the file) trained "
                                                  "for this network (default: the zoo model's bundled patch)."),
        train_patch_steps: int = typer.Option(0, "--train-patch-steps", min=0,
                                              help="Train a patch of K steps (batch 8) first, on the dataset's "
                                                   "train split."),
        dataset: str = typer.Option("synthetic", "--dataset", "-d", help="synthetic (built in) | cornell"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="Cornell folder (--dataset cornell)."),
        hands: Optional[Path] = typer.Option(None, "--hands",
                                             help="Hand photos (images/ + masks/) composited into Cornell scenes "
                                                  "(default: ROOT/hands or a hands/ folder beside ROOT)."),
        num_scenes: Optional[int] = typer.Option(None, "--num-scenes", "-n", min=1,
                                                 help="Hand-free scenes for O-ACC (default 24 synthetic / the whole "
                                                      "Cornell test split)."),
        num_hand_scenes: int = typer.Option(24, "--num-hand-scenes", min=1, help="Frames with a hand."),
        qacc_images: int = typer.Option(12, "--qacc-images", min=1, help="Images for Q-ACC."),
        qacc_scales: int = typer.Option(4, "--qacc-scales", min=1, help="Stratified patch scales for Q-ACC."),
        qacc_positions: int = typer.Option(1, "--qacc-positions", min=1, help="Seeded positions per scale."),
        figure_scenes: int = typer.Option(3, "--figure-scenes", min=0, max=8, help="Hand scenes in fig_quality."),
        seed: Optional[int] = typer.Option(None, "--seed", min=0,
                                           help=f"Held-out hand-free synthetic scene seed (default: the zoo's "
                                                f"held-out {D.HELDOUT_SEED_SINGLE}; {D.ZOO_TRAIN_SEED}, the zoo's "
                                                f"training seed, is refused)."),
        hand_seed: Optional[int] = typer.Option(None, "--hand-seed", min=0, help=D.HAND_SEED_HELP),
        width_decode: Optional[str] = typer.Option(None, "--width-decode",
                                                   help="reference (x150, the public code) | consistent (inverts "
                                                        "the trained width normaliser); default: consistent for a "
                                                        "zoo model, reference for --weights."),
        out: Path = typer.Option(Path("runs/demo"), "--out", "-o", help="Report folder."),
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        device: str = typer.Option("cpu", "--device", help="torch device."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help=D.PROGRESS_HELP),
        as_json: bool = typer.Option(False, "--json", help="Print the headline numbers as one JSON object."),
    ) -> None:
        """The main job, offline: a bundled zoo model on built-in synthetic scenes — O-ACC, Q-ACC of its bundled
        patch pair, and on scenes with a human hand next to an object the unsafe-grasp rate without protection,
        with hand zeroing and with MAQP (patch + GLMBS), mean rho and per-frame latency; writes a report folder
        (index.md/.html, fig_patch.png, fig_quality.png, summary.json). --dataset cornell --root DIR --weights FILE
        --patch DIR [--hands DIR] runs the same on real data."""
        from maqp.progress import Progress

        display = Progress.for_cli(progress, as_json)
        stages = _stages(display)  # "preparing" from the start: the imports and the checks take seconds
        try:
            from maqp.experiments.demo import DemoConfig, demo

            cfg = DemoConfig(
                model=model, weights=None if weights is None else str(weights), arch=arch,
                patch=None if patch is None else str(patch), train_patch_steps=train_patch_steps, dataset=dataset,
                root=None if root is None else str(root), hands=None if hands is None else str(hands),
                num_scenes=num_scenes, qacc_images=qacc_images, qacc_scales=qacc_scales,
                qacc_positions=qacc_positions, num_hand_scenes=num_hand_scenes, figure_scenes=figure_scenes,
                seed=seed, hand_seed=hand_seed, width_decode=width_decode, threads=threads, device=device)
            argv = sys.argv if sys.argv and Path(sys.argv[0]).name == "maqp" else ["maqp", "demo", "(API)"]
            command = " ".join(shlex.quote(a) for a in ["maqp", *argv[1:]])
            res = demo(cfg, out, progress=stages, command=command)
        except MaqpError as e:
            display.close()
            fail(str(e))
        finally:
            display.close()
        if as_json:
            print_json({"headline": res.summary["headline"], "files": res.files,
                        "total_wall_s": res.summary.get("total_wall_s")})
        else:
            _print_summary(res, out)
