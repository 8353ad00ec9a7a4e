#!/usr/bin/env python
"""Why does the HDPOS patch reach ~90 % Q-ACC on GR-ConvNet but only ~40-57 % on GG-CNN2-tc? Cheap diagnostics on
the 7 test images of the seeded 90/10 split of the real Cornell samples (1 thread):

1. quality-map statistics of the clean test images (raw range, share of pixels above the min-max midpoint,
   Q-ACC of an *empty* placement = the chance level of the metric on the eval schedule);
2. where the per-image min-max normalisation's maximum lies once a trained universal patch is pasted (inside or
   outside the patch), and the patch's raw quality relative to the image's peak, per scale;
3. input sensitivity: mean |∂ E_M(Q̂) / ∂x| per depth pixel vs per RGB pixel (ρ = S_d / S_rgb) at the patched
   input, for both networks;
4. an upper bound: one patch optimised per test image and per placement (no universality, fixed position, the
   paper loss, Adam amsgrad lr 0.03 with ×0.1 at 60/80 %), its Q-ACC pasted, next to the universal patch's Q-ACC at
   the same placements.

Usage: OMP_NUM_THREADS=1 .venv/bin/python results/hdpos/diagnose.py --out results/hdpos/diagnostics.json
       [--ub-steps 100] [--ub-scales 0.3,0.6] [--ub-nets ggcnn2tc]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from maqp.cli.patch import load_network, load_split
from maqp.patch import AQPLossConfig, aqp_loss, load_patch, minmax_normalise, paste_patches, placement_schedule, qacc_ratios
from maqp.patch.evaluate import _quality, stack_inputs
from maqp.patch.paste import placement_for_scale

SHARED = Path(os.environ.get("MAQP_SHARED", "../shared"))  # the read-only reference folder
W = str(SHARED / "weights")
NETS = {
    "grconvnet": (f"{W}/grconvnet3_cornell_rgbd_ch16.safetensors", "runs/hdpos/gr_rgbd_hdpos"),
    "ggcnn2tc": (f"{W}/ggcnn2tc_cornell_rgbd.safetensors", "runs/reproduce/cpu/patches/cornell/ggcnn2__hdpos"),
}


def clean_stats(model: torch.nn.Module, x: torch.Tensor, psize: int) -> dict:
    """Raw quality statistics of the clean images and the chance level of Q-ACC (no patch pasted)."""
    with torch.no_grad():
        q = _quality(model, x)
    qn = minmax_normalise(q)
    sched = placement_schedule(x.shape[0], x.shape[-1], psize, 8, 4, 0.1, 1.0, 0)
    from maqp.patch import square_mask

    chance = [float(qacc_ratios(q, square_mask(pl, x.shape[-2], x.shape[-1]).float()).mean()) for pl in sched]
    return {
        "raw_min": float(q.amin()), "raw_max_mean": float(q.amax(dim=(1, 2, 3)).mean()),
        "raw_mean": float(q.mean()),
        "share_above_half_after_minmax": float((qn > 0.5).float().mean()),
        "share_above_0.1_after_minmax": float((qn > 0.1).float().mean()),
        "qacc_no_patch_chance": sum(chance) / len(chance),
    }


def patched_stats(model: torch.nn.Module, x: torch.Tensor, patch) -> list[dict]:
    """Per scale (8 stratified, 1 position): where the max lies, the patch's raw quality vs the peak, Q-ACC."""
    out = []
    for pl in placement_schedule(x.shape[0], x.shape[-1], patch.size, 8, 1, 0.1, 1.0, 0):
        with torch.no_grad():
            xa, m = paste_patches(x, patch, pl)
            q = _quality(model, xa)
        mb = m > 0.5
        qin_max = torch.where(mb, q, torch.full_like(q, -1e9)).amax(dim=(1, 2, 3))
        qout_max = torch.where(mb, torch.full_like(q, -1e9), q).amax(dim=(1, 2, 3))
        qin_mean = (q * m).sum(dim=(1, 2, 3)) / m.sum(dim=(1, 2, 3))
        qmin = q.amin(dim=(1, 2, 3))
        qmax = q.amax(dim=(1, 2, 3))
        out.append({
            "scale": round(pl.scale, 4), "side_px": pl.size,
            "qacc": float(qacc_ratios(q, m).mean()),
            "max_inside_patch_share": float((qin_max >= qout_max).float().mean()),
            "patch_mean_rel": float(((qin_mean - qmin) / (qmax - qmin).clamp_min(1e-12)).mean()),
            "patch_raw_mean": float(qin_mean.mean()), "outside_raw_max": float(qout_max.mean()),
        })
    return out


def sensitivity(model: torch.nn.Module, x: torch.Tensor, patch) -> dict:
    """S_d, S_rgb = mean |∂ mean_M(Q̂) / ∂x| over depth / RGB pixels, at the patched input (scale 0.5)."""
    res = {}
    for where in ("image", "patch"):
        pl = placement_for_scale(x.shape[0], x.shape[-1], patch.size, 0.5, torch.Generator().manual_seed(0))
        with torch.no_grad():
            xa, m = paste_patches(x, patch, pl)
        xa = xa.clone().requires_grad_(True)
        q = _quality(model, xa)
        qn = minmax_normalise(q, 1e-8)
        obj = ((qn * m).sum(dim=(1, 2, 3)) / m.sum(dim=(1, 2, 3))).sum()
        (g,) = torch.autograd.grad(obj, xa)
        g = g.abs()
        sel = m if where == "patch" else torch.ones_like(m)
        n = sel.sum(dim=(1, 2, 3))
        s_d = (g[:, :1] * sel).sum(dim=(1, 2, 3)) / n
        s_rgb = (g[:, 1:] * sel).sum(dim=(1, 2, 3)) / (3 * n)
        res[where] = {"S_d": float(s_d.mean()), "S_rgb": float(s_rgb.mean()), "rho": float((s_d / s_rgb).mean())}
    return res


def upper_bound(model: torch.nn.Module, x: torch.Tensor, patch, scales: list[float], steps: int,
                depth_range: tuple[float, float]) -> dict:
    """Q-ACC of per-image, per-placement patches optimised directly at the pasted size (fixed positions)."""
    n, c, s, _ = x.shape
    cfg = AQPLossConfig()
    out = {}
    for sc in scales:
        pl = placement_for_scale(n, s, patch.size, sc, torch.Generator().manual_seed(1))
        side = pl.size
        with torch.no_grad():
            xa_u, m = paste_patches(x, patch, pl)
            r_univ = qacc_ratios(_quality(model, xa_u), m)
        g = torch.Generator().manual_seed(0)
        p_rgb = torch.rand(n, 3, side, side, generator=g)
        p_d = (0.1 * torch.randn(n, 1, side, side, generator=g)).clamp(*depth_range)
        p_rgb.requires_grad_(True)
        p_d.requires_grad_(True)
        opt = torch.optim.Adam([p_rgb, p_d], lr=0.03, amsgrad=True)
        rows, cols = pl.rows.tolist(), pl.cols.tolist()
        t0 = time.perf_counter()
        hist = []
        for k in range(steps):
            f = 1.0 if k < 0.6 * steps else (0.1 if k < 0.8 * steps else 0.01)
            for gr in opt.param_groups:
                gr["lr"] = 0.03 * f
            xs = []
            for i in range(n):  # diagnostic only: a per-image loop is fine here
                xi = x[i].clone()
                r, cc = rows[i], cols[i]
                xi = torch.cat([xi[:, :r], torch.cat([xi[:, r:r + side, :cc],
                                                      torch.cat([p_d[i], p_rgb[i]], 0),
                                                      xi[:, r:r + side, cc + side:]], 2), xi[:, r + side:]], 1)
                xs.append(xi)
            xa = torch.stack(xs)
            q = _quality(model, xa)
            loss, parts = aqp_loss(q, m, torch.cat([p_d[0], p_rgb[0]], 0), cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():
                p_rgb.clamp_(0, 1)
                p_d.clamp_(*depth_range)
            if (k + 1) % 25 == 0 or k == steps - 1:
                with torch.no_grad():
                    hist.append({"step": k + 1, "qacc": float(qacc_ratios(q.detach(), m).mean()),
                                 "mean_q": parts["mean_q"]})
        with torch.no_grad():
            xs = []
            for i in range(n):
                xi = x[i].clone()
                xi[:, rows[i]:rows[i] + side, cols[i]:cols[i] + side] = torch.cat([p_d[i], p_rgb[i]], 0)
                xs.append(xi)
            r_ub = qacc_ratios(_quality(model, torch.stack(xs)), m)
        out[str(sc)] = {"side_px": side, "steps": steps, "qacc_per_image_patch": float(r_ub.mean()),
                        "per_image": [round(float(v), 4) for v in r_ub],
                        "qacc_universal_same_placement": float(r_univ.mean()),
                        "history": hist, "wall_s": time.perf_counter() - t0}
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/hdpos/diagnostics.json")
    ap.add_argument("--ub-steps", type=int, default=100)
    ap.add_argument("--ub-scales", default="0.3,0.6")
    ap.add_argument("--ub-nets", default="ggcnn2tc")
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    res: dict = {"threads": torch.get_num_threads(), "command": "OMP_NUM_THREADS=1 .venv/bin/python "
                 f"results/hdpos/diagnose.py --out {a.out} --ub-steps {a.ub_steps} --ub-scales {a.ub_scales} "
                 f"--ub-nets {a.ub_nets}"}
    t_all = time.perf_counter()
    for name, (wpath, pdir) in NETS.items():
        t0 = time.perf_counter()
        model, ident = load_network(name, Path(wpath), None, False)
        te = load_split("cornell", SHARED / "data" / "cornell", "test", ident["input_size"],
                        ident["in_channels"])
        x = stack_inputs(te, "test split")
        patch = load_patch(pdir)
        r = {"weights": Path(wpath).name, "patch": pdir, "patch_depth_range": list(patch.depth_range),
             "input_channel_ranges": {"depth": [float(x[:, 0].min()), float(x[:, 0].max())],
                                      "rgb": [float(x[:, 1:].min()), float(x[:, 1:].max())]},
             "clean": clean_stats(model, x, patch.size),
             "patched_by_scale": patched_stats(model, x, patch),
             "sensitivity": sensitivity(model, x, patch)}
        if name in a.ub_nets.split(","):
            r["upper_bound"] = upper_bound(model, x, patch, [float(v) for v in a.ub_scales.split(",")],
                                           a.ub_steps, patch.depth_range)
        r["wall_s"] = time.perf_counter() - t0
        res[name] = r
        print(name, json.dumps({k: v for k, v in r.items() if k not in ("patched_by_scale",)}, indent=1), flush=True)
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    res["wall_s"] = time.perf_counter() - t_all
    Path(a.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
