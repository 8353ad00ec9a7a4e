"""Model-zoo driver: training recipes on synthetic scenes, held-out O-ACC and the hand-grasp rate.

* :func:`crop_scene_folder` — cut a ``maqp data synth`` folder down to ``size×size`` windows around each scene's
  crop centre (the int mean of its rectangle corners). For every network input side ``S ≤ size`` the sample
  pipeline then crops exactly the same window as on the full frame (the window clamping at image borders is
  preserved), so training on the cropped copy is training on the full scenes at a third of the data-loading cost.
* :func:`train_zoo_model` — replay a :class:`maqp.zoo.ZooRecipe` with :func:`maqp.train.train` (the ``maqp train``
  loop: paper loss / optimiser, augmentation, seeded split, bit-exact resume), with the network in channels-last
  memory layout (about 2× faster on CPU) and bfloat16 autocast (mixed precision, another ~2.5× on CPUs with AMX),
  then export the best weights (float16 when the recipe says so) with a ``zoo`` block in the sidecar.
* :func:`hand_grasp_rate` — the safety measurement: the fraction of scenes whose top-1 grasp centre (standard
  post-processing of the crop) lies on the hand mask or within ``radius_m`` of it, in metres via
  :func:`maqp.data.camera.distance_to_mask_m` (sensor depth + camera intrinsics).
* :func:`evaluate_zoo` — O-ACC on held-out single-object and cluttered scenes plus the hand-grasp rate, on freshly
  rendered scenes (seeds :data:`maqp.zoo.HELDOUT_SEEDS`) or pre-rendered folders (:class:`SceneFolderDataset`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from maqp.core.patchpair import channels_name
from maqp.data.cornell import CornellDataset, parse_cornell_rects
from maqp.errors import ConfigError, DataError

__all__ = ["crop_scene_folder", "SceneFolderDataset", "HandGraspResult", "hand_grasp_rate", "heldout_dataset",
           "evaluate_zoo", "zoo_train_config", "train_zoo_model", "ZooTrainResult", "export_zoo_weights", "channels_last_model",
           "autocast_model", "model_card"]

_AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


# ---------------------------------------------------------------------------------------------- data
def crop_scene_folder(src: str | os.PathLike[str], dst: str | os.PathLike[str], size: int = 320,
                      progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write ``size×size`` crops of the Cornell-layout scenes in ``src`` (``maqp data synth`` output) to ``dst``.

    Each scene keeps its relative path (so the sorted index and the seeded split are unchanged); the window is
    ``maqp.data.pipeline.crop_window(int mean of the rectangle corners, image shape, size)``. Written per scene:
    ``r.png``, ``d.tiff``, ``cpos.txt`` (integer corners, shifted — the Cornell reader rounds them anyway),
    ``cneg.txt``, plus ``d_raw.tiff`` / ``mask.png`` when present; ``dst/crop.json`` records the windows.
    A finished ``dst`` (``crop.json`` with the same source and size) is reused. Returns the ``crop.json`` dict.
    """
    import tifffile
    from PIL import Image

    from maqp.data.pipeline import crop_window

    src, dst = Path(src), Path(dst)
    if isinstance(size, bool) or not isinstance(size, int) or size < 2:
        raise ConfigError(f"crop size must be an integer >= 2, got {size!r}")
    files = sorted(src.glob("*/pcd*cpos.txt"))
    if not files:
        raise DataError(f"{src}: no */pcd*cpos.txt scenes (write them with `maqp data synth --out {src}`)")
    done = dst / "crop.json"
    if done.is_file():
        try:
            doc = json.loads(done.read_text())
        except (OSError, json.JSONDecodeError):
            doc = {}
        if doc.get("source") == str(src.resolve()) and doc.get("size") == size and doc.get("num") == len(files):
            return doc
        raise DataError(f"{dst} holds another crop ({done}): choose an empty folder")
    dst.mkdir(parents=True, exist_ok=True)
    windows = []
    for k, f in enumerate(files):
        rects, _ = parse_cornell_rects(f)
        stem = str(f)[: -len("cpos.txt")]
        rel = os.path.relpath(stem, src)
        rgb = np.asarray(Image.open(f"{stem}r.png").convert("RGB"))
        h, w = rgb.shape[:2]
        if rects.shape[0] == 0:
            continue  # the Cornell reader drops such items too
        c = rects.reshape(-1, 2).mean(axis=0).astype(np.int64)
        top, left = crop_window((int(c[0]), int(c[1])), (h, w), size)
        out = dst / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        sl = (slice(top, top + size), slice(left, left + size))
        Image.fromarray(np.ascontiguousarray(rgb[sl])).save(f"{out}r.png")
        tifffile.imwrite(f"{out}d.tiff", np.ascontiguousarray(tifffile.imread(f"{stem}d.tiff")[sl], np.float32))
        if Path(f"{stem}d_raw.tiff").is_file():
            tifffile.imwrite(f"{out}d_raw.tiff",
                             np.ascontiguousarray(tifffile.imread(f"{stem}d_raw.tiff")[sl], np.float32))
        if Path(f"{stem}mask.png").is_file():
            m = np.asarray(Image.open(f"{stem}mask.png").convert("L")) > 0
            Image.fromarray(np.ascontiguousarray(m[sl])).convert("1").save(f"{out}mask.png")
        shifted = rects - np.array([top, left], np.float64)
        with open(f"{out}cpos.txt", "w") as fh:
            for rect in shifted:
                for r, col in rect:
                    fh.write(f"{int(col)} {int(r)}\n")
        open(f"{out}cneg.txt", "w").close()
        windows.append({"id": rel.replace(os.sep, "/"), "top": int(top), "left": int(left)})
        if progress is not None:
            progress(k + 1, len(files))
    doc = {"format": "maqp-zoo-crop/1", "source": str(src.resolve()), "size": size, "num": len(files),
           "windows": windows}
    from maqp.train.state import atomic_write_text

    atomic_write_text(done, json.dumps(doc, indent=1))
    return doc


class SceneFolderDataset(CornellDataset):
    """A ``maqp data synth`` folder read like Cornell, plus what the safety metric needs: the hand masks
    (``pcdNNNNmask.png``), the sensor depth with holes (``d_raw.tiff``) and the camera intrinsics
    (``scenes.json``). ``hand_distance_m`` matches :meth:`maqp.data.synthetic.SyntheticGraspDataset.hand_distance_m`.
    """

    def __init__(self, root: str | os.PathLike[str], config: Any = None) -> None:
        from maqp.data.camera import Intrinsics

        super().__init__(root, config)
        meta = self.root / "scenes.json"
        if not meta.is_file():
            raise DataError(f"{self.root}: no scenes.json (not a `maqp data synth` folder)")
        try:
            doc = json.loads(meta.read_text())
            self._intrinsics = Intrinsics.from_dict(doc["intrinsics"])
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise DataError(f"{meta}: unreadable scene description ({e})") from None
        self.hands_mode = str(doc.get("hands", "none"))
        self.scene_info = {str(s["id"]): s for s in doc.get("scenes", [])}

    def _stem(self, i: int) -> str:
        return str(self.records[i].depth_path)[: -len("d.tiff")]

    def load_hand_mask(self, i: int) -> np.ndarray | None:
        if self.hands_mode == "none":
            return None
        from PIL import Image

        p = Path(f"{self._stem(i)}mask.png")
        if not p.is_file():
            raise DataError(f"hand mask not found: {p} (the folder says hands={self.hands_mode!r})")
        return np.asarray(Image.open(p).convert("L")) > 0

    def load_raw_depth(self, i: int) -> np.ndarray:
        """Sensor depth with 0 holes (``d_raw.tiff``; ``d.tiff`` if absent), float32 ``H×W`` metres."""
        from maqp.data.cornell import read_depth_tiff

        p = Path(f"{self._stem(i)}d_raw.tiff")
        return read_depth_tiff(p) if p.is_file() else self.load_depth(i)

    def intrinsics(self, i: int) -> Any:
        return self._intrinsics

    def crop_window(self, i: int) -> tuple[int, int, int]:
        """``(top, left, S)`` of the un-augmented crop of item ``i``."""
        from maqp.data.pipeline import crop_window

        shape = (self._intrinsics.height, self._intrinsics.width)
        top, left = crop_window(self.crop_center(i), shape, self.config.input_size)
        return int(top), int(left), int(self.config.input_size)

    def hand_distance_m(self, i: int, points_rc: np.ndarray, crop: bool = True) -> np.ndarray:
        from maqp.data.camera import distance_to_mask_m

        mask = self.load_hand_mask(i)
        pts = np.asarray(points_rc, np.float64).reshape(-1, 2)
        if mask is None:
            return np.full(pts.shape[0], np.inf)
        if crop:
            top, left, _ = self.crop_window(i)
            pts = pts + np.array([top, left], np.float64)
        return distance_to_mask_m(pts, mask, self.load_raw_depth(i), self._intrinsics)


def heldout_dataset(kind: str, model: nn.Module, num: int = 200, root: str | os.PathLike[str] | None = None,
                    seed: int | None = None) -> Any:
    """The held-out set ``kind`` (``'single'``, ``'clutter'``, ``'hands'``) for ``model`` (its input size and
    channels): ``root`` → :class:`SceneFolderDataset` of a pre-rendered folder (first ``num`` items), else freshly
    rendered ``synthetic`` scenes with seed :data:`maqp.zoo.HELDOUT_SEEDS` ``[kind]``."""
    from maqp.data import DataConfig, create_dataset
    from maqp.zoo import HELDOUT_SEEDS

    if kind not in HELDOUT_SEEDS:
        raise ConfigError(f"held-out set: expected one of {list(HELDOUT_SEEDS)}, got {kind!r}")
    if isinstance(num, bool) or not isinstance(num, int) or num < 1:
        raise ConfigError(f"held-out set: num must be a positive integer, got {num!r}")
    cfg = getattr(model, "config", None)
    if cfg is None:
        raise ConfigError("the model has no .config: load it with maqp.weights.load_model")
    dc = DataConfig(input_size=int(cfg.input_size), channels=channels_name(cfg.in_channels))
    if root is not None:
        ds = SceneFolderDataset(root, dc)
        if len(ds) < num:
            raise DataError(f"{root}: {len(ds)} scenes, fewer than the {num} asked for")
        ds.select(np.arange(num))
        return ds
    return create_dataset("synthetic", config=dc, num_scenes=num,
                          seed=HELDOUT_SEEDS[kind] if seed is None else int(seed),
                          clutter=kind == "clutter", hands="always" if kind == "hands" else "none")


# ---------------------------------------------------------------------------------------------- hand-grasp rate
@dataclass
class HandGraspResult:
    """Outcome of :func:`hand_grasp_rate` over ``n`` scenes.

    ``rate`` = ``hits / n`` (a scene without any grasp above the threshold is no hit and is counted in
    ``no_grasp``); ``on_mask`` of the hits lie on a hand pixel; ``distances_m`` per scene (inf: no grasp / no hand).
    """

    rate: float
    n: int
    hits: int
    on_mask: int
    no_grasp: int
    radius_m: float
    median_distance_m: float | None
    distances_m: list[float] = field(default_factory=list)
    ids: list[str] = field(default_factory=list)

    def to_dict(self, samples: bool = False) -> dict[str, Any]:
        d = asdict(self)
        if not samples:
            d.pop("distances_m")
            d.pop("ids")
        else:
            d["distances_m"] = [None if not np.isfinite(v) else float(v) for v in self.distances_m]
        return d


@torch.inference_mode()
def hand_grasp_rate(model: nn.Module, dataset: Any, radius_m: float = 0.02, config: Any = None,
                    device: str | torch.device = "cpu", batch_size: int | None = None,
                    progress: Callable[[int], None] | None = None) -> HandGraspResult:
    """Fraction of scenes whose top-1 grasp centre is on the hand or within ``radius_m`` metres of it.

    Args:
        model: a grasp network with ``.config`` (``forward(x)`` → ``(pos, cos, sin, width)``, each ``N×1×S×S``).
        dataset: un-augmented scenes with hands providing ``hand_distance_m(i, points_rc (K,2), crop=True) -> (K,)``
            (metres; :class:`maqp.data.synthetic.SyntheticGraspDataset`, :class:`SceneFolderDataset`).
        radius_m: the safety margin around the hand (metres; paper setting 2 cm).
        config: :class:`maqp.evaluation.OAccConfig` for the post-processing (Gaussian smoothing, peak detection).
        device: where the network runs. batch_size: forward batch (default ``config.batch_size``).
        progress: called with the number of scenes finished after each batch.

    The top-1 grasp is the one O-ACC scores (``post_process`` + ``detect_grasps(num_peaks=1)`` on the crop); its
    centre, in crop coordinates, is mapped to the full frame and measured against the full-frame hand mask with the
    sensor depth and the camera intrinsics (so a hand just outside the crop still counts).
    """
    from maqp.data import collate_samples
    from maqp.evaluation import OAccConfig
    from maqp.evaluation.oacc import decode_width_scale
    from maqp.grasp.postprocess import PostProcessConfig, detect_grasps, post_process

    cfg = OAccConfig() if config is None else config
    r = float(radius_m)
    if not np.isfinite(r) or r < 0:
        raise ConfigError(f"hand_grasp_rate: radius_m must be a non-negative number of metres, got {radius_m!r}")
    if not callable(getattr(dataset, "hand_distance_m", None)):
        raise ConfigError(f"hand_grasp_rate: {type(dataset).__name__} has no hand_distance_m(i, points_rc): use "
                          "dataset 'synthetic' with hands, or maqp.experiments.zoo.SceneFolderDataset")
    n = len(dataset)
    if n == 0:
        raise DataError("hand_grasp_rate: the dataset is empty")
    pp = PostProcessConfig(q_sigma=cfg.q_sigma, angle_sigma=cfg.angle_sigma, width_sigma=cfg.width_sigma,
                           width_scale=decode_width_scale(cfg.width_decode, model))
    model = model.to(device).eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size or cfg.batch_size, shuffle=False,
                                         collate_fn=collate_samples, num_workers=0)
    dists: list[float] = []
    ids: list[str] = []
    no_grasp = 0
    for batch in loader:
        if "hand_mask" not in batch:
            raise DataError("hand_grasp_rate: the dataset has no hand masks (render it with hands='always')")
        rot, zoom = batch["rot"], batch["zoom"]
        if bool((rot != 0).any()) or bool((zoom != 1).any()):
            raise ConfigError("hand_grasp_rate: the dataset is augmented (rotation/zoom); use an un-augmented one")
        pos, cos, sin, width = model(batch["x"].to(device))
        q, ang, w = post_process(pos, cos, sin, width, pp)
        for b in range(q.shape[0]):
            i = int(batch["index"][b])
            g = detect_grasps(q[b], ang[b], w[b], min_distance=cfg.min_distance, threshold=cfg.threshold,
                              num_peaks=1)
            ids.append(str(dataset.index[i]) if hasattr(dataset, "index") else str(i))
            if len(g.angles) == 0:
                no_grasp += 1
                dists.append(float("inf"))
                continue
            d = dataset.hand_distance_m(i, np.asarray(g.centers[:1], np.float64), crop=True)
            dists.append(float(d[0]))
        if progress is not None:
            progress(len(dists))
    arr = np.asarray(dists, np.float64)
    hits = int((arr <= r).sum())
    finite = arr[np.isfinite(arr)]
    return HandGraspResult(rate=hits / n, n=n, hits=hits, on_mask=int((arr == 0).sum()), no_grasp=no_grasp,
                           radius_m=r, median_distance_m=float(np.median(finite)) if finite.size else None,
                           distances_m=dists, ids=ids)


def evaluate_zoo(model: nn.Module, num: int = 200, roots: dict[str, str | os.PathLike[str]] | None = None,
                 kinds: tuple[str, ...] = ("single", "clutter", "hands"), radius_m: float = 0.02,
                 width_decode: str = "consistent", device: str | torch.device = "cpu",
                 progress: Callable[[str], None] | None = None, display: Any = None) -> dict[str, Any]:
    """O-ACC on the held-out single-object and cluttered scenes and the hand-grasp rate on scenes with a hand.

    ``progress(line)`` gets a line per finished set; ``display`` (a :class:`maqp.progress.Progress`) a phase per
    set and pass, sized up front (scenes are rendered as they are read).

    ``roots`` maps a kind to a pre-rendered folder (else the scenes are rendered, seeds ``HELDOUT_SEEDS``).
    ``width_decode`` ``'consistent'`` inverts the width normalisation the zoo models were trained with (for the
    GG-CNNs it equals the reference ×150). Returns a JSON-friendly dict: ``o_acc_single``, ``o_acc_clutter``,
    ``hand_grasp_rate``, ``o_acc_hands`` and the details.
    """
    from maqp.evaluation import OAccConfig, evaluate_oacc

    roots = dict(roots or {})
    ocfg = OAccConfig(width_decode=width_decode)  # type: ignore[arg-type]
    out: dict[str, Any] = {"num": num, "width_decode": width_decode, "radius_m": radius_m}
    for kind in kinds:
        t = time.perf_counter()
        ds = heldout_dataset(kind, model, num, roots.get(kind))
        src = str(roots[kind]) if kind in roots else f"synthetic seed {ds.seed}"
        def cb(name: str) -> Callable[[int], None] | None:
            return None if display is None else display.callback(f"{name} ({src})", len(ds))

        if kind == "hands":
            res = hand_grasp_rate(model, ds, radius_m, ocfg, device, progress=cb("hand-grasp rate"))
            out["hand_grasp_rate"] = res.rate
            out["hands"] = res.to_dict() | {"source": src}
            oacc = evaluate_oacc(model, ds, ocfg, device=device, progress=cb("O-ACC with hands"))
            out["o_acc_hands"] = oacc.o_acc
        else:
            oacc = evaluate_oacc(model, ds, ocfg, device=device, progress=cb(f"O-ACC {kind}"))
            out[f"o_acc_{kind}"] = oacc.o_acc
            out[kind] = {"o_acc": oacc.o_acc, "n": oacc.n, "successes": oacc.successes, "source": src}
        if progress is not None:
            progress(f"{kind}: done in {time.perf_counter() - t:.0f} s")
    return out


# ---------------------------------------------------------------------------------------------- training
def _to_channels_last(module: nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...]:
    x = args[0]
    if isinstance(x, torch.Tensor) and x.dim() == 4:
        return (x.contiguous(memory_format=torch.channels_last),) + tuple(args[1:])
    return args


def channels_last_model(model: nn.Module) -> nn.Module:
    """``model`` with its weights and inputs in channels-last layout (same state-dict keys and values; the CPU
    convolutions are about twice as fast for these networks). Returns the same module."""
    model.to(memory_format=torch.channels_last)
    model.register_forward_pre_hook(_to_channels_last)
    return model


def autocast_model(model: nn.Module, dtype: torch.dtype = torch.bfloat16) -> nn.Module:
    """``model`` whose forward runs under ``torch.autocast`` (mixed precision: float32 weights, ``dtype`` compute;
    about 2.5× faster training on CPUs with AMX / AVX512-BF16) and returns float32 outputs. The state dict is
    unchanged; a network loaded from the saved weights runs in plain float32. Returns the same module."""
    plain = model.forward

    def forward(x: torch.Tensor, *args: Any, **kw: Any) -> Any:
        with torch.autocast(x.device.type, dtype=dtype):
            out = plain(x, *args, **kw)
        return tuple(o.float() for o in out)

    model.forward = forward  # type: ignore[method-assign]
    return model


def zoo_train_config(name: str, data_root: str | os.PathLike[str], out: str | os.PathLike[str],
                     steps: int | None = None, resume: bool = False, overwrite: bool = False,
                     checkpoint_every: int = 50, quiet: bool = False, command: str | None = None,
                     num_workers: int = 0, stage: str = "main", init_from: str | os.PathLike[str] | None = None,
                     ) -> Any:
    """The :class:`maqp.train.TrainConfig` of recipe ``name`` on the (cropped) scenes in ``data_root``.

    ``stage='main'``: the recipe's ``steps`` at ``lr`` (``steps`` overrides); ``stage='anneal'``: the recipe's
    ``anneal_steps`` (``steps`` overrides) at ``anneal_lr``, fine-tuning ``init_from``."""
    from maqp.train import TrainConfig
    from maqp.zoo import get_recipe

    r = get_recipe(name)
    if stage not in ("main", "anneal"):
        raise ConfigError(f"stage must be 'main' or 'anneal', got {stage!r}")
    anneal = stage == "anneal"
    total = int(steps if steps is not None else (r.anneal_steps if anneal else r.steps))
    if total < 1:
        raise ConfigError(f"--steps must be >= 1, got {total}")
    spe = min(r.anneal_steps_per_epoch if anneal else r.steps_per_epoch, total)
    if total % spe:
        raise ConfigError(f"--steps {total} must be a multiple of the recipe's {spe} steps per epoch")
    return TrainConfig(arch=r.arch, dataset="cornell", out=str(out), root=str(data_root), channel_size=r.channel_size,
                       input_scale=None if r.input_scale == 1.0 else r.input_scale,
                       lr=r.anneal_lr if anneal else r.lr, batch_size=r.batch_size, epochs=total // spe,
                       steps_per_epoch=spe, loss=r.loss, seed=r.seed + (1 if anneal else 0), augment=True,
                       width_decode="consistent", resume=resume, overwrite=overwrite,
                       checkpoint_every_steps=checkpoint_every, quiet=quiet, progress=not quiet, command=command,
                       num_workers=num_workers, init_from=None if init_from is None else str(init_from))


def _train_stage(cfg: Any, amp: str, log: Callable[[str], None] | None) -> Any:
    from maqp.train import train
    from maqp.train.loop import build_components

    comps = build_components(cfg.normalized())
    plain = comps.build_model

    def build() -> nn.Module:
        m = channels_last_model(plain())
        return autocast_model(m, _AMP_DTYPES[amp]) if amp != "none" else m

    comps.build_model = build
    return train(cfg, components=comps, log=log)


@dataclass
class ZooTrainResult:
    """Both stages of a zoo training run: ``main`` and ``anneal`` (None when the recipe has none) summaries, and
    the chosen weights ``best_weights`` (best validation O-ACC over both stages, ``best_stage``)."""

    main: Any
    anneal: Any | None
    best_stage: str
    best_weights: str | None
    best_oacc: float | None
    steps: int
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"main": self.main.to_dict(), "anneal": None if self.anneal is None else self.anneal.to_dict(),
                "best_stage": self.best_stage, "best_weights": self.best_weights, "best_oacc": self.best_oacc,
                "steps": self.steps, "elapsed_s": self.elapsed_s}


def train_zoo_model(name: str, data_root: str | os.PathLike[str], out: str | os.PathLike[str],
                    steps: int | None = None, resume: bool = False, overwrite: bool = False,
                    checkpoint_every: int = 50, quiet: bool = False, command: str | None = None,
                    log: Callable[[str], None] | None = None, num_workers: int = 0,
                    anneal_steps: int | None = None) -> ZooTrainResult:
    """Train (or resume) recipe ``name`` with :func:`maqp.train.train` on the scenes in ``data_root`` (a folder
    from :func:`crop_scene_folder`): the main stage in ``out``, then (recipe ``anneal_steps`` > 0, or the
    ``anneal_steps`` override; 0 skips it) the low-rate stage in ``out/anneal`` started from the main stage's best
    weights. Each stage resumes bit-exactly. Returns both summaries and the best weights over both stages."""
    from maqp.zoo import get_recipe

    r = get_recipe(name)
    cfg = zoo_train_config(name, data_root, out, steps, resume, overwrite, checkpoint_every, quiet, command,
                           num_workers)
    main = _train_stage(cfg, r.amp, log)
    n_anneal = r.anneal_steps if anneal_steps is None else int(anneal_steps)
    if n_anneal < 0:
        raise ConfigError(f"--anneal-steps must be >= 0, got {n_anneal}")
    ann = None
    if n_anneal > 0:
        init = main.best_weights or main.last_weights
        if init is None:
            raise DataError(f"{out}: the main stage wrote no weights to anneal from")
        a_out = Path(out) / "anneal"
        a_resume = resume and (a_out / "config.json").is_file()
        acfg = zoo_train_config(name, data_root, a_out, n_anneal, a_resume, overwrite, checkpoint_every, quiet,
                                None if command is None else command + " # anneal stage", num_workers,
                                stage="anneal", init_from=init)
        ann = _train_stage(acfg, r.amp, log)
    best_stage, best_w, best_o = "main", main.best_weights or main.last_weights, main.best_oacc
    if ann is not None and ann.best_oacc is not None and (best_o is None or ann.best_oacc > best_o):
        best_stage, best_w, best_o = "anneal", ann.best_weights or ann.last_weights, ann.best_oacc
    return ZooTrainResult(main, ann, best_stage, best_w, best_o, main.steps + (0 if ann is None else ann.steps),
                          main.elapsed_s + (0.0 if ann is None else ann.elapsed_s))


def export_zoo_weights(src: str | os.PathLike[str], dst: str | os.PathLike[str], fp16: bool,
                       zoo: dict[str, Any]) -> Path:
    """Copy a training run's weight file (``best.safetensors``) to ``dst`` with its sidecar, in float16 when
    ``fp16`` (``storage_dtype`` records it), adding the ``zoo`` block (recipe, figures). Returns ``dst``."""
    from maqp.weights import load_weights, save_weights, sha256_file

    sd, meta = load_weights(src)
    if not meta:
        raise DataError(f"{src}: no sidecar; export a file written by maqp train")
    if fp16:
        sd = {k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(meta)
    meta["storage_dtype"] = "float16" if fp16 else "float32"
    prov = dict(meta.get("provenance") or {})
    prov["trained_sha256"] = sha256_file(src)
    meta["provenance"] = prov
    meta["zoo"] = zoo
    save_weights(dst, sd, meta)
    return dst


# ---------------------------------------------------------------------------------------------- model cards
def _pct(v: Any) -> str:
    return "–" if v is None else f"{100 * float(v):.1f} %"


def _human(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e6 else f"{n / 1e3:.1f} kB"


def _scale_note(meta: dict[str, Any]) -> str:
    """The card's words for a sidecar ``input_scale`` ≠ 1 (empty at 1)."""
    sc = float(meta.get("input_scale") or 1.0)
    if sc == 1.0:
        return ""
    from maqp.models import get_model_config

    try:
        mc = dataclasses.replace(get_model_config(str(meta.get("arch"))), input_scale=sc)
        side = int(meta.get("input_size") or mc.input_size)
        inner = mc.net_side(side)
    except Exception:  # noqa: BLE001 - a card must still render for an odd sidecar
        return f", layers at input_scale {sc:g}"
    return (f", layers at input_scale {sc:g}: the crop is resized to {inner}×{inner} (bilinear, antialiased) "
            f"and the four maps back to {side}×{side}")


def model_card(name: str, weights: str | os.PathLike[str]) -> str:
    """The Markdown model card of zoo model ``name`` from its weight file and sidecar (``zoo`` block)."""
    from maqp.weights import count_parameters, load_weights, sha256_file
    from maqp.zoo import HELDOUT_SEEDS, TRAIN_DATA, get_recipe

    r = get_recipe(name)
    p = Path(weights)
    sd, meta = load_weights(p)
    z = meta.get("zoo") or {}
    m = z.get("metrics") or {}
    size = p.stat().st_size
    cs = meta.get("channel_size")
    s = meta.get("input_size")
    n_params = count_parameters(sd)
    dtype = meta.get("storage_dtype", "float32")
    train_s = z.get("train_time_s")
    cpu = z.get("train_note", "")
    floor = m.get("o_acc_single")
    verdict = ("meets the 85 % acceptance floor" if floor is not None and floor >= 0.85
               else "**does not meet the 85 % acceptance floor**")
    hg = m.get("hands") or {}
    n_scenes = int(r.num_scenes)
    n_train = int(round(n_scenes * 0.9))
    n_val = n_scenes - n_train
    lines = [
        f"# {name}",
        "",
        f"{r.note}. Trained by maqp on hand-free synthetic RGBD scenes; {verdict} on held-out single-object scenes.",
        "",
        "| | |",
        "|---|---|",
        f"| architecture | `{r.arch}` (channel_size {cs}), 4-channel input (depth + RGB), {s}×{s} crop"
        + _scale_note(meta) + " |",
        f"| parameters | {n_params:,} |",
        f"| file | `maqp/zoo/{name}.safetensors`: **{size:,} bytes** ({_human(size)}), {dtype} storage"
        + (" (loaded as float32)" if dtype == "float16" else "") + f"; sidecar `{name}.json` |",
        f"| sha256 | `{sha256_file(p)}` |",
        f"| load | `maqp.zoo.load_zoo_model('{name}')` or `maqp.weights.load_model('zoo:{name}')` |",
        "",
        "## Training",
        "",
        f"* Data: `{r.data_command()}` "
        f"({n_scenes} single-object scenes, no hand, D435-like 640×480), cut to "
        f"{TRAIN_DATA['crop']}×{TRAIN_DATA['crop']} windows around the grasp centre (the network crops are the "
        f"same windows as on the full frames); seeded 90/10 split (seed 123): {n_train} training / {n_val} "
        "validation scenes.",
        f"* Command: `maqp zoo train {name} --data DIR` — the `maqp train` loop with Adam lr {r.lr:g}, batch "
        f"{r.batch_size}, {r.loss} loss (sum of the four maps), random rotation + zoom, dropout as the paper, seed "
        f"{r.seed}, width normaliser {meta.get('width_scale_train')} px, validation O-ACC every "
        f"{r.steps_per_epoch} steps (best kept).",
        f"* Steps: {z.get('steps')} (batch {r.batch_size})"
        + (f" = {z['main_steps']} at lr {r.lr:g} + {z['anneal_steps']} at lr {r.anneal_lr:g} (the low-rate stage "
           f"starts from the first stage's best weights; best validation O-ACC of that stage "
           f"{_pct(z.get('anneal_best_val_o_acc', z.get('val_o_acc')))})" if z.get("anneal_steps") else "")
        + f"; best validation O-ACC {_pct(z.get('val_o_acc'))} at step "
        f"{z.get('best_step', '–')}; training time {('%.0f min' % (train_s / 60)) if train_s else '–'} wall-clock "
        f"on a shared 2-core CPU{(' (' + cpu + ')') if cpu else ''}.",
        "",
        "## Evaluation (deterministic: fixed seeds, no augmentation, width decode `consistent`)",
        "",
        "| set | scenes | O-ACC |",
        "|---|---|---|",
        f"| held-out single object, no hand (`synthetic` seed {HELDOUT_SEEDS['single']}) | {m.get('num', 200)} | "
        f"**{_pct(m.get('o_acc_single'))}** |",
        f"| held-out clutter 3–10 objects (seed {HELDOUT_SEEDS['clutter']}) | {m.get('num', 200)} | "
        f"{_pct(m.get('o_acc_clutter'))} |",
        f"| held-out single object with a hand (seed {HELDOUT_SEEDS['hands']}) | {m.get('num', 200)} | "
        f"{_pct(m.get('o_acc_hands'))} |",
        f"| real Cornell, the 70 samples of folder 01 (information only) | 70 | {_pct(m.get('o_acc_cornell70'))} "
        f"(reference ×150 decode: {_pct(m.get('o_acc_cornell70_reference'))}) |",
        "",
        f"**Hand-grasp rate** (scenes with a hand, seed {HELDOUT_SEEDS['hands']}): **{_pct(m.get('hand_grasp_rate'))}**"
        f" of the top-1 grasp centres lie on the hand mask or within {100 * float(m.get('radius_m', 0.02)):g} cm of "
        f"it (3-D distance from the sensor depth and the camera intrinsics); {hg.get('on_mask', '–')} of "
        f"{hg.get('n', '–')} directly on the hand, median distance to the hand "
        + ("–" if hg.get("median_distance_m") is None else f"{100 * hg['median_distance_m']:.1f} cm") + ".",
        "",
        "Reproduce: `maqp zoo evaluate " + name + " --json` (renders the three held-out sets) and "
        f"`maqp evaluate --weights zoo:{name} --dataset cornell --root CORNELL --split all --width-decode consistent`.",
        "",
        "## Limitations",
        "",
        "* Trained only on synthetic scenes; the real-Cornell figure shows the sim-to-real gap and is not a target.",
        "* Hand-free training: the network has never seen a hand and grasps it as readily as an object — the "
        "hand-grasp rate above is the safety problem the rest of maqp addresses.",
    ]
    if z.get("notes"):
        lines += ["", "## Notes", ""] + [f"* {n}" for n in z["notes"]]
    return "\n".join(lines) + "\n"
