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
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--budget", default="smoke")
    ap.add_argument("--work", default="runs/bench_reproduce_executor", help="scratch folder (replaced)")
    ap.add_argument("--serial-threads1", action="store_true", help="also time the serial run with --threads 1")
    ap.add_argument("--extra", default="", help="more maqp reproduce options, e.g. '--no-zoo'")
    ap.add_argument("--json", default=None, help="write the figures here too")
    args = ap.parse_args()
    work = Path(args.work)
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
                     "last_line": p.stdout.strip().splitlines()[-1] if p.stdout.strip() else ""}
        print(f"{name}: {wall:.1f} s  ({res[name]['last_line']})", flush=True)
    load1 = os.getloadavg()
    ref = _records(work / "serial", [str(work / "serial_work"), str(work / "serial")])
    for name in runs:
        if name == "serial":
            continue
        got = _records(work / name, [str(work / f"{name}_work"), str(work / name)])
        d = _diff(ref, got)
        res[name]["records_identical_to_serial"] = not d
        res[name]["record_differences"] = d[:20]
        res[name]["speedup_vs_serial"] = res["serial"]["wall_s"] / res[name]["wall_s"]  # type: ignore[operator]
    doc = {"budget": args.budget, "cpu": _cpu(), "cpu_count": os.cpu_count(), "load_before": load0,
           "load_after": load1, "python": platform.python_version(), "runs": res,
           "n_ok_records": sum(1 for v in ref.values() if isinstance(v, dict) and v.get("status") == "ok")}
    print(json.dumps(doc, indent=1))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
