"""``maqp zoo list | evaluate NAME | train NAME``: the bundled model zoo (:mod:`maqp.zoo`)."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail, print_json

zoo_app = typer.Typer(help="The bundled model zoo: networks trained by maqp on hand-free synthetic scenes.",
                      no_args_is_help=True)


def _size(n: int | None) -> str:
    if n is None:
        return "-"
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.0f} kB"


def _pct(v: object) -> str:
    return f"{100 * float(v):.1f} %" if isinstance(v, (int, float)) else "-"


@zoo_app.command("list")
def list_cmd(as_json: bool = typer.Option(False, "--json", help="Print one JSON object.")) -> None:
    """Zoo models: name, architecture, file size, storage, held-out O-ACC and hand-grasp rate."""
    from maqp.zoo import list_zoo

    try:
        rows = list_zoo()
    except MaqpError as e:
        fail(str(e))
    if as_json:
        print_json({"models": [r.to_dict() for r in rows]})
        return
    typer.echo(f"{'name':28s} {'arch':10s} {'size':>9s} {'dtype':8s} {'O-ACC 1obj':>10s} {'clutter':>8s} "
               f"{'hand-grasp':>10s}  where")
    for r in rows:
        m = r.metrics
        where = r.path if r.path else ("absent: `maqp zoo train " + r.name + " --data DIR`")
        typer.echo(f"{r.name:28s} {r.arch:10s} {_size(r.size_bytes):>9s} {r.storage_dtype or '-':8s} "
                   f"{_pct(m.get('o_acc_single')):>10s} {_pct(m.get('o_acc_clutter')):>8s} "
                   f"{_pct(m.get('hand_grasp_rate')):>10s}  {where}")


@zoo_app.command("evaluate")
def evaluate_cmd(
    name: str = typer.Argument(..., help="Zoo model name (see `maqp zoo list`)."),
    weights: Optional[Path] = typer.Option(None, "--weights", "-w",
                                           help="Evaluate this weight file instead of the zoo's (e.g. a run's "
                                                "best.safetensors)."),
    num: int = typer.Option(200, "--num", "-n", min=1, help="Scenes per held-out set."),
    single_root: Optional[Path] = typer.Option(None, "--single-root",
                                               help="Pre-rendered single-object folder (maqp data synth --seed "
                                                    "1001); default: render."),
    clutter_root: Optional[Path] = typer.Option(None, "--clutter-root",
                                                help="Pre-rendered clutter folder (--seed 1002 --clutter)."),
    hands_root: Optional[Path] = typer.Option(None, "--hands-root",
                                              help="Pre-rendered hand folder (--seed 1003 --hands always)."),
    sets: str = typer.Option("single,clutter,hands", "--sets", help="Comma-separated subset of "
                                                                    "single,clutter,hands."),
    radius: float = typer.Option(D.UNSAFE_RADIUS_M, "--radius-m", "--radius", min=0.0, help=D.UNSAFE_RADIUS_HELP),
    width_decode: str = typer.Option("consistent", "--width-decode", help="consistent | reference."),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda | cuda:N"),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help=D.PROGRESS_HELP),
) -> None:
    """O-ACC on held-out single-object and cluttered synthetic scenes, and the hand-grasp rate (top-1 grasp centre
    on the hand or within --radius-m of it) on scenes with a hand; deterministic (fixed seeds, no augmentation)."""
    from maqp.progress import Progress

    display = Progress.for_cli(progress, as_json)
    display.start("preparing", None, info="loading torch and the network")
    from maqp.experiments.zoo import evaluate_zoo
    from maqp.weights import load_model
    from maqp.zoo import get_recipe, zoo_path

    try:
        if width_decode not in ("consistent", "reference"):
            raise MaqpError(f"--width-decode must be consistent or reference, got {width_decode!r}")
        kinds = tuple(s.strip() for s in sets.split(",") if s.strip())
        bad = [k for k in kinds if k not in ("single", "clutter", "hands")]
        if bad or not kinds:
            raise MaqpError(f"--sets: expected names from single,clutter,hands, got {sets!r}")
        get_recipe(name)
        path = weights if weights is not None else zoo_path(name)
        model = load_model(path)
        roots = {k: v for k, v in (("single", single_root), ("clutter", clutter_root), ("hands", hands_root))
                 if v is not None}
        log = None if as_json or display.mode == "rich" else (lambda m: typer.echo(m, err=True))
        display.finish("preparing")
        if display.active:
            display.log(f"zoo evaluate {name}: sets {', '.join(kinds)}, {num} scenes each (rendered as read)")
        res = evaluate_zoo(model, num=num, roots=roots, kinds=kinds, radius_m=radius, width_decode=width_decode,
                           device=device, progress=log, display=display)
    except MaqpError as e:
        display.close()
        fail(str(e))
    finally:
        display.close()
    res.update(name=name, arch=model.config.name, weights=str(path))
    if as_json:
        print_json(res)
        return
    for k in kinds:
        if k == "hands":
            h = res["hands"]
            typer.echo(f"hand-grasp rate {_pct(res['hand_grasp_rate'])} ({h['hits']}/{h['n']}, {h['on_mask']} on the "
                       f"mask, radius {radius * 100:g} cm); O-ACC with hands {_pct(res['o_acc_hands'])}")
        else:
            typer.echo(f"O-ACC {k} {_pct(res[f'o_acc_{k}'])} ({res[k]['successes']}/{res[k]['n']})")


def _warn_other_scenes(data: Path, recipe, quiet: bool) -> None:
    """Say so when a ``maqp data synth`` folder is not the recipe's training set (another count or seed): the
    run then trains on other scenes than the bundled model's (allowed, e.g. for a quick try, but not the recipe)."""
    import json

    doc_path = data / "scenes.json"
    if quiet or not doc_path.is_file():
        return
    try:
        doc = json.loads(doc_path.read_text())
    except (OSError, ValueError):
        return  # _check_label_version reports an unreadable file
    want = recipe.train_data()
    if doc.get("num") != want["num_scenes"] or doc.get("seed") != want["seed"]:
        typer.echo(f"warning: {data} holds {doc.get('num')} scenes of seed {doc.get('seed')}; recipe "
                   f"{recipe.name} trains on `{recipe.data_command()}` — this run will not reproduce the zoo model",
                   err=True)


def _check_label_version(data: Path, want: int) -> None:
    """Refuse a ``maqp data synth`` folder whose grasp labels follow other rules than the zoo recipes'."""
    import json

    doc_path = data / "scenes.json"
    if not doc_path.is_file():
        return  # not a maqp data synth folder: the user's own Cornell-layout scenes
    try:
        have = json.loads(doc_path.read_text()).get("labels", 1)
    except (OSError, ValueError) as e:
        raise MaqpError(f"{doc_path}: unreadable ({e}); re-render the folder with `maqp data synth`") from e
    if have != want:
        raise MaqpError(f"{data} holds grasp labels of version {have} (scenes.json 'labels'), the zoo recipes use "
                        f"version {want}: re-render it with `maqp data synth --out DIR --num N --seed 1` (N: the recipe's) "
                        "(the images stay the same, the labels change)")


@zoo_app.command("train")
def train_cmd(
    name: str = typer.Argument(..., help="Zoo model name (see `maqp zoo list`)."),
    data: Path = typer.Option(..., "--data", help="Training scenes: a `maqp data synth --num N --seed 1` folder (N: the recipe's, `maqp zoo list`)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder [runs/zoo/NAME]."),
    crop_dir: Optional[Path] = typer.Option(None, "--crop-dir", help="Where the 320x320 crops of --data go "
                                                                      "[DATA_c320]."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Optimiser steps [the recipe's]."),
    anneal_steps: Optional[int] = typer.Option(None, "--anneal-steps", min=0,
                                               help="Steps of the low-rate second stage [the recipe's; 0: none]."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out (bit-exact)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the run in --out."),
    checkpoint_every: int = typer.Option(50, "--checkpoint-every", min=0, help="Resume state every N steps."),
    num_workers: int = typer.Option(1, "--num-workers", min=0, help="DataLoader workers (data loading overlaps "
                                                                    "the network) [1]."),
    install_dir: Optional[Path] = typer.Option(None, "--install-dir",
                                               help="Where NAME.safetensors goes [$MAQP_ZOO_DIR or "
                                                    "~/.cache/maqp/zoo]."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no log lines."),
    as_json: bool = typer.Option(False, "--json", help="Print the training summary as JSON."),
) -> None:
    """Train zoo model NAME by its recipe (maqp train loop: Adam 1e-3, batch 8, smooth-L1, rotate/zoom
    augmentation, seeded 90/10 split) and install its best weights as NAME.safetensors (+ sidecar)."""
    from maqp.experiments.zoo import crop_scene_folder, export_zoo_weights, train_zoo_model
    from maqp.zoo import TRAIN_DATA, get_recipe, user_zoo_dir

    try:
        r = get_recipe(name)
        run = out if out is not None else Path("runs") / "zoo" / name
        crops = crop_dir if crop_dir is not None else data.with_name(data.name + f"_c{TRAIN_DATA['crop']}")
        _check_label_version(data, TRAIN_DATA["labels"])
        _warn_other_scenes(data, r, quiet)
        if not quiet:
            typer.echo(f"cropping {data} -> {crops}", err=True)
        crop_scene_folder(data, crops, TRAIN_DATA["crop"])
        cmd = (f"maqp zoo train {name} --data {shlex.quote(str(data))}" + (f" --steps {steps}" if steps else "")
               + (f" --anneal-steps {anneal_steps}" if anneal_steps is not None else ""))
        summary = train_zoo_model(name, crops, run, steps=steps, resume=resume, overwrite=overwrite,
                                  checkpoint_every=checkpoint_every, quiet=quiet, command=cmd,
                                  num_workers=num_workers, anneal_steps=anneal_steps)
        best = summary.best_weights
        if best is None:
            raise MaqpError(f"the run in {run} wrote no weights")
        dest = (install_dir or user_zoo_dir()) / f"{name}.safetensors"
        export_zoo_weights(best, dest, r.fp16, {"recipe": name, "steps": summary.steps,
                                               "train_time_s": summary.elapsed_s, "val_o_acc": summary.best_oacc,
                                               "best_stage": summary.best_stage,
                                               "train_data": r.train_data(), "metrics": {}})
    except MaqpError as e:
        fail(str(e))
    if as_json:
        print_json(summary.to_dict() | {"installed": str(dest)})
    else:
        typer.echo(f"trained {name}: {summary.steps} steps, best validation O-ACC "
                   f"{_pct(summary.best_oacc)}; installed {dest} (evaluate: maqp zoo evaluate {name})")


def register(app: typer.Typer) -> None:
    app.add_typer(zoo_app, name="zoo")
