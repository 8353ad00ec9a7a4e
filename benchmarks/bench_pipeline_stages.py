#!/usr/bin/env python
"""Per-frame latency of the safe-grasp pipeline by stage, for each network, and the cost of the adaptation stage.

For each network at its input size (random weights unless real ones are given: timing does not depend on them)
and each variant (``fp32``, ``channels_last``, ``bf16`` autocast, ``compile`` = ``torch.compile``), the
:class:`maqp.safety.pipeline.SafeGraspPipeline` (protection ``maqp``: patch + GLMBS N_i = 1 + zeroing) runs on one
640×480 synthetic frame whose ground-truth hand lies inside the crop (the mask backend returns it, so
``segment`` is the mask post-processing only; the classical segmenter is timed once on its own). Median over
``--repeats`` runs after ``--warmup`` untimed ones, stages as in ``SafeGraspResult.timings``.

In the same loop (interleaved with the pipeline runs, so both see the same machine load) it times the network's own
``forward + backward (to the input, loss = sum of pos) + forward`` on the same input, variant and autocast
setting — the irreducible work of one PQGD iteration plus the final prediction. ``ratio`` =
``median(patch + adapt + forward) / median(fbf)``: what the adaptation stage costs relative to that (goal ≤ 1.15).

With ``--qacc`` (default when the real GR-ConvNet weights, a patch trained for them and the Cornell sample are
found) it also evaluates, per variant, the Q-ACC of that patch on the Cornell test split (seeded 90/10), square
patch mask, stratified scales (spec §3.4/A14): ``qacc_aqp`` (pasted patch) and ``qacc_glmbs`` (after GLMBS),
per-image means — the effect of channels_last / bf16 / compile on the safety metric.

    TORCHINDUCTOR_COMPILE_THREADS=1 python benchmarks/bench_pipeline.py --repeats 3
    python benchmarks/bench_pipeline.py --models grconvnet --variants fp32,bf16 --repeats 5 --json out.json

The machine may be shared: the load average is printed; compare rows of one run only.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

MODELS = ("ggcnn", "ggcnn2", "grconvnet", "fcgnet", "seresunet", "grconvnet-real")
VARIANTS = ("fp32", "channels_last", "bf16", "compile")
REAL_WEIGHTS = "weights/grconvnet3_cornell_rgbd_ch16.safetensors"


def _frame(n_frames: int = 12, seed: int = 0) -> tuple[Any, np.ndarray]:
    """The synthetic frame with the most hand pixels inside the central 224×224 crop, and its hand mask."""
    import warnings

    from maqp.safety.sources import create_source

    best = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with create_source(f"synthetic:{seed}", num_frames=n_frames) as src:
            for fr in src:
                m = fr.meta["hand_mask"]
                h, w = m.shape
                inside = int(m[h // 2 - 112:h // 2 + 112, w // 2 - 112:w // 2 + 112].sum())
                if best is None or inside > best[0]:
                    best = (inside, fr)
    assert best is not None and best[0] > 0, "no synthetic frame with a hand inside the crop"
    return best[1], best[1].meta["hand_mask"]


def _load_model(name: str, shared: Path | None) -> tuple[Any, str]:
    from maqp.models import create_model
    from maqp.weights import load_model

    if name == "grconvnet-real":
        if shared is None or not (shared / REAL_WEIGHTS).is_file():
            raise FileNotFoundError("grconvnet-real needs --shared DIR (or MAQP_SHARED) with " + REAL_WEIGHTS)
        return load_model(shared / REAL_WEIGHTS), str(shared / REAL_WEIGHTS)
    torch.manual_seed(0)
    return create_model(name, in_channels=4), "random"


def find_patch(shared: Path | None, explicit: str | None) -> tuple[Any, str] | None:
    """A patch pair trained for the real GR-ConvNet: ``--patch``, else results/hdpos/**, runs/**."""
    from maqp.patch import load_patch

    if explicit:
        return load_patch(explicit), explicit
    if shared is None:
        return None
    from maqp.patch import sha256_file

    sha = sha256_file(shared / REAL_WEIGHTS)
    root = Path(__file__).resolve().parents[1]
    for base in (root / "results" / "hdpos", root / "runs"):
        for p in sorted(base.glob("**/patch.safetensors")):
            try:
                pp = load_patch(p)
            except Exception:  # noqa: BLE001 - a half-written patch of a running job
                continue
            net = pp.meta.get("network") or {}
            if net.get("weights_sha256") == sha and pp.size == 224:
                return pp, str(p.relative_to(root))
    return None


def _cfg(variant: str):
    from maqp.safety.pipeline import SafeGraspConfig

    return SafeGraspConfig(protection="maqp", channels_last=variant == "channels_last",
                           autocast="bf16" if variant == "bf16" else None, compile=variant == "compile")


def _fbf(pipe: Any, x: torch.Tensor) -> None:
    """The network's own forward + backward to the input + forward (same net, layout and autocast as the pipeline)."""
    with torch.enable_grad():
        xi = x.detach().requires_grad_(True)
        with pipe._autocast():
            pos = pipe.net(xi)[0]
        (g,) = torch.autograd.grad(pos.float().sum(), xi)
    with torch.inference_mode(), pipe._autocast():
        pipe.net(x)[0].float()
    pipe._sync()


def bench_variant(model: Any, variant: str, fr: Any, mask: np.ndarray, patch: Any, repeats: int,
                  warmup: int) -> dict[str, Any]:
    from maqp.patch import init_patches
    from maqp.safety.pipeline import SafeGraspPipeline
    from maqp.safety.segmentation import MaskSegmenter, SegmentationPostprocess

    m = copy.deepcopy(model)
    if variant == "compile":
        torch._dynamo.reset()  # the compile cache (and its recompile limit) is per code object, shared by instances
    seg = MaskSegmenter(array=mask, postprocess=SegmentationPostprocess(fill_holes=False))
    size = int(m.config.input_size)
    p = patch if patch is not None and patch.size == size else init_patches(size,
                                                                             generator=torch.Generator().manual_seed(0))
    pipe = SafeGraspPipeline(m, seg, p, _cfg(variant))
    # the network input of this frame, as the pipeline builds it
    from maqp.safety.pipeline import SafeGraspResult, crop_geometry

    geo = crop_geometry(fr.depth.shape, size, "center")
    x = pipe._preprocess(fr.rgb, fr.depth, mask, geo, SafeGraspResult("ok", "maqp"))[0]
    t0 = time.perf_counter()
    first = pipe(fr.rgb, fr.depth, fr.intrinsics)
    _fbf(pipe, x)
    first_s = time.perf_counter() - t0
    if first.status != "ok" and not first.status.startswith(("no_grasp", "grasp_")):
        raise RuntimeError(f"{variant}: pipeline status {first.status}")
    if first.flags.get("glmbs_iterations") != 1:
        raise RuntimeError(f"{variant}: GLMBS did not run (flags {first.flags})")
    for _ in range(max(0, warmup - 1)):
        pipe(fr.rgb, fr.depth, fr.intrinsics)
        _fbf(pipe, x)
    stages: dict[str, list[float]] = {}
    fbf: list[float] = []
    adapt_stage: list[float] = []
    for _ in range(repeats):
        r = pipe(fr.rgb, fr.depth, fr.intrinsics)
        for k, v in r.timings.items():
            stages.setdefault(k, []).append(v)
        adapt_stage.append(r.timings.get("patch", 0.0) + r.timings.get("adapt", 0.0) + r.timings.get("forward", 0.0))
        t = time.perf_counter()
        _fbf(pipe, x)
        fbf.append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in stages.items()}
    out = {f"{k}_ms": 1000 * v for k, v in med.items()}
    out["adaptation_ms"] = 1000 * statistics.median(adapt_stage)
    out["fbf_ms"] = 1000 * statistics.median(fbf)
    out["ratio"] = statistics.median(adapt_stage) / statistics.median(fbf)
    out["ratio_min"] = min(adapt_stage) / min(fbf)  # best-of: less sensitive to load spikes on a shared machine
    out["first_call_s"] = first_s
    out["status"] = first.status
    out["rho"] = first.rho
    return out


def qacc_variants(model: Any, patch: Any, shared: Path, variants: list[str], n_scales: int) -> dict[str, Any]:
    """Q-ACC of ``patch`` per variant on the Cornell test split (square mask; AQP and after GLMBS)."""
    from maqp.data import DataConfig, create_dataset
    from maqp.patch import paste_patches, placement_schedule, qacc_ratios, stack_inputs
    from maqp.safety.pipeline import SafeGraspPipeline

    ds = create_dataset("cornell", root=shared / "data" / "cornell", split="test", config=DataConfig(input_size=224))
    x = stack_inputs(ds, "cornell test split")
    sched = placement_schedule(x.shape[0], 224, patch.size, n_scales, 1, 0.1, 1.0, seed=0)
    out: dict[str, Any] = {"n_images": int(x.shape[0]), "n_placements": int(x.shape[0]) * len(sched)}
    for variant in variants:
        if variant == "compile":
            torch._dynamo.reset()
        # offline Q-ACC: the square placement mask stands in for the hand, so the segmenter is never called
        pipe = SafeGraspPipeline(copy.deepcopy(model), lambda rgb, depth: None, patch, _cfg(variant))
        assert pipe.glmbs is not None
        aqp, adapted, rhos = [], [], []
        for pl in sched:
            xp, m = paste_patches(x, pipe.patch, pl)
            xp = xp.contiguous(memory_format=torch.channels_last) if variant == "channels_last" else xp
            aqp.append(qacc_ratios(pipe._forward(xp)[0], m))
            with pipe._autocast():
                g = pipe.glmbs(xp, m, None, depth_ref=x[:, 0:1])
            adapted.append(qacc_ratios(pipe._forward(g.x_adv)[0], m))
            rhos.append(g.rho)
        out[variant] = {"qacc_aqp": float(torch.cat(aqp).mean()), "qacc_glmbs": float(torch.cat(adapted).mean()),
                        "rho_mean": float(torch.nanmean(torch.cat(rhos)))}
    return out


def _segmenter_ms(fr: Any, repeats: int) -> float:
    from maqp.safety.segmentation import create_segmenter

    seg = create_segmenter("classical")
    seg.segment(fr.rgb, fr.depth)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        seg.segment(fr.rgb, fr.depth)
        ts.append(time.perf_counter() - t)
    return 1000 * statistics.median(ts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--compile-models", default="grconvnet-real,grconvnet",
                    help="models that get the compile variant (compiling all five on a CPU takes long); 'all'")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shared", default=os.environ.get("MAQP_SHARED"))
    ap.add_argument("--patch", default=None, help="patch for grconvnet-real and Q-ACC (default: search)")
    ap.add_argument("--qacc", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--qacc-scales", type=int, default=4)
    ap.add_argument("--json", default=None, help="write the results here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    shared = Path(a.shared) if a.shared else None
    models = [m for m in a.models.split(",") if m]
    variants = [v for v in a.variants.split(",") if v]
    compile_models = set(MODELS) if a.compile_models == "all" else set(a.compile_models.split(","))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, repeats {a.repeats}, warmup {a.warmup}",
          file=sys.stderr)
    fr, mask = _frame()
    res: dict[str, Any] = {"torch": torch.__version__, "threads": torch.get_num_threads(),
                           "loadavg_start": os.getloadavg()[0], "frame": fr.name,
                           "hand_px": int(mask.sum()), "segmenter_classical_ms": _segmenter_ms(fr, a.repeats),
                           "models": {}}
    found = find_patch(shared, a.patch) if ("grconvnet-real" in models or a.qacc) else None
    res["patch"] = None if found is None else found[1]
    if found is not None:
        from maqp.patch import sha256_file

        pf = Path(found[1])
        pf = pf if pf.suffix == ".safetensors" else pf / "patch.safetensors"
        root = Path(__file__).resolve().parents[1]
        pf = pf if pf.is_absolute() else root / pf
        meta = found[0].meta
        res["patch_meta"] = {"sha256": sha256_file(pf) if pf.is_file() else None, "step": meta.get("step"),
                             "epoch": meta.get("epoch"), "complete": meta.get("complete")}
    for name in models:
        try:
            model, src = _load_model(name, shared)
        except FileNotFoundError as e:
            print(f"skip {name}: {e}", file=sys.stderr)
            continue
        rows: dict[str, Any] = {"weights": src, "input_size": int(model.config.input_size),
                                "params": sum(p.numel() for p in model.parameters())}
        for variant in variants:
            if variant == "compile" and name not in compile_models:
                continue
            patch = found[0] if (found is not None and name == "grconvnet-real") else None
            try:
                rows[variant] = bench_variant(model, variant, fr, mask, patch, a.repeats, a.warmup)
            except Exception as e:  # noqa: BLE001 - report and go on (e.g. no compiler for inductor)
                rows[variant] = {"error": f"{type(e).__name__}: {e}"[:300]}
            r = rows[variant]
            if "error" in r:
                print(f"{name:15s} {variant:13s} ERROR {r['error']}", file=sys.stderr)
            else:
                print(f"{name:15s} {variant:13s} total {r['total_ms']:7.1f} ms  adapt-stage {r['adaptation_ms']:7.1f}"
                      f"  fbf {r['fbf_ms']:7.1f}  ratio {r['ratio']:.3f} (best-of {r['ratio_min']:.3f})", file=sys.stderr)
        res["models"][name] = rows
        if name == "grconvnet-real" and a.qacc:
            if found is None or shared is None:
                res["qacc"] = "not measured: no patch trained for the real GR-ConvNet was found"
            else:
                res["qacc"] = qacc_variants(model, found[0], shared, variants, a.qacc_scales)
                print("Q-ACC", json.dumps(res["qacc"]), file=sys.stderr)
    res["loadavg_end"] = os.getloadavg()[0]
    print(markdown(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def markdown(res: dict[str, Any]) -> str:
    cols = ["segment", "preprocess", "forward_clean", "patch", "adapt", "forward", "postprocess", "total"]
    lines = ["| network | variant | " + " | ".join(cols) + " | adapt stage | f+b+f | ratio | best-of ratio |",
             "|---|---|" + "---|" * (len(cols) + 4)]
    for name, rows in res["models"].items():
        for variant, r in rows.items():
            if not isinstance(r, dict):
                continue
            if "error" in r:
                lines.append(f"| {name} | {variant} | " + " | ".join("" for _ in cols) + f" | error: {r['error'][:80]} | | | |")
                continue
            vals = [f"{r.get(c + '_ms', float('nan')):.1f}" for c in cols]
            lines.append(f"| {name} | {variant} | " + " | ".join(vals) +
                         f" | {r['adaptation_ms']:.1f} | {r['fbf_ms']:.1f} | {r['ratio']:.3f} | {r['ratio_min']:.3f} |")
    q = res.get("qacc")
    if isinstance(q, dict):
        lines += ["", f"Q-ACC (patch {res.get('patch')}, {q['n_images']} Cornell test images, "
                      f"{q['n_placements']} placements):", "", "| variant | Q-ACC AQP | Q-ACC GLMBS | mean ρ |",
                  "|---|---|---|---|"]
        for k, v in q.items():
            if isinstance(v, dict):
                lines.append(f"| {k} | {100 * v['qacc_aqp']:.1f} % | {100 * v['qacc_glmbs']:.1f} % | "
                             f"{v['rho_mean']:.3f} |")
    elif q:
        lines += ["", f"Q-ACC: {q}"]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
