"""Merge the two FCG-Net DRD halves (S1-S3, S4-S5) into one folder with the complete trials 0..k-1 of every scene."""
import json, shutil, sys
from pathlib import Path
from maqp.experiments.drd import DRDConfig, DRDResult, load_trials, write_outputs
from maqp.weights.io import sha256_file
from maqp.zoo import resolve_zoo_spec
a, b, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
prots = ("patch", "maqp", "none")
trials = [t for d in (a, b) if (d / "trials.jsonl").is_file() for t in load_trials(d / "trials.jsonl")]
have = {(t.scene, t.trial, t.protection) for t in trials}
scenes = ("S1", "S2", "S3", "S4", "S5")
k = 0
while all((s, k, p) in have for s in scenes for p in prots):
    k += 1
print("complete trials per scene:", k)
cfg = DRDConfig(trials=k, strips="first", protections=prots)
keep = [t for t in trials if t.trial < k]
order = {(s, i, p): n for n, (i, s, p) in enumerate((i, s, p) for i in range(k) for s in scenes for p in prots)}
keep.sort(key=lambda t: order[(t.scene, t.trial, t.protection)])
out.mkdir(parents=True, exist_ok=True)
patch = "src/maqp/zoo/patches/fcgnet_synth_rgbd.safetensors"
cmds = [f"maqp drd --weights zoo:fcgnet_synth_rgbd --patch {patch} --scenes {sc} --trials 5 --protections patch,maqp,none "
        f"--seed 0 --max-time 30 --strips first --threads 1 --out {d} --resume" for sc, d in (("S1,S2,S3", a), ("S4,S5", b))]
res = DRDResult(cfg, keep, meta={"command": " ; ".join(cmds) + f" (two processes side by side, scenes S1-S3 and S4-S5; merged into one folder by a script that keeps trials 0-{k - 1} of every scene)",
                                 "weights": "zoo:fcgnet_synth_rgbd", "weights_sha256": sha256_file(resolve_zoo_spec("zoo:fcgnet_synth_rgbd")),
                                 "patch": patch, "patch_sha256": sha256_file(Path(patch)),
                                 "wall_s": round(sum(t.wall_s for t in keep), 1), "threads": 1})
lines = []
for d in (a, b):
    if (d / "trials.jsonl").is_file():
        lines += [ln for ln in (d / "trials.jsonl").read_text().splitlines() if ln.strip() and json.loads(ln)["trial"] < k]
lines.sort(key=lambda ln: order[(lambda x: (x["scene"], x["trial"], x["protection"]))(json.loads(ln))])
write_outputs(res, out)
(out / "trials.jsonl").write_text("\n".join(lines) + "\n")
(out / "strips").mkdir(exist_ok=True)
for d in (a, b):
    for f in (d / "strips").glob("*.jpg"):
        shutil.copy(f, out / "strips" / f.name)
print((out / "table.md").read_text()[:3000])
