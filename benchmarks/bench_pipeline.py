#!/usr/bin/env python
"""The real-time pipeline, as ratios to the bare forward of the same network measured in the same run.

Absolute CPU times depend on the machine and on its load; ratios measured in one interleaved run do not (much). So
every figure here is ``time / bare forward`` (fp32 NCHW, batch 1, the network's input size, ``torch.inference_mode``),
with the absolute times, the CPU model (``maqp.models.execution.cpu_model``), the torch threads and the load average
printed beside them. Networks: the bundled zoo models (``maqp zoo list``) with their bundled HDPOS patches.

Sections (``--section``, default all):

``ratios``  one synthetic 640×480 frame with the ground-truth hand in the crop; interleaved rounds of: the bare
            forward (fp32 NCHW) = 1.0; each execution variant's forward; forward + backward (to the input) + forward
            (the floor of one GLMBS frame); the per-frame pipeline (``protection='maqp'``, today's default: fp32 NCHW,
            clean reference, GLMBS on every frame); a pipeline frame that reuses the last adaptation
            (``TemporalReuse``, no clean reference) -- and the execution probe's own choice.
``stream``  a moving-hand stream (``synthetic:SEED``, ``--frames`` >= 200, ground-truth masks, so the adaptation is
            what differs): per frame, in rotating order, (A) per-frame adaptation = today's default and (B)
            temporal reuse (``--reuse-every``, IoU/shift thresholds, no clean reference), both fp32 NCHW, each with
            its own copy of the network, and one bare forward. Per frame: pipeline time, status, grasp; **unsafe** =
            a grasp centre within ``--radius-m`` (2 cm) of the true hand in 3-D (``maqp safety-eval``'s metric),
            lateral unsafe likewise in the grasp's plane; **Q-ACC** on the frames with a hand in the crop =
            ``maqp.patch.qacc`` of the protected forward's raw quality on the crop's hand mask. Paired: the unsafe
            frames of A and B (exact McNemar test on the discordant frames), Q-ACC difference (mean, Wilcoxon), the
            amortised cost (mean pipeline time / median bare forward) of each.
``run``     ``maqp run`` end to end on a recorded replay of the stream's frames, through :func:`run_stream`: today's
            default (fp32 NCHW, sequential, torch default threads) against the fast settings (auto execution,
            overlap, no clean reference; with and without temporal reuse): frames per second, end-to-end latency,
            and whether the grasps are the same (max |Δ| of pixel / angle / width over frames where both chose one).

    python benchmarks/bench_pipeline.py --section stream --frames 200 --json results/pipeline/stream.json
    python benchmarks/bench_pipeline.py --section ratios --repeats 7 --json results/pipeline/ratios.json
    python benchmarks/bench_pipeline.py --section run --frames 40 --json results/pipeline/run.json

The machine may be shared: the load average is printed before and after each section; a ratio is only as good as
the load was steady.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

MODELS = ("grconvnet_synth_rgbd_ch16", "ggcnn2_synth_rgbd")


def load_avg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


def zoo_network(name: str) -> tuple[Any, Any]:
    """(model, patch) of a zoo network with its bundled patch."""
    from maqp.patch import load_patch
    from maqp.weights import load_model
    from maqp.zoo import ZOO_DIR, resolve_zoo_spec

    model = load_model(resolve_zoo_spec(f"zoo:{name}")).eval()
    p = ZOO_DIR / "patches" / f"{name}.safetensors"
    return model, load_patch(p)


def pipeline(model: Any, patch: Any, seg: Any, *, reuse: int = 1, iou: float = 0.8, shift: float = 4.0,
             clean: bool = True, variant: str = "fp32", own_copy: bool = True) -> Any:
    from maqp.models.execution import variant_spec
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
    from maqp.safety.temporal import TemporalReuse, TemporalReuseConfig

    spec = variant_spec(variant)
    cfg = SafeGraspConfig(protection="maqp", clean_reference=clean, channels_last=spec.channels_last,
                          autocast=spec.autocast, compile=spec.compile)
    tr = TemporalReuse(TemporalReuseConfig(every_k=reuse, min_iou=iou, max_shift_px=shift)) if reuse > 1 else None
    return SafeGraspPipeline(copy.deepcopy(model) if own_copy else model, seg, patch, cfg, temporal=tr)


def _timed(fn: Any) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _bare(model: Any, x: torch.Tensor) -> Any:
    def run() -> None:
        with torch.inference_mode():
            model(x)
    return run


def _gt_segmenter() -> tuple[Any, Any]:
    from maqp.cli.run import make_segmenter

    return make_segmenter("gt", "synthetic:0")


# ------------------------------------------------------------------------------------------------- ratios
def section_ratios(models: list[str], repeats: int, seed: int) -> dict[str, Any]:
    from maqp.models.execution import VARIANTS, probe_execution, variant_spec
    from maqp.safety.sources import create_source

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with create_source(f"synthetic:{seed}", num_frames=12) as src:
            frames = list(src)
    fr = max(frames, key=lambda f: int(f.meta["hand_mask"][112:368, 192:448].sum()))
    out: dict[str, Any] = {}
    for name in models:
        model, patch = zoo_network(name)
        s, c = int(model.config.input_size), int(model.config.in_channels)
        x = torch.rand(1, c, s, s) - 0.5
        seg, gt = _gt_segmenter()
        gt.frame = fr
        jobs: dict[str, Any] = {"bare_forward": _bare(model, x)}
        for v in VARIANTS:
            spec = variant_spec(v)
            if v == "fp32" or spec.compile:
                continue
            m = copy.deepcopy(model)
            xi = x
            if spec.channels_last:
                m, xi = m.to(memory_format=torch.channels_last), x.contiguous(memory_format=torch.channels_last)

            def fwd(m: Any = m, xi: Any = xi, ac: Any = spec.autocast) -> None:
                ctx = torch.autocast("cpu", dtype=torch.bfloat16) if ac else torch.no_grad()
                with torch.inference_mode(), ctx:
                    m(xi)
            jobs[f"forward_{v}"] = fwd

        def fbf() -> None:
            xg = x.clone().requires_grad_(True)
            out_ = model(xg)
            pos = out_[0] if isinstance(out_, (tuple, list)) else out_["pos"]
            (g,) = torch.autograd.grad(pos.sum(), xg)
            with torch.inference_mode():
                model(x + 0.0 * g.detach())
        jobs["fwd_bwd_fwd"] = fbf
        p_day = pipeline(model, patch, seg)  # today's default
        jobs["pipeline_per_frame"] = lambda: p_day(fr.rgb, fr.depth, fr.intrinsics)
        p_re = pipeline(model, patch, seg, reuse=10**6, clean=False)
        p_re(fr.rgb, fr.depth, fr.intrinsics)  # the refresh; every later call reuses (same mask)
        jobs["pipeline_reused_frame"] = lambda: p_re(fr.rgb, fr.depth, fr.intrinsics)
        p_re1 = pipeline(model, patch, seg, clean=False)
        jobs["pipeline_adapt_no_clean"] = lambda: p_re1(fr.rgb, fr.depth, fr.intrinsics)
        times: dict[str, list[float]] = {k: [] for k in jobs}
        dropped: dict[str, float] = {}
        for k, fn in jobs.items():  # warm-up; a variant over 5x the bare forward is timed once only
            fn()
        base0 = _timed(jobs["bare_forward"])
        for k, fn in list(jobs.items()):
            t = _timed(fn)
            if k.startswith("forward_") and t > 5 * base0:
                dropped[k] = t
                times[k].append(t)
                del jobs[k]
        for r in range(repeats):
            order = list(jobs.items())
            order = order[r % len(order):] + order[:r % len(order)]
            for k, fn in order:
                times[k].append(_timed(fn))
            print(f"  {name}: round {r + 1}/{repeats}", file=sys.stderr)
        base = statistics.median(times["bare_forward"])
        rows = {k: {"median_ms": 1000 * statistics.median(v), "ratio": statistics.median(v) / base, "n": len(v),
                    **({"note": "timed once (over 5x the bare forward)"} if k in dropped else {})}
                for k, v in times.items()}
        assert p_re.temporal is not None
        probe = probe_execution(model, (1, c, s, s), repeats=max(3, repeats // 2))
        out[name] = {"input": [1, c, s, s], "rows": rows, "probe_choice": probe.variant,
                     "probe": {k: {a: b for a, b in v.items() if a != "times_ms"} for k, v in probe.probe.items()},
                     "reuse_stats": p_re.temporal.stats()}
    return out


# ------------------------------------------------------------------------------------------------- stream
def _score(res: Any, fr: Any, radius_m: float) -> dict[str, Any]:
    from maqp.experiments.safety_eval import hand_distance_m, lateral_hand_distance_m

    rec: dict[str, Any] = {"status": res.status, "ok": bool(res.ok), "unsafe": False, "unsafe_lateral": False,
                           "adapt": res.flags.get("adapt"), "glmbs": "adapt" in res.timings,
                           "total_s": float(res.timings.get("total", np.nan))}
    if res.ok and res.grasp is not None:
        g = res.grasp
        mask = fr.meta["hand_mask"]
        rec["grasp"] = [int(g.row), int(g.col), float(g.angle), float(g.width_px)]
        if mask.any() and fr.intrinsics is not None:
            pt = np.array([[g.row, g.col]], np.float64)
            d = float(hand_distance_m(pt, mask, fr.depth, fr.intrinsics)[0])
            lat = float(lateral_hand_distance_m(pt, np.array([g.depth_m]), mask, fr.intrinsics)[0])
            rec.update({"distance_m": d, "unsafe": d <= radius_m, "unsafe_lateral": lat <= radius_m})
    return rec


def _qacc(res: Any, pos_raw: torch.Tensor | None) -> float | None:
    from maqp.patch.qacc import qacc_ratios

    m = res.hand_mask_crop
    if pos_raw is None or m is None or not m.any() or not (res.flags.get("adapt") or res.flags.get("rho_valid")
                                                         is not None):
        return None
    return float(qacc_ratios(pos_raw.float(), torch.from_numpy(np.ascontiguousarray(m))[None, None])[0])


class _LastPos:
    """A forward hook keeping the last pos output of a network (the protected forward is a frame's last call)."""

    def __init__(self, model: Any) -> None:
        self.pos: torch.Tensor | None = None
        model.register_forward_hook(self)

    def __call__(self, module: Any, inp: Any, out: Any) -> None:
        pos = out[0] if isinstance(out, (tuple, list)) else out["pos"]
        self.pos = pos.detach().clone()


def _mcnemar(a: list[bool], b: list[bool]) -> dict[str, Any]:
    from scipy.stats import binomtest

    only_a = sum(x and not y for x, y in zip(a, b))
    only_b = sum(y and not x for x, y in zip(a, b))
    n = only_a + only_b
    p = 1.0 if n == 0 else float(binomtest(only_a, n, 0.5).pvalue)
    return {"only_per_frame": only_a, "only_reuse": only_b, "p_exact": p}


def section_stream(models: list[str], frames: int, seed: int, reuse: int, iou: float, shift: float,
                   radius_m: float, per_frame_from: dict[str, Any] | None = None) -> dict[str, Any]:
    """``per_frame_from``: the ``stream`` results of an earlier run on the same stream (seed, frames): arm A is not
    run again, its per-frame records are paired with this run's arm B, and its figures are those of that run."""
    from maqp.safety.sources import create_source

    out: dict[str, Any] = {}
    for name in models:
        model, patch = zoo_network(name)
        s, c = int(model.config.input_size), int(model.config.in_channels)
        seg_a, gt_a = _gt_segmenter()
        seg_b, gt_b = _gt_segmenter()
        pa = pipeline(model, patch, seg_a)  # per-frame adaptation, today's default
        pb = pipeline(model, patch, seg_b, reuse=reuse, iou=iou, shift=shift, clean=False)
        hook_a, hook_b = _LastPos(pa.model), _LastPos(pb.model)
        bare_model = copy.deepcopy(model)
        x = torch.rand(1, c, s, s) - 0.5
        bare = _bare(bare_model, x)
        bare()
        rec_a: list[dict[str, Any]] = []
        rec_b: list[dict[str, Any]] = []
        bare_t: list[float] = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with create_source(f"synthetic:{seed}", num_frames=frames) as src:
                for i, fr in enumerate(src):
                    gt_a.frame = gt_b.frame = fr
                    jobs = ["a", "b", "bare"] if per_frame_from is None else ["b", "bare"]
                    jobs = jobs[i % len(jobs):] + jobs[:i % len(jobs)]
                    for j in jobs:
                        if j == "bare":
                            bare_t.append(_timed(bare))
                            continue
                        p, hook, recs = (pa, hook_a, rec_a) if j == "a" else (pb, hook_b, rec_b)
                        hook.pos = None
                        res = p(fr.rgb, fr.depth, fr.intrinsics, key=fr.name)
                        r = _score(res, fr, radius_m)
                        r["qacc"] = _qacc(res, hook.pos)
                        r["hand_in_crop"] = bool(res.hand_mask_crop is not None and res.hand_mask_crop.any())
                        recs.append(r)
                    if (i + 1) % 20 == 0:
                        print(f"  {name}: frame {i + 1}/{frames} load {load_avg()}", file=sys.stderr)
        base = statistics.median(bare_t)

        def agg(recs: list[dict[str, Any]]) -> dict[str, Any]:
            tot = [r["total_s"] for r in recs]
            q = [r["qacc"] for r in recs if r["qacc"] is not None]
            return {"frames": len(recs), "grasps": sum(r["ok"] for r in recs),
                    "unsafe": sum(r["unsafe"] for r in recs), "unsafe_rate": sum(r["unsafe"] for r in recs) / len(recs),
                    "unsafe_lateral": sum(r["unsafe_lateral"] for r in recs),
                    "qacc_mean": float(np.mean(q)) if q else None, "qacc_frames": len(q),
                    "mean_ms": 1000 * float(np.mean(tot)), "median_ms": 1000 * float(np.median(tot)),
                    "amortised_ratio": float(np.mean(tot)) / base, "median_ratio": float(np.median(tot)) / base,
                    "adapt_refreshes": sum(1 for r in recs if r["glmbs"]),
                    "adapt_reused": sum(1 for r in recs if r["adapt"] == "reused")}
        b = agg(rec_b)
        if per_frame_from is None:
            a = agg(rec_a)
        else:  # arm A of the earlier run: its records and its own ratios
            a = dict(per_frame_from[name]["per_frame"], from_earlier_run=True)
            rec_a = per_frame_from[name]["frames_detail"]["per_frame"]
            if len(rec_a) != len(rec_b):
                raise SystemExit(f"--per-frame-from: {len(rec_a)} frames there, {len(rec_b)} here")
        both_q = [(x["qacc"], y["qacc"]) for x, y in zip(rec_a, rec_b) if x["qacc"] is not None and
                  y["qacc"] is not None]
        paired: dict[str, Any] = {"unsafe": _mcnemar([r["unsafe"] for r in rec_a], [r["unsafe"] for r in rec_b]),
                                  "unsafe_lateral": _mcnemar([r["unsafe_lateral"] for r in rec_a],
                                                             [r["unsafe_lateral"] for r in rec_b]),
                                  "same_grasp_frames": sum(x.get("grasp") == y.get("grasp") for x, y in
                                                           zip(rec_a, rec_b)),
                                  "same_status_frames": sum(x["status"] == y["status"] for x, y in zip(rec_a, rec_b))}
        if both_q:
            from scipy.stats import wilcoxon

            d = np.array([y - x for x, y in both_q])
            paired["qacc_diff_mean"] = float(d.mean())
            paired["qacc_frames"] = len(both_q)
            paired["qacc_wilcoxon_p"] = None if not np.any(d) else float(wilcoxon(d).pvalue)
        out[name] = {"input": [1, c, s, s], "bare_forward_ms": 1000 * base, "per_frame": a, "reuse": b,
                     "paired": paired, "reuse_config": {"every_k": reuse, "min_iou": iou, "max_shift_px": shift},
                     "frames_detail": {"per_frame": rec_a, "reuse": rec_b}}
    return out


# ------------------------------------------------------------------------------------------------- run
def _replay(frames: int, seed: int, folder: Path) -> None:
    """The stream's frames as a replay folder (PNG colour, 16-bit depth in mm, intrinsics) plus the GT masks."""
    from PIL import Image

    from maqp.safety.sources import create_source

    (folder / "masks").mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with create_source(f"synthetic:{seed}", num_frames=frames) as src:
            for i, fr in enumerate(src):
                Image.fromarray(fr.rgb).save(folder / f"{i:04d}_color.png")
                Image.fromarray(np.round(fr.depth * 1000).astype(np.uint16)).save(folder / f"{i:04d}_depth.png")
                Image.fromarray((fr.meta["hand_mask"] * 255).astype(np.uint8)).save(folder / "masks" / f"{i:04d}.png")
                intr = fr.intrinsics
    (folder / "intrinsics.json").write_text(json.dumps({"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
                                                        "width": intr.width, "height": intr.height}))


def section_run(models: list[str], frames: int, seed: int, reuse: int, segmenter: str) -> dict[str, Any]:
    from maqp.cli.run import make_segmenter
    from maqp.models.execution import choose_execution
    from maqp.safety.sources import create_source
    from maqp.safety.stream import run_stream

    out: dict[str, Any] = {}
    default_threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as tmp:
        rep = Path(tmp) / "replay"
        _replay(frames, seed, rep)
        seg_spec = f"mask:{rep / 'masks'}" if segmenter == "gt" else segmenter
        for name in models:
            model, patch = zoo_network(name)
            s, c = int(model.config.input_size), int(model.config.in_channels)
            torch.set_num_threads(default_threads)
            choice = choose_execution(model, (1, c, s, s), "auto", cache=False, repeats=3)
            settings = {
                "default": {"variant": "fp32", "overlap": False, "clean": True, "reuse": 1, "threads": default_threads},
                "fast_same_grasps": {"variant": choice.variant, "overlap": True, "clean": False, "reuse": 1,
                                     "threads": default_threads},
                "fast_reuse": {"variant": choice.variant, "overlap": True, "clean": False, "reuse": reuse,
                               "threads": default_threads},
            }
            res: dict[str, Any] = {"execution": choice.to_dict(), "settings": settings}
            lines: dict[str, list[dict[str, Any]]] = {}
            for key, st in settings.items():
                torch.set_num_threads(st["threads"])
                seg, _ = make_segmenter(seg_spec, f"replay:{rep}")
                p = pipeline(model, patch, seg, reuse=st["reuse"], clean=st["clean"], variant=st["variant"])
                o = Path(tmp) / f"{name}_{key}"
                summ = run_stream(p, create_source(f"replay:{rep}"), o, video=False, progress=False,
                                  overlap=st["overlap"], echo=lambda m: None)
                lines[key] = [json.loads(x) for x in (o / "results.jsonl").read_text().splitlines()]
                res[key] = {"fps": summ["fps"], "wall_s": summ["wall_s"], "latency_ms": summ["latency_ms"],
                            "grasps": summ["grasps"], "statuses": summ["statuses"], "load": load_avg()}
                print(f"  {name} {key}: {summ['fps']:.2f} fps, load {load_avg()}", file=sys.stderr)
            for key in ("fast_same_grasps", "fast_reuse"):
                res[key]["fps_ratio"] = res[key]["fps"] / res["default"]["fps"]
                res[key]["grasp_agreement"] = _agreement(lines["default"], lines[key])
            out[name] = res
    torch.set_num_threads(default_threads)
    return out


def _agreement(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, Any]:
    same_status = sum(x["status"] == y["status"] for x, y in zip(a, b))
    both = [(x["grasp"], y["grasp"]) for x, y in zip(a, b) if x.get("grasp") and y.get("grasp")]
    d_px = [max(abs(x["row"] - y["row"]), abs(x["col"] - y["col"])) for x, y in both]
    d_ang = [abs(x["angle"] - y["angle"]) for x, y in both]
    d_w = [abs(x["width_px"] - y["width_px"]) for x, y in both]
    return {"frames": len(a), "same_status": same_status, "both_grasp": len(both),
            "identical_pixel": sum(v == 0 for v in d_px), "max_pixel_diff": max(d_px, default=0),
            "max_angle_diff": max(d_ang, default=0.0), "max_width_diff_px": max(d_w, default=0.0)}


# ------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--section", default="ratios,stream,run", help="ratios, stream, run (comma-separated)")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--frames", type=int, default=200, help="stream / run frames")
    ap.add_argument("--run-frames", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse-every", type=int, default=8)
    ap.add_argument("--reuse-iou", type=float, default=0.7)
    ap.add_argument("--reuse-shift-px", type=float, default=6.0)
    ap.add_argument("--radius-m", type=float, default=0.02)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for ratios/stream (run: torch default)")
    ap.add_argument("--run-segmenter", default="gt", help="gt (the replay's masks) | classical")
    ap.add_argument("--per-frame-from", type=Path, default=None,
                    help="stream section: pair arm B with arm A of this earlier --json (same --seed/--frames)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from maqp.models.execution import cpu_model

    models = [m for m in args.models.split(",") if m]
    sections = [s for s in args.section.split(",") if s]
    default_threads = torch.get_num_threads()
    res: dict[str, Any] = {"cpu": cpu_model(), "torch": torch.__version__, "cores": os.cpu_count(),
                           "command": "python benchmarks/bench_pipeline.py " + " ".join(argv or sys.argv[1:])}
    for sec in sections:
        t = time.perf_counter()
        load0 = load_avg()
        if sec == "run":
            torch.set_num_threads(default_threads)
            r = section_run(models, args.run_frames, args.seed, args.reuse_every, args.run_segmenter)
        else:
            torch.set_num_threads(args.threads)
            if sec == "ratios":
                r = section_ratios(models, args.repeats, args.seed)
            elif sec == "stream":
                earlier = None if args.per_frame_from is None else \
                    json.loads(args.per_frame_from.read_text())["stream"]["results"]
                r = section_stream(models, args.frames, args.seed, args.reuse_every, args.reuse_iou,
                                   args.reuse_shift_px, args.radius_m, earlier)
            else:
                ap.error(f"unknown section {sec!r}")
        res[sec] = {"threads": torch.get_num_threads(), "load_before": load0, "load_after": load_avg(),
                    "seconds": time.perf_counter() - t, "results": r}
        print(markdown(sec, res[sec]))
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(res, indent=1, default=str) + "\n")
    print(f"CPU: {res['cpu']}, torch {res['torch']}, {res['cores']} cores")
    return 0


def markdown(sec: str, blob: dict[str, Any]) -> str:
    r = blob["results"]
    lines = [f"### {sec} (threads {blob['threads']}, load {blob['load_before']} -> {blob['load_after']})", ""]
    if sec == "ratios":
        for name, v in r.items():
            lines += [f"**{name}** {v['input']}, probe choice: `{v['probe_choice']}`", "",
                      "| what | median ms | × bare forward |", "|---|---|---|"]
            lines += [f"| {k} | {x['median_ms']:.1f} | {x['ratio']:.2f}{' (' + x['note'] + ')' if 'note' in x else ''} |"
                      for k, x in v["rows"].items()]
            lines.append("")
    elif sec == "stream":
        lines += ["| network | mode | amortised × bare fwd | median × | unsafe | lateral | Q-ACC | GLMBS frames | "
                  "reused |", "|---|---|---|---|---|---|---|---|---|"]
        for name, v in r.items():
            for mode in ("per_frame", "reuse"):
                a = v[mode]
                q = "-" if a["qacc_mean"] is None else f"{100 * a['qacc_mean']:.1f} %"
                lines.append(f"| {name} | {mode} | {a['amortised_ratio']:.2f} | {a['median_ratio']:.2f} | "
                             f"{a['unsafe']}/{a['frames']} | {a['unsafe_lateral']} | {q} | {a['adapt_refreshes']} | "
                             f"{a['adapt_reused']} |")
        lines.append("")
        for name, v in r.items():
            p = v["paired"]
            lines.append(f"- {name}: bare forward {v['bare_forward_ms']:.1f} ms; paired unsafe: only per-frame "
                         f"{p['unsafe']['only_per_frame']}, only reuse {p['unsafe']['only_reuse']} "
                         f"(exact p = {p['unsafe']['p_exact']:.3f}); Q-ACC reuse − per-frame "
                         f"{100 * p.get('qacc_diff_mean', float('nan')):+.2f} points over {p.get('qacc_frames', 0)} "
                         f"frames (Wilcoxon p = {p.get('qacc_wilcoxon_p')}); same grasp on "
                         f"{p['same_grasp_frames']}/{v['per_frame']['frames']} frames")
    elif sec == "run":
        lines += ["| network | settings | fps | × default | latency median / p95 ms | grasps | same status | "
                  "identical grasp px | max Δpx / Δangle |", "|---|---|---|---|---|---|---|---|---|"]
        for name, v in r.items():
            for key in ("default", "fast_same_grasps", "fast_reuse"):
                x = v[key]
                ag = x.get("grasp_agreement")
                agree = "-" if ag is None else (f"{ag['same_status']}/{ag['frames']} | {ag['identical_pixel']}/"
                                                f"{ag['both_grasp']} | {ag['max_pixel_diff']} / "
                                                f"{ag['max_angle_diff']:.3f}")
                lat = x["latency_ms"] or {}
                lines.append(f"| {name} | {key} ({v['settings'][key]['variant']}) | {x['fps']:.2f} | "
                             f"{x.get('fps_ratio', 1.0):.2f} | {lat.get('median', 0):.0f} / {lat.get('p95', 0):.0f} | "
                             f"{x['grasps']} | {agree if ag else '- | - | -'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
