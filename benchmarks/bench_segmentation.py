"""IoU and latency of the hand-segmentation backends on a folder of photos + ground-truth masks.

Layout expected under ``--data``: ``images/NN.jpg`` (any PIL-readable format; grayscale is converted to RGB) and
``masks/NN.png`` (1-bit or 8-bit, nonzero = hand). For each backend: IoU per image, mean / median IoU, and latency
of ``segment()`` (median and p90 over all images, per image size too), after ``--warmup`` untimed calls on the first
image. Run it once per environment and merge into one file with ``--update``::

    python benchmarks/bench_segmentation.py --data ../shared/data/hands --backends classical none mask \\
        --update results/segmentation/results.json
    .venv-mediapipe/bin/python benchmarks/bench_segmentation.py --data ../shared/data/hands \\
        --backends mediapipe --update results/segmentation/results.json
    python benchmarks/bench_segmentation.py --no-hand-rgbd ../shared/data/realsense \\
        --update results/segmentation/results.json       # depth gate on hand-free RGB-D frames
    python benchmarks/bench_segmentation.py --table results/segmentation/results.json   # markdown table

Backend specs: ``NAME`` or ``NAME:key=value,key=value`` (values parsed as JSON when possible), e.g.
``classical:rule=hsv`` or ``onnx:model_path=m.onnx,output=logits``. ``mask`` defaults to the data's own masks
(an I/O + post-processing sanity check: IoU 1 up to the ground-truth holes that hole filling closes). ``--overlays DIR`` writes one overlay PNG per backend and image
(green = true positive, red = false positive, blue = missed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
#: the seeded photo split (maqp.patch.paste.split_hand_photos) used by --hands-split in safety-eval / patch train:
#: segmenter options are tuned on 'train' only, and 'eval' is reported as held out.
SPLIT_SEED, SPLIT_TRAIN_FRACTION = 0, 0.5


def load_pairs(data: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(stem, rgb uint8 H×W×3, gt bool H×W) for every image with a mask, sorted by stem."""
    from PIL import Image

    img_dir, mask_dir = data / "images", data / "masks"
    if not img_dir.is_dir() or not mask_dir.is_dir():
        sys.exit(f"error: {data} must contain images/ and masks/")
    out = []
    for p in sorted(img_dir.iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        m = mask_dir / (p.stem + ".png")
        if not m.is_file():
            continue
        with Image.open(p) as im:
            rgb = np.asarray(im.convert("RGB"))
        with Image.open(m) as mm:
            gt = np.asarray(mm.convert("L")) > 0
        if gt.shape != rgb.shape[:2]:
            sys.exit(f"error: {m} is {gt.shape}, image {p} is {rgb.shape[:2]}")
        out.append((p.stem, np.ascontiguousarray(rgb), gt))
    if not out:
        sys.exit(f"error: no image/mask pairs under {data}")
    return out


def parse_spec(spec: str) -> tuple[str, str, dict[str, Any]]:
    """``name[:k=v,...]`` -> (label, name, kwargs)."""
    name, _, rest = spec.partition(":")
    kw: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        try:
            kw[k] = json.loads(v)
        except json.JSONDecodeError:
            kw[k] = v
    return spec, name, kw


def overlay(rgb: np.ndarray, pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32) * 0.5
    out[pred & gt] += np.array([0, 127, 0], np.float32)
    out[pred & ~gt] += np.array([127, 0, 0], np.float32)
    out[~pred & gt] += np.array([0, 0, 127], np.float32)
    return out.clip(0, 255).astype(np.uint8)


def run_backend(label: str, name: str, kw: dict[str, Any], pairs: list, data: Path, warmup: int,
                overlays: Path | None) -> dict[str, Any]:
    from maqp.safety.segmentation import create_segmenter, mask_iou

    if name == "mask" and not kw:
        kw = {"folder": str(data / "masks")}
    seg = create_segmenter(name, **kw)
    resolved = {"class": type(seg).__name__, "name": seg.name,
                "landmark_source": getattr(seg, "landmark_source", None)}
    try:
        for _ in range(warmup):
            seg.reset()
            seg.segment(pairs[0][1], key=pairs[0][0])
        per_image = []
        for stem, rgb, gt in pairs:
            seg.reset()  # each photo is an independent scene: no temporal prior from the previous one
            t0 = time.perf_counter()
            res = seg.segment_result(rgb, key=stem)
            dt = time.perf_counter() - t0
            pred = res.mask
            tp = int(np.count_nonzero(pred & gt))
            per_image.append({"image": stem, "size": f"{rgb.shape[1]}x{rgb.shape[0]}", "iou": mask_iou(pred, gt),
                              "recall": tp / max(int(gt.sum()), 1), "precision": tp / max(int(pred.sum()), 1),
                              "latency_ms": dt * 1e3, "pred_fraction": float(pred.mean()),
                              "gt_fraction": float(gt.mean()), "confidence": res.confidence})
            if overlays is not None:
                from PIL import Image

                overlays.mkdir(parents=True, exist_ok=True)
                safe = label.replace(":", "_").replace(",", "_").replace("=", "-").replace("/", "_")
                Image.fromarray(overlay(rgb, pred, gt)).save(overlays / f"{safe}_{stem}.png")
    finally:
        seg.close()
    ious = np.array([r["iou"] for r in per_image])
    lat = np.array([r["latency_ms"] for r in per_image])
    by_size: dict[str, Any] = {}
    for size in sorted({r["size"] for r in per_image}):
        sel = np.array([r["size"] == size for r in per_image])
        by_size[size] = {"n": int(sel.sum()), "mean_iou": float(ious[sel].mean()),
                         "latency_ms_median": float(np.median(lat[sel]))}
    by_split: dict[str, Any] = {}
    try:
        from maqp.patch.paste import split_hand_photos

        sp = split_hand_photos(data, SPLIT_TRAIN_FRACTION, SPLIT_SEED)
        for part in ("train", "eval"):
            stems = set(sp.part(part))
            rows = [r for r in per_image if r["image"] in stems]
            if rows:
                by_split[part] = {"images": sorted(stems), "n": len(rows),
                                  "mean_iou": float(np.mean([r["iou"] for r in rows])),
                                  "mean_recall": float(np.mean([r["recall"] for r in rows])),
                                  "mean_precision": float(np.mean([r["precision"] for r in rows]))}
    except Exception as e:  # a folder without the split's layout: no split figures
        print(f"note: no train/eval split figures ({e})", file=sys.stderr)
    return {
        "backend": name, "resolved": resolved, "options": kw, "n_images": len(per_image), "by_split": by_split,
        "mean_iou": float(ious.mean()), "median_iou": float(np.median(ious)),
        "min_iou": float(ious.min()), "max_iou": float(ious.max()),
        "mean_recall": float(np.mean([r["recall"] for r in per_image])),
        "mean_precision": float(np.mean([r["precision"] for r in per_image])),
        "latency_ms_median": float(np.median(lat)), "latency_ms_p90": float(np.percentile(lat, 90)),
        "by_size": by_size, "per_image": per_image,
    }


def load_rgbd_frames(folder: Path, depth_scale: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(name, rgb, depth metres)`` of every ``*-color.png`` / ``*-depth.png`` (z16) pair under ``folder``."""
    from PIL import Image

    frames = []
    for c in sorted(folder.rglob("*-color.png")):
        d = c.with_name(c.name.replace("-color", "-depth"))
        if d.is_file():
            with Image.open(c) as ci, Image.open(d) as di:
                frames.append((str(c.relative_to(folder)), np.ascontiguousarray(np.asarray(ci.convert("RGB"))),
                               np.asarray(di).astype(np.float32) * depth_scale))
    if not frames:
        sys.exit(f"error: no *-color.png / *-depth.png pairs under {folder}")
    return frames


def backend_no_hand(name: str, kw: dict[str, Any], frames: list, warmup: int) -> dict[str, Any]:
    """One backend on hand-free RGB-D frames, run as a stream (temporal tracking on, frames in order per
    folder, reset between folders): the fraction of the frame marked hand (every marked pixel is a false
    positive), with and without the depth map."""
    from maqp.safety.segmentation import create_segmenter

    out: dict[str, Any] = {}
    seg = create_segmenter(name, **kw)
    try:
        for label, use_d in (("rgbd", True), ("rgb_only", False)):
            for _ in range(warmup):
                seg.reset()
                seg.segment(frames[0][1], frames[0][2] if use_d else None)
            seg.reset()
            fr, lat, conf = [], [], []
            folder = None
            for fname, rgb, depth in frames:
                if Path(fname).parent != folder:
                    folder = Path(fname).parent
                    seg.reset()
                t0 = time.perf_counter()
                r = seg.segment_result(rgb, depth if use_d else None)
                lat.append((time.perf_counter() - t0) * 1e3)
                fr.append(float(r.mask.mean()))
                conf.append(r.confidence)
            out[label] = {"mean_false_positive_fraction": float(np.mean(fr)),
                          "max_false_positive_fraction": float(np.max(fr)),
                          "latency_ms_median": float(np.median(lat)),
                          "per_frame": [{"frame": f[0], "fraction": x, "confidence": c}
                                        for f, x, c in zip(frames, fr, conf)]}
    finally:
        seg.close()
    return out


def no_hand_rgbd(folder: Path, depth_scale: float, warmup: int) -> dict[str, Any]:
    """Classical backend on hand-free RGB-D frames (``*-color.png`` + ``*-depth.png`` z16): the fraction of the
    frame wrongly marked as hand, colour only vs colour + depth gate. Shows what the depth cue buys on a
    skin-toned table; there is no hand ground truth here, every marked pixel is a false positive."""
    from PIL import Image

    from maqp.safety.segmentation import create_segmenter

    frames = []
    for c in sorted(folder.rglob("*-color.png")):
        d = c.with_name(c.name.replace("-color", "-depth"))
        if d.is_file():
            with Image.open(c) as ci, Image.open(d) as di:
                frames.append((str(c.relative_to(folder)), np.ascontiguousarray(np.asarray(ci.convert("RGB"))),
                               np.asarray(di).astype(np.float32) * depth_scale))
    if not frames:
        sys.exit(f"error: no *-color.png / *-depth.png pairs under {folder}")
    out: dict[str, Any] = {"folder": str(folder), "n_frames": len(frames), "depth_scale": depth_scale}
    for label, kw, use_d in (("colour_only", {"use_depth": False}, False), ("colour_and_depth", {}, True)):
        seg = create_segmenter("classical", **kw)
        for _ in range(warmup):
            seg.segment(frames[0][1], frames[0][2] if use_d else None)
        fr, lat = [], []
        for _name, rgb, depth in frames:
            t0 = time.perf_counter()
            m = seg.segment(rgb, depth if use_d else None)
            lat.append((time.perf_counter() - t0) * 1e3)
            fr.append(float(m.mean()))
        out[label] = {"mean_false_positive_fraction": float(np.mean(fr)), "max_false_positive_fraction":
                      float(np.max(fr)), "latency_ms_median": float(np.median(lat))}
        print(f"no-hand RGB-D {label:18s} marked {np.mean(fr):.4f} of each frame on average (max {np.max(fr):.4f}),"
              f" latency median {np.median(lat):.1f} ms", file=sys.stderr)
    return out


def synthetic_scenes(num: int, seed: int, clutter: bool) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """``(name, rgb, sensor depth with holes, exact hand+arm mask)`` of ``num`` synthetic scenes with a hand
    (:func:`maqp.data.synth.scene.render_scene`, ``hands='always'``), scene seeds ``scene_seed(seed, i)``."""
    from maqp.data.synth.scene import SyntheticConfig, render_scene, scene_seed

    cfg = SyntheticConfig(objects=(3, 10) if clutter else (1, 1), hands="always", seed=int(seed))
    out = []
    for i in range(int(num)):
        sc = render_scene(scene_seed(int(seed), i), cfg)
        out.append((f"scene{i:05d}", sc.rgb, sc.depth, sc.hand_mask.astype(bool)))
    return out


def backend_synthetic(name: str, kw: dict[str, Any], scenes: list, warmup: int) -> dict[str, Any]:
    """Recall / precision / IoU of one backend on synthetic scenes, with the sensor depth and RGB only."""
    from maqp.safety.segmentation import create_segmenter, mask_iou

    out: dict[str, Any] = {"n_scenes": len(scenes)}
    seg = create_segmenter(name, **kw)
    try:
        for label, use_d in (("rgbd", True), ("rgb_only", False)):
            for _ in range(warmup):
                seg.reset()
                seg.segment(scenes[0][1], scenes[0][2] if use_d else None)
            rows = []
            for sname, rgb, depth, gt in scenes:
                seg.reset()
                t0 = time.perf_counter()
                r = seg.segment_result(rgb, depth if use_d else None)
                dt = (time.perf_counter() - t0) * 1e3
                tp = int(np.count_nonzero(r.mask & gt))
                rows.append({"scene": sname, "recall": tp / max(int(gt.sum()), 1),
                             "precision": tp / max(int(r.mask.sum()), 1), "iou": mask_iou(r.mask, gt),
                             "latency_ms": dt, "confidence": r.confidence})
            out[label] = {"mean_recall": float(np.mean([x["recall"] for x in rows])),
                          "min_recall": float(np.min([x["recall"] for x in rows])),
                          "mean_precision": float(np.mean([x["precision"] for x in rows])),
                          "mean_iou": float(np.mean([x["iou"] for x in rows])),
                          "latency_ms_median": float(np.median([x["latency_ms"] for x in rows])),
                          "per_scene": rows}
            print(f"synthetic {name} {label}: recall {out[label]['mean_recall']:.3f} (min "
                  f"{out[label]['min_recall']:.3f}), IoU {out[label]['mean_iou']:.3f}", file=sys.stderr)
    finally:
        seg.close()
    return out


def make_demo_onnx(path: Path) -> None:
    """Write a trivial dynamic-size ONNX 'segmenter' (hand = red channel > 0.5, NCHW float, sigmoid output). Its
    IoU means nothing; it measures the onnx backend's own overhead (resize, normalise, session.run, post-process)."""
    import onnx
    from onnx import TensorProto, helper

    def const(name: str, vals: list, dtype: int) -> Any:
        return helper.make_tensor(name, dtype, [len(vals)] if len(vals) > 1 or dtype == TensorProto.INT64 else [],
                                  vals)

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])
    y = helper.make_tensor_value_info("prob", TensorProto.FLOAT, [1, 1, "h", "w"])
    nodes = [helper.make_node("Slice", ["image", "s", "e", "a"], ["red"]),
             helper.make_node("Sub", ["red", "half"], ["c"]), helper.make_node("Mul", ["c", "gain"], ["z"]),
             helper.make_node("Sigmoid", ["z"], ["prob"])]
    inits = [const("s", [0], TensorProto.INT64), const("e", [1], TensorProto.INT64),
             const("a", [1], TensorProto.INT64), const("half", [0.5], TensorProto.FLOAT),
             const("gain", [40.0], TensorProto.FLOAT)]
    model = helper.make_model(helper.make_graph(nodes, "red_demo", [x], [y], initializer=inits),
                              opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))


def _portable_path(path: str) -> str:
    """``path`` relative to the working directory when it lies under it, else its last two parts (``bin/python``):
    the recorded environment names no absolute machine path."""
    p = Path(path)
    try:
        return str(p.relative_to(Path.cwd()))
    except ValueError:
        return str(Path(*p.parts[-2:]))


def environment() -> dict[str, Any]:
    env = {"python": platform.python_version(), "numpy": np.__version__, "machine": platform.machine(),
           "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
           "executable": _portable_path(sys.executable), "loadavg_1min_at_end": os.getloadavg()[0]}
    for mod in ("scipy", "skimage", "mediapipe", "onnxruntime"):
        try:
            env[mod] = __import__(mod).__version__
        except Exception:
            pass
    return env


def _eval_half(per_image: list[dict[str, Any]]) -> dict[str, float]:
    """The 'eval' half of the seeded split (as :func:`maqp.patch.paste.split_hand_photos` draws it from the sorted
    stems) recomputed from per-image records (rows measured before the split figures were recorded)."""
    if not per_image:
        return {}
    stems = sorted(r["image"] for r in per_image)
    n = len(stems)
    k = min(max(int(round(SPLIT_TRAIN_FRACTION * n)), 1), n - 1) if n >= 2 else n
    perm = np.random.default_rng(SPLIT_SEED).permutation(n)
    ev = {stems[i] for i in perm[k:]}
    rows = [r for r in per_image if r["image"] in ev]
    if not rows:
        return {}
    return {"mean_iou": float(np.mean([r["iou"] for r in rows])),
            "mean_recall": float(np.mean([r["recall"] for r in rows]))}


def table(results: dict[str, Any]) -> str:
    """Markdown table of a results file: all 20 photos, the held-out 'eval' half, latency, and the area marked on
    the hand-free RealSense frames (RGB-D, where measured)."""
    lines = ["| backend | options | mean IoU | median IoU | min IoU | recall | precision | eval-half IoU | eval-half "
             "recall | 1280×720 IoU | 384×216 IoU | latency median (ms) | p90 (ms) | 1280×720 lat. (ms) | "
             "384×216 lat. (ms) | hand-free RealSense marked (mean / max % of frame) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    nan = float("nan")
    for label, r in results["backends"].items():
        bs = r["by_size"]
        big, small = bs.get("1280x720", {}), bs.get("384x216", {})
        opts = ", ".join(f"{k}={v}" for k, v in r["options"].items() if k != "folder") or "defaults"
        name = r["backend"] + (f" [{r['tag']}]" if r.get("tag") else "")
        ev = r.get("by_split", {}).get("eval") or _eval_half(r.get("per_image", []))
        nh = r.get("no_hand_rgbd", {}).get("rgbd")
        fp = f"{100 * nh['mean_false_positive_fraction']:.2f} / {100 * nh['max_false_positive_fraction']:.2f}" \
            if nh else "–"
        lines.append(
            f"| {name} | {opts} | {r['mean_iou']:.3f} | {r['median_iou']:.3f} | {r['min_iou']:.3f} | "
            f"{r['mean_recall']:.3f} | {r['mean_precision']:.3f} | {ev.get('mean_iou', nan):.3f} | "
            f"{ev.get('mean_recall', nan):.3f} | "
            f"{big.get('mean_iou', nan):.3f} | {small.get('mean_iou', nan):.3f} | "
            f"{r['latency_ms_median']:.1f} | {r['latency_ms_p90']:.1f} | "
            f"{big.get('latency_ms_median', nan):.1f} | {small.get('latency_ms_median', nan):.1f} | {fp} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="folder with images/ and masks/")
    ap.add_argument("--backends", nargs="+", default=["classical", "none", "mask"])
    ap.add_argument("--tag", default="", help="appended to each backend's label in the results (e.g. the "
                    "environment: 'default' measures something else with and without mediapipe installed)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed calls on the first image")
    ap.add_argument("--json", action="store_true", help="print the full results as JSON on stdout")
    ap.add_argument("--update", type=Path, help="merge the results into this JSON file (by backend spec)")
    ap.add_argument("--overlays", type=Path, help="write overlay PNGs here")
    ap.add_argument("--table", type=Path, help="print a markdown table of a results file and exit")
    ap.add_argument("--no-hand-rgbd", type=Path, help="folder of hand-free *-color.png/*-depth.png frames: "
                    "false-positive fraction of the classical backend with and without the depth gate")
    ap.add_argument("--make-demo-onnx", type=Path, help="write a trivial red-channel ONNX model here first (needs "
                    "the onnx package); use it with onnx:model_path=PATH to time the backend's overhead")
    ap.add_argument("--no-hand-backends", action="store_true",
                    help="with --no-hand-rgbd and --data: also run every --backends spec on the hand-free frames")
    ap.add_argument("--synthetic", type=int, default=0, help="also measure every --backends spec on this many "
                    "synthetic hand scenes (exact hand+arm masks, sensor depth with holes)")
    ap.add_argument("--synthetic-seed", type=int, default=17, help="base seed of the synthetic scenes (held out: "
                    "nothing in the segmenters was tuned on synthetic scenes)")
    ap.add_argument("--synthetic-clutter", action="store_true", help="3-10 objects per synthetic scene")
    ap.add_argument("--depth-scale", type=float, default=0.001, help="metres per z16 unit (RealSense D4xx: 0.001)")
    args = ap.parse_args(argv)
    if args.table:
        print(table(json.loads(args.table.read_text())))
        return 0
    if args.make_demo_onnx is not None:
        make_demo_onnx(args.make_demo_onnx)
    if args.data is None and args.no_hand_rgbd is None:
        ap.error("--data (or --no-hand-rgbd) is required")
    command = " ".join([Path(sys.executable).name, *sys.argv])
    results: dict[str, Any] = {"backends": {}}
    if args.no_hand_rgbd is not None:
        results["no_hand_rgbd"] = no_hand_rgbd(args.no_hand_rgbd, args.depth_scale, args.warmup)
        results["no_hand_rgbd"]["command"] = command
        results["no_hand_rgbd"]["environment"] = environment()
    pairs = load_pairs(args.data) if args.data is not None else []
    for spec in (args.backends if pairs else []):
        label, name, kw = parse_spec(spec)
        r = run_backend(label, name, kw, pairs, args.data, args.warmup, args.overlays)
        if args.synthetic > 0 and name != "mask":
            r["synthetic"] = backend_synthetic(name, kw, synthetic_scenes(args.synthetic, args.synthetic_seed,
                                                                          args.synthetic_clutter), args.warmup)
            r["synthetic"].update({"seed": args.synthetic_seed, "clutter": bool(args.synthetic_clutter)})
        if args.no_hand_backends and args.no_hand_rgbd is not None and name != "mask":
            r["no_hand_rgbd"] = backend_no_hand(name, kw, load_rgbd_frames(args.no_hand_rgbd, args.depth_scale),
                                                args.warmup)
        r["environment"] = environment()
        r["command"] = command
        if args.tag:
            label = f"{label} [{args.tag}]"
            r["tag"] = args.tag
        results["backends"][label] = r
        print(f"{label:40s} mean IoU {r['mean_iou']:.3f}  median {r['median_iou']:.3f}  "
              f"latency median {r['latency_ms_median']:.1f} ms  (n={r['n_images']})", file=sys.stderr)
    if args.update:
        merged: dict[str, Any] = {"backends": {}}
        if args.update.is_file():
            merged = json.loads(args.update.read_text())
        merged.setdefault("backends", {}).update(results["backends"])
        if "no_hand_rgbd" in results:
            merged["no_hand_rgbd"] = results["no_hand_rgbd"]
        merged["data"] = "shared/data/hands (CristianBold4/HandSegmentationCV @ e172cf8, 20 image/mask pairs)"
        args.update.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.update.with_suffix(".tmp")
        tmp.write_text(json.dumps(merged, indent=1) + "\n")
        os.replace(tmp, args.update)
    if args.json:
        print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
