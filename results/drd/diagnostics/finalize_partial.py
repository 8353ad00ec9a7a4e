"""Write table.md / summary.json of a DRD run that was stopped at a deadline, from the trials it finished.

    python results/drd/diagnostics/finalize_partial.py RUN_DIR DEST_DIR "COMMAND" "NOTE" \
        --geometry observe --protections maqp,zero,oracle --latency-ms zero=..,maqp=.. [--max-time 60]

Keeps only complete trial *sets*: a (scene, trial) whose rows did not all finish is dropped, so the rows stay paired.
Copies trials.jsonl (those trials, run order) and strips/ to DEST_DIR, with the run directory's path in the records
made relative to DEST_DIR. COMMAND is the command that was run (with --resume it continues the run)."""
import argparse
import json
import shutil
from pathlib import Path

from maqp.experiments.drd import DRDConfig, DRDResult, TrialResult, write_outputs
from maqp.weights.io import sha256_file

ap = argparse.ArgumentParser()
ap.add_argument("run")
ap.add_argument("dest")
ap.add_argument("command")
ap.add_argument("note")
ap.add_argument("--geometry", required=True)
ap.add_argument("--protections", required=True)
ap.add_argument("--latency-ms", default=None)
ap.add_argument("--max-time", type=float, default=60.0)
ap.add_argument("--weights", default="zoo:grconvnet_synth_rgbd_ch16")
ap.add_argument("--weights-file", default="src/maqp/zoo/grconvnet_synth_rgbd_ch16.safetensors")
ap.add_argument("--patch", default="src/maqp/zoo/patches/grconvnet_synth_rgbd_ch16.safetensors")
a = ap.parse_args()
run, dest = Path(a.run), Path(a.dest)
prots = tuple(a.protections.split(","))
lines = [ln for ln in (run / "trials.jsonl").read_text().splitlines() if ln.strip()]
recs = [json.loads(ln) for ln in lines]
sets: dict = {}
for r in recs:
    sets.setdefault((r["scene"], r["trial"]), set()).add(r["protection"])
complete = {k for k, v in sets.items() if set(prots) <= v}
keep = [(ln, r) for ln, r in zip(lines, recs) if (r["scene"], r["trial"]) in complete and r["protection"] in prots]
dest.mkdir(parents=True, exist_ok=True)
if (run / "strips").is_dir():
    shutil.copytree(run / "strips", dest / "strips", dirs_exist_ok=True)
out_lines = []
trials = []
for ln, r in keep:
    if r.get("strip"):
        r["strip"] = str(Path("strips") / Path(r["strip"]).name)
    out_lines.append(json.dumps(r))
    trials.append(TrialResult.from_json(r))
(dest / "trials.jsonl").write_text("\n".join(out_lines) + "\n")
scenes = tuple(dict.fromkeys(s for s, _ in sorted(complete)))
n_trials = max((t for _, t in complete), default=0) + 1
cfg = DRDConfig(scenes=("S1", "S2", "S3", "S4", "S5"), trials=n_trials, protections=prots, geometry=a.geometry,
                latency_ms=a.latency_ms, max_time_s=a.max_time, strips="first")
lat = {t.protection: t.latency_ms for t in trials}
dropped = sorted(k for k in sets if k not in complete)
res = DRDResult(cfg, trials, meta={
    "command": a.command, "weights": a.weights, "weights_sha256": sha256_file(Path(a.weights_file)),
    "patch": a.patch, "patch_sha256": sha256_file(Path(a.patch)), "geometry": a.geometry, "latency_ms": lat,
    "wall_s": round(sum(t.wall_s for t in trials), 1), "threads": 1,
    "note": a.note + (f" Trial sets finished: {len(complete)} (scene, trial) of 25; unfinished sets dropped: "
                      f"{dropped}." if dropped else f" Trial sets finished: {len(complete)} of 25.")})
write_outputs(res, dest)
print((dest / "table.md").read_text()[:2500])
