#!/usr/bin/env python
"""Soak of the stream loop (`maqp run`'s ``run_stream``): resident memory over a long stream, and p50/p99 latency.

A moving hand (it sweeps across the frame and back, vanishing for a few frames each cycle) over a fixed scene goes
through :func:`maqp.cli.run.run_stream` with the full protection (``maqp``: patch + GLMBS + zeroing), writing every
annotated frame and the JSONL as ``maqp run`` does (no video). Resident memory (``VmRSS``) is sampled as the source
yields frames; the growth is measured from the frame ``--warmup`` onward (after the allocator and torch have
settled). Latencies are the pipeline's per-frame ``timings.total`` and the loop's ``loop_s`` (pipeline + annotation +
PNG + JSONL).

    python benchmarks/soak_stream.py --frames 2000                      # tiny network (the CI-sized check)
    python benchmarks/soak_stream.py --frames 2000 --network zoo        # the bundled zoo GR-ConvNet + its patch

Prints one JSON object (CPU model and load included) and a summary line; exit code 1 when the memory growth exceeds
``--max-growth`` (default 5 %).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def rss_bytes() -> int:
    """Resident set size of this process (Linux ``/proc/self/status``; ``ru_maxrss`` elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def cpu_model() -> str:
    from maqp.models.execution import cpu_model as _cpu_model  # the package's one CPU-model helper

    return _cpu_model()


class TinyNet(nn.Module):
    """A small differentiable grasp network (two 3×3 convolutions per head) with a maqp ``config``."""

    def __init__(self, size: int = 64) -> None:
        from maqp.models.base import ModelConfig

        super().__init__()
        self.config = ModelConfig(name="tiny", input_size=size, width_scale_train=size / 2, in_channels=4)
        g = torch.Generator().manual_seed(0)
        self.c1 = nn.Conv2d(4, 8, 3, padding=1)
        self.c2 = nn.Conv2d(8, 4, 3, padding=1)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)

    def forward(self, x: torch.Tensor):
        y = self.c2(F.relu(self.c1(x)))
        return torch.sigmoid(y[:, :1]), torch.tanh(y[:, 1:2]), torch.tanh(y[:, 2:3]), torch.sigmoid(y[:, 3:4])


class MovingHandSource:
    """``n`` frames of one scene with a hand (an ellipse + a forearm band) sweeping across it; the hand is absent for
    5 frames of every 60. Yields :class:`maqp.safety.sources.frame.Frame`; calls ``on_frame(i)`` before each."""

    def __init__(self, n: int, shape: tuple[int, int] = (120, 160), on_frame: Any = None, seed: int = 0) -> None:
        from maqp.data.camera import Intrinsics

        self.n, self.shape, self.on_frame = int(n), shape, on_frame
        h, w = shape
        rng = np.random.default_rng(seed)
        self.rgb = rng.integers(30, 200, (h, w, 3), dtype=np.uint8)
        rr, cc = np.mgrid[:h, :w]
        self.depth = (0.55 + 0.02 * np.sin(rr / 9.0) + 0.02 * np.cos(cc / 11.0)).astype(np.float32)
        self.depth[rng.random((h, w)) < 0.01] = 0.0  # sensor holes
        self.intr = Intrinsics(fx=0.9 * w, fy=0.9 * w, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
        self.fps = 30.0

    def __len__(self) -> int:
        return self.n

    def __enter__(self) -> "MovingHandSource":
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def hand(self, i: int) -> np.ndarray:
        h, w = self.shape
        k = i % 60
        m = np.zeros((h, w), bool)
        if k >= 55:
            return m
        t = k / 55.0
        cx = (0.15 + 0.7 * (t if (i // 60) % 2 == 0 else 1 - t)) * w
        cy = 0.5 * h + 0.15 * h * np.sin(2 * np.pi * t)
        rr, cc = np.ogrid[:h, :w]
        m |= ((rr - cy) / (0.12 * h)) ** 2 + ((cc - cx) / (0.08 * w)) ** 2 <= 1
        m[int(cy):, max(int(cx - 0.03 * w), 0):int(cx + 0.03 * w)] = True  # forearm to the border
        return m

    def __iter__(self) -> Iterator[Any]:
        from maqp.safety.sources.frame import Frame

        for i in range(self.n):
            if self.on_frame is not None:
                self.on_frame(i)
            m = self.hand(i)
            rgb = self.rgb.copy()
            rgb[m] = (205, 150, 125)
            yield Frame(rgb=rgb, depth=np.where(m, np.float32(0.45), self.depth), intrinsics=self.intr, index=i,
                        timestamp=i / self.fps, name=f"frame {i}", meta={"invalid_depth": 0, "hand_mask": m})


def soak(frames: int, network: str = "tiny", warmup: int = 200, out: Path | None = None,
         shape: tuple[int, int] = (120, 160), sample_every: int = 50) -> dict[str, Any]:
    """Run the stream loop over ``frames`` frames; returns memory samples, growth and latency percentiles."""
    from maqp.cli.run import make_segmenter, run_stream
    from maqp.patch import PatchPair
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline

    if network == "tiny":
        model: nn.Module = TinyNet(64)
        s = 64
        patch = PatchPair(torch.rand(3, s, s, generator=torch.Generator().manual_seed(1)), torch.zeros(1, s, s),
                          "rgbd")
        crop = "resize"
    elif network == "zoo":
        from maqp.experiments.demo import bundled_patch_path
        from maqp.patch import load_patch
        from maqp.weights import load_model
        from maqp.zoo import resolve_zoo_spec

        name = "grconvnet_synth_rgbd_ch16"
        model = load_model(resolve_zoo_spec(Path(f"zoo:{name}")))
        patch = load_patch(bundled_patch_path(name))
        crop = "center"
        shape = (480, 640)
    else:
        raise SystemExit(f"--network {network!r}: tiny | zoo")
    samples: list[tuple[int, int]] = []

    def on_frame(i: int) -> None:
        if i % sample_every == 0 or i == warmup:
            samples.append((i, rss_bytes()))

    src = MovingHandSource(frames, shape, on_frame)
    gt = make_segmenter("gt", "synthetic")[1]  # the frames' meta['hand_mask'], validated like any segmenter
    assert gt is not None
    pipe = SafeGraspPipeline(model, gt.segmenter, patch, SafeGraspConfig(protection="maqp", crop=crop))
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="maqp_soak_")
        out = Path(tmp.name)
    t0 = time.perf_counter()
    summary = run_stream(pipe, src, out, video=False, progress=False, gt=gt, echo=lambda msg: None)
    wall = time.perf_counter() - t0
    samples.append((frames, rss_bytes()))
    totals, loops = [], []
    with (out / "results.jsonl").open() as f:
        for line in f:
            d = json.loads(line)
            if d.get("timings", {}).get("total") is not None:
                totals.append(1000 * d["timings"]["total"])
            loops.append(1000 * d["loop_s"])
    if tmp is not None:
        tmp.cleanup()
    base = next(v for i, v in samples if i >= warmup)
    end = samples[-1][1]

    def pct(v: list[float], q: float) -> float:
        return float(np.percentile(np.asarray(v), q)) if v else float("nan")

    return {
        "frames": frames, "network": network, "frame_shape": list(shape), "warmup": warmup,
        "statuses": summary["statuses"], "grasps": summary["grasps"],
        "rss_mb": [[i, round(v / 2**20, 1)] for i, v in samples],
        "rss_base_mb": round(base / 2**20, 1), "rss_end_mb": round(end / 2**20, 1),
        "growth": (end - base) / base,
        "pipeline_ms": {"p50": pct(totals, 50), "p99": pct(totals, 99), "mean": statistics.fmean(totals)},
        "loop_ms": {"p50": pct(loops, 50), "p99": pct(loops, 99)},
        "wall_s": wall, "cpu": cpu_model(), "load": os.getloadavg(), "torch_threads": torch.get_num_threads(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--network", default="tiny", help="tiny | zoo (the bundled GR-ConvNet + its patch, 640×480)")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-growth", type=float, default=0.05)
    ap.add_argument("--json", type=Path, default=None, help="also write the result here")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    r = soak(a.frames, a.network, a.warmup)
    print(json.dumps(r))
    if a.json is not None:
        a.json.write_text(json.dumps(r, indent=1) + "\n")
    print(f"{r['frames']} frames ({r['network']}, {r['frame_shape'][1]}x{r['frame_shape'][0]}): RSS "
          f"{r['rss_base_mb']} -> {r['rss_end_mb']} MB ({100 * r['growth']:+.2f} % after frame {r['warmup']}); "
          f"pipeline p50 {r['pipeline_ms']['p50']:.1f} / p99 {r['pipeline_ms']['p99']:.1f} ms, loop p50 "
          f"{r['loop_ms']['p50']:.1f} / p99 {r['loop_ms']['p99']:.1f} ms; {r['cpu']}, load "
          f"{r['load'][0]:.1f}", file=sys.stderr)
    return 0 if r["growth"] < a.max_growth else 1


if __name__ == "__main__":
    sys.exit(main())
