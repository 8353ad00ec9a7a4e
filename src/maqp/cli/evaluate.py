"""``maqp evaluate``: O-ACC of a grasp network on a dataset.

Depth must be metres. Items whose depth does not look like it (median valid reading above 20 m: millimetres; or
readings above 10 km, e.g. ``1e30``) are evaluated, counted and reported in one ``warning:`` line (and in the
``--json`` object as ``depth_warnings``); ``--strict-depth`` refuses them instead (exit 2, naming the file). See
:meth:`maqp.data.GraspDataset.sample`.

``--figures DIR`` must be a new or empty folder unless ``--overwrite``, which first removes the figures of an earlier
evaluation there (``NNNN_ok.png`` / ``NNNN_fail.png``) and keeps anything else. A folder that cannot be written is a
one-line error with exit code 1.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import typer

from maqp.cli._common import (MaqpError, check_output_dir, fail, fail_os, parse_kv, prepare_output_dir,
                              print_json, with_one_line_warnings)
from maqp.cli.defaults import PROGRESS_HELP

_FIGURE = re.compile(r"^\d{4,}_(ok|fail)\.png$")


def _is_figure(p: Path) -> bool:
    return p.is_file() and _FIGURE.match(p.name) is not None


def parse_data_options(items: list[str] | None) -> dict:
    """``["num_scenes=200", "clutter=true"]`` -> ``{"num_scenes": 200, "clutter": True}`` (:func:`parse_kv`)."""
    return parse_kv(items, "--data-opt")


def channels_for(in_channels: int) -> str:
    """Dataset channel selection matching a network's input channel count (:func:`maqp.core.channels_name`)."""
    from maqp.core.patchpair import channels_name

    return channels_name(in_channels)


def load_model_and_dataset(arch: Optional[str], weights: Path, dataset: str, root: Optional[Path], split: str,
                           data_opts: dict, strict_depth: bool = False):
    """Build the network from ``weights`` and a deterministic dataset matched to its input size and channels."""
    from maqp.data import DataConfig, create_dataset
    from maqp.weights import load_model

    model = load_model(weights, arch=arch)
    cfg = model.config
    dcfg = DataConfig(input_size=cfg.input_size, channels=channels_for(cfg.in_channels),
                      width_scale=cfg.width_scale_train, strict_depth=strict_depth)
    ds = create_dataset(dataset, root=root, split=split, config=dcfg, **data_opts)
    return model, ds


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    @with_one_line_warnings
    def evaluate(
        weights: Path = typer.Option(..., "--weights", "-w", help="Weight file (.safetensors) of the network."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a",
                                           help="Architecture name (default: from the sidecar or the keys)."),
        dataset: str = typer.Option("cornell", "--dataset", "-d", help="cornell | jacquard | ocid | synthetic"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="Dataset folder (not needed for synthetic)."),
        split: str = typer.Option("test", "--split", help="test | train | all (seeded 90/10 split, seed 123)."),
        width_decode: str = typer.Option("reference", "--width-decode",
                                         help="reference (x150, the public numbers) | consistent (inverse of the "
                                              "training normalisation)."),
        batch_size: int = typer.Option(8, "--batch-size", min=1, help="Images per forward pass."),
        device: str = typer.Option("cpu", "--device", help="cpu | cuda | cuda:N"),
        data_opt: Optional[list[str]] = typer.Option(None, "--data-opt", metavar="KEY=VALUE",
                                                     help="Extra dataset option KEY=VALUE (repeatable), e.g. "
                                                          "num_scenes=200."),
        figures: Optional[Path] = typer.Option(None, "--figures",
                                               help="Folder for prediction figures (PNG); must be new or empty "
                                                    "unless --overwrite."),
        overwrite: bool = typer.Option(False, "--overwrite",
                                       help="Reuse a non-empty --figures folder: remove an earlier evaluation's "
                                            "figures there first."),
        strict_depth: bool = typer.Option(False, "--strict-depth",
                                          help="Refuse depth that does not look like metres (median > 20 m, or "
                                               "readings > 10 km) instead of warning."),
        num_figures: int = typer.Option(12, "--num-figures", min=0,
                                        help="Prediction figures written to --figures."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object (o_acc, n, successes, samples)."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help=PROGRESS_HELP),
    ) -> None:
        """Top-1 O-ACC (IoU > 0.25 and |angle difference| <= 30 deg) of a network on a dataset, unaugmented."""
        import warnings

        from maqp.progress import Progress

        display = Progress.for_cli(progress, as_json)
        display.start("preparing", None, info="loading torch, the network and the data")
        from maqp.data.checks import DepthUnitsWarning
        from maqp.evaluation import OAccConfig, evaluate_oacc

        try:
            if split not in {"test", "train", "all"}:
                raise MaqpError(f"--split must be test, train or all, not {split!r}")
            if width_decode not in {"reference", "consistent"}:
                raise MaqpError(f"--width-decode must be reference or consistent, not {width_decode!r}")
            want_figures = figures is not None and num_figures > 0
            if want_figures:
                check_output_dir(figures, "--figures", overwrite, "an earlier evaluation's figures")
            model, ds = load_model_and_dataset(arch, weights, dataset, root, split, parse_data_options(data_opt),
                                               strict_depth=strict_depth)
            cfg = OAccConfig(width_decode=width_decode, batch_size=batch_size)  # type: ignore[arg-type]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DepthUnitsWarning)  # summed up in one line below
                display.finish("preparing")
                result = evaluate_oacc(model, ds, cfg, device=device,
                                       progress=display.callback(f"O-ACC ({dataset}/{split})", len(ds)))
                fig_paths = []
                if want_figures:
                    from maqp.evaluation.figures import save_evaluation_figures

                    display.start("figures", None, info=f"up to {num_figures} PNGs")
                    prepare_output_dir(figures, "--figures", overwrite, _is_figure, "an earlier evaluation's figures")
                    fig_paths = save_evaluation_figures(model, ds, result, figures, limit=num_figures)
                    display.finish("figures")
        except MaqpError as e:
            display.close()
            fail(str(e))
        except OSError as e:
            display.close()
            fail_os(e)
        finally:
            display.close()
        depth_warnings = dict(getattr(ds, "depth_warnings", {}) or {})
        if depth_warnings:
            first = next(iter(depth_warnings.values()))
            typer.echo(f"warning: the depth of {len(depth_warnings)} of {len(ds)} item(s) does not look like metres "
                       f"(first: {first}); their O-ACC is meaningless: convert the depth to metres, or pass "
                       f"--strict-depth to refuse such items", err=True)
        if as_json:
            d = result.to_dict()
            d.update(arch=model.config.name, weights=str(weights), dataset=dataset, split=split,
                     figures=[str(p) for p in fig_paths], depth_warnings=len(depth_warnings))
            print_json(d)
        else:
            typer.echo(f"O-ACC {100 * result.o_acc:.1f} % ({result.successes}/{result.n}) "
                       f"[{model.config.name}, {dataset}/{split}, width decode {width_decode}]")
            if fig_paths:
                typer.echo(f"figures: {figures}")
