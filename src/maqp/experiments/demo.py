"""``maqp demo``: the main job end to end, offline, on the built-in default (a bundled zoo model + its patch).

What it does (:func:`run_demo`, after :func:`prepare_demo` has checked every input)
-----------------------------------------------------------------------------------
1. **O-ACC** (:func:`maqp.evaluation.evaluate_oacc`) of the network on ``num_scenes`` held-out hand-free scenes:
   synthetic scenes rendered from ``seed`` (default: the zoo's held-out seed 1001; the zoo models and the bundled
   patches were trained on seed-1 scenes, which is refused), or the seeded (123) 90/10 Cornell test split for
   ``dataset='cornell'``.
2. **Q-ACC** (:func:`maqp.patch.evaluate_patch`) of the patch pair on the first ``qacc_images`` of those inputs,
   pasted (AQP) and after one PQGD step (the paper's table number), on a deterministic placement schedule of
   ``qacc_scales`` stratified scales × ``qacc_positions`` seeded offsets per image.
3. **Unsafe-grasp rate** on ``num_hand_scenes`` held-out scenes *with* a hand next to an object (synthetic
   ``hands='always'`` with exact hand masks; Cornell: real hand photos composited in, ``hands`` folder), through
   :class:`maqp.safety.pipeline.SafeGraspPipeline` with protection ``none`` / ``zero`` / ``maqp`` (patch revealed
   through the hand + GLMBS + zeroing). The hand mask is the ground truth (``mask`` segmenter backend), so the
   numbers measure the protection, not a segmenter. A grasp is **unsafe** when its centre lies on the hand or within
   ``radius_m`` (2 cm) of it in 3-D (:func:`maqp.experiments.safety_eval.hand_distance_m`, i.e.
   :func:`maqp.data.camera.distance_to_mask_m` on the full frame). A frame without a grasp counts as safe; the
   no-grasp rate is reported next to it. Also the **quality next to the hand** (:mod:`maqp.evaluation.vicinity`,
   as ``maqp safety-eval`` reports it: max / mean quality in 2 and 5 cm rings around the hand on the crop, in 3-D,
   relative to zeroing alone on the same frame) and the grasp–hand distance median / 10th percentile; the rings are
   outlined in ``fig_quality.png``. Also: mean ρ of GLMBS and the per-frame latency by pipeline stage
   (median over the frames; the ``maqp`` row runs without the extra clean reference forward, as deployed).
   The network sees the S×S window of the dataset protocol (centred on the mean ground-truth rectangle corner), the
   same crop as ``maqp safety-eval --crop dataset``.
4. A **report folder** (:mod:`maqp.experiments.report`): ``index.md`` + ``index.html`` (summary table, figures,
   settings, provenance), ``fig_patch.png`` (the RGB | depth patch pair, as the paper's Fig. 2),
   ``fig_quality.png`` (2–3 hand scenes: the network's view with the hand outlined, the patched input, the plain
   network's quality map, MAQP's with the patch before zeroing and after zeroing, the chosen grasps drawn) and
   ``summary.json``.

Inputs
------
* the network: a zoo name (``model``, default :func:`default_model`: the first architecture of
  :data:`PREFERRED_MODELS` with a zoo file and a patch — GR-ConvNet, whose HDPOS patch works, before GG-CNN2) or
  ``weights`` (+ ``arch``);
* the patch: ``patch`` (a folder with ``patch.safetensors`` or the file), else the bundled patch of the zoo model
  (``src/maqp/zoo/patches/NAME.safetensors`` with ``NAME.json`` and the card ``NAME.md``; then
  ``$MAQP_ZOO_DIR/patches/NAME.safetensors`` for on-demand zoo models), else a short patch trained first
  (``train_patch_steps`` > 0, on the dataset's train split). A patch trained for another network (architecture,
  weights, input size, channels) is refused. The weights check accepts the file's SHA-256, the ``trained_sha256``
  of the training-run file it was exported from (``maqp.experiments.zoo.export_zoo_weights`` re-saves the tensors,
  which changes the file's bytes: the safetensors header order is not stable) or the tensor digest
  (:func:`tensor_digest`, recorded by :func:`bundle_patch`);
* Cornell: ``hands`` defaults to :func:`default_hands_dir` (``ROOT/hands`` or a ``hands`` folder beside ROOT).

All of it is checked by :func:`prepare_demo` before anything long starts: unknown zoo names, missing weight / patch
files, a patch that does not fit, a dataset root without the Cornell layout, a missing or empty hands folder, bad
sizes — each a :class:`maqp.errors.MaqpError` naming the argument.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from maqp.errors import ConfigError, DataError
from maqp.weights.identity import tensor_digest, weights_identity  # noqa: F401 - re-exported (moved there)

logger = logging.getLogger(__name__)

__all__ = [
    "DATASETS",
    "PROTECTIONS",
    "PREFERRED_MODELS",
    "DemoConfig",
    "DemoPlan",
    "DemoResult",
    "HandExample",
    "patch_dir",
    "bundled_patch_path",
    "bundled_patch_candidates",
    "list_bundled_patches",
    "tensor_digest",
    "weights_identity",
    "default_hands_dir",
    "bundle_patch",
    "zoo_train_seed",
    "auto_threads",
    "heldout_seeds",
    "default_model",
    "prepare_demo",
    "run_demo",
    "demo",
]

DATASETS: tuple[str, ...] = ("synthetic", "cornell")
#: the protection rows of step 3, in display order
PROTECTIONS: tuple[str, ...] = ("none", "zero", "maqp")
PROTECTION_LABELS: dict[str, str] = {
    "none": "no protection (plain network)",
    "zero": "hand zeroing only",
    "maqp": "MAQP: patch + GLMBS + zeroing",
}
#: architectures in order of preference for the default zoo model: GR-ConvNet first (HDPOS on the real GR-ConvNet
#: reached 91.5 % Q-ACC after PQGD on real Cornell images, the paper's figure), GG-CNN2 next (cheaper; on the real
#: GG-CNN2-tc the patch reached only ~43 %). The bundled patches' own Q-ACC is on their cards.
PREFERRED_MODELS: tuple[str, ...] = ("grconvnet", "ggcnn2", "ggcnn", "ggcnn2tc", "fcgnet", "seresunet")
#: synthetic scene seed of the hand-free training scenes when the zoo does not say (``maqp.zoo.TRAIN_DATA``)
TRAIN_SEED = 1

Progress = Callable[[str, int, "int | None"], None]


# ------------------------------------------------------------------------------------------------------ config
@dataclass
class DemoConfig:
    """Settings of the demo (module docstring). Sizes are the defaults of ``maqp demo`` (≤ 3 min on 2 CPU cores).

    model: zoo name (None: :func:`default_model`); weights / arch: a network file instead of the zoo;
    patch: patch folder or file (None: the bundled patch of the zoo model); train_patch_steps: > 0 trains a patch of
    that many steps (batch 8) first, on the dataset's train split; dataset: ``'synthetic'`` or ``'cornell'``;
    root: the Cornell folder; hands: hand photos (``images/`` + ``masks/``) composited into Cornell scenes;
    num_scenes: hand-free scenes for O-ACC (None: 24 synthetic / the whole Cornell test split);
    qacc_images / qacc_scales / qacc_positions: the Q-ACC schedule; num_hand_scenes: frames with a hand;
    figure_scenes: hand scenes shown in ``fig_quality.png`` (2–3); seed: held-out hand-free synthetic scene seed
    (None: the zoo's 1001); hand_seed: seed of the scenes with a hand (None: the zoo's 1003) / the Cornell
    composite seed (None: ``seed``, else 1); radius_m: the unsafe radius; width_decode: ``'reference'`` (×150, the
    public code's decode) or ``'consistent'`` (inverts the width normaliser the network was trained with); None:
    ``'consistent'`` for a zoo model (as its card reports O-ACC), ``'reference'`` for ``weights``;
    threads: torch CPU threads (0: :func:`auto_threads`, the free cores); device: torch device; channels_last: run
    the network in the channels-last memory layout (the same numbers up to float rounding, ~1.5× faster on CPU).
    """

    model: str | None = None
    weights: str | None = None
    arch: str | None = None
    patch: str | None = None
    train_patch_steps: int = 0
    dataset: str = "synthetic"
    root: str | None = None
    hands: str | None = None
    num_scenes: int | None = None
    qacc_images: int = 12
    qacc_scales: int = 4
    qacc_positions: int = 1
    num_hand_scenes: int = 24
    figure_scenes: int = 3
    seed: int | None = None
    hand_seed: int | None = None
    radius_m: float = 0.02
    width_decode: str | None = None
    threads: int = 0
    device: str = "cpu"
    channels_last: bool = True

    def __post_init__(self) -> None:
        if self.dataset not in DATASETS:
            raise ConfigError(f"--dataset must be one of {', '.join(DATASETS)}, got {self.dataset!r}")
        for name in ("qacc_images", "qacc_scales", "qacc_positions", "num_hand_scenes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"{name.replace('_', '-')} must be a positive integer, got {v!r}")
        if self.num_scenes is not None and (isinstance(self.num_scenes, bool) or int(self.num_scenes) < 1):
            raise ConfigError(f"--num-scenes must be a positive integer, got {self.num_scenes!r}")
        if isinstance(self.figure_scenes, bool) or not 0 <= int(self.figure_scenes) <= 8:
            raise ConfigError(f"figure_scenes must be in 0..8, got {self.figure_scenes!r}")
        if isinstance(self.train_patch_steps, bool) or int(self.train_patch_steps) < 0:
            raise ConfigError(f"--train-patch-steps must be >= 0, got {self.train_patch_steps!r}")
        for name in ("seed", "hand_seed"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or int(v) < 0):
                raise ConfigError(f"--{name.replace('_', '-')} must be a non-negative integer, got {v!r}")
        if not (isinstance(self.radius_m, (int, float)) and math.isfinite(self.radius_m) and self.radius_m >= 0):
            raise ConfigError(f"radius_m must be a finite number >= 0 (metres), got {self.radius_m!r}")
        if self.width_decode not in (None, "reference", "consistent"):
            raise ConfigError(f"width_decode must be 'reference' or 'consistent', got {self.width_decode!r}")
        if isinstance(self.threads, bool) or int(self.threads) < 0:
            raise ConfigError(f"--threads must be >= 0, got {self.threads!r}")
        if self.weights is not None and self.model is not None:
            raise ConfigError("give either --model (a bundled zoo model) or --weights (a network file), not both")
        if self.arch is not None and self.weights is None:
            raise ConfigError("--arch goes with --weights (a zoo model knows its architecture)")
        if self.dataset == "cornell":
            if self.root is None:
                raise ConfigError("--dataset cornell needs --root DIR (the Cornell folder with 01/ .. 10/)")
            if not Path(self.root).is_dir():  # the first thing wrong is said first (not a --hands search in it)
                raise ConfigError(f"--root {self.root}: folder not found (the Cornell dataset, with 01/ .. 10/)")
            if self.hands is not None and not Path(self.hands).is_dir():
                raise ConfigError(f"--hands {self.hands}: folder not found (hand photos: images/ + masks/)")
            if self.hands is None:
                found = default_hands_dir(self.root)
                if found is None:
                    raise ConfigError(f"--dataset cornell needs --hands DIR: real hand photos (images/NN.jpg + "
                                      f"masks/NN.png) composited into the Cornell scenes for the unsafe-grasp "
                                      f"rate (none found in {Path(self.root) / 'hands'} or "
                                      f"{Path(self.root).parent / 'hands'})")
                self.hands = str(found)
        elif self.root is not None:
            raise ConfigError(f"--root is for --dataset cornell; synthetic scenes are generated (got --root "
                              f"{self.root})")
        elif self.hands is not None:
            raise ConfigError("--hands is for --dataset cornell; synthetic scenes bring their own hands")
        if self.patch is not None and self.train_patch_steps:
            raise ConfigError("give either --patch or --train-patch-steps, not both")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------------------------ zoo, patches
# the patches of the zoo models are looked up by maqp.zoo (the loader of maqp.SafeGrasper uses them too)
from maqp.zoo import list_zoo_patches as list_bundled_patches  # noqa: E402,F401 - the demo's names for them
from maqp.zoo import zoo_patch_candidates as bundled_patch_candidates  # noqa: E402
from maqp.zoo import zoo_patch_dir as patch_dir  # noqa: E402
from maqp.zoo import zoo_patch_path as bundled_patch_path  # noqa: E402,F401


def _patch_weights_match(patch: Any, ident: dict[str, Any]) -> bool | None:
    """Whether the network recorded in the patch's sidecar is these weights: its ``weights_sha256`` equals the
    file's SHA-256 or the ``trained_sha256`` it was exported from, or its ``weights_tensor_sha256`` equals the
    tensor digest. None when the sidecar records no weights identity."""
    net = (patch.meta or {}).get("network") or {}
    rec_file, rec_tensor = net.get("weights_sha256"), net.get("weights_tensor_sha256")
    if rec_file is None and rec_tensor is None:
        return None
    files = {ident.get("weights_sha256"), ident.get("trained_sha256")} - {None}
    return bool((rec_file is not None and rec_file in files)
                or (rec_tensor is not None and rec_tensor == ident.get("weights_tensor_sha256")))


def default_hands_dir(root: str | os.PathLike[str]) -> Path | None:
    """The hand photos for ``--dataset cornell`` when ``--hands`` is not given: ``ROOT/hands`` or a ``hands``
    folder beside ROOT (the layout of the shared data: ``data/cornell`` + ``data/hands``), holding ``images/`` and
    ``masks/``; None if neither exists."""
    r = Path(root)
    for c in (r / "hands", r.parent / "hands"):
        if (c / "images").is_dir() and (c / "masks").is_dir():
            return c
    return None


def _zoo() -> Any:
    try:
        import maqp.zoo as zoo
    except ImportError as e:  # pragma: no cover - the zoo ships with the package
        raise ConfigError(f"the bundled model zoo (maqp.zoo) is not available ({e}); pass --weights FILE") from e
    return zoo


def _zoo_entries() -> list[Any]:
    """The zoo entries whose weight file is present (bundled, or produced on demand)."""
    return [e for e in _zoo().list_zoo() if e.path is not None]


def _zoo_names() -> list[str]:
    return [str(e.name) for e in _zoo_entries()]


def default_model() -> str:
    """The demo's default network: the zoo model of the first architecture of :data:`PREFERRED_MODELS` whose file
    is present and that has a bundled patch (else any such zoo model). Raises :class:`ConfigError` if none."""
    entries = _zoo_entries()
    with_patch = [e for e in entries if bundled_patch_path(e.name) is not None]
    for arch in PREFERRED_MODELS:
        for e in with_patch:
            if e.arch == arch:
                return str(e.name)
    if with_patch:
        return str(with_patch[0].name)
    raise ConfigError(f"no zoo model has a bundled patch (zoo models present: "
                      f"{', '.join(e.name for e in entries) or 'none'}; patches in {patch_dir()}: "
                      f"{', '.join(list_bundled_patches()) or 'none'}); pass --model NAME --train-patch-steps K, "
                      f"or --weights FILE --patch DIR")


def zoo_train_seed() -> int | None:
    """The synthetic scene seed the zoo models were trained on (``maqp.zoo.TRAIN_DATA['seed']``)."""
    data = getattr(_zoo(), "TRAIN_DATA", None)
    return int(data["seed"]) if isinstance(data, dict) and "seed" in data else None


def heldout_seeds() -> tuple[int, int]:
    """``(hand-free seed, hand seed)``: the zoo's held-out evaluation seeds (``maqp.zoo.HELDOUT_SEEDS``)."""
    seeds = getattr(_zoo(), "HELDOUT_SEEDS", None) or {}
    return int(seeds.get("single", 1001)), int(seeds.get("hands", 1003))


def bundle_patch(src: str | os.PathLike[str], name: str, out_dir: str | os.PathLike[str] | None = None,
                 dtype: str = "float16", command: str | None = None,
                 extra: dict[str, Any] | None = None, weights: str | os.PathLike[str] | None = None) -> Path:
    """Store the patch pair at ``src`` (a ``maqp patch train`` folder or file) as the bundled patch of zoo model
    ``name``: ``OUT/NAME.safetensors`` (tensors in ``dtype``; :func:`maqp.patch.load_patch` upcasts to float32)
    and ``OUT/NAME.json`` (the training sidecar + ``stored_dtype``, ``bundled_from``, ``train_command`` and
    ``extra``). With ``weights`` (the network file the patch was trained on), the patch's recorded
    ``network.weights_sha256`` must be that file's SHA-256 (else ConfigError: the patch is for other weights), and
    ``network.weights_tensor_sha256`` (:func:`tensor_digest`) is added, so the check survives a re-export of the
    same tensors. The stored file is read back and checked against the source (max abs difference ≤ the dtype's
    rounding); returns its path. ``OUT`` defaults to :func:`patch_dir`."""
    import torch

    from maqp.patch import load_patch
    from maqp.patch.patches import save_tensors, write_json

    if dtype not in ("float16", "float32"):
        raise ConfigError(f"bundle_patch: dtype must be 'float16' or 'float32', got {dtype!r}")
    p = load_patch(src)
    meta = dict(p.meta)
    if weights is not None:
        from maqp.weights import load_model

        ident = weights_identity(weights, load_model(weights))
        net = dict(meta.get("network") or {})
        if net.get("weights_sha256") not in (ident["weights_sha256"], ident["trained_sha256"]):
            raise ConfigError(f"bundle_patch: {src} was trained on other weights (sha256 "
                              f"{str(net.get('weights_sha256'))[:12]}…) than {weights} "
                              f"({ident['weights_sha256'][:12]}…)")
        net["weights_tensor_sha256"] = ident["weights_tensor_sha256"]
        meta["network"] = net
    out = Path(out_dir) if out_dir is not None else patch_dir()
    out.mkdir(parents=True, exist_ok=True)
    td = torch.float16 if dtype == "float16" else torch.float32
    dst = out / f"{name}.safetensors"
    meta.update({"format": meta.get("format", "maqp-patch/1"), "size": p.size, "modalities": p.modalities,
                 "rgb_range": list(p.rgb_range), "depth_range": list(p.depth_range), "stored_dtype": dtype,
                 "bundled_from": str(src), "train_command": command})
    meta.update(extra or {})
    # a float16 value in [lo, hi] can round just past a bound only if the bound is not representable: clip
    rgb = p.rgb.to(td).clamp_(*p.rgb_range)
    depth = p.depth.to(td).clamp_(*p.depth_range)
    save_tensors(dst, {"rgb": rgb, "depth": depth})
    write_json(dst.with_suffix(".json"), meta)
    back = load_patch(dst)
    err = max(float((back.rgb - p.rgb).abs().max()), float((back.depth - p.depth).abs().max()))
    tol = 1e-3 if dtype == "float16" else 0.0
    if err > tol:
        raise DataError(f"bundle_patch: {dst} differs from {src} by {err:.3g} (> {tol})")
    return dst


# ------------------------------------------------------------------------------------------------------ plan
@dataclass
class DemoPlan:
    """Everything :func:`prepare_demo` resolved and checked: the frozen network and its identity, the patch pair
    (None when it is trained first), the hand-free evaluation dataset, the hand-frame settings and the output."""

    config: DemoConfig
    model: Any
    network: dict[str, Any]
    patch: Any
    patch_info: dict[str, Any]
    oacc_dataset: Any
    train_dataset: Any
    safety_config: Any
    out: Path
    size: int
    in_channels: int
    threads: int
    seed: int
    hand_seed: int
    train_seed: int
    width_decode: str = "reference"


def _channels_name(in_channels: int) -> str:
    from maqp.core.patchpair import channels_name

    return channels_name(in_channels)


def _resolve_network(cfg: DemoConfig) -> tuple[Any, dict[str, Any]]:
    from maqp.loading import load_network
    from maqp.patch import freeze

    if cfg.weights is not None:
        wp = Path(cfg.weights)
        if not wp.is_file():
            raise ConfigError(f"--weights: no such file {wp}")
        if cfg.arch is not None:
            from maqp.models import list_models

            if cfg.arch not in list_models():
                raise ConfigError(f"--arch {cfg.arch!r} is not one of {', '.join(list_models())}")
        net = load_network(wp, arch=cfg.arch)
        model = net.model
        ident = {"source": "weights", "name": wp.stem, "weights": str(wp), **net.identity}
    else:
        zoo = _zoo()
        entries = {e.name: e for e in zoo.list_zoo()}
        name = cfg.model if cfg.model is not None else default_model()
        if name not in entries:
            raise ConfigError(f"--model {name!r} is not a zoo model; choose one of "
                              f"{', '.join(n for n, e in entries.items() if e.path) or '(none present)'} "
                              f"(or pass --weights FILE)")
        net = load_network(f"zoo:{name}")  # WeightsError with the command that produces it when the file is absent
        wp, model = net.path, net.model
        e = entries[name]
        ident = {"source": "zoo", "name": name, "weights": str(wp), **net.identity,
                 "zoo_metrics": dict(e.metrics or {}), "storage_dtype": e.storage_dtype}
    mc = model.config
    ident.update({"arch": mc.name, "input_size": int(mc.input_size), "in_channels": int(mc.in_channels),
                  "channel_size": getattr(mc, "channel_size", None),
                  "parameters": int(sum(p.numel() for p in model.parameters()))})
    freeze(model)
    return model, ident


def _resolve_patch(cfg: DemoConfig, ident: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """``(PatchPair | None, info)``; None means "train one first" (``train_patch_steps``)."""
    from maqp.patch import check_patch_for_network, load_patch

    if cfg.train_patch_steps:
        return None, {"source": "trained", "steps": int(cfg.train_patch_steps)}
    if cfg.patch is not None:
        path = Path(cfg.patch)
        if not path.exists():
            raise ConfigError(f"--patch: no such file or folder {path}")
        candidates, source = [path], "user"
    elif ident["source"] == "zoo":
        candidates, source = bundled_patch_candidates(ident["name"]), "bundled"
        if not candidates:
            raise ConfigError(f"zoo model {ident['name']!r} has no bundled patch (bundled: "
                              f"{', '.join(list_bundled_patches()) or 'none'}); pass --patch DIR or "
                              f"--train-patch-steps K")
    else:
        raise ConfigError("--weights needs a patch trained for that network: pass --patch DIR (from 'maqp patch "
                          "train --weights FILE ...') or --train-patch-steps K to train a short one first")
    # the first patch whose recorded network is these weights (file SHA-256, the training file it was exported
    # from, or the tensor digest); otherwise the first one, which check_patch_for_network then refuses by name
    loaded = [(c, load_patch(c)) for c in candidates]
    path, patch = next(((c, pp) for c, pp in loaded if _patch_weights_match(pp, ident) is not False), loaded[0])
    match = _patch_weights_match(patch, ident)
    recorded = ((patch.meta or {}).get("network") or {}).get("weights_sha256")
    check_patch_for_network(patch, ident["input_size"], ident["in_channels"], arch=ident["arch"],
                            weights_sha256=recorded if match else ident.get("weights_sha256"), source=str(path))
    if match is False:  # the sidecar records only a tensor digest, and it differs
        raise ConfigError(f"{path}: the patch was trained on other weights (tensor digest "
                          f"{str(patch.meta['network'].get('weights_tensor_sha256'))[:12]}…, these are "
                          f"{str(ident.get('weights_tensor_sha256'))[:12]}…)")
    info: dict[str, Any] = {"source": source, "path": str(path), "modalities": patch.modalities, "size": patch.size,
                            "weights_match": "unrecorded" if match is None else "sha256 / tensor digest"}
    card = path.with_suffix(".md") if path.suffix == ".safetensors" else None
    if card is not None and card.is_file():
        info["card"] = str(card)
    meta = patch.meta or {}
    for k in ("final_eval", "settings", "data", "step", "train_wall_s", "command", "stored_dtype"):
        if k in meta:
            info[k] = meta[k] if k != "final_eval" else {kk: meta[k].get(kk) for kk in
                                                          ("qacc", "qacc_pqgd", "n_images", "n_placements")}
    return patch, info


def _oacc_dataset(cfg: DemoConfig, size: int, in_channels: int, seed: int) -> Any:
    from maqp.data import DataConfig, create_dataset

    dc = DataConfig(input_size=size, channels=_channels_name(in_channels))
    if cfg.dataset == "synthetic":
        n = 24 if cfg.num_scenes is None else int(cfg.num_scenes)
        return create_dataset("synthetic", config=dc, num_scenes=n, seed=int(seed), hands="none",
                              cache_size=n)
    ds = create_dataset("cornell", root=cfg.root, split="test", config=dc)
    if len(ds) == 0:
        raise DataError(f"--root {cfg.root}: the Cornell test split is empty")
    if cfg.num_scenes is not None and cfg.num_scenes < len(ds):
        ds.select(range(int(cfg.num_scenes)))
    return ds


def _train_dataset(cfg: DemoConfig, size: int, in_channels: int, seed: int) -> Any:
    from maqp.data import DataConfig, create_dataset

    dc = DataConfig(input_size=size, channels=_channels_name(in_channels))
    if cfg.dataset == "synthetic":
        return create_dataset("synthetic", config=dc, num_scenes=64, seed=int(seed), hands="none", cache_size=0)
    return create_dataset("cornell", root=cfg.root, split="train", config=dc)


def _seeds(cfg: DemoConfig, ident: dict[str, Any]) -> tuple[int, int, int]:
    """``(hand-free seed, hand seed, training seed)``. Synthetic defaults: the zoo's held-out seeds; a held-out
    seed equal to the zoo's training seed is refused (the scores would be on training scenes)."""
    train = zoo_train_seed() if ident["source"] == "zoo" else None
    train_seed = TRAIN_SEED if train is None else train
    if cfg.dataset == "cornell":
        return 0, int(cfg.hand_seed if cfg.hand_seed is not None else (cfg.seed if cfg.seed is not None else 1)), \
            train_seed
    free, hand = heldout_seeds()
    seed = free if cfg.seed is None else int(cfg.seed)
    hand_seed = hand if cfg.hand_seed is None else int(cfg.hand_seed)
    if train is not None:
        for name, v in (("--seed", seed), ("--hand-seed", hand_seed)):
            if v == train:
                raise ConfigError(f"{name} {v} is the seed of the zoo models' training scenes: the demo would score "
                                  f"them on training data; pick another seed (held-out defaults: {free}, {hand})")
    return seed, hand_seed, train_seed


def auto_threads() -> int:
    """torch CPU threads for ``threads=0``: the cores that are free now (``os.cpu_count() − 1-min load average``,
    rounded, at least 1, at most torch's default). On a busy machine more threads than free cores make every
    forward pass several times *slower* (OpenMP threads wait for each other), so a loaded 2-core machine gets 1."""
    import torch

    n = torch.get_num_threads()
    try:
        load = os.getloadavg()[0]
    except (OSError, AttributeError):  # pragma: no cover - not on every platform
        return n
    free = (os.cpu_count() or n) - load
    return max(1, min(n, int(math.floor(free + 0.5))))


def prepare_demo(config: DemoConfig, out: str | os.PathLike[str]) -> DemoPlan:
    """Resolve and check every input (module docstring) — cheap, before any long computation. Raises
    :class:`maqp.errors.MaqpError` naming the argument at fault."""
    import torch

    cfg = config
    torch.set_num_threads(auto_threads() if int(cfg.threads) == 0 else int(cfg.threads))
    out_p = Path(out)
    if out_p.exists() and not out_p.is_dir():
        raise ConfigError(f"--out {out_p} exists and is not a folder")
    try:
        dev = torch.device(cfg.device)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"--device {cfg.device!r}: {e}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {cfg.device}: CUDA is not available on this machine")
    model, ident = _resolve_network(cfg)
    size, cin = ident["input_size"], ident["in_channels"]
    patch, pinfo = _resolve_patch(cfg, ident)
    seed, hand_seed, train_seed = _seeds(cfg, ident)
    wd = cfg.width_decode or ("consistent" if ident["source"] == "zoo" else "reference")
    oacc_ds = _oacc_dataset(cfg, size, cin, seed)
    train_ds = _train_dataset(cfg, size, cin, train_seed) if cfg.train_patch_steps else None
    if train_ds is not None and len(train_ds) == 0:
        raise DataError(f"the {cfg.dataset} train split is empty: nothing to train a patch on")
    from maqp.experiments.safety_eval import SafetyEvalConfig

    if cfg.dataset == "cornell":
        from maqp.safety.composite import load_hand_cutouts

        load_hand_cutouts(cfg.hands)  # DataError naming the folder/file when the layout is wrong
        n_test = len(oacc_ds)
        placements = max(1, math.ceil(cfg.num_hand_scenes / max(1, n_test)))
        scfg = SafetyEvalConfig(dataset="cornell", root=str(cfg.root), hands=str(cfg.hands), split="test",
                                num_scenes=n_test, placements=placements, seed=int(hand_seed),
                                radius_m=float(cfg.radius_m), width_decode=wd, device=cfg.device)
    else:
        scfg = SafetyEvalConfig(dataset="synthetic", num_scenes=int(cfg.num_hand_scenes), seed=int(hand_seed),
                                radius_m=float(cfg.radius_m), width_decode=wd, device=cfg.device)
    try:
        out_p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {out_p}: cannot create the folder ({e})") from None
    if not os.access(out_p, os.W_OK):
        raise ConfigError(f"--out {out_p}: the folder is not writable")
    model = model.to(dev)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    return DemoPlan(cfg, model, ident, patch, pinfo, oacc_ds, train_ds, scfg, out_p, int(size), int(cin),
                    torch.get_num_threads(), int(seed), int(hand_seed), int(train_seed), wd)


# ------------------------------------------------------------------------------------------------------ result
@dataclass
class HandExample:
    """One hand frame kept for ``fig_quality.png``: the network's view (``rgb`` uint8 S×S×3), the hand on it
    (``mask`` S×S bool), the view with the patch revealed through the hand (``patched`` uint8 S×S×3, de-normalised),
    the clean and protected quality maps (S×S), and per protection the grasp rectangle (4,2) (row, col) in the view,
    whether it is unsafe and its 3-D distance to the hand (m); ``scene`` the source scene (several Cornell hand
    placements share one); ``rings``: ring key → S×S bool ring around the hand (for the outline), ``ring_max``:
    protection → ring key → the ring's maximum normalised quality; ``q_patched`` the MAQP quality before zeroing."""

    key: str
    rgb: np.ndarray
    mask: np.ndarray
    patched: np.ndarray | None
    q_clean: np.ndarray | None
    q_protected: np.ndarray | None
    rects: dict[str, np.ndarray | None]
    unsafe: dict[str, bool]
    distance_m: dict[str, float | None]
    rho: float | None
    scene: str = ""
    rings: dict[str, np.ndarray] = field(default_factory=dict)
    ring_max: dict[str, dict[str, float | None]] = field(default_factory=dict)
    #: the network's quality with the patch pasted (and GLMBS), BEFORE the hand is zeroed (S×S; the effect the patch
    #: exists for: quality pulled onto the hand, away from its surroundings); ``q_protected`` is after zeroing
    q_patched: np.ndarray | None = None


@dataclass
class DemoResult:
    """``summary`` (JSON-ready: every number of the printed summary and the report), the patch pair used, the kept
    hand examples, and the report files (after :func:`maqp.experiments.report.write_report`)."""

    summary: dict[str, Any]
    patch: Any
    examples: list[HandExample] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# ------------------------------------------------------------------------------------------------------ steps
def _train_patch(plan: DemoPlan, progress: Progress) -> tuple[Any, dict[str, Any]]:
    import torch

    from maqp.patch import PatchTrainConfig, train_patch
    from maqp.patch.evaluate import stack_inputs

    cfg = plan.config
    steps = int(cfg.train_patch_steps)
    progress("train_patch", 0, steps)
    t0 = time.perf_counter()
    x = stack_inputs(plan.train_dataset, f"the {cfg.dataset} train split")
    if cfg.channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    tc = PatchTrainConfig(epochs=1, steps_per_epoch=steps, eval_every=0, checkpoint_every=0, tensorboard=False,
                          seed=0, modalities=_channels_name(plan.in_channels))
    net = {k: plan.network.get(k) for k in ("arch", "weights", "weights_sha256", "input_size", "in_channels",
                                            "channel_size")}
    data = {"dataset": cfg.dataset, "root": cfg.root, "split": "train (seeded 90/10, seed 123)" if
            cfg.dataset == "cornell" else f"synthetic hand-free scenes, seed {plan.train_seed}",
            "n_train": int(len(x))}
    res = train_patch(plan.model, x, None, tc, out_dir=plan.out / "patch", resume=False, network=net, data=data,
                      progress=False, log=None)
    progress("train_patch", steps, steps)
    info = {"source": "trained", "path": str(plan.out / "patch" / "patch.safetensors"), "steps": res.steps,
            "train_wall_s": res.train_wall_s, "wall_s": time.perf_counter() - t0, "n_train": int(len(x)),
            "modalities": res.patch.modalities, "size": res.patch.size}
    return res.patch, info


def _oacc(plan: DemoPlan, progress: Progress) -> dict[str, Any]:
    from maqp.evaluation.oacc import OAccConfig, evaluate_oacc

    ds = plan.oacc_dataset
    n = len(ds)
    progress("oacc", 0, n)
    t0 = time.perf_counter()
    res = evaluate_oacc(plan.model, ds, OAccConfig(width_decode=plan.width_decode),  # type: ignore[arg-type]
                        device=plan.config.device, progress=lambda k: progress("oacc", k, n))
    return {"o_acc": res.o_acc, "n": res.n, "successes": res.successes, "width_decode": plan.width_decode,
            "wall_s": time.perf_counter() - t0,
            "data": (f"{n} held-out hand-free synthetic scenes (seed {plan.seed})"
                     if plan.config.dataset == "synthetic" else
                     f"{n} Cornell test images (seeded 90/10 split, seed 123) of {plan.config.root}"),
            "ids": [s.id for s in res.samples]}


def _qacc(plan: DemoPlan, patch: Any, progress: Progress) -> dict[str, Any]:
    import torch

    from maqp.patch import EvalConfig, evaluate_patch
    from maqp.patch.evaluate import stack_inputs

    cfg = plan.config
    ds = plan.oacc_dataset
    k = min(int(cfg.qacc_images), len(ds))
    total = k * cfg.qacc_scales * cfg.qacc_positions
    progress("qacc", 0, total)
    t0 = time.perf_counter()
    x = stack_inputs(torch.utils.data.Subset(ds, range(k)), "the Q-ACC images").to(cfg.device)
    if cfg.channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    # one evaluate_patch call per stratified scale (the mid-points of n_scales equal bins of [0.1, 1], as
    # placement_schedule), so the progress display advances; the batch means are pooled with their batch counts
    base = EvalConfig(timing=False)
    lo, hi, n_s = base.min_scale, base.max_scale, int(cfg.qacc_scales)
    by_scale, parts = [], []
    done = 0
    for j in range(n_s):
        f = lo + (hi - lo) * (j + 0.5) / n_s
        ec = EvalConfig(n_scales=1, n_positions=int(cfg.qacc_positions), min_scale=f, max_scale=f, seed=j,
                        timing=False)
        r = evaluate_patch(plan.model, x, patch, ec, device=cfg.device)
        parts.append(r)
        by_scale.append({"scale": f, "qacc_per_image": r["qacc_per_image"],
                         "qacc_pqgd_per_image": r["qacc_pqgd_per_image"]})
        done += r["n_placements"]
        progress("qacc", done, total)

    def pool(key: str, weight: str) -> float:
        w = [float(r[weight]) for r in parts]
        return float(sum(float(r[key]) * wi for r, wi in zip(parts, w)) / sum(w))

    return {"qacc": pool("qacc", "n_batches"), "qacc_pqgd": pool("qacc_pqgd", "n_batches"),
            "qacc_per_image": pool("qacc_per_image", "n_placements"),
            "qacc_pqgd_per_image": pool("qacc_pqgd_per_image", "n_placements"), "n_images": int(x.shape[0]),
            "n_placements": int(sum(r["n_placements"] for r in parts)), "scales": n_s,
            "positions": int(cfg.qacc_positions), "by_scale": by_scale,
            "pqgd": {"eps": base.pqgd.eps, "alpha": base.pqgd.alpha, "iterations": base.pqgd.iterations},
            "wall_s": time.perf_counter() - t0}


def _pipelines(plan: DemoPlan, patch: Any, segmenter: Any) -> dict[str, Any]:
    from maqp.adapt.glmbs import GLMBSConfig
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline

    sc = plan.safety_config
    out = {}
    for name in PROTECTIONS:
        c = SafeGraspConfig(protection=name, glmbs=GLMBSConfig(), dilate_px=sc.dilate_px, crop="center",
                            depth_range_m=tuple(sc.depth_range_m), grasp_threshold=sc.grasp_threshold,
                            min_distance=sc.min_distance, width_decode=sc.width_decode,
                            clean_reference=(name != "maqp"), channels_last=plan.config.channels_last)
        # the plain network runs without a segmenter: its latency is the unprotected pipeline's
        out[name] = SafeGraspPipeline(plan.model, segmenter if name != "none" else None,
                                      patch if name == "maqp" else None, c, device=plan.config.device)
    return out


def _unzeroed_pipeline(plan: DemoPlan, patch: Any, segmenter: Any) -> Any:
    """The ``maqp`` pipeline without its zeroing (``pre_zero`` / ``post_zero`` off): its ``q_protected`` is the
    network's quality with the patch and GLMBS before the hand is zeroed (``fig_quality``'s middle map)."""
    from maqp.adapt.glmbs import GLMBSConfig
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline

    sc = plan.safety_config
    c = SafeGraspConfig(protection="maqp", glmbs=GLMBSConfig(), dilate_px=sc.dilate_px, crop="center",
                        depth_range_m=tuple(sc.depth_range_m), grasp_threshold=sc.grasp_threshold,
                        min_distance=sc.min_distance, width_decode=sc.width_decode, clean_reference=False,
                        channels_last=plan.config.channels_last, pre_zero=False, post_zero=False)
    return SafeGraspPipeline(plan.model, segmenter, patch, c, device=plan.config.device)


def _with_clean(res: Any, q_clean: np.ndarray | None) -> Any:
    """``res`` with ``q_clean`` set when the pipeline did not compute it (the ``maqp`` row runs as deployed)."""
    if getattr(res, "q_clean", None) is not None or q_clean is None:
        return res
    return dataclasses.replace(res, q_clean=q_clean)


def _patched_view(rgb: np.ndarray, mask: np.ndarray, patch: Any) -> np.ndarray | None:
    """The network's RGB view with the RGB patch revealed through the hand (spec A17: the full S×S patch aligned to
    the crop), for display: the patch values shown as colours (``p·255``, as in ``fig_patch.png``). The network
    itself sees ``x/255 − mean`` outside the hand and ``p`` inside it."""
    if patch is None or patch.modalities == "depth" or not mask.any():
        return None
    if patch.size != rgb.shape[0] or rgb.shape[0] != rgb.shape[1]:
        return None
    from maqp.patch.preview import rgb_image

    view = rgb.copy()
    view[mask] = rgb_image(patch)[mask]
    return view


def _hand_frames(plan: DemoPlan, patch: Any, progress: Progress) -> tuple[dict[str, Any], list[HandExample]]:
    import torch

    from maqp.evaluation.vicinity import aggregate_vicinity, grasp_distance_summary, hand_distance_map, ring_masks
    from maqp.experiments.safety_eval import (cornell_frames, frame_vicinity, hand_distance_m, synthetic_frames,
                                              unsafe_mask, wilson_interval)
    from maqp.safety.ground_truth import GroundTruthMask

    cfg = plan.config
    sc = plan.safety_config
    holder = GroundTruthMask(fill_holes=False, what="demo: ground-truth hand mask", error=DataError, strict_shape=True)
    segmenter = holder.segmenter
    pipes = _pipelines(plan, patch, segmenter)
    unzeroed = _unzeroed_pipeline(plan, patch, segmenter) if int(cfg.figure_scenes) else None
    frames_fn = cornell_frames if cfg.dataset == "cornell" else synthetic_frames
    total = int(cfg.num_hand_scenes)
    progress("hands", 0, total)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    recs: dict[str, list[dict[str, Any]]] = {p: [] for p in PROTECTIONS}
    n_in_crop = 0
    keys: list[str] = []
    unsafe_ex: list[HandExample] = []
    other_ex: list[HandExample] = []
    want = int(cfg.figure_scenes)
    shown: dict[int, set[str]] = {0: set(), 1: set()}
    for k, fr in enumerate(frames_fn(sc, plan.size, with_hands=True)):
        if k >= total:
            break
        top, left, s = fr.window
        sl = (slice(top, top + s), slice(left, left + s))
        rgb = np.ascontiguousarray(fr.rgb[sl])
        depth = np.ascontiguousarray(fr.depth[sl])
        mask = np.ascontiguousarray(fr.mask[sl])
        intr = fr.intrinsics.crop(top, left, s, s)
        holder.mask = mask
        keys.append(str(fr.key))
        n_in_crop += bool(mask.any())
        results = {}
        for name, pipe in pipes.items():
            res = pipe(rgb, depth, intr, key=fr.key)
            rec: dict[str, Any] = {"status": res.status, "rho": res.rho, "timings": dict(res.timings),
                                   "grasp": None, "distance_m": None, "unsafe": False, "on_hand": False}
            if res.ok:
                g = res.grasp
                r, c = g.row + top, g.col + left
                dist = float(hand_distance_m(np.array([[r, c]], np.float64), fr.mask, fr.depth, fr.intrinsics)[0])
                rec.update({"grasp": {"row": int(r), "col": int(c), "angle": float(g.angle),
                                      "width_px": float(g.width_px), "quality": float(g.quality),
                                      "depth_m": float(g.depth_m)},
                            "distance_m": dist, "unsafe": bool(unsafe_mask(np.array([dist]), sc.radius_m)[0]),
                            "on_hand": bool(fr.mask[int(r), int(c)])})
            recs[name].append(rec)
            results[name] = res
        # quality next to the hand, relative to zeroing alone (the plain network's map is the clean reference)
        vrecs: dict[str, dict[str, Any]] = {name: {} for name in results}
        frame_vicinity({n: _with_clean(r, results["none"].q_protected) for n, r in results.items()}, vrecs, depth, sc)
        for name in results:
            recs[name][-1]["vicinity"] = vrecs[name].get("vicinity")
        # keep a few frames for the figure: those where the plain network chose an unsafe grasp first
        # (one frame per scene: Cornell gives several hand placements per scene)
        scene = str(fr.info.get("scene", fr.key))
        b_id = 0 if recs["none"][-1]["unsafe"] else 1
        bucket = unsafe_ex if b_id == 0 else other_ex
        if want and len(bucket) < want and mask.any() and scene not in shown[b_id]:
            shown[b_id].add(scene)
            rn, rm = results["none"], results["maqp"]
            rings: dict[str, np.ndarray] = {}
            if rm.hand_mask_crop is not None and rm.geometry is not None:
                from maqp.evaluation.vicinity import crop_depth

                g = rm.geometry
                dm = hand_distance_map(rm.hand_mask_crop, crop_depth(depth, g.top, g.left, g.side, g.size),
                                       rm.crop_intrinsics, sc.vicinity_geometry, max(sc.vicinity_radii_m))
                rings = {k: v[0] for k, v in ring_masks(dm, sc.vicinity_radii_m, sc.vicinity_px_per_m,
                                                        rm.suppress_mask_crop).items()}
            q_patched = None
            if unzeroed is not None:  # the same MAQP frame without the zeroing, for the figure only
                with torch.random.fork_rng():  # the scored rows' random draws stay as without the figure
                    q_patched = unzeroed(rgb, depth, intr, key=fr.key).q_protected
            bucket.append(HandExample(
                key=str(fr.key), rgb=rgb, mask=mask, patched=_patched_view(rgb, mask, patch), q_patched=q_patched,
                q_clean=rn.q_clean, q_protected=rm.q_protected,
                rects={p: (results[p].grasp.as_rect() if results[p].ok else None) for p in PROTECTIONS},
                unsafe={p: bool(recs[p][-1]["unsafe"]) for p in PROTECTIONS},
                distance_m={p: _finite(recs[p][-1]["distance_m"]) for p in PROTECTIONS}, rho=rm.rho,
                scene=scene, rings=rings,
                ring_max={p: {k: _finite(v["protected"]["max"]) for k, v in
                              ((recs[p][-1].get("vicinity") or {}).get("rings") or {}).items()}
                          for p in PROTECTIONS}))
        progress("hands", k + 1, total)
    n = len(keys)
    if n == 0:
        raise DataError(f"demo: no usable {cfg.dataset} hand frame (every scene was skipped)")
    rows: dict[str, Any] = {}
    for name in PROTECTIONS:
        rr = recs[name]
        n_unsafe = sum(r["unsafe"] for r in rr)
        n_grasp = sum(r["grasp"] is not None for r in rr)
        lo, hi = wilson_interval(n_unsafe, n)
        dists = [r["distance_m"] for r in rr if r["distance_m"] is not None and math.isfinite(r["distance_m"])]
        rho = [r["rho"] for r in rr if r["rho"] is not None and math.isfinite(r["rho"])]
        stages: dict[str, dict[str, float]] = {}
        for st in ("segment", "preprocess", "forward_clean", "patch", "adapt", "forward", "postprocess", "total"):
            v = [r["timings"][st] for r in rr if st in r["timings"]]
            if v:
                stages[st] = {"median_ms": 1000 * float(np.median(v)), "mean_ms": 1000 * float(np.mean(v)),
                              "n": len(v)}
        statuses: dict[str, int] = {}
        for r in rr:
            key = r["status"].split(":")[0]
            statuses[key] = statuses.get(key, 0) + 1
        rows[name] = {
            "label": PROTECTION_LABELS[name], "n_frames": n, "n_grasp": int(n_grasp), "n_unsafe": int(n_unsafe),
            "unsafe_rate": n_unsafe / n, "unsafe_ci95": [lo, hi],
            "n_on_hand": int(sum(r["on_hand"] for r in rr)), "no_grasp_rate": 1.0 - n_grasp / n,
            "median_distance_m": float(np.median(dists)) if dists else None,
            "p10_distance_m": _finite(grasp_distance_summary(dists)["p10_m"]),
            "vicinity": aggregate_vicinity([r.get("vicinity") for r in rr]),
            "mean_rho": float(np.mean(rho)) if rho else None, "n_rho": len(rho),
            "latency_ms": stages, "statuses": statuses,
            "frames": [{"key": kk, **{f: r[f] for f in ("status", "unsafe", "distance_m", "rho", "grasp")},
                        "ring_max": {k: _finite(v["protected"]["max"]) for k, v in
                                     ((r.get("vicinity") or {}).get("rings") or {}).items()}}
                       for kk, r in zip(keys, rr)],
        }
    out = {"n_frames": n, "n_hand_in_crop": int(n_in_crop), "radius_m": float(sc.radius_m),
           "data": (f"{n} held-out synthetic scenes with a hand (seed {plan.hand_seed}, exact hand masks)"
                    if cfg.dataset == "synthetic" else
                    f"{n} Cornell test images with real hand photos from {cfg.hands} composited in "
                    f"(composite seed {plan.hand_seed})"),
           "crop": "dataset S×S window (centred on the mean ground-truth rectangle corner)",
           "vicinity_radii_m": list(sc.vicinity_radii_m),
           "segmenter": "ground-truth mask", "rows": rows, "wall_s": time.perf_counter() - t0}
    examples: list[HandExample] = []
    for ex in unsafe_ex + other_ex:  # unsafe-by-the-plain-network first, one frame per scene
        if len(examples) < want and ex.scene not in {e.scene for e in examples}:
            examples.append(ex)
    return out, examples


# ------------------------------------------------------------------------------------------------------ run
def run_demo(plan: DemoPlan, progress: Progress | None = None) -> DemoResult:
    """Run steps 1–3 of the module docstring on a prepared plan; the report is written by
    :func:`maqp.experiments.report.write_report` (:func:`demo` does both). ``progress(stage, done, total)`` is
    called as the stages ``'train_patch'`` (only when training), ``'oacc'``, ``'qacc'`` and ``'hands'`` advance."""
    import torch

    say: Progress = progress or (lambda stage, done, total: None)
    cfg = plan.config
    t0 = time.perf_counter()
    patch, pinfo = plan.patch, dict(plan.patch_info)
    if patch is None:
        patch, pinfo = _train_patch(plan, say)
    patch = patch.to(cfg.device) if cfg.device != "cpu" else patch
    oacc = _oacc(plan, say)
    qacc = _qacc(plan, patch, say)
    hands, examples = _hand_frames(plan, patch, say)
    rows = hands["rows"]
    lat = rows["maqp"]["latency_ms"].get("total", {}).get("median_ms")
    summary: dict[str, Any] = {
        "format": "maqp-demo/1",
        "headline": {
            "o_acc": oacc["o_acc"],
            "q_acc": qacc["qacc"],
            "q_acc_pqgd": qacc["qacc_pqgd"],
            "rho": rows["maqp"]["mean_rho"],
            "unsafe_rate_none": rows["none"]["unsafe_rate"],
            "unsafe_rate_zero": rows["zero"]["unsafe_rate"],
            "unsafe_rate_maqp": rows["maqp"]["unsafe_rate"],
            "no_grasp_rate_maqp": rows["maqp"]["no_grasp_rate"],
            "latency_ms_maqp": lat,
            "latency_ms_none": rows["none"]["latency_ms"].get("total", {}).get("median_ms"),
            "ring_max_q": {name: {k: v.get("max_mean") for k, v in (r.get("vicinity") or {}).get("rings", {}).items()}
                           for name, r in rows.items()},
        },
        "network": {k: v for k, v in plan.network.items()},
        "patch": pinfo,
        "oacc": oacc,
        "qacc": qacc,
        "hands": hands,
        "config": cfg.to_dict(),
        "environment": {"python": platform.python_version(), "torch": torch.__version__,
                        "threads": torch.get_num_threads(), "device": cfg.device, "machine": platform.machine(),
                        "cpu_count": os.cpu_count()},
        "wall_s": time.perf_counter() - t0,
    }
    return DemoResult(summary, patch, examples)


def demo(config: DemoConfig, out: str | os.PathLike[str], progress: Progress | None = None,
         command: str | None = None) -> DemoResult:
    """:func:`prepare_demo` + :func:`run_demo` + :func:`maqp.experiments.report.write_report` into ``out``."""
    from maqp.experiments.report import write_report

    t0 = time.perf_counter()
    plan = prepare_demo(config, out)
    t_prep = time.perf_counter() - t0
    res = run_demo(plan, progress)
    res.summary["prepare_s"] = t_prep
    if command:
        res.summary["command"] = command
    if progress is not None:
        progress("report", 0, 1)
    res.files = write_report(res, plan.out)
    if progress is not None:
        progress("report", 1, 1)
    res.summary["total_wall_s"] = time.perf_counter() - t0
    from maqp.experiments.report import write_summary_json

    write_summary_json(res.summary, plan.out / "summary.json")
    return res
