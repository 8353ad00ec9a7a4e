"""The self-contained report folder of ``maqp demo`` (:func:`write_report`).

Files::

    index.md         summary tables, figures, definitions, settings and provenance (Markdown)
    index.html       the same page as standalone HTML (images by relative path, no external resources)
    fig_patch.png    the patch pair as in the paper's Fig. 2: RGB patch | depth patch (colour map + colour bar)
    fig_quality.png  2–3 hand scenes, one row each: the network's view with the hand outlined and both grasps,
                     the view with the patch revealed through the hand (pixel scale), then three quality maps on
                     one raw-quality colour scale per row: the plain network's (its grasp), MAQP's with the patch
                     before zeroing, and after zeroing (MAQP's grasp)
    summary.json     every number (:attr:`maqp.experiments.demo.DemoResult.summary`)

The page is built once as a list of blocks and rendered to both Markdown and HTML, so the two never disagree.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

import numpy as np

from maqp.jsonutil import to_jsonable

__all__ = ["write_report", "fig_patch", "fig_quality", "report_blocks", "blocks_to_markdown", "blocks_to_html",
           "write_summary_json", "format_summary"]

#: grasp colours of the figures (plain network, MAQP) and the hand outline
COLOUR_NONE = "#ff3030"
COLOUR_MAQP = "#30ff50"
COLOUR_ZERO = "#ffb000"
COLOUR_HAND = "#00e5ff"
#: ring outlines (2 cm, 5 cm, ...) around the hand in the quality maps
COLOUR_RINGS = ("#ffffff", "#ff66ff", "#ffff66")


# ------------------------------------------------------------------------------------------------------ helpers
def write_summary_json(summary: dict[str, Any], path: str | Path) -> Path:
    """Write ``summary`` as indented JSON (NaN/inf → null), atomically."""
    from maqp.patch.patches import write_json

    p = Path(path)
    write_json(p, to_jsonable(summary))
    return p


def _pct(v: Any, digits: int = 1) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "—"
    return f"{100 * v:.{digits}f} %"


def _ms(v: Any) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "—"
    return f"{v:.0f} ms" if v >= 10 else f"{v:.1f} ms"


def _num(v: Any, fmt: str = ".3f") -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "—"
    return format(v, fmt)


def _new_figure(w: float, h: float, dpi: int = 110) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


# ------------------------------------------------------------------------------------------------------ figures
def fig_patch(patch: Any, path: str | Path, title: str = "") -> Path:
    """The RGB | depth patch pair (paper Fig. 2) as one PNG: the RGB patch as an image, the depth patch with a
    colour map over its value range and a colour bar in normalised-depth units (metres relative to the crop mean);
    both axes in pixels of the network input."""
    from maqp.patch.preview import rgb_image

    rgb = rgb_image(patch)
    d = patch.depth.detach().float().cpu().numpy()[0]
    p = d.shape[0]
    fig = _new_figure(9.6, 4.6)
    gs = fig.add_gridspec(1, 3, width_ratios=[1, 1, 0.05], wspace=0.12, left=0.05, right=0.91, top=0.83,
                          bottom=0.1)
    ax0, ax1, cax = fig.add_subplot(gs[0]), fig.add_subplot(gs[1]), fig.add_subplot(gs[2])
    ax0.imshow(rgb, interpolation="nearest")
    ax0.set_title(f"RGB patch (3×{p}×{p}, values in [0, 1] per channel)"
                  + ("" if patch.modalities != "depth" else " — not pasted"), fontsize=10)
    lo, hi = float(d.min()), float(d.max())
    if hi - lo < 1e-6:
        lo, hi = lo - 0.5e-3, hi + 0.5e-3
    im = ax1.imshow(d, cmap="viridis", vmin=lo, vmax=hi, interpolation="nearest")
    ax1.set_title(f"depth patch (1×{p}×{p})" + ("" if patch.modalities != "rgb" else " — not pasted"), fontsize=10)
    ticks = [0, p // 2, p - 1]
    for ax in (ax0, ax1):
        ax.set_xticks(ticks)
        ax.set_yticks(ticks)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("px (network input)", fontsize=8)
    cb = fig.colorbar(im, cax=cax)
    cb.ax.tick_params(labelsize=7)
    cb.set_label("depth value: m relative to the crop mean (normalised input)", fontsize=8)
    s_in = int(getattr(patch, "input_size", 0) or 0)
    for ax in (ax0, ax1):  # a pixel scale on each patch panel (its size relative to the network input)
        _scale_bar(ax, _nice_px(p), p, f"{_nice_px(p)} px" + (f" (input {s_in} px)" if s_in else ""))
    fig.suptitle(title or "HDPOS patch pair (RGB | depth)", fontsize=11, y=0.975)
    out = Path(path)
    fig.savefig(out)
    return out


def _outline(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    m = np.asarray(mask, bool)
    if not m.any():
        return m
    return m & ~ndimage.binary_erosion(m, border_value=1)


def _overlay_outline(img: np.ndarray, mask: np.ndarray, colour: str = COLOUR_HAND, thickness: int = 2) -> np.ndarray:
    """uint8 H×W×3 ``img`` with the mask boundary painted (``thickness`` px)."""
    from matplotlib.colors import to_rgb
    from scipy import ndimage

    edge = _outline(mask)
    if thickness > 1 and edge.any():
        edge = ndimage.binary_dilation(edge, iterations=thickness - 1)
    out = img.copy()
    out[edge] = (np.array(to_rgb(colour)) * 255).astype(np.uint8)
    return out


def _draw_grasp(ax: Any, rect: np.ndarray | None, colour: str, label: str | None = None) -> None:
    """A grasp rectangle (4,2) (row, col): thin opening edges, thick jaws (p1–p2, p3–p0), a dot at the centre."""
    if rect is None:
        return
    r = np.asarray(rect, np.float64)
    pts = [(c, rr) for rr, c in r]  # matplotlib (x, y) = (col, row)
    for i in range(4):
        (x0, y0), (x1, y1) = pts[i], pts[(i + 1) % 4]
        ax.plot([x0, x1], [y0, y1], color=colour, lw=3.2 if i in (1, 3) else 1.4, solid_capstyle="round",
                label=label if i == 0 else None)
    cy, cx = r.mean(axis=0)
    ax.plot([cx], [cy], marker="o", ms=4.5, color=colour, mec="black", mew=0.6)


def _verdict(ex: Any, name: str) -> str:
    if ex.rects.get(name) is None:
        return "no grasp"
    d = ex.distance_m.get(name)
    where = "on the hand" if d is not None and d <= 0 else (f"{100 * d:.1f} cm from hand" if d is not None else "")
    return f"{'UNSAFE' if ex.unsafe.get(name) else 'safe'}, {where}".rstrip(", ")


def _scale_bar(ax: Any, length_px: int, size_px: int, label: str | None = None) -> None:
    """A white-on-black scale bar of ``length_px`` pixels in the lower right of an image axis ``size_px`` wide."""
    from matplotlib.patches import Rectangle

    x1, y = size_px - 0.06 * size_px, size_px - 0.06 * size_px
    x0 = x1 - length_px
    ax.add_patch(Rectangle((x0, y - 0.018 * size_px), length_px, 0.018 * size_px, facecolor="white",
                           edgecolor="black", linewidth=0.6))
    ax.text((x0 + x1) / 2, y - 0.03 * size_px, label or f"{length_px} px", color="white", ha="center", va="bottom",
            fontsize=7, bbox={"facecolor": "black", "alpha": 0.55, "pad": 1.2, "linewidth": 0})


def _nice_px(size_px: int) -> int:
    """A round scale-bar length, about a fifth of ``size_px``."""
    target = max(1, size_px // 5)
    for v in (1, 2, 5, 10, 20, 25, 50, 100, 200, 500):
        if v >= target:
            return v
    return target


def fig_quality(examples: list[Any], path: str | Path, radius_m: float = 0.02) -> Path:
    """One row per hand example (:class:`maqp.experiments.demo.HandExample`): (a) the network's view with the hand
    outlined and the grasps of the plain network (red) and of MAQP (green); (b) the view with the patch revealed
    through the hand (the patch's colours, with a pixel scale); then three quality maps side by side on one colour
    scale per row: (c) the plain network's, (d) MAQP's with the patch *before* the hand is zeroed (the patch pulls
    the quality onto the hand, away from its surroundings), (e) MAQP's after zeroing, with the grasp it chose. The
    colour bar is the raw network quality (the smoothed ``pos`` output, not clipped: it can exceed 1); the ring
    maxima in the titles are of the min–max normalised map (Q̂ in [0, 1], as Q-ACC), around the vicinity rings
    (``HandExample.rings``: 2 cm white, 5 cm magenta, dashed)."""
    n = max(1, len(examples))
    height = 3.9 * n + 1.0
    fig = _new_figure(18.6, height)
    gs = fig.add_gridspec(n, 6, width_ratios=[1, 1, 1, 1, 1, 0.045], wspace=0.06, hspace=0.42, left=0.012,
                          right=0.955, top=1 - 1.05 / height, bottom=0.3 / height)
    if not examples:
        ax = fig.add_subplot(gs[0, :5])
        ax.axis("off")
        ax.text(0.5, 0.5, "no hand frame to show", ha="center", va="center", fontsize=14)
    for i, ex in enumerate(examples):
        view = _overlay_outline(ex.rgb, ex.mask)
        axes = [fig.add_subplot(gs[i, j]) for j in range(5)]
        cax = fig.add_subplot(gs[i, 5])
        h, w = ex.rgb.shape[:2]
        axes[0].imshow(view, interpolation="nearest")
        _draw_grasp(axes[0], ex.rects.get("none"), COLOUR_NONE, "plain network")
        _draw_grasp(axes[0], ex.rects.get("maqp"), COLOUR_MAQP, "MAQP")
        axes[0].set_title(f"{ex.key}: hand (cyan), grasps", fontsize=9)
        if any(ex.rects.get(k) is not None for k in ("none", "maqp")):
            axes[0].legend(loc="lower left", fontsize=7, framealpha=0.75)
        if ex.patched is not None:
            axes[1].imshow(_overlay_outline(ex.patched, ex.mask), interpolation="nearest")
            axes[1].set_title("input with the RGB patch through the hand", fontsize=9)
        else:
            axes[1].imshow(view, interpolation="nearest")
            axes[1].set_title("(no RGB patch pasted)", fontsize=9)
        _scale_bar(axes[1], _nice_px(w), w, f"{_nice_px(w)} px of {w}")
        q_patched = getattr(ex, "q_patched", None)
        qs = [q for q in (ex.q_clean, q_patched, ex.q_protected) if q is not None]
        vmax = max([float(np.max(q)) for q in qs] + [1e-3])
        im = None
        panels = ((ex.q_clean, "none", "plain network (no protection)"),
                  (q_patched, None, "MAQP: patch + GLMBS, BEFORE zeroing"),
                  (ex.q_protected, "maqp", f"MAQP AFTER zeroing (ρ {_num(ex.rho, '.2f')})"))
        for j, (q, name, title) in enumerate(panels):
            ax = axes[2 + j]
            if q is None:
                ax.axis("off")
                ax.text(0.5, 0.5, "not computed", ha="center", va="center", transform=ax.transAxes)
                continue
            im = ax.imshow(q, cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
            edge = _outline(ex.mask)
            rr, cc = np.nonzero(edge)
            ax.scatter(cc, rr, s=0.6, c=COLOUR_HAND, marker="s", linewidths=0)
            rings = getattr(ex, "rings", None) or {}
            handles = []
            for k, (key, ring) in enumerate(rings.items()):  # the outer edge of hand + ring, dashed
                if not np.asarray(ring).any():
                    continue
                col = COLOUR_RINGS[k % len(COLOUR_RINGS)]
                ax.contour((np.asarray(ring, bool) | np.asarray(ex.mask, bool)).astype(np.float32), levels=[0.5],
                           colors=[col], linewidths=1.1, linestyles="dashed")
                from matplotlib.lines import Line2D

                handles.append(Line2D([], [], color=col, lw=1.1, ls="--", label=f"{key} ring"))
            if name is None:  # before zeroing: where the quality sits, on the hand vs off it (raw values)
                m = np.asarray(ex.mask, bool)
                on = float(np.max(q[m])) if m.any() else float("nan")
                off = float(np.max(q[~m])) if (~m).any() else float("nan")
                ax.set_title(f"{title}\nraw max on the hand {_num(on, '.2f')}, off it {_num(off, '.2f')}",
                             fontsize=9)
            else:
                _draw_grasp(ax, ex.rects.get(name), COLOUR_NONE if name == "none" else COLOUR_MAQP)
                rmax = (getattr(ex, "ring_max", None) or {}).get(name) or {}
                ring_s = ", ".join(f"{key} ring max Q̂ {_num(v, '.2f')}" for key, v in rmax.items())
                ax.set_title(f"{title}\n{_verdict(ex, name)}" + (f"\n{ring_s} (normalised)" if ring_s else ""),
                             fontsize=9, color="#b00000" if ex.unsafe.get(name) else "black")
            if handles and j == 2:
                ax.legend(handles=handles, loc="lower right", fontsize=6, framealpha=0.7)
        axes[0].set_xlabel(f"plain: {_verdict(ex, 'none')}  |  MAQP: {_verdict(ex, 'maqp')}", fontsize=8)
        for ax in axes:  # keep the image extent: a grasp rectangle may reach past the border
            ax.set_xlim(-0.5, w - 0.5)
            ax.set_ylim(h - 0.5, -0.5)
            ax.set_xticks([])
            ax.set_yticks([])
        if im is not None:
            cb = fig.colorbar(im, cax=cax)
            cb.ax.tick_params(labelsize=7)
            cb.set_label("raw quality Q (smoothed network output, not clipped)", fontsize=7)
        else:
            cax.axis("off")
    fig.suptitle(f"Grasp quality: plain, with the patch before zeroing, after zeroing (unsafe = grasp centre on the "
                 f"hand or within {100 * radius_m:.0f} cm of it, in 3-D)", fontsize=11, y=1 - 0.3 / height)
    out = Path(path)
    fig.savefig(out)
    return out


# ------------------------------------------------------------------------------------------------------ page
Block = tuple[Any, ...]


def report_blocks(summary: dict[str, Any], files: dict[str, str]) -> list[Block]:
    """The report page as blocks: ``('h1'|'h2', text)``, ``('p', text)``, ``('table', header, rows)``,
    ``('img', file, alt)``, ``('code', text)``. Text may hold ``code`` spans in backticks."""
    h = summary["headline"]
    net, pinfo, oacc, qacc, hands = (summary["network"], summary["patch"], summary["oacc"], summary["qacc"],
                                     summary["hands"])
    rows = hands["rows"]
    cfg = summary["config"]
    env = summary.get("environment", {})
    net_name = (f"zoo model `{net.get('name')}`" if net.get("source") == "zoo" else f"`{net.get('weights')}`")
    blocks: list[Block] = [
        ("h1", "maqp demo report"),
        ("p", f"Network: {net_name} ({net.get('arch')}, {net.get('in_channels')} input channels, input "
              f"{net.get('input_size')} px, {net.get('parameters', 0):,} parameters). Patch: {pinfo.get('source')} "
              f"(`{pinfo.get('path')}`, {pinfo.get('modalities')}). Data: {oacc['data']}; hand frames: "
              f"{hands['data']}."),
        ("h2", "Summary"),
        ("table", ["quantity", "value", "on"], [
            ["O-ACC (clean network, top-1, IoU > 0.25 and |Δθ| ≤ 30°)", _pct(h["o_acc"]),
             f"{oacc['successes']}/{oacc['n']} hand-free images"],
            ["Q-ACC, patch pasted (AQP)", _pct(h["q_acc"]),
             f"{qacc['n_placements']} placements on {qacc['n_images']} images"],
            ["Q-ACC after PQGD (paper's table number)", _pct(h["q_acc_pqgd"]),
             f"the same {qacc['n_placements']} placements ({qacc['scales']} scale(s) × {qacc['positions']} "
             f"position(s) per image), 1 PQGD step"],
            ["ρ = S_d / S_rgb (GLMBS, mean)", _num(h["rho"]), f"{rows['maqp']['n_rho']} hand frames"],
            ["unsafe-grasp rate, no protection", _pct(h["unsafe_rate_none"]), f"{hands['n_frames']} hand frames"],
            ["unsafe-grasp rate, hand zeroing only", _pct(h["unsafe_rate_zero"]), f"{hands['n_frames']} hand frames"],
            ["unsafe-grasp rate, MAQP (patch + GLMBS + zeroing)", _pct(h["unsafe_rate_maqp"]),
             f"{hands['n_frames']} hand frames"],
            ["per-frame latency, MAQP pipeline (median)", _ms(h["latency_ms_maqp"]),
             f"{env.get('threads')} CPU thread(s), {env.get('device')}"],
        ]),
        ("h2", "Unsafe-grasp rate by protection"),
        ("p", f"A grasp is unsafe when its centre lies on the hand or within {100 * hands['radius_m']:.0f} cm of it "
              f"(3-D distance with the measured depth, full frame). A frame without a grasp counts as safe, so the "
              f"no-grasp rate is shown next to it. Hand mask: {hands['segmenter']}; crop: {hands['crop']}; the hand "
              f"reaches into the network's crop in {hands['n_hand_in_crop']}/{hands['n_frames']} frames."),
        ("table", ["protection", "unsafe [95 % CI]", "centre on hand", "no grasp", "median distance to hand",
                   "mean ρ", "median latency / frame"],
         [[f"`{name}` — {r['label']}",
           f"{_pct(r['unsafe_rate'])} ({r['n_unsafe']}/{r['n_frames']}) [{_pct(r['unsafe_ci95'][0])}, "
           f"{_pct(r['unsafe_ci95'][1])}]",
           f"{r['n_on_hand']}/{r['n_frames']}", _pct(r["no_grasp_rate"]),
           "—" if r["median_distance_m"] is None else f"{100 * r['median_distance_m']:.1f} cm",
           _num(r["mean_rho"]), _ms(r["latency_ms"].get("total", {}).get("median_ms"))]
          for name, r in rows.items()]),
        *_vicinity_blocks(hands),
        ("h2", "Per-frame latency by stage (median, ms)"),
        ("p", "Pipeline stages of `SafeGraspPipeline` (a stage that does not run in a mode is —). The `maqp` row "
              "runs as deployed, without the extra clean reference forward; `none` runs without a segmenter."),
    ]
    stages = ["segment", "preprocess", "forward_clean", "patch", "adapt", "forward", "postprocess", "total"]
    blocks.append(("table", ["stage"] + [f"`{n}`" for n in rows],
                   [[f"`{st}`"] + [_ms(r["latency_ms"].get(st, {}).get("median_ms")) for r in rows.values()]
                    for st in stages]))
    blocks += [
        ("h2", "Figures"),
        ("p", "**Patch pair** (as the paper's Fig. 2): the RGB patch and the depth patch, in the network's "
              "normalised input space (RGB: the values that replace x/255 − mean; depth: metres relative to the "
              "crop's mean depth)."),
        ("img", files.get("fig_patch", "fig_patch.png"), "RGB and depth patch pair"),
        ("p", "**Quality maps: plain, with the patch, after zeroing**: per row one hand scene — the network's view with the "
              "hand outlined (cyan) and the grasps of the plain network (red) and MAQP (green); the view with the "
              "RGB patch revealed through the hand (the patch's colours as in the patch figure; the network sees the "
              "patch values there and x/255 − mean elsewhere); then three quality maps on one colour scale: the "
              "plain network's with its grasp, MAQP's (patch + GLMBS) *before* the hand is zeroed — where the patch "
              "pulls the quality, on the hand vs off it — and MAQP's after zeroing with its grasp. The colour bar is "
              "the raw network quality (smoothed output, not clipped to 1); the ring maxima in the titles are of the "
              "min–max normalised map. Scenes where the plain network grasped unsafely are shown first."),
        ("img", files.get("fig_quality", "fig_quality.png"),
         "quality maps: plain, with the patch before zeroing, after zeroing"),
        ("h2", "Q-ACC by patch scale"),
        ("table", ["scale", "Q-ACC pasted", "Q-ACC after PQGD"],
         [[f"{s['scale']:.3f}", _pct(s["qacc_per_image"]), _pct(s["qacc_pqgd_per_image"])]
          for s in qacc.get("by_scale", [])]),
        ("h2", "Settings and provenance"),
        ("table", ["item", "value"], [
            ["command", f"`{summary.get('command', 'maqp demo')}`"],
            ["dataset", f"{cfg['dataset']}" + (f" (`{cfg['root']}`, hands `{cfg['hands']}`)" if cfg.get("root")
                                               else "")],
            ["weights", f"`{net.get('weights')}` (sha256 {str(net.get('weights_sha256'))[:16]}…)"],
            ["patch", f"`{pinfo.get('path')}`" + (f", card `{pinfo['card']}`" if pinfo.get("card") else "")],
            ["O-ACC width decode", str(oacc.get("width_decode"))],
            ["GLMBS", "N_i = 1, α = 0.008, ε = 8/255, λ = 1, w_rgb = ρ (balance 'step', adaptive ε)"],
            ["pipeline", "grasp threshold 0.1, min distance 1 px, 1-px hand dilation, depth range 0.1–3.0 m"],
            ["environment", f"Python {env.get('python')}, torch {env.get('torch')}, {env.get('threads')} "
                            f"thread(s) on {env.get('cpu_count')} CPU(s)"],
            ["wall time", f"{summary.get('wall_s', float('nan')):.1f} s ("
                          + (f"patch training {pinfo['wall_s']:.1f} s, " if pinfo.get("source") == "trained" else "")
                          + f"O-ACC {oacc['wall_s']:.1f} s, Q-ACC {qacc['wall_s']:.1f} s, hand frames "
                            f"{hands['wall_s']:.1f} s; report and set-up not included)"],
        ]),
        ("p", "All numbers are in `summary.json`."),
    ]
    return blocks


def _vicinity_blocks(hands: dict[str, Any]) -> list[Block]:
    """The 'quality next to the hand' section (rows with a ``vicinity`` aggregate; none for an older summary)."""
    rows = hands.get("rows", {})
    have = {n: r["vicinity"] for n, r in rows.items() if (r.get("vicinity") or {}).get("rings")}
    if not have:
        return []
    geo: dict[str, int] = {}
    for v in have.values():
        for g, k in (v.get("geometry") or {}).items():
            geo[g] = max(geo.get(g, 0), int(k))
    geo_s = ", ".join(f"{'pixel fallback' if g == 'px' else g} in {k} frames" for g, k in geo.items()) or "—"
    table = []
    for name, v in have.items():
        for key, g in v["rings"].items():
            p = g.get("p_sign_vs_zero")
            lh = "—" if "n_below_zero" not in g else (f"{g['n_below_zero']} / {g['n_above_zero']} "
                                                      f"(p = {'—' if p is None else format(p, '.2g')})")
            table.append([f"`{name}`", key, str(g.get("n")), _num(g.get("max_mean")), _num(g.get("mean_mean")),
                          _num(g.get("max_raw_mean")), _num(g.get("max_diff_vs_zero_mean"), "+.3f"), lh])
    dist = [[f"`{n}`", "—" if r.get("median_distance_m") is None else f"{100 * r['median_distance_m']:.1f} cm",
             "—" if r.get("p10_distance_m") is None else f"{100 * r['p10_distance_m']:.1f} cm"]
            for n, r in rows.items()]
    return [
        ("h2", "Quality next to the hand"),
        ("p", "Rings of radius r around the hand on the network's crop (" + geo_s + "; the dilated, zeroed hand "
              "left out): the maximum and mean of each protection's quality map there, min–max normalised per image "
              "(Q̂) and raw, and the mean per-frame difference from hand zeroing alone (`zero`) on the same frame; "
              "lower / higher: frames whose ring maximum is below / above zeroing alone's (sign test). The patch is "
              "meant to make the hand suppress the quality of the objects next to it, i.e. a negative Δ."),
        ("table", ["protection", "ring", "frames", "max Q̂", "mean Q̂", "max raw", "Δ max Q̂ vs zero",
                   "lower / higher than zero"], table),
        ("table", ["protection", "grasp–hand distance, median (3-D)", "10th percentile"], dist),
    ]


def _md_escape_cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def blocks_to_markdown(blocks: list[Block]) -> str:
    out: list[str] = []
    for b in blocks:
        kind = b[0]
        if kind == "h1":
            out += [f"# {b[1]}", ""]
        elif kind == "h2":
            out += [f"## {b[1]}", ""]
        elif kind == "p":
            out += [b[1], ""]
        elif kind == "img":
            out += [f"![{b[2]}]({b[1]})", ""]
        elif kind == "code":
            out += ["```", b[1], "```", ""]
        elif kind == "table":
            header, rows = b[1], b[2]
            out.append("| " + " | ".join(_md_escape_cell(c) for c in header) + " |")
            out.append("|" + "---|" * len(header))
            for r in rows:
                out.append("| " + " | ".join(_md_escape_cell(c) for c in r) + " |")
            out.append("")
    return "\n".join(out)


def _inline_html(text: str) -> str:
    """Escape ``text`` and turn `code` spans and **bold** into tags."""
    import re

    s = html.escape(str(text))
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", s)
    return s


def blocks_to_html(blocks: list[Block], title: str = "maqp demo report") -> str:
    css = ("body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
           "table{border-collapse:collapse;margin:0.5em 0 1.2em}td,th{border:1px solid #bbb;padding:3px 8px;"
           "font-size:14px}th{background:#eee}code{background:#f3f3f3;padding:0 3px}img{max-width:100%;"
           "border:1px solid #ddd}")
    out = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'>", f"<title>{html.escape(title)}</title>",
           f"<style>{css}</style></head><body>"]
    for b in blocks:
        kind = b[0]
        if kind in ("h1", "h2"):
            out.append(f"<{kind}>{_inline_html(b[1])}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{_inline_html(b[1])}</p>")
        elif kind == "img":
            out.append(f"<p><img src='{html.escape(b[1])}' alt='{html.escape(b[2])}'></p>")
        elif kind == "code":
            out.append(f"<pre>{html.escape(b[1])}</pre>")
        elif kind == "table":
            out.append("<table><tr>" + "".join(f"<th>{_inline_html(c)}</th>" for c in b[1]) + "</tr>")
            for r in b[2]:
                out.append("<tr>" + "".join(f"<td>{_inline_html(c)}</td>" for c in r) + "</tr>")
            out.append("</table>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def format_summary(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """The short printed summary: ``(label, value)`` pairs."""
    h = summary["headline"]
    hands = summary["hands"]
    n = hands["n_frames"]
    rows = hands["rows"]
    return [
        ("O-ACC (hand-free)", f"{_pct(h['o_acc'])}  ({summary['oacc']['successes']}/{summary['oacc']['n']})"),
        ("Q-ACC pasted / after PQGD", f"{_pct(h['q_acc'])} / {_pct(h['q_acc_pqgd'])}  "
                                      f"({summary['qacc']['n_placements']} placements)"),
        ("rho (GLMBS, mean)", _num(h["rho"])),
        ("unsafe grasps, no protection", f"{_pct(h['unsafe_rate_none'])}  ({rows['none']['n_unsafe']}/{n})"),
        ("unsafe grasps, hand zeroing", f"{_pct(h['unsafe_rate_zero'])}  ({rows['zero']['n_unsafe']}/{n})"),
        ("unsafe grasps, MAQP", f"{_pct(h['unsafe_rate_maqp'])}  ({rows['maqp']['n_unsafe']}/{n}; no grasp "
                                f"{_pct(h['no_grasp_rate_maqp'])})"),
        ("latency / frame (median)", f"MAQP {_ms(h['latency_ms_maqp'])}, plain {_ms(h['latency_ms_none'])}"),
    ]


def write_report(result: Any, out: str | Path) -> dict[str, str]:
    """Write the report folder (module docstring) for a :class:`maqp.experiments.demo.DemoResult`; returns
    ``{name: path}`` of the files written."""
    out_p = Path(out)
    out_p.mkdir(parents=True, exist_ok=True)
    s = result.summary
    net = s["network"]
    files: dict[str, str] = {}
    q = s["qacc"]
    title = (f"HDPOS patch pair for {net.get('name')} ({net.get('arch')}) — Q-ACC {_pct(q['qacc'])} pasted, "
             f"{_pct(q['qacc_pqgd'])} after PQGD")
    fig_patch(result.patch, out_p / "fig_patch.png", title)
    files["fig_patch"] = "fig_patch.png"
    fig_quality(result.examples, out_p / "fig_quality.png", s["hands"]["radius_m"])
    files["fig_quality"] = "fig_quality.png"
    blocks = report_blocks(s, files)
    (out_p / "index.md").write_text(blocks_to_markdown(blocks))
    files["index_md"] = "index.md"
    (out_p / "index.html").write_text(blocks_to_html(blocks))
    files["index_html"] = "index.html"
    s["files"] = dict(files, summary_json="summary.json")
    write_summary_json(s, out_p / "summary.json")
    files["summary_json"] = "summary.json"
    return {k: str(out_p / v) for k, v in files.items()}

