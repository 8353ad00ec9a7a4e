"""CPU time (``time.process_time``: all threads of this process) and wall time of one ``segment()`` call per photo
of ``../shared/data/hands``, median / p90 over the 20 photos after one warm-up call; each photo after ``reset()``.
On a shared, loaded machine the process time is the load-independent figure. Prints one JSON object.

usage: python results/segmentation/commands/cpu_latency.py SPEC [SPEC ...]   (specs as in bench_segmentation.py)
"""

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, "benchmarks")
import bench_segmentation as bench  # noqa: E402

from maqp.safety.segmentation import create_segmenter  # noqa: E402

pairs = bench.load_pairs(Path("../shared/data/hands"))
out: dict = {}
for spec in sys.argv[1:]:
    label, name, kw = bench.parse_spec(spec)
    seg = create_segmenter(name, **kw)
    seg.reset()
    seg.segment(pairs[0][1])
    cpu, wall = [], []
    for _stem, rgb, _gt in pairs:
        seg.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        seg.segment(rgb)
        cpu.append((time.process_time() - c0) * 1e3)
        wall.append((time.perf_counter() - t0) * 1e3)
    seg.close()
    out[label] = {"cpu_ms_median": float(np.median(cpu)), "cpu_ms_p90": float(np.percentile(cpu, 90)),
                  "wall_ms_median": float(np.median(wall))}
    print(label, out[label], file=sys.stderr, flush=True)
out["loadavg"] = os.getloadavg()
print(json.dumps(out))
