"""``maqp segmenter train``: train the small hand-segmentation network (:mod:`maqp.safety.segmentation.train`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail, print_json

segmenter_app = typer.Typer(help="Hand segmenters: train the small ONNX-exportable network.", no_args_is_help=True)


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().replace("x", ",").split(","))
    except ValueError:
        raise MaqpError(f"--input-size: expected 'H,W' (multiples of 8), got {text!r}") from None
    return h, w


@segmenter_app.command("train")
def train(
    out: Path = typer.Option(..., "--out", "-o", help="Folder for model.safetensors/.json, model.onnx, MODEL_CARD.md."),
    synthetic: int = typer.Option(48, "--synthetic", min=0, help="Synthetic hand scenes rendered for training."),
    synthetic_seed: int = typer.Option(1700, "--synthetic-seed", min=0, help="Seed of the synthetic scenes."),
    folder: Optional[Path] = typer.Option(None, "--folder", help="Your images/ + masks/ folder (nonzero = hand)."),
    folder_split: str = typer.Option("all", "--folder-split",
                                     help="all | train | eval: with the seeded photo split of the folder "
                                          "(as --hands-split of safety-eval), train on that part only."),
    folder_split_seed: int = typer.Option(0, "--folder-split-seed", help="Seed of the photo split."),
    folder_repeat: int = typer.Option(4, "--folder-repeat", min=1, help="Folder images repeated per epoch."),
    epochs: int = typer.Option(12, "--epochs", min=1, help="Passes over the training images."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Images per optimiser step."),
    lr: float = typer.Option(3e-3, "--lr", help="Peak learning rate of Adam's one-cycle schedule."),
    width: int = typer.Option(16, "--width", min=4, help="Channels of the first U-Net level."),
    input_size: str = typer.Option("128,224", "--input-size", help="Network input H,W (multiples of 8)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the initialisation, order and augmentation."),
    threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
    json_out: bool = typer.Option(False, "--json", help="Print the sidecar (config, history, metrics) as JSON."),
) -> None:
    """Train the TinyHandUNet on synthetic hand scenes (+ your folder), export it to ONNX, write its model card.
    Use it with `--segmenter onnx:OUT/model.onnx`."""
    try:
        from maqp.safety.segmentation.train import SegTrainConfig, train_segmenter

        stems = None
        if folder is not None and folder_split != "all":
            if folder_split not in ("train", "eval"):
                raise MaqpError(f"--folder-split must be all, train or eval, got {folder_split!r}")
            from maqp.patch.paste import split_hand_photos

            stems = tuple(split_hand_photos(folder, 0.5, folder_split_seed).part(folder_split))
        cfg = SegTrainConfig(input_size=_size(input_size), width=width, synthetic_scenes=synthetic,
                             synthetic_seed=synthetic_seed, folder=None if folder is None else str(folder),
                             folder_stems=stems, folder_repeat=folder_repeat, epochs=epochs, batch_size=batch_size,
                             lr=lr, seed=seed, threads=threads)
        D.apply_threads(threads)  # 0: the free cores, as every command
        meta = train_segmenter(cfg, out, progress=lambda s: typer.echo(s, err=True))
        if json_out:
            print_json(meta)
    except MaqpError as e:
        fail(str(e))


def register(app: typer.Typer) -> None:
    app.add_typer(segmenter_app, name="segmenter")
