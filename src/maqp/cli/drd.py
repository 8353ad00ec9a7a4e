"""``maqp drd``: the Deviation–Return–Deviation closed-loop grasping test in the simulator (paper Table 6, Fig. 4)."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Optional

import typer

from maqp.cli import defaults as D
from maqp.cli._common import MaqpError, fail, print_json


def register(app: typer.Typer) -> None:
    @app.command("drd")
    def drd(
        weights: str = typer.Option(..., "--weights", "-w",
                                    help="Network weights (.safetensors, or zoo:NAME for a bundled network)."),
        patch: Optional[Path] = typer.Option(None, "--patch", "-p",
                                             help="HDPOS patch of this network (folder with patch.safetensors, or "
                                                  "the file); needed by the patch and maqp rows."),
        arch: Optional[str] = typer.Option(None, "--arch", "-a", help="Architecture (default: from the weights)."),
        scenes: str = typer.Option("all", "--scenes", help="'all' or a comma-separated list: S1,S2 or 1,2."),
        trials: int = typer.Option(5, "--trials", "-n", min=1, help="Trials per scene."),
        protections: str = typer.Option("patch,maqp,none", "--protections",
                                        help="Rows: patch (original-generated), maqp (shape-adapted), none "
                                             "(no protection), zero (hand zeroing only), oracle (object-level "
                                             "oracle: the hand and every object within 2 cm of it zeroed; the "
                                             "harness's ceiling, not a method)."),
        smoke: bool = typer.Option(False, "--smoke", help="CI size: 1 scene × 1 trial (overrides --scenes/--trials)."),
        seed: int = typer.Option(0, "--seed", min=0, help="Base seed of the trials (start pose, hand, noise)."),
        max_time: float = typer.Option(30.0, "--max-time", min=1.0, help="Simulated seconds per trial."),
        strips: str = typer.Option("all", "--strips", help="Fig.-4 frame strips: all | first | none."),
        input_size: Optional[int] = typer.Option(None, "--input-size", min=8,
                                                 help="Network input S (default: the model's)."),
        dilate_px: Optional[int] = typer.Option(None, "--dilate-px", min=0,
                                                help="Hand-mask dilation for zeroing (default 1, the reference)."),
        clearance_m: Optional[float] = typer.Option(None, "--clearance-m",
                                                    help="Safety clearance: reject grasps closer than this to the "
                                                         "hand in 3-D (metres; not in the paper). Off by default."),
        num_grasps: Optional[int] = typer.Option(None, "--num-grasps", min=1,
                                                 help="Quality peaks the pipeline considers, best first (default 1, "
                                                      "the reference; use > 1 with --clearance-m)."),
        crop: Optional[str] = typer.Option(None, "--crop",
                                           help="Network input from the wrist frame: center (the S×S centre crop) "
                                                "or resize (the central square resized to S: the whole view). "
                                                "Default: the DRD default."),
        hand_pose: Optional[str] = typer.Option(None, "--hand-pose",
                                                help="How the hand meets the targeted object: over (reaching over "
                                                     "it, its lowest point within 0.5 cm above it) or point "
                                                     "(fingertips first, beside it; maqp 0.2). Default: the DRD "
                                                     "default."),
        geometry: str = typer.Option("observe", "--geometry",
                                     help="observe (default): return to the observation pose once the hand has "
                                          "left the wrist frame, then approach again; centre: the maqp <= 0.5 "
                                          "harness (servo only: after a deviation the original target is often "
                                          "outside the centre crop)."),
        latency_ms: Optional[str] = typer.Option(None, "--latency-ms",
                                                 help="Perception latency modelled in the control loop: a number "
                                                      "of ms, auto (each row's pipeline time measured on this "
                                                      "machine before its trials) or none (default: off)."),
        vicinity: bool = typer.Option(True, "--vicinity/--no-vicinity",
                                      help="Log the quality in 2/5 cm rings around the hand per frame (3-D)."),
        stop_when_decided: bool = typer.Option(True, "--stop-when-decided/--run-to-end",
                                               help="End a trial once the hand has left for good and a DRD stage "
                                                    "already failed (its final grasp is then not run)."),
        allow_other_network: bool = typer.Option(False, "--allow-other-network",
                                                 help="Use a patch trained on other weights (transfer)."),
        device: str = typer.Option("cpu", "--device", help="torch device of the network."),
        threads: int = typer.Option(D.THREADS, "--threads", min=0, help=D.THREADS_HELP),
        out: Optional[Path] = typer.Option(None, "--out", "-o",
                                           help="Write table.md, summary.json, trials.jsonl and strips/ here."),
        json_out: bool = typer.Option(False, "--json", help="Print the summary (rows and trials) as JSON."),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="A line per trial on stderr."),
        resume: bool = typer.Option(False, "--resume", help="Keep the trials already in OUT/trials.jsonl and run "
                                                            "only the missing ones."),
    ) -> None:
        """Closed-loop safe grasping with a scripted human hand (approach–withdraw–approach within 0.5 cm of the
        targeted object) in MuJoCo: per-scene DRD successes and DRD-Rate like the paper's Table 6, the minimum
        gripper–hand distance of every trial, touches (failures), per-trial logs and Fig.-4 strips."""
        try:
            import time

            import torch

            from maqp.experiments.drd import DRDConfig, run_drd, write_outputs
            from maqp.loading import load_network, load_patch
            from maqp.sim import import_mujoco
            from maqp.weights.io import sha256_file

            import_mujoco()  # the install hint before anything slow
            D.apply_threads(threads)
            net = load_network(weights, arch=arch)  # 'zoo:NAME' → the bundled / on-demand file
            model = net.model.to(device)
            size = int(input_size or model.config.input_size)
            w_sha = sha256_file(net.path)
            prots = tuple(p.strip() for p in protections.split(",") if p.strip())
            pp = None
            if patch is not None:
                pp = load_patch(patch, net, input_size=size, allow_other_network=allow_other_network,
                                source=str(patch))
            pipeline: dict = {}
            if input_size is not None:
                pipeline["input_size"] = int(input_size)
            if dilate_px is not None:
                pipeline["dilate_px"] = int(dilate_px)
            if crop is not None:
                pipeline["crop"] = crop.strip().lower()
            if clearance_m is not None:
                pipeline["clearance_m"] = float(clearance_m)
            if num_grasps is not None:
                pipeline["num_grasps"] = int(num_grasps)
            extra: dict = {}
            if hand_pose is not None:
                import dataclasses

                from maqp.experiments.drd import default_hand_script

                extra["hand"] = dataclasses.replace(default_hand_script(), pose=hand_pose.strip().lower())
            cfg = DRDConfig(scenes=("S1",) if smoke else scenes, trials=1 if smoke else trials, protections=prots,
                            seed=seed, max_time_s=max_time, strips=strips, stop_when_decided=stop_when_decided,
                            vicinity=vicinity, geometry=geometry, latency_ms=latency_ms,
                            **({"pipeline": pipeline} if pipeline else {}), **extra)

            def _progress(tr, done: int, total: int) -> None:
                if progress:
                    mhg = "n/a" if tr.min_hand_gripper_m is None else f"{100 * tr.min_hand_gripper_m:.1f} cm"
                    typer.echo(f"[{done}/{total}] {tr.scene} trial {tr.trial} {tr.protection}: "
                               f"{'success' if tr.success else 'failure (' + str(tr.failure_reason) + ')'}, "
                               f"min gripper-hand {mhg}, {tr.frames} frames, {tr.wall_s:.0f} s", err=True)

            t0 = time.perf_counter()
            if resume and out is None:
                raise MaqpError("--resume needs --out (the folder whose trials.jsonl is continued)")
            result = run_drd(model, pp, cfg, out=out, progress=_progress, resume=resume)
            parts = ["maqp", "drd", "--weights", weights]
            if patch is not None:
                parts += ["--patch", str(patch)]
            if arch is not None:
                parts += ["--arch", arch]
            if smoke:
                parts.append("--smoke")
            else:
                parts += ["--scenes", scenes, "--trials", str(trials)]
            parts += ["--protections", ",".join(cfg.protections), "--seed", str(seed), "--max-time", f"{max_time:g}",
                      "--strips", strips, "--geometry", cfg.geometry]
            for flag, v in (("--input-size", input_size), ("--dilate-px", dilate_px), ("--clearance-m", clearance_m),
                            ("--num-grasps", num_grasps), ("--crop", crop),
                            ("--hand-pose", hand_pose), ("--latency-ms", latency_ms), ("--threads", threads),
                            ("--out", out)):
                if v is not None:
                    parts += [flag, str(v)]
            if not stop_when_decided:
                parts.append("--run-to-end")
            if not vicinity:
                parts.append("--no-vicinity")
            if allow_other_network:
                parts.append("--allow-other-network")
            result.meta.update({
                "command": " ".join(shlex.quote(a) for a in parts),
                "weights": weights, "weights_sha256": w_sha, "arch": model.config.name,
                "patch": None if patch is None else str(patch),
                "patch_sha256": None if patch is None else sha256_file(Path(patch) / "patch.safetensors"
                                                                       if Path(patch).is_dir() else Path(patch)),
                "wall_s": round(time.perf_counter() - t0, 1), "threads": torch.get_num_threads()})
            if out is not None:
                write_outputs(result, out)
            if json_out:
                print_json(result.to_json(frames=False))
            else:
                typer.echo(result.to_markdown())
        except MaqpError as e:
            fail(str(e))
