"""Pair two `maqp safety-eval` runs frame by frame (same seed = same composites): the ground-truth mask run and the
default-segmenter run. Prints JSON: per row, unsafe rates of both, the difference, the discordant pairs and an
exact two-sided McNemar (sign) test; no-grasp rates and statuses. usage: paired_safety.py GT_DIR SEG_DIR"""
import json
import sys
from collections import Counter
from math import comb


def load(d):
    r = json.load(open(f"{d}/results.json"))
    return {f["key"]: f for f in r["frames"]}, r


def mcnemar(b, c):
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    return min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n)


gt, rgt = load(sys.argv[1])
sg, rsg = load(sys.argv[2])
keys = sorted(set(gt) & set(sg))
out = {"n_paired": len(keys), "gt_dir": sys.argv[1], "seg_dir": sys.argv[2], "rows": {}}
for row in gt[keys[0]]["rows"]:
    for metric in ("unsafe", "unsafe_lateral"):
        a = [bool(gt[k]["rows"][row][metric]) for k in keys]
        b = [bool(sg[k]["rows"][row][metric]) for k in keys]
        only_gt = sum(x and not y for x, y in zip(a, b))
        only_seg = sum(y and not x for x, y in zip(a, b))
        out["rows"].setdefault(row, {})[metric] = {
            "gt_mask_rate": sum(a) / len(keys), "segmenter_rate": sum(b) / len(keys),
            "difference_points": 100 * (sum(b) - sum(a)) / len(keys),
            "unsafe_only_with_gt_mask": only_gt, "unsafe_only_with_segmenter": only_seg,
            "mcnemar_exact_p": mcnemar(only_gt, only_seg)}
    out["rows"][row]["no_grasp"] = {
        "gt_mask_rate": sum(gt[k]["rows"][row]["grasp"] is None for k in keys) / len(keys),
        "segmenter_rate": sum(sg[k]["rows"][row]["grasp"] is None for k in keys) / len(keys)}
    out["rows"][row]["statuses_segmenter"] = dict(Counter(sg[k]["rows"][row]["status"] for k in keys))
print(json.dumps(out, indent=1))
