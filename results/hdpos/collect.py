#!/usr/bin/env python
"""Collect the patch-training runs under runs/hdpos/ (and the reproduce patches it is pointed at) into
results/hdpos/runs.json (settings, per-epoch history, final evaluation, wall/CPU time) and print a Markdown table.

Usage: .venv/bin/python results/hdpos/collect.py [RUN_DIR ...]

The final evaluation is ``RUN/final_eval.json``: written by ``maqp patch train`` (``--final-positions 4``) or by a
later ``maqp patch evaluate --out RUN/final_eval.json`` (the ``RUN.eval.log`` then holds its /usr/bin/time line).
Evaluation placements: 8 stratified scales in [0.1, 1] × 4 seeded positions × the 7 test images (n = 224), except
where ``n`` says 56 (1 position; a final evaluation that was cut short falls back to the last per-epoch one).
"""

from __future__ import annotations

import glob
import json
import os
import re
import sys

#: PatchTrainConfig defaults (the paper's); the table lists what a run changed
DEFAULTS = {"batch_size": 8, "lr": 0.03, "lr_depth": None, "amsgrad": True, "lr_milestones": [0.6, 0.8],
            "lr_gamma": 0.1, "init": "hdpos", "modalities": "rgbd", "sigma_p": 0.1, "rgb_range": [0.0, 1.0],
            "depth_range": [0.0, 1.0], "min_scale": 0.1, "max_scale": 1.0}
LOSS_DEFAULTS = {"mode": "paper", "alpha_var": 0.1, "beta_diff": 0.1, "gamma_tv": 0.5, "tv_floor": 0.1,
                 "soft_weight": 0.0, "soft_tau": 0.05}


def _time_line(path: str) -> tuple[float | None, float | None]:
    if not os.path.exists(path):
        return None, None
    m = re.search(r"([\d.]+) s wall(?: ([\d.]+) s user)?", open(path).read())
    if not m:
        return None, None
    return float(m.group(1)), (float(m.group(2)) if m.group(2) else None)


def collect(run: str) -> dict:
    meta = json.load(open(os.path.join(run, "patch.json")))
    st = meta["settings"]
    changed = {k: st.get(k) for k, v in DEFAULTS.items() if st.get(k, v) != v}
    changed.update({f"loss.{k}": st["loss"].get(k) for k, v in LOSS_DEFAULTS.items() if st["loss"].get(k, v) != v})
    out = {
        "run": os.path.basename(run),
        "dir": run,
        "network": {k: meta["network"].get(k) for k in ("arch", "weights_name", "weights_sha256", "input_size")},
        "settings": st,
        "changed_from_paper_defaults": changed,
        "data": {k: meta["data"].get(k) for k in ("dataset", "n_train", "n_test", "augment", "test_source_indices")},
        "steps": meta["step"],
        "schedule_steps": st["epochs"] * st["steps_per_epoch"],
        "train_wall_s": meta["train_wall_s"],
        "threads": meta.get("threads", 1),
        "history": [{k: h.get(k) for k in ("epoch", "step", "lr", "loss", "mean_q", "steps_per_s", "qacc",
                                           "qacc_pqgd", "n_placements")} for h in meta["history"]],
    }
    fe = os.path.join(run, "final_eval.json")
    if os.path.exists(fe):
        e = json.load(open(fe))
        out["final_eval"] = {k: e.get(k) for k in ("qacc", "qacc_per_image", "qacc_pqgd", "qacc_pqgd_per_image",
                                                   "n_images", "n_placements", "runtime_batch_s", "runtime_frame_s",
                                                   "runtime_aqp_batch_s", "runtime_aqp_frame_s", "by_scale",
                                                   "eval_wall_s")}
    else:
        ev = [h for h in meta["history"] if h.get("qacc") is not None]
        if ev:
            h = ev[-1]
            out["last_epoch_eval"] = {"step": h["step"], "qacc": h["qacc"], "qacc_pqgd": h["qacc_pqgd"],
                                      "n_placements": h.get("n_placements")}
    # /usr/bin/time line of the whole training command (load, train, evaluations) and of a separate evaluation
    out["command_wall_s"], out["command_user_s"] = _time_line(run + ".log")
    out["eval_command_wall_s"], out["eval_command_user_s"] = _time_line(run + ".eval.log")
    return out


def _fmt_changed(c: dict) -> str:
    if not c:
        return "paper defaults"
    parts = []
    for k, v in c.items():
        parts.append(f"{k} {','.join(str(x) for x in v) if isinstance(v, list) else v}")
    return "; ".join(parts)


def markdown(res: list[dict]) -> str:
    rows = ["| run | network | steps (of) | changed from the paper defaults | Q-ACC pasted (%) | after PQGD (%) | n | "
            "train wall (s) | command wall / user (s) |", "|---|---|---:|---|---:|---:|---:|---:|---:|"]
    for r in res:
        fe = r.get("final_eval")
        if fe:
            q, qp, n = f"{100 * fe['qacc']:.1f}", f"{100 * fe['qacc_pqgd']:.1f}", str(fe["n_placements"])
        elif r.get("last_epoch_eval"):
            le = r["last_epoch_eval"]
            q, qp, n = f"{100 * le['qacc']:.1f}", f"{100 * le['qacc_pqgd']:.1f}", f"{le['n_placements']} (step {le['step']})"
        else:
            q, qp, n = "-", "-", "-"
        cw = r.get("command_wall_s")
        cu = r.get("command_user_s")
        cmd = f"{cw:.0f} / {cu:.0f}" if cw and cu else (f"{cw:.0f} / -" if cw else "-")
        rows.append(f"| {r['run']} | {r['network']['arch']} | {r['steps']} ({r['schedule_steps']}) | "
                    f"{_fmt_changed(r['changed_from_paper_defaults'])} | {q} | {qp} | {n} | {r['train_wall_s']:.0f} | "
                    f"{cmd} |")
    return "\n".join(rows)


def main() -> None:
    runs = sys.argv[1:] or sorted(d for d in glob.glob("runs/hdpos/*") if os.path.isfile(os.path.join(d, "patch.json")))
    res = [collect(r) for r in runs]
    json.dump(res, open("results/hdpos/runs.json", "w"), indent=1)
    print(markdown(res))


if __name__ == "__main__":
    main()
