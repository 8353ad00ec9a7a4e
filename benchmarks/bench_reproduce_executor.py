#!/usr/bin/env python
"""``maqp reproduce --budget B`` serial vs ``--executor ray`` on this machine, in one run: wall times, their ratio,
and whether the per-run records are identical (:func:`maqp.experiments.executor.comparable_record`: everything but
timings, timestamps and the environment; the output folders' names are normalised).

Runs, one after the other, in fresh folders under ``--work``:

* ``serial``: ``maqp reproduce --budget B`` (torch's default threads: every core for the one process);
* ``serial1`` (with ``--serial-threads1``): the same with ``--threads 1`` (what one Ray worker gets);
* ``ray``: ``maqp reproduce --budget B --executor ray`` (a local Ray cluster started by the command: one worker per
  CPU, one thread each; Ray's start-up is inside the measured time).

    python benchmarks/bench_reproduce_executor.py --budget smoke --json results/interop/reproduce_executor.json

Timings on a shared machine are noisy: the load average before and after and the CPU model are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path


def _cpu() -> str:
    from maqp.models.execution import cpu_model  # the package's one CPU-model helper

    return cpu_model()


def _records(out: Path, names: list[str]) -> dict[str, object]:
    from maqp.experiments.executor import comparable_record

    recs = {}
    for p in sorted((out / "runs").rglob("*.json")):
        text = p.read_text()
        for n in sorted(names, key=len, reverse=True):
            text = text.replace(n, "DIR")
        recs[str(p.relative_to(out))] = comparable_record(json.loads(text))
    return recs


def _diff(a: object, b: object, path: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{path}/{k}: only in one" for k in set(a) ^ set(b)]
        for k in set(a) & set(b):
            out += _diff(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {str(a)[:60]} != {str(b)[:60]}"]


def _compare(doc: dict, work: Path, names: list[str]) -> None:
    """Record identity and wall-time ratio of every run against ``serial`` (and ``ray`` against ``serial1``: the
    same torch thread count per process; the ``command`` field then differs by ``--threads 1`` only)."""
    res = doc["runs"]
    recs = {n: _records(work / n, [str(work / f"{n}_work"), str(work / n)]) for n in names}
    for name in names:
        if name == "serial":
            continue
        d = _diff(recs["serial"], recs[name])
        res[name]["records_identical_to_serial"] = not d
        res[name]["n_record_differences"] = len(d)
        res[name]["record_differences"] = sorted(d)[:20]
        res[name]["speedup_vs_serial"] = res["serial"]["wall_s"] / res[name]["wall_s"]
    if "serial1" in names and "ray" in names:
        d = _diff(recs["serial1"], recs["ray"])
        res["ray"]["differences_vs_serial1"] = sorted({x.split(": ")[0].split(".json")[-1] for x in d})
        res["ray"]["identical_to_serial1_except"] = sorted({x.split(": ")[0].split("/")[-1] for x in d})
        res["ray"]["speedup_vs_serial1"] = res["serial1"]["wall_s"] / res["ray"]["wall_s"]
    doc["n_ok_records"] = sum(1 for v in recs["serial"].values() if isinstance(v, dict) and v.get("status") == "ok")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", default="smoke")
    ap.add_argument("--work", default="runs/bench_reproduce_executor", help="scratch folder (replaced)")
    ap.add_argument("--serial-threads1", action="store_true", help="also time the serial run with --threads 1")
    ap.add_argument("--extra", default="", help="more maqp reproduce options, e.g. '--no-zoo'")
    ap.add_argument("--json", default=None, help="write the figures here too")
    ap.add_argument("--compare-only", action="store_true",
                    help="no runs: compare the records of the folders in --work again (wall times from --json)")
    args = ap.parse_args()
    work = Path(args.work)
    if args.compare_only:
        doc = json.loads(Path(args.json).read_text())
        _compare(doc, work, list(doc["runs"]))
        print(json.dumps(doc, indent=1))
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
        return
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    maqp = str(Path(sys.executable).with_name("maqp"))
    base = [maqp, "reproduce", "--budget", args.budget, *args.extra.split()]
    runs = {"serial": [], "ray": ["--executor", "ray"]}
    if args.serial_threads1:
        runs = {"serial": [], "serial1": ["--threads", "1"], "ray": ["--executor", "ray"]}
    load0 = os.getloadavg()
    res: dict[str, dict[str, object]] = {}
    for name, extra in runs.items():
        out, w = work / name, work / f"{name}_work"
        cmd = [*base, "--out", str(out), "--work", str(w), *extra]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            sys.exit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
        res[name] = {"wall_s": wall, "command": " ".join(["maqp", *cmd[1:]]).replace(str(work), "WORK"),
                     "last_line": (p.stdout.strip().splitlines()[-1] if p.stdout.strip() else "").replace(
                         str(work), "WORK")}
        print(f"{name}: {wall:.1f} s  ({res[name]['last_line']})", flush=True)
    load1 = os.getloadavg()
    doc = {"budget": args.budget, "cpu": _cpu(), "cpu_count": os.cpu_count(), "load_before": load0,
           "load_after": load1, "python": platform.python_version(), "runs": res}
    _compare(doc, work, list(runs))
    print(json.dumps(doc, indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
