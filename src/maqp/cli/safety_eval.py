"""``maqp safety-eval``: the unsafe-grasp-rate benchmark (:mod:`maqp.experiments.safety_eval`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail, print_json


def _pair(text: str, name: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise MaqpError(f"{name}: expected 'LOW,HIGH' (two numbers), got {text!r}") from None
    return a, b


def _radii(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise MaqpError(f"--vicinity-radii: expected metres like 0.02,0.05, got {text!r}") from None
    if not vals:
        raise MaqpError("--vicinity-radii: give at least one radius")
    return vals


def register(app: typer.Typer) -> None:
    @app.command("safety-eval")
    def safety_eval(
        weights: Path = typer.Option(..., "--weights", "-w", help="Network weights (.safetensors, or zoo:NAME)."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture (default: from the weights)."),
        patch: Optional[Path] = typer.Option(None, "--patch", "-p",
                                             help="MAQP RGBD patch (folder with patch.safetensors, or the file)."),
        rgb_patch: Optional[Path] = typer.Option(None, "--rgb-patch",
                                                 help="RGB-only patch for the rgb_patch (QFAAP) row."),
        dataset: str = typer.Option("synthetic", "--dataset", "-d", help="synthetic | cornell"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="Cornell folder."),
        hands: Optional[Path] = typer.Option(None, "--hands", help="Hand photos (images/ + masks/), Cornell only."),
        hands_split: str = typer.Option("all", "--hands-split",
                                        help="Which photos of --hands: all | eval (the part of the seeded split a "
                                             "patch trained with --train-hands on the same folder did not see) | "
                                             "train."),
        hands_split_seed: int = typer.Option(0, "--hands-split-seed", help="Seed of the photo split."),
        hands_train_fraction: float = typer.Option(0.5, "--hands-train-fraction",
                                                   help="Training fraction of the photo split."),
        split: str = typer.Option("all", "--split", help="Cornell split: all | train | test (seeded 90/10, 123)."),
        num: Optional[int] = typer.Option(None, "--num", "-n", min=1,
                                          help="Synthetic scenes (default 100) / first N Cornell scenes."),
        placements: int = typer.Option(1, "--placements", min=1, help="Hand placements per Cornell scene."),
        seed: Optional[int] = typer.Option(None, "--seed", min=0, help=D.HAND_SEED_HELP),
        rows: Optional[str] = typer.Option(None, "--rows",
                                           help="Comma-separated rows (default: all whose patch is given): none, "
                                                "zero, rgb_patch, maqp_patch, maqp_glmbs, maqp_glmbs_unbalanced, "
                                                "maqp_glmbs_static."),
        radius_m: float = typer.Option(D.UNSAFE_RADIUS_M, "--radius-m", help=D.UNSAFE_RADIUS_HELP),
        vicinity: bool = typer.Option(True, "--vicinity/--no-vicinity",
                                      help="Quality in rings around the hand, per row and vs the zero row."),
        vicinity_radii: str = typer.Option("0.02,0.05", "--vicinity-radii", help="Ring radii, metres (comma list)."),
        vicinity_geometry: str = typer.Option("auto", "--vicinity-geometry",
                                              help="auto (3-D with depth + intrinsics, else px) | 3d | lateral | px."),
        vicinity_px_per_m: float = typer.Option(1000.0, "--vicinity-px-per-m",
                                                help="Pixel fallback: ring radius px = r × this (2 cm → 20 px)."),
        crop: str = typer.Option(D.BENCHMARK_CROP, "--crop", help=D.BENCHMARK_CROP_HELP),
        segmenter: str = typer.Option("mask", "--segmenter",
                                      help="mask (ground truth) or a segmenter name (classical, onnx, ...)."),
        input_size: Optional[int] = typer.Option(None, "--input-size", min=1, help="Network input S (default: the "
                                                                                   "model's)."),
        threshold: float = typer.Option(0.1, "--threshold", help="Grasp quality threshold (robot: 0.1)."),
        dilate: int = typer.Option(1, "--dilate", min=0, help="Hand-mask dilation (px) of the zeroing (every row)."),
        pre_zero: bool = typer.Option(True, "--pre-zero/--no-pre-zero",
                                      help="Zero the raw quality on the dilated hand before the Gaussian."),
        post_zero: bool = typer.Option(True, "--post-zero/--no-post-zero",
                                       help="Zero the smoothed quality on the dilated hand."),
        reveal_dilate: int = typer.Option(0, "--reveal-dilate", min=0,
                                          help="Paste the patch on the hand mask dilated by this many px."),
        glmbs_iterations: int = typer.Option(1, "--glmbs-iterations", min=0, help="GLMBS iterations N_i (paper 1)."),
        depth_range: str = typer.Option(D.BENCHMARK_DEPTH_RANGE, "--depth-range", help=D.BENCHMARK_DEPTH_RANGE_HELP),
        width_decode: str = typer.Option("reference", "--width-decode", help="reference (×150) | consistent."),
        hand_free: bool = typer.Option(True, "--hand-free/--no-hand-free",
                                       help="Also run the hand-free O-ACC with the pipeline on."),
        examples: int = typer.Option(4, "--examples", min=0, help="Example PNGs written to --out."),
        allow_other_network: bool = typer.Option(False, "--allow-other-network",
                                                 help="Use a patch trained on other weights (transfer)."),
        device: str = typer.Option("cpu", "--device", help="torch device."),
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        out: Optional[Path] = typer.Option(None, "--out", "-o",
                                           help="Write results.json, results.md and example PNGs here."),
        json_out: bool = typer.Option(False, "--json", help="Print the summary (rows, paired tests) as JSON."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help=D.PROGRESS_HELP),
    ) -> None:
        """Unsafe-grasp rate (grasp centre on the hand or within --radius-m of it, in metres) of each protection
        variant, on held-out synthetic scenes with hands or Cornell scenes with real hand photos composited in,
        plus the hand-free O-ACC with the pipeline switched on."""
        from maqp.progress import Progress

        display = Progress.for_cli(progress, json_out)
        display.start("preparing", None, info="loading torch, the network and the patches")
        try:
            import json

            from maqp.adapt import GLMBSConfig
            from maqp.experiments.safety_eval import SafetyEvalConfig, render_example, run_safety_eval
            from maqp.loading import load_network, load_patch
            from maqp.weights.io import sha256_file

            D.apply_threads(threads)
            seed = D.hand_seed(dataset, seed)

            if dataset == "synthetic" and seed == D.ZOO_TRAIN_SEED and str(weights).startswith("zoo:"):
                typer.echo(f"warning: --seed {seed} is the seed of the zoo models' training scenes (these frames are "
                           f"training scenes with a hand added); the held-out default is {D.HELDOUT_SEED_HANDS}",
                           err=True)
            net = load_network(weights, arch=arch)  # 'zoo:NAME' → the bundled / on-demand file
            weights, model = net.path, net.model
            size = int(input_size or model.config.input_size)
            patches = {}
            for key, path in (("rgbd", patch), ("rgb", rgb_patch)):
                if path is None:
                    continue
                # an exported zoo file (e.g. float16) is still the network its patch was trained on: the loader
                # compares the training run's SHA-256 and the tensor digest too
                p = load_patch(path, net, input_size=size, allow_other_network=allow_other_network, source=str(path))
                if key == "rgb" and p.modalities != "rgb":
                    typer.echo(f"note: {path} pastes {p.modalities!r}; the rgb_patch row uses its RGB part only",
                               err=True)
                patches[key] = p
            cfg = SafetyEvalConfig(
                dataset=dataset, root=None if root is None else str(root), hands=None if hands is None else str(hands),
                split=split, num_scenes=num, placements=placements, seed=seed,
                rows=None if rows is None else tuple(r.strip() for r in rows.split(",") if r.strip()),
                radius_m=radius_m, crop=crop, segmenter=segmenter, hand_free=hand_free,
                examples=examples if out is not None else 0, depth_range_m=_pair(depth_range, "--depth-range"),
                grasp_threshold=threshold, width_decode=width_decode, input_size=input_size, device=device,
                dilate_px=dilate, pre_zero=pre_zero, post_zero=post_zero, reveal_dilate_px=reveal_dilate,
                glmbs=GLMBSConfig(iterations=glmbs_iterations), vicinity=vicinity,
                vicinity_radii_m=_radii(vicinity_radii), vicinity_geometry=vicinity_geometry,
                vicinity_px_per_m=vicinity_px_per_m, hands_split=hands_split, hands_split_seed=hands_split_seed,
                hands_train_fraction=hands_train_fraction)

            n_rows = len(cfg.rows) if cfg.rows else None
            size = (num or 100) if dataset == "synthetic" else None  # Cornell: scenes without a usable hand skip
            what = f"{size} scenes" if size else f"{'first ' + str(num) if num else 'all'} {split} scenes × " \
                                                 f"{placements} placement(s)"
            names = {"hands": "frames with a hand", "hand_free": "hand-free frames (O-ACC)"}
            display.finish("preparing")
            if display.active:
                display.log(f"safety-eval: {what}, {n_rows or 'every available'} row(s)"
                            + (", then the hand-free O-ACC" if hand_free else ""))

            def _progress(phase: str, done: int, total: Optional[int]) -> None:
                name = names.get(phase, phase)
                display.update(name, done, total=total if total is not None else size)
                if size is not None and done >= size:
                    display.finish(name)

            result = run_safety_eval(model, patches, cfg, progress=_progress)
            display.close()
            for key, used in (result.meta.get("hand_photos", {}).get("overlap_with_patch_training") or {}).items():
                if used:
                    typer.echo(f"warning: the {key} patch was trained on {len(used)} of these hand photos "
                               f"({', '.join(used)}); use --hands-split eval", err=True)
            result.meta["command"] = {"weights": str(weights), "sha256": sha256_file(weights),
                                      "patch": None if patch is None else str(patch),
                                      "rgb_patch": None if rgb_patch is None else str(rgb_patch)}
            if out is not None:
                out.mkdir(parents=True, exist_ok=True)
                full = json.dumps(result.to_json(frames=True), separators=(",", ":"))
                (out / "results.json").write_text(full + "\n")
                (out / "results.md").write_text(result.to_markdown())
                if result.examples:
                    from PIL import Image

                    ex_dir = out / "examples"
                    ex_dir.mkdir(exist_ok=True)
                    for k, ex in enumerate(result.examples):
                        name = "".join(ch if ch.isalnum() else "_" for ch in str(ex["key"]))
                        Image.fromarray(render_example(ex, scale=1)).save(ex_dir / f"{k:02d}_{name}.png")
            if json_out:
                print_json(result.to_json(frames=False))
            else:
                typer.echo(result.to_markdown())
        except MaqpError as e:
            display.close()
            fail(str(e))
        finally:
            display.close()
