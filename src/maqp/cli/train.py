"""``maqp train``: train (or fine-tune, or resume) a grasp network; also ``python -m maqp.train`` for torchrun."""

from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path
from typing import Any, Optional

import typer

from maqp.cli._common import MaqpError, fail, fail_os, parse_kv, print_json, with_one_line_warnings
from maqp.cli.defaults import PROGRESS_HELP
from maqp.interrupt import EXIT_INTERRUPTED

_HELP = (
    "Train a grasp network. Paper defaults: Adam lr 1e-3, batch 8, 50 epochs x 1000 steps, random rotate/zoom, "
    "sum of four smooth-L1 losses, seeded 90/10 split, validation O-ACC every epoch.\n\n"
    "Writes config.json, metrics.csv, tb/ (TensorBoard), last/best.safetensors (+ .json sidecars) and resume/ "
    "into --out (every file through a same-folder temporary file, fsync and rename; leftovers of a killed save are "
    "removed when the run is resumed or overwritten). An unwritable or full --out is a one-line error, exit 1.\n\n"
    "Ctrl-C stops cleanly: the current step finishes, the resume state is saved (atomically) and the command "
    "that continues the run is printed (exit 130); a second Ctrl-C exits at once.\n\n"
    "--resume continues a stopped or killed run bit-exactly: only --out is needed, other options must match the "
    "saved run except --epochs, --device, --num-workers, --checkpoint-every, --val-batch-size, --quiet and "
    "--progress.\n\n"
    "Several processes / GPUs / nodes: torchrun --nproc_per_node=N -m maqp.train --arch ... --out ... "
    "(gloo on CPU, nccl on CUDA; --batch-size is per process)."
)


def _parse_data_opts(items: list[str] | None) -> dict[str, Any]:
    return parse_kv(items, "--data-opt")


_FLAG = {"checkpoint_every_steps": "--checkpoint-every"}
_SWITCHES = {"dropout": ("--dropout", "--no-dropout"), "augment": ("--augment", "--no-augment")}


def _command_line(opts: dict[str, Any]) -> str:
    """The command as given (options that were set, in a canonical order), for the weight sidecars."""
    main = sys.argv[0].replace(os.sep, "/") if sys.argv else ""
    words = ["python", "-m", "maqp.train"] if main.endswith("maqp/train/__main__.py") else ["maqp", "train"]
    for k, v in opts.items():
        if v is None or v is False and k not in _SWITCHES:
            continue
        if k in _SWITCHES:
            words.append(_SWITCHES[k][0] if v else _SWITCHES[k][1])
        elif v is True:
            words.append("--" + k.replace("_", "-"))
        elif k == "data_opt":
            for item in v:
                words += ["--data-opt", str(item)]
        else:
            words += [_FLAG.get(k, "--" + k.replace("_", "-")), str(v)]
    return shlex.join(words)


def run_train(display: Any = None, **opts: Any) -> dict[str, Any]:
    """Build the :class:`maqp.train.TrainConfig` from CLI options (None = not given) and train.

    Without ``--resume`` unset options take the TrainConfig defaults; with ``--resume`` they take the values saved
    in ``<out>/config.json`` (explicitly given ones must match it, except the resume-free fields).
    """
    import dataclasses
    import json

    from maqp.train import TrainConfig, train
    from maqp.train.config import CONFIG_FORMAT

    command = _command_line(opts)
    data_opts = _parse_data_opts(opts.pop("data_opt", None))
    num_scenes = opts.pop("num_scenes", None)
    if num_scenes is not None:
        data_opts["num_scenes"] = num_scenes
    given = {k: v for k, v in opts.items() if v is not None}
    for k in ("root", "init_from", "out", "replica_digest_dir"):
        if k in given:
            given[k] = str(given[k])
    if data_opts:
        given["dataset_kwargs"] = data_opts
    out = Path(given["out"])
    if given.get("resume"):
        cfg_path = out / "config.json"
        base: dict[str, Any] = {}
        if cfg_path.is_file():
            try:
                doc = json.loads(cfg_path.read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise MaqpError(f"{cfg_path}: unreadable run config ({e})") from e
            if isinstance(doc, dict) and doc.get("format") == CONFIG_FORMAT and isinstance(doc.get("config"), dict):
                base = dict(doc["config"])
        base.update(given)
        for k in ("arch", "dataset"):
            if k not in base:
                raise MaqpError(f"--resume: {out} holds no training run (no config.json); give --arch and --dataset "
                                "without --resume to start one")
        base["resume"], base["overwrite"] = True, False
        cfg = TrainConfig.from_dict(base, source=str(cfg_path))
    else:
        for k in ("arch", "dataset"):
            if k not in given:
                raise MaqpError(f"--{k} is required (unless --resume continues the run in --out)")
        cfg = TrainConfig(**given)
    cfg = dataclasses.replace(cfg, command=command)
    return train(cfg, progress=display).to_dict()


def register(app: typer.Typer) -> None:
    @app.command("train", help=_HELP)
    @with_one_line_warnings
    def train_cmd(
        out: Path = typer.Option(..., "--out", "-o", help="Output folder of the run."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a",
                                           help="ggcnn | ggcnn2 | ggcnn2tc | grconvnet | fcgnet | seresunet"),
        dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="cornell | jacquard | ocid | synthetic"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="Dataset folder (not needed for synthetic)."),
        epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="Epochs [50]."),
        steps_per_epoch: Optional[int] = typer.Option(None, "--steps-per-epoch", min=1,
                                                      help="Optimiser steps per epoch [1000]."),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", "-b", min=1, help="Per-process batch [8]."),
        lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate [1e-3]."),
        loss: Optional[str] = typer.Option(None, "--loss", help="smooth_l1 (QFAAP) | mse (dougsm GG-CNN) [smooth_l1]."),
        seed: Optional[int] = typer.Option(None, "--seed", min=0,
                                           help="Seed of init, data order, augmentation, dropout [0]."),
        in_channels: Optional[int] = typer.Option(None, "--in-channels",
                                                  help="4 = depth + RGB, 1 = depth, 3 = RGB [4]."),
        channel_size: Optional[int] = typer.Option(None, "--channel-size", min=1,
                                                   help="Network width [the architecture's default]."),
        input_size: Optional[int] = typer.Option(None, "--input-size", min=2,
                                                 help="Crop side S [the architecture's default]."),
        input_scale: Optional[float] = typer.Option(None, "--input-scale",
                                                    help="Resolution the layers run at, as a fraction of the crop "
                                                         "(e.g. 0.48: GG-CNN on 144 px of a 300-px crop) [1]."),
        width_scale: Optional[float] = typer.Option(None, "--width-scale",
                                                    help="Width-target normaliser [model's, or S/2]."),
        dropout: Optional[bool] = typer.Option(None, "--dropout/--no-dropout",
                                               help="Head dropout for the nets that use it [on]."),
        prob: Optional[float] = typer.Option(None, "--prob", help="Dropout probability [0.1]."),
        augment: Optional[bool] = typer.Option(None, "--augment/--no-augment",
                                               help="Random rotate + zoom on the training split [on]."),
        val_every: Optional[int] = typer.Option(None, "--val-every", min=0,
                                                help="Validate every N epochs, 0 = never [1]."),
        val_batch_size: Optional[int] = typer.Option(None, "--val-batch-size", min=1,
                                                     help="Batch of the validation O-ACC [8]."),
        width_decode: Optional[str] = typer.Option(None, "--width-decode",
                                                   help="Validation width decode: reference | consistent."),
        split_seed: Optional[int] = typer.Option(None, "--split-seed", min=0, help="Seed of the 90/10 split [123]."),
        num_workers: Optional[int] = typer.Option(None, "--num-workers", min=0, help="DataLoader workers [0]."),
        device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda | cuda:N [cpu]."),
        init_from: Optional[Path] = typer.Option(None, "--init-from",
                                                 help="Weights (.safetensors) to fine-tune from, loaded strictly."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out where it stopped."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace the run in --out."),
        checkpoint_every: Optional[int] = typer.Option(None, "--checkpoint-every", min=0,
                                                       help="Save the resume state every N steps [100]."),
        num_scenes: Optional[int] = typer.Option(None, "--num-scenes", min=1,
                                                 help="Synthetic dataset: number of scenes."),
        data_opt: Optional[list[str]] = typer.Option(None, "--data-opt", metavar="KEY=VALUE",
                                                     help="Extra dataset option KEY=VALUE (repeatable)."),
        replica_digest_dir: Optional[Path] = typer.Option(None, "--replica-digest-dir", hidden=True),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no log lines."),
        progress: Optional[bool] = typer.Option(None, "--progress/--no-progress", help=PROGRESS_HELP + " [on]"),
    ) -> None:
        from maqp.progress import Progress

        rank0 = os.environ.get("RANK", "0") == "0"
        try:
            with Progress(enabled=progress is not False and not quiet and rank0) as display:
                display.start("preparing", None, info="loading torch, the data and the network")
                summary = run_train(
                    display=display, out=out, arch=arch, dataset=dataset, root=root, epochs=epochs,
                    steps_per_epoch=steps_per_epoch, batch_size=batch_size, lr=lr, loss=loss, seed=seed,
                    in_channels=in_channels, channel_size=channel_size, input_size=input_size,
                    input_scale=input_scale, width_scale=width_scale, dropout=dropout, prob=prob, augment=augment,
                    val_every=val_every, val_batch_size=val_batch_size,
                    width_decode=width_decode, split_seed=split_seed, num_workers=num_workers, device=device,
                    init_from=init_from, resume=resume or None, overwrite=overwrite or None,
                    checkpoint_every_steps=checkpoint_every, num_scenes=num_scenes, data_opt=data_opt,
                    replica_digest_dir=replica_digest_dir, quiet=quiet or None, progress=progress,
                )
        except MaqpError as e:
            fail(str(e))
        except OSError as e:  # an unwritable or full --out: one line naming the path, exit 1
            fail_os(e)
        if os.environ.get("RANK", "0") == "0":
            print_json(summary)
        if summary.get("interrupted"):  # Ctrl-C: the resume state was saved and the resume command printed
            raise typer.Exit(EXIT_INTERRUPTED)


def main() -> None:
    """Entry point of ``python -m maqp.train`` (a one-command app: no ``train`` word needed)."""
    app = typer.Typer(add_completion=False, pretty_exceptions_show_locals=False)
    register(app)
    app()
