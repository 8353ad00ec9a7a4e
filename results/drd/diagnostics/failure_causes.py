"""Why DRD trials failed, per row, from a run's trials.jsonl (frame logs needed: the default --keep-frames).

    python results/drd/diagnostics/failure_causes.py RUN_DIR [RUN_DIR ...] [--json OUT.json]

Per row: the first failing stage of every trial; for "no first deviation" trials, what the robot targeted during the
first hold (T0 / another object / nothing) and the median grasp-hand distance there; for "no return" trials, what
it targeted in the return window (T0 / the object it deviated to / other / nothing) and how many of those frames
were servo frames at all (with geometry 'observe' the way back to the observation pose is not servoing).
"""
from __future__ import annotations

import json
import statistics
import sys
from collections import Counter
from pathlib import Path


def _hold1(t: dict) -> list[dict]:
    w = t["hand_windows"]
    lo, hi = w["hold1"][0], w["withdraw1"][0]
    return [f for f in t["frame_log"] if f["phase"] == "servo" and lo <= f["t"] < hi]


def _ret(t: dict) -> list[dict]:
    w = t["hand_windows"]
    lo = w["withdraw1"][1]
    hi = w["approach2"][0] if "approach2" in w else float("inf")
    return [f for f in t["frame_log"] if lo <= f["t"] < hi]


def analyse(run: Path) -> dict:
    rows: dict[str, dict] = {}
    for line in (run / "trials.jsonl").read_text().splitlines():
        t = json.loads(line)
        r = rows.setdefault(t["protection"], {"trials": 0, "successes": 0, "failures": Counter(),
                                              "no_dev1": {"frames": 0, "on_T0": 0, "other": 0, "none": 0,
                                                          "hand_d": []},
                                              "no_ret": {"frames": 0, "servo": 0, "on_T0": 0, "on_deviated": 0,
                                                         "other": 0, "none": 0}})
        r["trials"] += 1
        r["successes"] += bool(t["success"])
        fr = t.get("failure_reason")
        if fr:
            r["failures"][fr] += 1
        if not t.get("frame_log") or t.get("status") != "ok":
            continue
        T0 = t["target"]
        if fr == "no first deviation":
            for f in _hold1(t):
                d = r["no_dev1"]
                d["frames"] += 1
                d["on_T0" if f["obj"] == T0 else ("none" if f["obj"] is None else "other")] += 1
                if f["hand_distance_m"] is not None:
                    d["hand_d"].append(f["hand_distance_m"])
        if fr == "no return":
            h1 = _hold1(t)
            devs = Counter(f["obj"] for f in h1 if f["obj"] is not None and f["obj"] != T0)
            dev = devs.most_common(1)[0][0] if devs else None
            d = r["no_ret"]
            for f in _ret(t):
                d["frames"] += 1
                if f["phase"] != "servo":
                    continue
                d["servo"] += 1
                o = f["obj"]
                d["on_T0" if o == T0 else ("on_deviated" if o == dev and o is not None else
                                           ("none" if o is None else "other"))] += 1
    out = {}
    for p, r in rows.items():
        hd = r["no_dev1"].pop("hand_d")
        r["no_dev1"]["median_grasp_hand_cm"] = round(100 * statistics.median(hd), 1) if hd else None
        r["failures"] = dict(r["failures"].most_common())
        out[p] = r
    return out


def main(argv: list[str]) -> None:
    js = None
    if "--json" in argv:
        i = argv.index("--json")
        js = argv[i + 1]
        argv = argv[:i] + argv[i + 2:]
    res = {a: analyse(Path(a)) for a in argv}
    for run, rows in res.items():
        print(f"## {run}")
        for p, r in rows.items():
            print(f"- {p}: {r['successes']}/{r['trials']} success; failures {r['failures']}; "
                  f"no-first-deviation hold-1 frames {r['no_dev1']}; no-return window frames {r['no_ret']}")
    if js:
        Path(js).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
