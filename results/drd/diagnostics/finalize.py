"""Write table.md / summary.json of a DRD folder from its trials.jsonl (after a run that was stopped at a deadline
and trimmed to its complete trials): the same DRDConfig as the CLI, meta with the command that reproduces exactly
these trials (the seeds do not depend on --trials), the weights / patch hashes and the summed trial wall time.

usage: finalize.py OUT WEIGHTS PATCH TRIALS NOTE"""
import sys
from pathlib import Path

from maqp.experiments.drd import DRDConfig, DRDResult, load_trials, write_outputs
from maqp.weights.io import sha256_file

out, weights, patch, k, note = Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
cfg = DRDConfig(trials=k, strips="first")
trials = [t for t in load_trials(out / "trials.jsonl") if t.trial < k]
want = {(s, i, p) for s in cfg.scenes for i in range(k) for p in cfg.protections}
have = {(t.scene, t.trial, t.protection) for t in trials}
assert have == want, f"missing trials: {sorted(want - have)}"
order = {(s, i, p): n for n, (i, s, p) in enumerate((i, s, p) for i in range(k) for s in cfg.scenes
                                                        for p in cfg.protections)}
trials.sort(key=lambda t: order[(t.scene, t.trial, t.protection)])
cmd = (f"maqp drd --weights {weights} --patch {patch} --scenes all --trials {k} --protections patch,maqp,none "
       f"--seed 0 --max-time 30 --strips first --threads 1 --out {out}")
res = DRDResult(cfg, trials, meta={"command": cmd, "weights": weights, "weights_sha256": sha256_file(Path(weights)),
                                   "patch": patch, "patch_sha256": sha256_file(Path(patch) / "patch.safetensors"),
                                   "wall_s": round(sum(t.wall_s for t in trials), 1), "threads": 1, "note": note})
write_outputs(res, out)
import json
lines = [ln for ln in (out / "trials.jsonl").read_text().splitlines() if ln.strip() and json.loads(ln)["trial"] < k]
lines.sort(key=lambda ln: order[(lambda d: (d["scene"], d["trial"], d["protection"]))(json.loads(ln))])
(out / "trials.jsonl").write_text("\n".join(lines) + "\n")
print((out / "table.md").read_text()[:3000])
