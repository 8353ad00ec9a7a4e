import sys, time, json, numpy as np
sys.path.insert(0, "benchmarks")
import bench_segmentation as b
from pathlib import Path
from maqp.safety.segmentation import create_segmenter
pairs = b.load_pairs(Path("../shared/data/hands"))
out = {}
for spec in sys.argv[1:]:
    label, name, kw = b.parse_spec(spec)
    seg = create_segmenter(name, **kw)
    seg.reset(); seg.segment(pairs[0][1])
    cpu, wall = [], []
    for stem, rgb, gt in pairs:
        seg.reset()
        c0, t0 = time.process_time(), time.perf_counter()
        seg.segment(rgb)
        cpu.append((time.process_time() - c0) * 1e3); wall.append((time.perf_counter() - t0) * 1e3)
    out[label] = {"cpu_ms_median": float(np.median(cpu)), "cpu_ms_p90": float(np.percentile(cpu, 90)),
                  "wall_ms_median": float(np.median(wall))}
    print(label, out[label], flush=True)
import os; out["loadavg"] = os.getloadavg()
print(json.dumps(out))
