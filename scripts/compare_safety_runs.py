#!/usr/bin/env python
"""Paired comparison of one row across two `maqp safety-eval` runs on the same frames.

Two runs with the same dataset, seed and size see the same frames in the same order (their per-frame records carry
the frame keys, which are checked). This pairs row ROW_A of run A with row ROW_B of run B frame by frame and prints
the exact sign tests of :func:`maqp.experiments.safety_eval.paired_tests` (unsafe, unsafe lateral, safe success):
e.g. the same protection with two different patches.

    python scripts/compare_safety_runs.py runs/a/results.json runs/b/results.json --row maqp_glmbs
    python scripts/compare_safety_runs.py A.json B.json --row-a maqp_glmbs --row-b zero --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from maqp.experiments.safety_eval import paired_tests


def compare(a: dict, b: dict, row_a: str, row_b: str) -> dict:
    ka = [f["key"] for f in a["frames"]]
    kb = [f["key"] for f in b["frames"]]
    if ka != kb:
        raise SystemExit(f"the runs saw different frames ({len(ka)} vs {len(kb)}; first difference at "
                         f"{next((i for i, (x, y) in enumerate(zip(ka, kb)) if x != y), min(len(ka), len(kb)))})")
    for name, d, row in (("A", a, row_a), ("B", b, row_b)):
        if row not in d["frames"][0]["rows"]:
            raise SystemExit(f"run {name} has no row {row!r} (rows: {', '.join(d['frames'][0]['rows'])})")
    per_row = {"A": [f["rows"][row_a] for f in a["frames"]], "B": [f["rows"][row_b] for f in b["frames"]]}
    tests = paired_tests(per_row, method="A")
    counts = {m: {"A": sum(bool(r[m]) for r in per_row["A"]), "B": sum(bool(r[m]) for r in per_row["B"])}
              for m in tests}
    return {"frames": len(ka), "row_a": row_a, "row_b": row_b,
            "tests": {m: t["B"] for m, t in tests.items()}, "counts": counts}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--row", default=None, help="the row compared in both runs")
    ap.add_argument("--row-a", default="maqp_glmbs")
    ap.add_argument("--row-b", default=None, help="(default: --row-a)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    row_a = args.row or args.row_a
    row_b = args.row or args.row_b or row_a
    r = compare(json.loads(args.a.read_text()), json.loads(args.b.read_text()), row_a, row_b)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"{r['frames']} frames: A = {args.a} [{row_a}], B = {args.b} [{row_b}]")
    for m, t in r["tests"].items():
        c = r["counts"][m]
        p = "—" if t["p_value"] is None else f"{t['p_value']:.3g}"
        print(f"  {m}: A {c['A']} / B {c['B']} frames; only A good {t['method_better']}, only B good "
              f"{t['other_better']}, p = {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
