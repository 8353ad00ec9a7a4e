"""``maqp data synth``: write synthetic RGBD grasp scenes as a Cornell-layout folder.

Layout (readable by ``dataset=cornell``): ``DIR/<FF>/pcdNNNNr.png`` (RGB), ``pcdNNNNd.tiff`` (float32 metres, holes
filled), ``pcdNNNNd_raw.tiff`` (float32 metres, sensor holes = 0), ``pcdNNNNcpos.txt`` (4 lines ``x y`` = col row per
rectangle), ``pcdNNNNcneg.txt`` (empty), with hands ``pcdNNNNmask.png`` (1-bit hand mask), with ``--labels``
``pcdNNNNlabels.png`` (16-bit: 0 table, k object k, 65535 hand), and ``DIR/scenes.json`` (format, options,
intrinsics and every scene's seed and description). Scene k goes to folder ``FF = k // 100 + 1`` as number
``FF·100 + k % 100`` (Cornell's own numbering: folder 01 holds pcd0100..pcd0199), so the sorted Cornell index lists
the scenes in order.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from maqp.cli._common import MaqpError, fail, print_json
from maqp.cli.data import data_app

_OUR_SUFFIXES = ("r.png", "d.tiff", "d_raw.tiff", "cpos.txt", "cneg.txt", "mask.png", "labels.png")


def scene_stem(k: int, num: int) -> str:
    """Relative path stem ``FF/pcdNNNN`` of scene ``k`` of ``num``."""
    folders = (num - 1) // 100 + 1
    width = max(2, len(str(folders)))
    f = k // 100 + 1
    return f"{f:0{width}d}/pcd{f * 100 + k % 100:04d}"


def _ours(p: Path) -> bool:
    return p.is_file() and p.name.startswith("pcd") and p.name.endswith(_OUR_SUFFIXES)


def write_synthetic(out: Path, num: int, seed: int, clutter: bool, hands: str, hand_probability: float,
                    noise: bool, depth_fill: str, labels: bool, overwrite: bool, progress=None) -> dict:
    """Write ``num`` scenes under ``out`` (see the module docstring). Returns a summary dict."""
    import numpy as np
    import tifffile
    from PIL import Image

    from maqp.data.synthetic import DEPTH_FILLS, SyntheticConfig, fill_depth, render_scene, scene_seed
    from maqp.errors import ConfigError, DataError

    if num < 1:
        raise ConfigError(f"--num must be >= 1, got {num}")
    if depth_fill not in DEPTH_FILLS:
        raise ConfigError(f"--depth-fill must be one of {list(DEPTH_FILLS)}, got {depth_fill!r}")
    cfg = SyntheticConfig(objects=(3, 10) if clutter else (1, 1), hands=hands, hand_probability=hand_probability,
                          noise=noise, seed=seed)
    if out.exists() and not out.is_dir():
        raise DataError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise DataError(f"--out {out} is not empty: choose an empty folder or pass --overwrite")
        for p in sorted(out.glob("*/pcd*")):  # remove only our own files, so no stale scene survives
            if _ours(p):
                p.unlink()
        if (out / "scenes.json").is_file():
            (out / "scenes.json").unlink()
    out.mkdir(parents=True, exist_ok=True)
    scenes = []
    n_rects = n_hands = 0
    intr = cfg.intrinsics
    for k in range(num):
        s = scene_seed(seed, k)
        sc = render_scene(s, cfg)
        stem = scene_stem(k, num)
        base = out / stem
        base.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(sc.rgb).save(f"{base}r.png")
        tifffile.imwrite(f"{base}d.tiff", fill_depth(sc.depth, depth_fill).astype(np.float32))
        tifffile.imwrite(f"{base}d_raw.tiff", sc.depth.astype(np.float32))
        with open(f"{base}cpos.txt", "w") as fh:
            for rect in sc.rects:
                for r, c in rect:
                    fh.write(f"{c:.3f} {r:.3f}\n")
        open(f"{base}cneg.txt", "w").close()
        if hands != "none":
            Image.fromarray(sc.hand_mask).convert("1").save(f"{base}mask.png")
        if labels:
            lab = np.where(sc.labels < 0, 65535, sc.labels).astype(np.uint16)
            Image.fromarray(lab).save(f"{base}labels.png")
        n_rects += int(sc.rects.shape[0])
        n_hands += int(sc.has_hand)
        scenes.append({"id": stem, "index": k, "seed": s, "num_rects": int(sc.rects.shape[0]),
                       "hand": bool(sc.has_hand), "table_depth": sc.table_depth, "metadata": sc.metadata})
        if progress is not None:
            progress(k + 1, num)
    import dataclasses

    import maqp
    from maqp.data.synth.shapes import LABELS_VERSION

    doc = {"format": "maqp-synthetic/1", "maqp": maqp.__version__, "labels": LABELS_VERSION, "layout": "cornell",
           "num": num, "seed": seed, "clutter": clutter,
           "hands": hands, "hand_probability": hand_probability, "noise": noise, "depth_fill": depth_fill,
           "config": dataclasses.asdict(cfg), "intrinsics": intr.to_dict(), "scenes": scenes}
    from maqp.train.state import atomic_write_text

    atomic_write_text(out / "scenes.json",
                      json.dumps(doc, indent=1, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    return {"out": str(out), "num": num, "seed": seed, "rects": n_rects, "hands": n_hands}


@data_app.command("synth")
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (Cornell layout)."),
    num: int = typer.Option(100, "--num", "-n", min=1, help="Number of scenes."),
    seed: int = typer.Option(0, "--seed", min=0, help="Base seed (scene k uses a SeedSequence of (seed, k))."),
    clutter: bool = typer.Option(False, "--clutter", help="3-10 objects per scene (OCID-like) instead of 1."),
    hands: str = typer.Option("none", "--hands", help="none | always | random."),
    hand_probability: float = typer.Option(0.5, "--hand-probability", min=0.0, max=1.0,
                                           help="Probability of a hand per scene with --hands random."),
    noise: bool = typer.Option(True, "--noise/--no-noise", help="Sensor noise and depth holes."),
    depth_fill: str = typer.Option("nearest", "--depth-fill", help="Hole filling of d.tiff: nearest | harmonic | "
                                   "none (d_raw.tiff always keeps the holes)."),
    labels: bool = typer.Option(False, "--labels", help="Also write 16-bit label images (objects, hand)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the scenes of a non-empty folder."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON summary."),
) -> None:
    """Write synthetic tabletop RGBD scenes (optionally with human hands) as a Cornell-layout dataset."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from maqp.data.synth.scene import HAND_MODES

    if hands not in HAND_MODES:
        fail(f"--hands must be one of {', '.join(HAND_MODES)}, got {hands!r}")
    try:
        with Progress(TextColumn("synth"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      transient=True) as bar:
            task = bar.add_task("scenes", total=num)

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done, total=total)

            res = write_synthetic(out, num, seed, clutter, hands, hand_probability, noise, depth_fill, labels,
                                  overwrite, progress)
    except MaqpError as e:
        fail(str(e))
    if as_json:
        print_json(res)
    else:
        typer.echo(f"wrote {res['num']} scene(s) ({res['rects']} rectangles, {res['hands']} with a hand) to {out}")


def register(app: typer.Typer) -> None:
    """The ``synth`` command is attached to ``maqp data`` when this module is imported."""
