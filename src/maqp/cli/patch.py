"""``maqp patch train`` / ``maqp patch evaluate``: HDPOS patch generation and Q-ACC."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail, parse_kv, print_json
from maqp.interrupt import EXIT_INTERRUPTED


def _phase(display: Any, name: str) -> Any:
    """``cb(done, total)`` for :func:`maqp.patch.evaluate_patch` driving phase ``name`` of ``display``."""

    def cb(done: int, total: int) -> None:
        display.update(name, done, total=total)
        if done >= total:
            display.finish(name)

    return cb


def _resume_command() -> str:
    """The command line as typed (``maqp patch train ...``), to resume an interrupted run."""
    import shlex
    import sys

    return shlex.join(["maqp", *(a for a in sys.argv[1:] if a != "--no-resume")])


def _range(text: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise MaqpError(f"{name} expects LO,HI (e.g. 0,1), got {text!r}") from None
    if not lo < hi:
        raise MaqpError(f"{name}: need LO < HI, got {text!r}")
    return lo, hi


def _data_opts(items: Optional[list[str]]) -> dict[str, Any]:
    return parse_kv(items, "--data-opt")


def _hand_config(length: str, over_prob: float, dilate_px: int):
    from maqp.patch.paste import HandMaskConfig

    return HandMaskConfig(length_frac=_range_le(length, "--hand-length"), over_prob=over_prob, dilate_px=dilate_px)


def _range_le(text: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise MaqpError(f"{name} expects LO,HI (e.g. 0.4,1.0), got {text!r}") from None
    if not 0 < lo <= hi:
        raise MaqpError(f"{name}: need 0 < LO <= HI, got {text!r}")
    return lo, hi


def hand_photo_overlap(patch_meta: dict[str, Any] | None, root: Optional[Path], stems: list[str]) -> list[str]:
    """The photo stems of ``root`` used now that the patch's training also used (its sidecar's
    ``data.hand_masks.photos``), comparing resolved folders; [] when disjoint or unknown."""
    photos = (((patch_meta or {}).get("data") or {}).get("hand_masks") or {}).get("photos") or {}
    if root is None or not photos.get("root"):
        return []
    try:
        same = Path(photos.get("root_resolved") or photos["root"]).resolve() == Path(root).resolve()
    except OSError:
        same = False
    if not same:
        return []
    used = {Path(f).stem for f in photos.get("files", [])}
    return sorted(used & set(stems))


def _setup_threads(threads: int) -> None:
    from maqp.cli.defaults import apply_threads

    apply_threads(threads)


def load_network(arch: Optional[str], weights: Path, input_size: Optional[int], channels_last: bool):
    """``(model, identity)``: the frozen network from ``weights`` and its identity for the patch sidecar."""
    _, model, ident = _load_network(arch, weights, input_size, channels_last)
    return model, ident


def _load_network(arch: Optional[str], weights: Path, input_size: Optional[int], channels_last: bool):
    """``(LoadedNetwork, model, identity)``: :func:`maqp.loading.load_network`, frozen (channels_last on request),
    and the identity recorded in the patch sidecar."""
    import torch

    from maqp.loading import load_network as _load
    from maqp.patch import freeze

    net = _load(weights, arch=arch)  # 'zoo:NAME' -> the bundled / on-demand file
    weights, model = net.path, net.model
    # an exported zoo file records the training file it came from: a patch trained on that file fits it too
    trained = net.identity["trained_sha256"]
    cfg = model.config
    size = int(input_size or cfg.input_size)
    freeze(model)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    ident = {
        "arch": cfg.name,
        "weights": str(weights),
        "weights_name": Path(weights).name,
        "weights_sha256": net.identity["weights_sha256"],
        "trained_sha256": trained,
        "input_size": size,
        "in_channels": cfg.in_channels,
        "channel_size": getattr(cfg, "channel_size", None),
    }
    return net, model, ident


def load_split(
    dataset: str, root: Optional[Path], split: str, size: int, in_channels: int, augment: bool = False,
    seed: int = 0, opts: Optional[dict[str, Any]] = None,
):
    """A dataset split (seeded 90/10, seed 123) matched to the network; augmented (rot/zoom, seeded) on request."""
    from maqp.data import DataConfig, create_dataset

    from maqp.core.patchpair import channels_name

    cfg = DataConfig(input_size=size, channels=channels_name(in_channels), random_rotate=augment, random_zoom=augment,
                     seed=seed if augment else None)
    return create_dataset(dataset, root=root, split=split, config=cfg, **(opts or {}))


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="HDPOS: train RGBD adversarial quality patches and measure Q-ACC.", no_args_is_help=True)
    app.add_typer(sub, name="patch")

    @sub.command("train")
    def train(
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture (default: from the weights)."),
        weights: Path = typer.Option(..., "--weights", "-w", help="Network weights (.safetensors)."),
        dataset: str = typer.Option("cornell", "--dataset", "-d", help="cornell | jacquard | ocid | synthetic"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="Dataset folder (not for synthetic)."),
        out: Path = typer.Option(..., "--out", "-o", help="Output folder (checkpoints, logs, previews)."),
        epochs: int = typer.Option(50, "--epochs", min=1, help="Epochs (paper 50)."),
        steps_per_epoch: int = typer.Option(1000, "--steps-per-epoch", min=1,
                                     help="Optimiser steps per epoch (paper 1000)."),
        batch_size: int = typer.Option(8, "--batch-size", min=1, help="Images per step (paper 8)."),
        lr: float = typer.Option(0.03, "--lr", help="Adam learning rate of the patch (reference 0.03)."),
        lr_depth: Optional[float] = typer.Option(None, "--lr-depth", help="Separate lr of the depth patch."),
        lr_milestones: str = typer.Option("0.6,0.8", "--lr-milestones", help="Fractions of the schedule where lr ×= gamma."),
        lr_gamma: float = typer.Option(0.1, "--lr-gamma", help="lr factor at each --lr-milestones point."),
        amsgrad: bool = typer.Option(True, "--amsgrad/--no-amsgrad", help="Adam's AMSGrad variant (reference: on)."),
        init: str = typer.Option("hdpos", "--init", help="hdpos (U RGB, clipped N(0,σp) depth) | uniform (U both)."),
        modalities: str = typer.Option("rgbd", "--modalities", help="rgbd | rgb | depth (which patches are pasted)."),
        sigma_p: float = typer.Option(0.1, "--sigma-p", help="Std of the depth-patch initialisation."),
        depth_range: str = typer.Option("0,1", "--depth-range", help="Value range of the depth patch (0,1 or -1,1)."),
        rgb_range: str = typer.Option("0,1", "--rgb-range", help="Value range LO,HI of the RGB patch."),
        min_scale: float = typer.Option(0.1, "--min-scale", help="Smallest patch side, as a fraction of the input "
                                                                  "size S."),
        max_scale: float = typer.Option(1.0, "--max-scale", help="Largest patch side, as a fraction of S."),
        loss: str = typer.Option("paper", "--loss", help="paper (masked statistics) | qfaap-code (reference code)."),
        alpha_var: float = typer.Option(0.1, "--alpha-var", help="α: weight of the quality variance under "
                                                                    "the patch in L_q."),
        beta_diff: float = typer.Option(0.1, "--beta-diff", help="β: weight of L_d (min quality under the "
                                                                    "patch vs max outside)."),
        gamma_tv: float = typer.Option(0.5, "--gamma-tv", help="γ: weight of the total variation term."),
        tv_floor: float = typer.Option(0.1, "--tv-floor", help="Floor of the total variation: γ·max(L_tv, "
                                                                    "floor)."),
        soft_weight: float = typer.Option(0.0, "--soft-weight",
                                          help="Weight of the smooth Q-ACC surrogate term (extension; 0 = paper)."),
        soft_tau: float = typer.Option(0.05, "--soft-tau", help="Temperature of the Q-ACC surrogate."),
        mask_source: str = typer.Option("square", "--mask-source",
                                        help="square (the paper) | hands (patch revealed through random hand masks, "
                                             "as in the pipeline) | mixed (each image: square or hand, p = 0.5)."),
        train_hands: Optional[Path] = typer.Option(None, "--train-hands",
                                                   help="Hand-photo folder with masks/*.png: its training part "
                                                        "(--hands-train-fraction, seeded split) adds real hand masks."),
        synthetic_hands: int = typer.Option(64, "--synthetic-hands", min=0,
                                            help="Synthetic hand silhouettes in the mask bank (0: photos only)."),
        hands_split_seed: int = typer.Option(0, "--hands-split-seed", help="Seed of the photo train/eval split."),
        hands_train_fraction: float = typer.Option(0.5, "--hands-train-fraction",
                                                   help="Fraction of the photos used for training (rest: evaluation)."),
        hand_length: str = typer.Option("0.4,1.0", "--hand-length",
                                        help="Hand length range LO,HI as fractions of the input size."),
        over_prob: float = typer.Option(0.5, "--over-prob", help="Probability a hand is placed partly over an object."),
        reveal_dilate_px: int = typer.Option(0, "--reveal-dilate-px", min=0,
                                             help="Reveal the patch on the hand mask dilated by N px (0: the mask)."),
        mixed_square_prob: float = typer.Option(0.5, "--mixed-square-prob", help="mixed: probability of a square."),
        vicinity_weight: float = typer.Option(0.0, "--vicinity-weight",
                                              help="Weight of the vicinity hinge on the raw quality around the mask "
                                                   "(extension; 0 = the paper's loss)."),
        band_px: int = typer.Option(16, "--band-px", min=1, help="Vicinity band width around the mask (px)."),
        band_inner_px: int = typer.Option(0, "--band-inner-px", min=0,
                                          help="Skip this many px next to the mask (e.g. the 1-px zeroing dilation)."),
        far_px: Optional[int] = typer.Option(None, "--far-px", min=1,
                                             help="'Far' = beyond this many px from the mask (default --band-px)."),
        vicinity_margin: float = typer.Option(0.1, "--vicinity-margin",
                                              help="Hinge margin (raw quality units) below the far peak."),
        vicinity_topk: int = typer.Option(16, "--vicinity-topk", min=1, help="Top-k mean used as a smooth maximum."),
        seed: int = typer.Option(0, "--seed", help="Seed of the patch initialisation, batches and placements."),
        augment: bool = typer.Option(False, "--augment/--no-augment", help="Random rotate/zoom copies of the train set."),
        augment_copies: int = typer.Option(4, "--augment-copies", min=1, help="Augmented copies per image (--augment)."),
        eval_scales: int = typer.Option(8, "--eval-scales", min=1,
                                        help="Stratified scales of the per-epoch and final evaluation."),
        eval_positions: int = typer.Option(1, "--eval-positions", min=1, help="Per-epoch evaluation placements per scale."),
        eval_every: int = typer.Option(1, "--eval-every", min=0, help="Evaluate every N epochs (0: never)."),
        final_positions: int = typer.Option(4, "--final-positions", min=0,
                                            help="Final evaluation positions per scale (0: none)."),
        checkpoint_every: int = typer.Option(50, "--checkpoint-every", min=0,
                                              help="Save the resume state every N steps (and at every epoch end; "
                                                   "0: epoch ends only)."),
        resume: bool = typer.Option(True, "--resume/--no-resume", help="Resume from OUT/state.json if present."),
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        channels_last: bool = typer.Option(True, "--channels-last/--no-channels-last",
                                           help="Run the network in channels_last (faster on CPU)."),
        tensorboard: bool = typer.Option(True, "--tensorboard/--no-tensorboard",
                                          help="Write TensorBoard scalars to OUT/tb."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help=D.PROGRESS_HELP),
        data_opt: Optional[list[str]] = typer.Option(None, "--data-opt", metavar="KEY=VALUE",
                                                     help="Dataset option KEY=VALUE (repeatable)."),
        as_json: bool = typer.Option(False, "--json", help="Print a JSON summary at the end."),
    ) -> None:
        """Train an HDPOS patch pair for a frozen network on a dataset's train split (seeded 90/10).

        Progress covers loading, the steps, every per-epoch evaluation and the final one (sizes shown as they
        start). Ctrl-C stops cleanly: the current step (and an evaluation under way) finishes, the checkpoint is
        saved and the command that resumes is printed (exit 130); a second Ctrl-C exits at once.

        Data-parallel: torchrun --nproc-per-node N -m maqp.cli.main patch train ... (gloo on CPU): each process
        runs its share of every batch, the patch gradient is all-reduced (maqp.patch.distributed); rank 0 writes."""
        from maqp.progress import Progress

        if int(os.environ.get("WORLD_SIZE", "1") or 1) > 1 and int(os.environ.get("RANK", "0") or 0) > 0:
            progress = False  # torchrun: only rank 0 reports
        display = Progress.for_cli(progress, as_json)
        display.start("preparing", None, info="loading torch, the network and the data")
        try:
            import torch

            from maqp.adapt.pqgd import PQGDConfig
            from maqp.patch import AQPLossConfig, EvalConfig, PatchTrainConfig, evaluate_patch, save_patch, train_patch
            from maqp.patch.evaluate import stack_inputs
            from maqp.patch.patches import write_json

            _setup_threads(threads)
            model, ident = load_network(arch, weights, None, channels_last)
            size, cin = ident["input_size"], ident["in_channels"]
            opts = _data_opts(data_opt)
            tr = load_split(dataset, root, "train", size, cin, augment, seed, opts)
            te = load_split(dataset, root, "test", size, cin, False, seed, opts)
            cfg = PatchTrainConfig(
                epochs=epochs, steps_per_epoch=steps_per_epoch, batch_size=batch_size, lr=lr, lr_depth=lr_depth, amsgrad=amsgrad,
                lr_milestones=tuple(float(v) for v in lr_milestones.split(",") if v.strip()), lr_gamma=lr_gamma,
                init=init, modalities=modalities, sigma_p=sigma_p, rgb_range=_range(rgb_range, "--rgb-range"),
                depth_range=_range(depth_range, "--depth-range"), min_scale=min_scale, max_scale=max_scale,
                loss=AQPLossConfig(mode=loss, alpha_var=alpha_var, beta_diff=beta_diff, gamma_tv=gamma_tv,
                                   tv_floor=tv_floor, soft_weight=soft_weight, soft_tau=soft_tau,
                                   vicinity_weight=vicinity_weight, band_px=band_px, band_inner_px=band_inner_px,
                                   far_px=far_px, vicinity_margin=vicinity_margin, vicinity_topk=vicinity_topk),
                seed=seed, eval=EvalConfig(n_scales=eval_scales, n_positions=eval_positions, timing=False),
                eval_every=eval_every, checkpoint_every=checkpoint_every, tensorboard=tensorboard,
                mask_source=mask_source, hand_masks=_hand_config(hand_length, over_prob, reveal_dilate_px),
                synthetic_hands=synthetic_hands, train_hands=None if train_hands is None else str(train_hands),
                hands_split_seed=hands_split_seed, hands_train_fraction=hands_train_fraction,
                mixed_square_prob=mixed_square_prob,
            )
            cfg.loss.check_size(size)
            t_load = time.perf_counter()
            x_tr = stack_inputs(tr, f"the train split of {dataset}", copies=augment_copies if augment else 1)
            x_te = stack_inputs(te, f"the test split of {dataset}")
            load_s = time.perf_counter() - t_load
            data = {
                "dataset": dataset, "root": str(root) if root else None, "split": "seeded 90/10, seed 123",
                "train_source_indices": [int(i) for i in getattr(tr, "source_indices", [])],
                "test_source_indices": [int(i) for i in getattr(te, "source_indices", [])],
                "augment": augment, "augment_copies": augment_copies if augment else 1, "data_opts": opts,
                "n_train_inputs": int(x_tr.shape[0]), "load_s": load_s,
            }
            if channels_last:
                x_tr = x_tr.contiguous(memory_format=torch.channels_last)
            display.finish("preparing")
            if display.active:  # the evaluation sizes up front: they do not follow --steps-per-epoch
                n_te = int(x_te.shape[0])
                per = n_te * eval_scales * eval_positions
                display.log(
                    f"patch train: {int(x_tr.shape[0])} training inputs, {cfg.total_steps} steps; evaluation "
                    + (f"every {eval_every} epoch(s): {n_te} test images × {eval_scales} scales × {eval_positions} "
                       f"position(s) = {per} placements" if eval_every else "per epoch off")
                    + (f"; final: × {final_positions} positions = {n_te * eval_scales * final_positions} "
                       f"placements" if final_positions else "; no final evaluation")
                    + " (--eval-scales, --eval-positions, --eval-every, --final-positions)")
            from maqp.patch.distributed import PatchDDP

            ddp = PatchDDP.from_env("cpu")  # None unless torchrun started this process with WORLD_SIZE > 1
            try:
                res = train_patch(model, x_tr, x_te, cfg, out_dir=out, resume=resume, network=ident, data=data,
                                  progress=progress, log=display.log if ddp is None or ddp.is_main else None,
                                  display=display, ddp=ddp)
            finally:
                if ddp is not None:
                    ddp.close()
            if ddp is not None and not ddp.is_main:
                return  # rank 0 evaluates, writes and reports
            summary: dict[str, Any] = {
                "out": str(out), "steps": res.steps, "resumed_from": res.resumed_from,
                "train_wall_s": res.train_wall_s, "threads": torch.get_num_threads(),
                "last_epoch": res.history[-1] if res.history else None,
                "mask_source": mask_source,
                "hand_masks": (json.loads((out / "patch.json").read_text()).get("data") or {}).get("hand_masks")
                if (out / "patch.json").is_file() else None,
                "vicinity_weight": vicinity_weight,
            }
            if res.interrupted:
                display.close()
                typer.echo(f"interrupted: saved the checkpoint of step {res.steps}/{cfg.total_steps} to "
                           f"{out / 'state.json'}; continue with the same command (resume is on by default):\n"
                           f"  {_resume_command()}", err=True)
                if as_json:
                    print_json({**summary, "interrupted": True})
                raise typer.Exit(EXIT_INTERRUPTED)
            if final_positions > 0:
                ecfg = EvalConfig(n_scales=eval_scales, n_positions=final_positions, pqgd=PQGDConfig())
                ev = evaluate_patch(model, x_te, res.patch, ecfg, progress=_phase(
                    display, f"final evaluation ({x_te.shape[0]} images × {eval_scales} scales × "
                             f"{final_positions} positions)"))
                summary["final_eval"] = ev
                meta = json.loads((out / "patch.json").read_text())
                meta["final_eval"] = ev
                save_patch(out / "patch.safetensors", res.patch, meta)
                write_json(out / "final_eval.json", ev)
        except MaqpError as e:
            display.close()
            fail(str(e))
        finally:
            display.close()
        if as_json:
            print_json(summary)
        else:
            fe = summary.get("final_eval")
            if fe:
                typer.echo(
                    f"Q-ACC {100 * fe['qacc']:.1f} % (AQP), {100 * fe['qacc_pqgd']:.1f} % after PQGD, "
                    f"{fe['n_placements']} placements on {fe['n_images']} test images; patch in {out}"
                )
            else:
                typer.echo(f"patch in {out}")

    @sub.command("evaluate")
    def evaluate(
        patch: Path = typer.Option(..., "--patch", "-p", help="Patch folder (patch.safetensors) or file."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture (default: from the weights)."),
        weights: Path = typer.Option(..., "--weights", "-w", help="Network weights (.safetensors)."),
        dataset: str = typer.Option("cornell", "--dataset", "-d", help="cornell | jacquard | ocid | synthetic"),
        root: Optional[Path] = typer.Option(None, "--root", "-r", help="Dataset folder (not for synthetic)."),
        split: str = typer.Option("test", "--split", help="test | train | all (seeded 90/10, seed 123)."),
        adapt: str = typer.Option("pqgd", "--adapt", help="none | pqgd (one PQGD step with the patch mask)."),
        scales: int = typer.Option(8, "--scales", min=1, help="Stratified scales in [min, max]."),
        positions: int = typer.Option(4, "--positions", min=1, help="Seeded positions per image and scale."),
        min_scale: float = typer.Option(0.1, "--min-scale", help="Smallest patch side, as a fraction of S."),
        max_scale: float = typer.Option(1.0, "--max-scale", help="Largest patch side, as a fraction of S."),
        seed: int = typer.Option(0, "--seed", help="Seed of the placement schedule."),
        batch_size: int = typer.Option(8, "--batch-size", min=1, help="Images per forward pass."),
        pqgd_alpha: float = typer.Option(0.008, "--pqgd-alpha", help="PQGD step size α."),
        pqgd_eps: float = typer.Option(8 / 255, "--pqgd-eps", show_default="8/255",
                                       help="PQGD perturbation bound ε (L-inf)."),
        pqgd_iterations: int = typer.Option(1, "--pqgd-iterations", min=0, help="PQGD iterations (paper 1)."),
        value_clip: str = typer.Option("input", "--value-clip", help="input (code: min/max of x') | unit | none."),
        timing: bool = typer.Option(True, "--timing/--no-timing", help="Measure runtimes (batch 8 and 1 frame)."),
        allow_other_network: bool = typer.Option(False, "--allow-other-network",
                                                 help="Evaluate a patch trained on another network (transfer)."),
        mask_source: str = typer.Option("square", "--mask-source",
                                        help="square (placement schedule) | hands (the full patch revealed through "
                                             "--scales × --positions random hand masks per image)."),
        eval_hands: Optional[Path] = typer.Option(None, "--eval-hands",
                                                  help="Hand-photo folder (masks/*.png): its evaluation part of the "
                                                       "seeded split joins the hand masks."),
        synthetic_hands: int = typer.Option(64, "--synthetic-hands", min=0,
                                            help="Synthetic hand silhouettes (--mask-source hands)."),
        hand_bank_seed: int = typer.Option(1001, "--hand-bank-seed",
                                           help="Seed of the synthetic silhouettes (training uses the patch seed, 0)."),
        hands_split_seed: int = typer.Option(0, "--hands-split-seed", help="Seed of the photo train/eval split "
                                                                          "(as in patch train)."),
        hands_train_fraction: float = typer.Option(0.5, "--hands-train-fraction",
                                                   help="Training fraction of the photo split (as in patch train)."),
        hand_length: str = typer.Option("0.4,1.0", "--hand-length", help="Hand length LO,HI, fractions of S."),
        over_prob: float = typer.Option(0.5, "--over-prob", help="Probability a hand is placed partly over an object."),
        reveal_dilate_px: int = typer.Option(0, "--reveal-dilate-px", min=0,
                                             help="Reveal the patch on the hand mask dilated by N px (0: the mask)."),
        vicinity: bool = typer.Option(True, "--vicinity/--no-vicinity",
                                      help="Ring quality around the square / mask vs zeroing alone and clean (px)."),
        vicinity_px_per_m: float = typer.Option(1000.0, "--vicinity-px-per-m",
                                                help="Pixel rings: radius px = r_m × this (2 cm → 20 px)."),
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        channels_last: bool = typer.Option(True, "--channels-last/--no-channels-last",
                                           help="Run the network in channels_last (faster on CPU)."),
        data_opt: Optional[list[str]] = typer.Option(None, "--data-opt", metavar="KEY=VALUE",
                                                     help="Dataset option KEY=VALUE (repeatable)."),
        out_json: Optional[Path] = typer.Option(None, "--out", help="Also write the JSON result to this file."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help=D.PROGRESS_HELP),
    ) -> None:
        """Q-ACC of a patch (pasted, and after PQGD) on a dataset split, with a deterministic placement schedule."""
        from maqp.progress import Progress

        display = Progress.for_cli(progress, as_json)
        display.start("preparing", None, info="loading torch, the network and the data")
        try:
            from maqp.adapt.pqgd import PQGDConfig
            from maqp.loading import check_patch_fits
            from maqp.patch import EvalConfig, evaluate_patch, load_patch
            from maqp.patch.evaluate import stack_inputs
            from maqp.patch.patches import write_json

            if split not in {"test", "train", "all"}:
                raise MaqpError(f"--split must be test, train or all, not {split!r}")
            if value_clip not in {"input", "unit", "none"}:
                raise MaqpError(f"--value-clip must be input, unit or none, not {value_clip!r}")
            _setup_threads(threads)
            pp = load_patch(patch)
            net, model, ident = _load_network(arch, weights, None, channels_last)
            check_patch_fits(pp, net, allow_other_network=allow_other_network, source=str(patch))
            ds = load_split(dataset, root, split, ident["input_size"], ident["in_channels"], opts=_data_opts(data_opt))
            x = stack_inputs(ds, f"the {split} split of {dataset}")
            cfg = EvalConfig(
                batch_size=batch_size, n_scales=scales, n_positions=positions, min_scale=min_scale,
                max_scale=max_scale, seed=seed, adapt=adapt, timing=timing,
                pqgd=PQGDConfig(eps=pqgd_eps, alpha=pqgd_alpha, iterations=pqgd_iterations,
                                value_clip=None if value_clip == "none" else value_clip),
                mask_source=mask_source, hand_masks=_hand_config(hand_length, over_prob, reveal_dilate_px),
                vicinity=vicinity, vicinity_px_per_m=vicinity_px_per_m,
            )
            bank, overlap = None, []
            if mask_source == "hands":
                from maqp.patch.paste import build_hand_mask_bank, split_hand_photos

                hsplit = None if eval_hands is None else split_hand_photos(eval_hands, hands_train_fraction,
                                                                           hands_split_seed)
                if hsplit is not None and not hsplit.eval:
                    raise MaqpError(f"--eval-hands {eval_hands}: the split leaves no photo for evaluation")
                bank = build_hand_mask_bank(synthetic_hands, eval_hands, None if hsplit is None else hsplit.eval,
                                            seed=hand_bank_seed, photo_split=hsplit)
                if hsplit is not None:
                    overlap = hand_photo_overlap(pp.meta, eval_hands, list(hsplit.eval))
                    if overlap:
                        typer.echo(f"warning: the patch was trained on {len(overlap)} of these evaluation photos "
                                   f"({', '.join(overlap)})", err=True)
            elif eval_hands is not None:
                raise MaqpError("--eval-hands needs --mask-source hands")
            display.finish("preparing")
            n_pl = f"{scales} × {positions}"
            res = evaluate_patch(model, x, pp, cfg, hand_bank=bank, progress=_phase(
                display, f"Q-ACC ({x.shape[0]} images × {n_pl} placements"
                         f"{', timing after' if timing else ''})"))
            display.close()
            import torch

            res.update({"patch": str(patch), "network": ident, "dataset": dataset, "split": split,
                        "source_indices": [int(i) for i in getattr(ds, "source_indices", [])],
                        "threads": torch.get_num_threads(), "modalities": pp.modalities,
                        "patch_mask_source": ((((pp.meta or {}).get("data") or {}).get("hand_masks") or {})
                                              .get("mask_source", "square")),
                        "hand_photo_overlap_with_training": overlap})
            if out_json is not None:
                write_json(out_json, res)
        except MaqpError as e:
            display.close()
            fail(str(e))
        finally:
            display.close()
        if as_json:
            print_json(res)
        else:
            line = f"Q-ACC {100 * res['qacc']:.1f} % (AQP, per image {100 * res['qacc_per_image']:.1f} %)"
            if res["qacc_pqgd"] is not None:
                line += f", {100 * res['qacc_pqgd']:.1f} % after PQGD"
            line += f"; {res['n_placements']} placements on {res['n_images']} images"
            if "runtime_batch_s" in res:
                line += f"; {res['runtime_batch_s']:.3f} s / batch of 8, {res['runtime_frame_s']:.4f} s / frame"
            typer.echo(line)
            vic = res.get("vicinity")
            if vic:
                agg = vic["pqgd"] or vic["aqp"]
                for key, r in agg["rings"].items():
                    typer.echo(f"ring {key} ({r.get('radius_m', 0) * vicinity_px_per_m:.0f} px, "
                               f"{'after PQGD' if vic['pqgd'] else 'pasted'}): max Q̂ {r['max_mean']:.3f} "
                               f"(zeroing alone {r.get('max_zero_mean', float('nan')):.3f}, clean "
                               f"{r.get('max_clean_mean', float('nan')):.3f}), raw max {r['max_raw_mean']:.3f}, "
                               f"{r['n']} images")
