"""``maqp reproduce``: regenerate the paper's Tables 1–5 for the networks and datasets available.

A *job* is one (table, network, variant) measurement; it writes ``OUT/runs/table<T>/<network>__<variant>.json``
with every metric, the command line and configuration, the seeds, the weights (path + SHA-256), the data (sample
counts, source indices) and timings. The tables (``OUT/tables.md`` + ``OUT/tables.json``, :mod:`maqp.experiments.
tables`) are rendered from those JSON files only, so they can be rebuilt without recomputing anything
(:func:`rebuild_tables`, ``maqp reproduce --from-results DIR``).

What each table measures (paper §V, spec §3.4–§3.5, §4, §5.5, §6):

* **Table 1 / 2** (Cornell / OCID), variant ``maqp``: O-ACC of the clean network on the test split of the seeded
  90/10 split (and on ``all`` images), with :func:`maqp.evaluation.evaluate_oacc` (reference ×150 width decoding);
  an HDPOS patch trained at the budget (:func:`maqp.patch.train_patch`, init ``hdpos``, the modalities the network
  takes: ``rgbd``, or ``depth`` for a depth-only network); Q-ACC after PQGD (N_i = 1, the paper's number, spec A14)
  and of the pasted patch (AQP) with :func:`maqp.patch.evaluate_patch` on a deterministic placement schedule;
  runtime of [paste + PQGD + forward + ratio] per batch of 8 (the column) and per frame.
* **Table 3**, variants ``uniform`` (Fixed, both patches U(0, 1)) and ``hdpos`` (Adaptive): one patch per init,
  Q-ACC after PQGD; runtime of the hdpos variant.
* **Table 4**, variants ``unbalanced`` / ``balanced``: the hdpos patch of Table 1 evaluated with GLMBS
  (:class:`maqp.adapt.GLMBS`), ``balance='none'`` vs ``'step'`` (w_rgb = ρ), both with the adaptive depth bound;
  ρ = the mean of the per-frame sensitivity ratios S_d / S_rgb (and the post-balance ratio).
* **Table 5**, variants ``static`` / ``adaptive`` (N_i = 1, the paper's setting) and ``static_ni5`` /
  ``adaptive_ni5`` (N_i = 5): balanced GLMBS with ε'(d) = ε vs Eq. 19. With N_i = 1 and α = 0.008 < ε = 8/255 the
  projection never binds (spec §5.5 / A22), so the paper-setting pair is identical by construction; the N_i = 5
  variant is where the bound binds.

Budgets (:data:`BUDGETS`): ``smoke`` (minutes; tiny subsets, synthetic data when no root is given, random weights
when none are available: a plumbing check, not a measurement), ``cpu`` (the HDPOS acceptance schedule: 400 steps of
batch 8 per patch, full test split) and ``paper`` (50 epochs × 1000 steps, for a GPU via ``device``).

Everything is validated (table names, weight files and their architectures, dataset layouts, device, output
folder) by :func:`make_plan` before any computation starts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import math
import os
import platform
import shlex
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping, Sequence

from maqp.errors import ConfigError, DataError, MaqpError, WeightsError
from maqp.experiments.paper import NETWORKS, ROW_ARCHS, TABLE_IDS, TABLES

RUN_FORMAT = "maqp-reproduce-run/1"
MANIFEST_FORMAT = "maqp-reproduce/1"

#: the order jobs run in: Table 1 first, then 2, the cheap evaluation-only ablations 4 and 5, then 3 (which needs a
#: second patch per network)
TABLE_ORDER: tuple[int, ...] = (1, 2, 4, 5, 3)

#: the order networks run in within a table (the acceptance rows first); tables render in the paper's order
NETWORK_PRIORITY: tuple[str, ...] = ("grconvnet", "ggcnn2", "ggcnn", "fcgnet", "seresunet")

#: N_i of the Table 5 variant where the ε-projection binds
NI_BOUND = 5

#: the network a smoke run uses when no weights are given (the fastest row on a CPU): its zoo model, or a random
#: init with --no-zoo
SMOKE_NETWORK = "ggcnn2"

#: default architecture of a paper row when a network is created (random init) or trained
ROW_DEFAULT_ARCH: Mapping[str, str] = MappingProxyType(
    {"ggcnn": "ggcnn", "ggcnn2": "ggcnn2", "grconvnet": "grconvnet", "fcgnet": "fcgnet", "seresunet": "seresunet"}
)

#: the real checkpoints looked up in ``weights_dir`` per paper row, in order of preference
REAL_CHECKPOINTS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "grconvnet": ("grconvnet3_cornell_rgbd_ch16",),
        "ggcnn2": ("ggcnn2tc_cornell_rgbd", "ggcnn2_cornell_depth"),
        "ggcnn": ("ggcnn_cornell_depth",),
    }
)

#: what the report says about a real checkpoint standing for a paper row
CHECKPOINT_NOTES: Mapping[str, str] = MappingProxyType(
    {
        "grconvnet3_cornell_rgbd_ch16": "real checkpoint: skumra GR-ConvNet3, channel size 16, Cornell RGBD",
        "ggcnn2tc_cornell_rgbd": "real checkpoint: GG-CNN2 with transposed-conv upsampling (sawyermade), Cornell "
        "RGBD — the only RGBD GG-CNN2 checkpoint",
        "ggcnn2_cornell_depth": "real checkpoint: original GG-CNN2, depth only — Q-ACC of a depth patch "
        "(modalities = depth)",
        "ggcnn_cornell_depth": "real checkpoint: original GG-CNN, depth only — Q-ACC of a depth patch "
        "(modalities = depth)",
    }
)

#: PatchTrainConfig / AQPLossConfig fields a budget may override per network, with their `maqp patch train` flag
PATCH_OVERRIDE_FLAGS: Mapping[str, str] = MappingProxyType(
    {
        "epochs": "--epochs",
        "steps_per_epoch": "--steps-per-epoch",
        "batch_size": "--batch-size",
        "lr": "--lr",
        "lr_depth": "--lr-depth",
        "sigma_p": "--sigma-p",
        "depth_range": "--depth-range",
        "loss_mode": "--loss",
        "alpha_var": "--alpha-var",
        "beta_diff": "--beta-diff",
        "gamma_tv": "--gamma-tv",
        "soft_weight": "--soft-weight",
        "soft_tau": "--soft-tau",
    }
)
_LOSS_KEYS = {"loss_mode": "mode", "alpha_var": "alpha_var", "beta_diff": "beta_diff", "gamma_tv": "gamma_tv",
              "soft_weight": "soft_weight", "soft_tau": "soft_tau"}


# ==================================================================================================== budgets
@dataclass(frozen=True)
class Budget:
    """How much computation a reproduce run spends.

    Patch training: ``patch_epochs × patch_steps`` optimiser steps of ``patch_batch`` images (lr milestones at 0.6
    and 0.8 of the schedule, as the paper's epochs 30/40 of 50); ``patch_overrides`` per paper row (e.g. a loss
    setting found by the HDPOS acceptance runs). Evaluation: ``eval_scales × eval_positions`` placements of every
    test image; runtimes from ``timing_repeats`` calls after ``timing_warmup``. ``max_*_images`` cap the splits
    (None: all). ``synthetic_scenes``: scenes of the synthetic stand-in dataset. ``train_*``: the schedule of
    ``maqp train`` for networks trained on request.
    """

    name: str
    description: str
    patch_epochs: int
    patch_steps: int
    patch_batch: int
    eval_scales: int
    eval_positions: int
    timing_repeats: int
    timing_warmup: int
    max_train_images: int | None
    max_test_images: int | None
    max_all_images: int | None
    synthetic_scenes: int
    train_epochs: int
    train_steps: int
    train_batch: int
    random_weights: bool = False  # networks without weights get a seeded random init (plumbing checks only)
    random_input_size: int | None = None  # input side of those random networks (None: the architecture's)
    patch_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["patch_overrides"] = {k: {kk: list(vv) if isinstance(vv, tuple) else vv for kk, vv in v.items()}
                                for k, v in self.patch_overrides.items()}
        return d


BUDGETS: Mapping[str, Budget] = MappingProxyType(
    {
        "micro": Budget(
            name="micro",
            description="test-only: the smoke budget with 2 patch steps, one test image, 96-px random networks "
            "(with --no-zoo; else the zoo model)",
            patch_epochs=1, patch_steps=2, patch_batch=2, eval_scales=1, eval_positions=1, timing_repeats=1,
            timing_warmup=0, max_train_images=2, max_test_images=1, max_all_images=2, synthetic_scenes=12,
            train_epochs=1, train_steps=1, train_batch=2, random_weights=True, random_input_size=96,
        ),
        "smoke": Budget(
            name="smoke",
            description="a few minutes: 3 patch steps of batch 2 on 4 train images, 2 test images, one placement "
            "per image; synthetic data when no root is given; without weights one network, GG-CNN2, from the "
            "bundled zoo (random weights with --no-zoo) (plumbing, not a measurement)",
            patch_epochs=1, patch_steps=3, patch_batch=2, eval_scales=1, eval_positions=1, timing_repeats=1,
            timing_warmup=0, max_train_images=4, max_test_images=2, max_all_images=4, synthetic_scenes=20,
            train_epochs=1, train_steps=2, train_batch=2, random_weights=True,
        ),
        "cpu": Budget(
            name="cpu",
            description="hours on 2 CPU cores: 400 steps of batch 8 per patch (8 × 50, the HDPOS acceptance "
            "schedule), the whole test split, 8 scales × 4 positions per test image",
            patch_epochs=8, patch_steps=50, patch_batch=8, eval_scales=8, eval_positions=4, timing_repeats=5,
            timing_warmup=2, max_train_images=None, max_test_images=None, max_all_images=None,
            synthetic_scenes=200, train_epochs=10, train_steps=100, train_batch=8,
            # GG-CNN2: the best setting of the HDPOS exploration runs (150 steps: Q-ACC after PQGD 42.6 % with the
            # depth patch in the depth input range [-1, 1] (spec A2 option) vs 38.1 % with the paper's [0, 1])
            patch_overrides=MappingProxyType({"ggcnn2": MappingProxyType({"depth_range": (-1.0, 1.0)})}),
        ),
        "paper": Budget(
            name="paper",
            description="the paper's schedules: 50 epochs × 1000 steps of batch 8 per patch (lr ÷10 at epochs 30 "
            "and 40) and per trained network; for a GPU (--device cuda)",
            patch_epochs=50, patch_steps=1000, patch_batch=8, eval_scales=8, eval_positions=4, timing_repeats=20,
            timing_warmup=5, max_train_images=None, max_test_images=None, max_all_images=None,
            synthetic_scenes=1000, train_epochs=50, train_steps=1000, train_batch=8,
        ),
    }
)
PUBLIC_BUDGETS: tuple[str, ...] = ("smoke", "cpu", "paper")


def get_budget(name: str) -> Budget:
    """The :class:`Budget` called ``name``; ConfigError naming the known ones otherwise."""
    b = BUDGETS.get(str(name).strip().lower())
    if b is None:
        raise ConfigError(f"--budget {name!r} is not one of {', '.join(PUBLIC_BUDGETS)}")
    return b


# ==================================================================================================== config
@dataclass
class ReproduceConfig:
    """One ``maqp reproduce`` invocation (the CLI options).

    ``weights`` maps paper rows (``ggcnn``, ``ggcnn2``, ``grconvnet``, ``fcgnet``, ``seresunet``) to weight files
    (or ``zoo:NAME``); ``weights_dir`` is searched for the real checkpoints of :data:`REAL_CHECKPOINTS`;
    ``networks`` restricts the rows (None: every row with weights, or every row with ``train_missing``).
    ``dataset``/``root``: the data of Tables 1, 3, 4 and 5; ``ocid_root``: Table 2's. ``command``: the command line
    as typed (recorded next to the canonical one). ``work``: where trained patches, evaluation caches and
    created networks go (default: ``out``; large binary files you may not want next to the results).
    """

    budget: str = "smoke"
    tables: tuple[int, ...] = TABLE_IDS
    weights: dict[str, str] = field(default_factory=dict)
    weights_dir: str | None = None
    networks: tuple[str, ...] | None = None
    dataset: str = "cornell"
    root: str | None = None
    ocid_root: str | None = None
    out: str = "runs/reproduce"
    work: str | None = None
    device: str = "cpu"
    resume: bool = False
    overwrite: bool = False
    train_missing: bool = False
    use_zoo: bool = True
    seed: int = 0
    threads: int = 0
    command: str | None = None
    executor: str = "serial"  # serial | ray (maqp.experiments.executor; the records do not depend on it)
    address: str | None = None  # the Ray cluster to join (None: a local one on this machine)

    def canonical_command(self) -> str:
        """The ``maqp reproduce`` command line that reproduces this run (without --resume/--overwrite)."""
        parts = ["maqp", "reproduce", "--budget", self.budget, "--tables", ",".join(str(t) for t in self.tables)]
        for k in sorted(self.weights):
            parts += ["--weights", f"{k}={self.weights[k]}"]
        if self.weights_dir:
            parts += ["--weights-dir", str(self.weights_dir)]
        if self.networks:
            parts += ["--networks", ",".join(self.networks)]
        parts += ["--dataset", self.dataset]
        if self.root:
            parts += ["--root", str(self.root)]
        if self.ocid_root:
            parts += ["--ocid-root", str(self.ocid_root)]
        parts += ["--out", str(self.out)]
        if self.work:
            parts += ["--work", str(self.work)]
        parts += ["--device", self.device, "--seed", str(self.seed)]
        if self.threads:
            parts += ["--threads", str(self.threads)]
        if self.train_missing:
            parts.append("--train-missing")
        if not self.use_zoo:
            parts.append("--no-zoo")
        return shlex.join(parts)


def parse_tables(text: str | Sequence[int | str] | None) -> tuple[int, ...]:
    """``"1,2,5"`` / ``"table1,3"`` / ``[1, 3]`` → ``(1, 2, 5)``; ConfigError for an unknown table name."""
    if text is None:
        return TABLE_IDS
    items = text.split(",") if isinstance(text, str) else list(text)
    out: list[int] = []
    for raw in items:
        s = str(raw).strip().lower()
        if not s:
            continue
        if s == "all":
            return TABLE_IDS
        s = s.removeprefix("table").removeprefix("t").strip()
        if not s.isdigit() or int(s) not in TABLES:
            raise ConfigError(
                f"--tables: unknown table {str(raw).strip()!r}; the paper's tables are "
                f"{', '.join(str(t) for t in TABLE_IDS)} (e.g. --tables 1,4,5)"
            )
        if int(s) not in out:
            out.append(int(s))
    if not out:
        raise ConfigError("--tables: no table given (e.g. --tables 1,2,3,4,5)")
    return tuple(sorted(out))


def parse_networks(text: str | Sequence[str] | None) -> tuple[str, ...] | None:
    """``"grconvnet,ggcnn2"`` → ``('grconvnet', 'ggcnn2')`` (paper order); ConfigError for an unknown row."""
    if text is None:
        return None
    items = text.split(",") if isinstance(text, str) else list(text)
    names = [s.strip().lower().replace("-", "") for s in items if s.strip()]
    for n in names:
        if n not in NETWORKS:
            raise ConfigError(f"--networks: unknown network {n!r}; the paper's rows are {', '.join(NETWORKS)}")
    return tuple(n for n in NETWORKS if n in names) or None


def parse_weights(items: Sequence[str] | Mapping[str, str] | None) -> dict[str, str]:
    """``["grconvnet=path", ...]`` → ``{'grconvnet': 'path'}``; ConfigError for a malformed item or unknown row."""
    if items is None:
        return {}
    pairs = list(items.items()) if isinstance(items, Mapping) else []
    if not isinstance(items, Mapping):
        for item in items:
            if "=" not in item:
                raise ConfigError(f"--weights expects NAME=PATH (NAME one of {', '.join(NETWORKS)}), got {item!r}")
            k, v = item.split("=", 1)
            pairs.append((k, v))
    out: dict[str, str] = {}
    for k, v in pairs:
        name = k.strip().lower().replace("-", "")
        if name not in NETWORKS:
            raise ConfigError(f"--weights {k}=...: unknown network {k!r}; use one of {', '.join(NETWORKS)}")
        if not str(v).strip():
            raise ConfigError(f"--weights {k}=: the path is empty")
        out[name] = str(v).strip()
    return out


# ==================================================================================================== plan
@dataclass
class NetworkPlan:
    """Where a paper row's network comes from: ``source`` is ``user`` (--weights), ``weights-dir`` (a real
    checkpoint found there), ``zoo``, ``train`` (trained first with ``maqp train``) or ``random`` (smoke)."""

    network: str
    source: str
    path: str | None
    arch: str
    in_channels: int
    input_size: int
    note: str


@dataclass
class DataPlan:
    """A dataset a table runs on. ``tag`` names it in paths; ``stand_in`` says what it replaces (synthetic)."""

    tag: str
    name: str
    root: str | None
    kwargs: dict[str, Any]
    label: str
    stand_in: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Job:
    """One (table, network, variant) measurement; ``reason`` set when it cannot run."""

    table: int
    network: str
    variant: str
    data: DataPlan | None
    reason: str | None = None

    @property
    def key(self) -> str:
        return f"table{self.table}/{self.network}__{self.variant}"

    def path(self, out: Path) -> Path:
        return out / "runs" / f"table{self.table}" / f"{self.network}__{self.variant}.json"


@dataclass
class Plan:
    config: ReproduceConfig
    budget: Budget
    out: Path
    networks: dict[str, NetworkPlan]
    unavailable: dict[str, str]
    data: dict[int, DataPlan | None]
    data_reasons: dict[int, str]
    jobs: list[Job]

    def summary(self) -> str:
        todo = [j for j in self.jobs if j.reason is None]
        lines = [f"budget {self.budget.name}: {len(todo)} job(s), {len(self.jobs) - len(todo)} not run"]
        for n, p in self.networks.items():
            lines.append(f"  {NETWORKS[n]}: {p.source} {p.path or ''} ({p.arch}, {p.in_channels} ch)")
        for n, why in self.unavailable.items():
            lines.append(f"  {NETWORKS[n]}: not run ({why})")
        return "\n".join(lines)


def _zoo_module() -> Any | None:
    try:
        return importlib.import_module("maqp.zoo")
    except ModuleNotFoundError as e:
        if e.name not in ("maqp.zoo", "maqp"):
            raise
        return None


def _zoo_names(zoo: Any) -> list[str]:
    """The zoo models whose weight file is present (bundled, or produced on demand), in the zoo's order."""
    return [e.name for e in zoo.list_zoo() if e.path is not None]


def zoo_entry(network: str) -> str | None:
    """The name of a present zoo model standing for paper row ``network`` (``maqp.zoo.list_zoo``), or None.

    A zoo name stands for a row when it is the row name followed by ``_`` (``ggcnn2_synth_rgbd`` for ``ggcnn2``;
    it does not stand for ``ggcnn``); a recipe without a weight file (``seresunet_synth_rgbd`` until
    ``maqp zoo train`` produced it) does not count.
    """
    zoo = _zoo_module()
    if zoo is None:
        return None
    for name in _zoo_names(zoo):
        base = name.lower()
        if base == network or base.startswith(network + "_"):
            return name
    return None


def _zoo_path(name: str) -> str:
    """The weight file of zoo model ``name`` (:func:`maqp.zoo.zoo_path`; WeightsError when absent)."""
    from maqp.zoo import zoo_path

    return str(zoo_path(name))


def _load_network_file(path: str, arch: str | None, network: str, what: str) -> Any:
    """Load ``path`` (``zoo:NAME`` allowed) and check its architecture fits paper row ``network``."""
    from maqp.weights import load_model

    if not path.startswith("zoo:") and not Path(path).is_file():
        raise WeightsError(f"{what}: weight file not found: {path} (pass --weights {network}=PATH to an existing "
                           ".safetensors file)")
    try:
        model = load_model(path, arch=arch)
    except MaqpError as e:
        raise WeightsError(f"{what}: {e}") from None
    if model.config.name not in ROW_ARCHS[network]:
        raise WeightsError(
            f"{what}: {path} holds a {model.config.name} network, not {NETWORKS[network]} "
            f"(expected {' or '.join(ROW_ARCHS[network])}); pass the right file as --weights {network}=PATH"
        )
    return model


def _known_checkpoint(path: str) -> str | None:
    from maqp.models.registry import PRETRAINED

    stem = Path(path).name.removesuffix(".safetensors")
    return stem if stem in PRETRAINED else None


def _resolve_network(network: str, cfg: ReproduceConfig, budget: Budget) -> NetworkPlan | str:
    """A :class:`NetworkPlan` for ``network``, or the reason it cannot run (a string)."""
    from maqp.models import get_model_config
    from maqp.models.registry import PRETRAINED

    if network in cfg.weights:
        path = cfg.weights[network]
        tag = _known_checkpoint(path)
        arch = PRETRAINED[tag].arch if tag else None
        model = _load_network_file(path, arch, network, f"--weights {network}")
        note = CHECKPOINT_NOTES.get(tag or "", "user weights")
        if path.startswith("zoo:"):
            note = f"zoo model {path[4:]} (synthetic-trained)"
        return NetworkPlan(network, "user", path, model.config.name, model.config.in_channels,
                           model.config.input_size, note)
    if cfg.weights_dir:
        for tag in REAL_CHECKPOINTS.get(network, ()):
            p = Path(cfg.weights_dir) / PRETRAINED[tag].filename
            if p.is_file():
                model = _load_network_file(str(p), PRETRAINED[tag].arch, network, f"--weights-dir {cfg.weights_dir}")
                return NetworkPlan(network, "weights-dir", str(p), model.config.name, model.config.in_channels,
                                   model.config.input_size, CHECKPOINT_NOTES[tag])
    if cfg.use_zoo:
        name = zoo_entry(network)
        if name is not None:
            spec = f"zoo:{name}"
            model = _load_network_file(spec, None, network, f"zoo model {name}")
            return NetworkPlan(network, "zoo", spec, model.config.name, model.config.in_channels,
                               model.config.input_size, f"zoo model {name} (synthetic-trained, no real weights)")
    arch = ROW_DEFAULT_ARCH[network]
    mc = get_model_config(arch)
    if cfg.train_missing:
        return NetworkPlan(network, "train", None, arch, 4, mc.input_size,
                           f"trained here with maqp train ({budget.train_epochs} × {budget.train_steps} steps of "
                           f"batch {budget.train_batch}) on the train split")
    if budget.random_weights:
        return NetworkPlan(network, "random", None, arch, 4, budget.random_input_size or mc.input_size,
                           "seeded random init (smoke budget: no weights given; numbers are meaningless)")
    return (f"no weights: pass --weights {network}=PATH" + (" (or --weights-dir)" if network in REAL_CHECKPOINTS
                                                             else "") + ", or --train-missing")


def _check_device(device: str) -> None:
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"--device {device!r} is not a torch device (use cpu or cuda[:N])") from None
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {device!r}: only cpu and cuda[:N] are supported")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available here; use --device cpu")


def _check_dataset(d: DataPlan, what: str) -> None:
    """Open dataset ``d`` (index only) so that a wrong root or layout fails now, naming ``what``."""
    from maqp.data import DataConfig, create_dataset

    try:
        ds = create_dataset(d.name, root=d.root, split="all", config=DataConfig(), **d.kwargs)
    except MaqpError as e:
        raise type(e)(f"{what}: {e}") from None
    if len(ds) < 2:
        raise DataError(f"{what}: {d.root or d.name} holds {len(ds)} sample(s); the 90/10 split needs at least 2")


def _primary_data(cfg: ReproduceConfig, budget: Budget) -> DataPlan:
    name = cfg.dataset.strip().lower()
    if name == "synthetic" or (cfg.root is None and budget.random_weights):
        stand = None if name == "synthetic" else f"synthetic single-object scenes stand in for {name} (no --root)"
        return DataPlan("synthetic", "synthetic", None, {"num_scenes": budget.synthetic_scenes, "seed": cfg.seed},
                        f"synthetic single-object scenes ({budget.synthetic_scenes}, seed {cfg.seed})", stand)
    if cfg.root is None:
        raise ConfigError(f"--root: the {name} dataset folder is required for --budget {budget.name} "
                          "(or use --dataset synthetic)")
    return DataPlan(name, name, str(cfg.root), {}, f"{name} ({cfg.root})")


def _ocid_data(cfg: ReproduceConfig, budget: Budget) -> tuple[DataPlan | None, str | None]:
    if cfg.ocid_root is not None:
        return DataPlan("ocid", "ocid", str(cfg.ocid_root), {}, f"ocid ({cfg.ocid_root})"), None
    if budget.random_weights:
        return DataPlan("synthetic-clutter", "synthetic", None,
                        {"num_scenes": budget.synthetic_scenes, "seed": cfg.seed, "clutter": True},
                        f"synthetic cluttered scenes ({budget.synthetic_scenes}, seed {cfg.seed})",
                        "synthetic cluttered scenes stand in for OCID (no --ocid-root)"), None
    return None, "OCID not available (pass --ocid-root DIR with the OCID_grasp layout)"


def _unselected_reason(network: str, cfg: ReproduceConfig) -> str:
    """Why a row left out by ``--networks`` is not run (saying whether weights would be available)."""
    from maqp.models.registry import PRETRAINED

    has = network in cfg.weights or (cfg.use_zoo and zoo_entry(network) is not None) or bool(
        cfg.weights_dir and any((Path(cfg.weights_dir) / PRETRAINED[t].filename).is_file()
                                for t in REAL_CHECKPOINTS.get(network, ())))
    if has:
        return "not selected (--networks)"
    return (f"no weights (pass --weights {network}=PATH, or --train-missing); not in --networks")


def identity_hash(obj: Any) -> str:
    """A short stable hash of a JSON-able object (settings that must match for --resume)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def make_plan(config: ReproduceConfig) -> Plan:
    """Validate ``config`` and list the jobs, without any heavy computation.

    Raises ConfigError (unknown budget/table/network, bad device, an output folder holding another run),
    WeightsError (a weight file missing or of the wrong architecture, weights missing for a requested network) or
    DataError (a dataset root without the expected layout) — each naming the option at fault.
    """
    cfg = config
    budget = get_budget(cfg.budget)
    cfg.tables = parse_tables(cfg.tables)
    cfg.weights = parse_weights(cfg.weights)
    if cfg.networks is not None:
        cfg.networks = parse_networks(cfg.networks)
    if cfg.seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {cfg.seed}")
    if cfg.resume and cfg.overwrite:
        raise ConfigError("--resume and --overwrite exclude each other")
    _check_device(cfg.device)
    from maqp.experiments.executor import check_executor

    check_executor(cfg.executor, cfg.address)
    if cfg.weights_dir is not None and not Path(cfg.weights_dir).is_dir():
        raise WeightsError(f"--weights-dir: folder not found: {cfg.weights_dir}")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a folder")
    if out.is_dir() and (out / "runs").is_dir() and any((out / "runs").rglob("*.json")):
        if not (cfg.resume or cfg.overwrite):
            raise ConfigError(f"--out {out} already holds a reproduce run; pass --resume to continue it, "
                              "--overwrite to replace it, or choose another --out")

    wanted_rows = {n for t in cfg.tables for n in TABLES[t].networks}
    if cfg.networks is not None:
        for n in cfg.networks:
            if n not in wanted_rows:
                raise ConfigError(f"--networks {n}: none of --tables {','.join(map(str, cfg.tables))} has a "
                                  f"{NETWORKS[n]} row")
    for n in cfg.weights:
        if n not in wanted_rows:
            raise ConfigError(f"--weights {n}=...: none of --tables {','.join(map(str, cfg.tables))} has a "
                              f"{NETWORKS[n]} row")

    networks: dict[str, NetworkPlan] = {}
    unavailable: dict[str, str] = {}
    explicit = cfg.networks is not None
    candidates = cfg.networks if explicit else tuple(n for n in NETWORKS if n in wanted_rows)
    for n in candidates:
        r = _resolve_network(n, cfg, budget)
        if isinstance(r, str):
            unavailable[n] = r
        else:
            networks[n] = r
    if explicit and unavailable:
        n, why = next(iter(unavailable.items()))
        raise WeightsError(f"--networks {n}: weights missing for {NETWORKS[n]} — {why}")
    if not explicit and budget.random_weights and not cfg.train_missing:
        # smoke: the rows with weights given (--weights, --weights-dir), else one network (SMOKE_NETWORK): its zoo
        # model when the zoo has one, a random init otherwise (the other zoo rows would only add minutes)
        given = {k: v for k, v in networks.items() if v.source in ("user", "weights-dir")}
        if given:
            networks = given
        else:
            first = SMOKE_NETWORK if SMOKE_NETWORK in networks else next(iter(networks))
            networks = {first: networks[first]}
        unavailable = {n: "not selected: the smoke budget runs one network unless weights are given"
                       for n in candidates if n not in networks}
    if not networks:
        raise WeightsError("no network to run: weights missing for every row of the requested tables — pass "
                           "--weights NAME=PATH, --weights-dir DIR (real checkpoints), or --train-missing")

    data: dict[int, DataPlan | None] = {}
    reasons: dict[int, str] = {}
    primary = _primary_data(cfg, budget)
    for t in cfg.tables:
        if TABLES[t].dataset == "ocid":
            d, why = _ocid_data(cfg, budget)
            data[t] = d
            if why:
                reasons[t] = why
        else:
            data[t] = primary
    checked: set[str] = set()
    for t, d in data.items():
        if d is not None and d.tag not in checked:
            what = "--ocid-root" if d.tag == "ocid" else ("--root" if d.root else f"--dataset {d.name}")
            _check_dataset(d, what)
            checked.add(d.tag)

    jobs: list[Job] = []
    for t in sorted(cfg.tables, key=TABLE_ORDER.index):
        tab = TABLES[t]
        for n in sorted(tab.networks, key=NETWORK_PRIORITY.index):
            for v in tab.variants:
                reason = None
                if n not in networks:
                    reason = unavailable.get(n) or _unselected_reason(n, cfg)
                jobs.append(Job(t, n, v, data[t], reasons.get(t) or reason))
    plan = Plan(cfg, budget, out, networks, unavailable, data, reasons, jobs)
    if cfg.resume:
        _check_resume(plan)
    return plan


def _job_identity(plan: Plan, job: Job, weights_sha: str | None) -> str:
    b = plan.budget.to_dict()
    b.pop("description", None)
    return identity_hash({"budget": b, "table": job.table, "network": job.network, "variant": job.variant,
                          "weights_sha256": weights_sha, "data": job.data.to_dict() if job.data else None,
                          "seed": plan.config.seed})


def _check_resume(plan: Plan) -> None:
    """--resume: every finished job JSON in OUT must come from the same settings (else ConfigError, now)."""
    for job in plan.jobs:
        p = job.path(plan.out)
        if not p.is_file():
            continue
        try:
            doc = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"--resume: {p} is not valid JSON ({e}); delete it to recompute that job") from None
        if doc.get("status") != "ok":
            continue
        want = doc.get("budget", {}).get("name")
        if want != plan.budget.name:
            raise ConfigError(f"--resume: {p} was measured with --budget {want}, not {plan.budget.name}; "
                              "use the same budget, --overwrite, or another --out")


# ==================================================================================================== runner
def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _env() -> dict[str, Any]:
    import torch

    return {"torch": torch.__version__, "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def _write_json(path: Path, obj: Any) -> None:
    from maqp.train.state import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default, allow_nan=True) + "\n")


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o):
        return asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o)!r}")


def _pct(v: float | None) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else 100.0 * float(v)


def _channels(in_channels: int) -> str:
    from maqp.core.patchpair import channels_name

    return channels_name(in_channels)


class _Runner:
    """Executes the jobs of a :class:`Plan`, caching networks, inputs, patches and evaluations."""

    def __init__(self, plan: Plan, log: Callable[[str], None]) -> None:
        self.plan = plan
        self.cfg = plan.config
        self.budget = plan.budget
        self.out = plan.out
        self.work = Path(self.cfg.work) if self.cfg.work else plan.out
        self.log = log
        self._models: dict[str, tuple[Any, dict[str, Any]]] = {}
        self._data: dict[tuple, Any] = {}
        self._patches: dict[tuple, tuple[Any, dict[str, Any]]] = {}
        self._evals: dict[tuple, dict[str, Any]] = {}
        self._oacc: dict[tuple, dict[str, Any]] = {}
        import torch

        self.device = torch.device(self.cfg.device)
        self.channels_last = self.device.type == "cpu"

    # ------------------------------------------------------------------ networks
    def _materialise(self, net: NetworkPlan) -> None:
        """Create (random) or train the weights of ``net`` when it has no file yet."""
        import torch

        if net.path is not None:
            return
        from maqp.models import create_model, get_model_config
        from maqp.models.base import default_preprocessing
        from maqp.weights import save_weights

        if net.source == "random":
            p = self.work / "networks" / f"{net.network}__random.safetensors"
            if not p.is_file():
                with torch.random.fork_rng():
                    torch.manual_seed(self.cfg.seed)
                    model = create_model(net.arch, in_channels=net.in_channels)
                mc = get_model_config(net.arch)
                p.parent.mkdir(parents=True, exist_ok=True)
                save_weights(p, model.state_dict(), {
                    "arch": net.arch, "in_channels": net.in_channels, "channel_size": mc.channel_size,
                    "input_size": net.input_size, "width_scale_train": mc.width_scale_train,
                    "preprocessing": default_preprocessing(net.in_channels),
                    "provenance": {"source": f"random init, torch.manual_seed({self.cfg.seed})", "created": _now(),
                                   "command": self.cfg.canonical_command()},
                })
            net.path = str(p)
            return
        if net.source == "train":
            from maqp.train import TrainConfig, train

            d = self.plan.data.get(1) or next(v for v in self.plan.data.values() if v is not None)
            run = self.work / "networks" / net.network
            tc = TrainConfig(
                arch=net.arch, dataset=d.name, out=str(run), root=d.root, dataset_kwargs=dict(d.kwargs),
                in_channels=net.in_channels, epochs=self.budget.train_epochs, steps_per_epoch=self.budget.train_steps,
                batch_size=self.budget.train_batch, seed=self.cfg.seed, device=self.cfg.device,
                resume=(run / "config.json").is_file(), quiet=True, progress=False,
                command=f"{self.cfg.canonical_command()} --train-missing",
            )
            self.log(f"training {NETWORKS[net.network]} ({net.arch}) with maqp train: {tc.epochs} × "
                     f"{tc.steps_per_epoch} steps of batch {tc.batch_size} on {d.label}")
            summary = train(tc)
            path = summary.last_weights or summary.best_weights  # last: no model selection on the test split
            if path is None:
                raise ConfigError(f"maqp train of {net.network} in {run} wrote no weights")
            net.path = str(path)
            net.note += f"; weights {path}"
            return
        raise ConfigError(f"{net.network}: no weights")  # pragma: no cover - make_plan guarantees a source

    def model(self, network: str) -> tuple[Any, dict[str, Any]]:
        """``(frozen model on the device, identity)`` of a paper row."""
        if network in self._models:
            return self._models[network]
        import torch

        from maqp.patch import freeze
        from maqp.patch.patches import sha256_file
        from maqp.weights import load_model

        net = self.plan.networks[network]
        self._materialise(net)
        tag = _known_checkpoint(net.path) if net.path and not net.path.startswith("zoo:") else None
        from maqp.models.registry import PRETRAINED

        model = load_model(net.path, arch=PRETRAINED[tag].arch if tag else None)
        freeze(model)
        model = model.to(self.device)
        if self.channels_last:
            model = model.to(memory_format=torch.channels_last)
        file = net.path if not net.path.startswith("zoo:") else _zoo_path(net.path[4:])
        ident = {
            "network": network, "display": NETWORKS[network], "source": net.source, "path": net.path,
            "file": file, "sha256": sha256_file(file) if file else None, "arch": model.config.name,
            "in_channels": model.config.in_channels, "channel_size": getattr(model.config, "channel_size", None),
            "input_size": model.config.input_size, "width_scale_train": model.config.width_scale_train,
            "modalities": _channels(model.config.in_channels), "note": net.note,
        }
        self._models[network] = (model, ident)
        return model, ident

    # ------------------------------------------------------------------ data
    def dataset(self, d: DataPlan, split: str, ident: dict[str, Any], limit: int | None) -> Any:
        from torch.utils.data import Subset

        from maqp.data import DataConfig, create_dataset

        key = ("ds", d.tag, split, ident["input_size"], ident["in_channels"], ident["width_scale_train"], limit)
        if key not in self._data:
            dc = DataConfig(input_size=ident["input_size"], channels=ident["modalities"],
                            width_scale=ident["width_scale_train"])
            ds = create_dataset(d.name, root=d.root, split=split, config=dc, **d.kwargs)
            src = [int(i) for i in getattr(ds, "source_indices", range(len(ds)))]
            if limit is not None and len(ds) > limit:
                ds = Subset(ds, list(range(limit)))
                src = src[:limit]
            self._data[key] = (ds, src)
        return self._data[key]

    def inputs(self, d: DataPlan, split: str, ident: dict[str, Any], limit: int | None) -> tuple[Any, list[int]]:
        """``(x N×C×S×S on the device, source indices)`` of a split."""
        import torch

        from maqp.patch import stack_inputs

        key = ("x", d.tag, split, ident["input_size"], ident["in_channels"], limit)
        if key not in self._data:
            ds, src = self.dataset(d, split, ident, limit)
            x = stack_inputs(ds, f"the {split} split of {d.label}").to(self.device)
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            self._data[key] = (x, src)
        return self._data[key]

    def data_info(self, d: DataPlan, ident: dict[str, Any]) -> dict[str, Any]:
        _, tr = self.dataset(d, "train", ident, self.budget.max_train_images)
        _, te = self.dataset(d, "test", ident, self.budget.max_test_images)
        full, _ = self.dataset(d, "all", ident, None)
        return {**d.to_dict(), "split": "seeded 90/10 image-wise shuffle, seed 123 (maqp.data.seeded_split)",
                "n_samples": len(full), "n_train": len(tr), "n_test": len(te),
                "train_source_indices": tr, "test_source_indices": te,
                "max_train_images": self.budget.max_train_images, "max_test_images": self.budget.max_test_images}

    # ------------------------------------------------------------------ O-ACC
    def oacc(self, d: DataPlan, network: str) -> dict[str, Any]:
        key = (d.tag, network)
        if key in self._oacc:
            return self._oacc[key]
        from maqp.evaluation import OAccConfig, evaluate_oacc

        model, ident = self.model(network)
        res: dict[str, Any] = {}
        for split, limit in (("test", self.budget.max_test_images), ("all", self.budget.max_all_images)):
            ds, src = self.dataset(d, split, ident, limit)
            for decode in ("reference", "consistent"):
                t0 = time.perf_counter()
                r = evaluate_oacc(model, ds, OAccConfig(width_decode=decode), device=self.device)  # type: ignore[arg-type]
                res[f"{split}_{decode}"] = {"o_acc": r.o_acc, "n": r.n, "successes": r.successes,
                                            "wall_s": time.perf_counter() - t0,
                                            "per_sample": [bool(s.success) for s in r.samples],
                                            "source_indices": src}
        self._oacc[key] = res
        return res

    # ------------------------------------------------------------------ patches
    def patch_config(self, network: str, init: str, modalities: str) -> Any:
        from maqp.patch import AQPLossConfig, EvalConfig, PatchTrainConfig

        b = self.budget
        ov = dict(b.patch_overrides.get(network, {}))
        loss = AQPLossConfig(**{_LOSS_KEYS[k]: ov.pop(k) for k in list(ov) if k in _LOSS_KEYS})
        kw: dict[str, Any] = {"epochs": b.patch_epochs, "steps_per_epoch": b.patch_steps, "batch_size": b.patch_batch}
        kw.update(ov)
        if "depth_range" in kw:
            kw["depth_range"] = tuple(kw["depth_range"])
        return PatchTrainConfig(init=init, modalities=modalities, loss=loss, seed=self.cfg.seed,
                                eval=EvalConfig(n_positions=1, timing=False), eval_every=0, tensorboard=False,
                                checkpoint_every=50, **kw)

    def patch(self, d: DataPlan, network: str, init: str) -> tuple[Any, dict[str, Any]]:
        """Train (or resume, or reuse) the patch of ``network`` with ``init`` on ``d``'s train split."""
        key = (d.tag, network, init)
        if key in self._patches:
            return self._patches[key]
        from maqp.patch import load_patch, train_patch
        from maqp.patch.patches import sha256_file

        model, ident = self.model(network)
        pcfg = self.patch_config(network, init, ident["modalities"])
        pdir = self.work / "patches" / d.tag / f"{network}__{init}"
        x_tr, src = self.inputs(d, "train", ident, self.budget.max_train_images)
        info = self.data_info(d, ident)
        self.log(f"  patch {NETWORKS[network]} init={init} modalities={pcfg.modalities}: {pcfg.total_steps} steps "
                 f"of batch {pcfg.batch_size} on {x_tr.shape[0]} train images -> {pdir}")
        t0 = time.perf_counter()
        res = train_patch(model, x_tr, None, pcfg, out_dir=pdir, resume=True,
                          network={k: ident[k] for k in ("arch", "path", "sha256", "input_size", "in_channels")}
                          | {"weights_sha256": ident["sha256"]},
                          data={k: info[k] for k in ("tag", "name", "root", "n_train", "train_source_indices")},
                          progress=False, log=lambda s: self.log("    " + s))
        patch = load_patch(pdir)  # the saved float tensors (what a later --resume or `maqp patch evaluate` reads)
        pinfo = {
            "dir": str(pdir), "sha256": sha256_file(pdir / "patch.safetensors"), "init": init,
            "modalities": pcfg.modalities, "steps": res.steps, "resumed_from": res.resumed_from,
            "train_wall_s": res.train_wall_s, "wall_s_this_call": time.perf_counter() - t0,
            "settings": pcfg.to_dict(), "equivalent_command": self._patch_command(network, ident, d, pdir, pcfg),
        }
        self._patches[key] = (patch, pinfo)
        return patch, pinfo

    def _patch_command(self, network: str, ident: dict[str, Any], d: DataPlan, pdir: Path, pcfg: Any) -> str:
        parts = ["maqp", "patch", "train", "--arch", ident["arch"], "--weights", str(ident["file"] or ident["path"]),
                 "--dataset", d.name]
        if d.root:
            parts += ["--root", d.root]
        for k, v in d.kwargs.items():
            parts += ["--data-opt", f"{k}={json.dumps(v)}"]
        parts += ["--out", str(pdir), "--epochs", str(pcfg.epochs), "--steps-per-epoch", str(pcfg.steps_per_epoch),
                  "--batch-size", str(pcfg.batch_size), "--init", pcfg.init, "--modalities", pcfg.modalities,
                  "--seed", str(pcfg.seed), "--eval-every", "0", "--final-positions", "0", "--no-tensorboard"]
        for k, v in self.budget.patch_overrides.get(network, {}).items():
            if k in ("epochs", "steps_per_epoch", "batch_size"):
                continue
            flag = PATCH_OVERRIDE_FLAGS[k]
            val = ",".join(str(x) for x in v) if isinstance(v, (list, tuple)) else str(v)
            parts.append(f"{flag}={val}")
        cmd = shlex.join(parts)
        if self.budget.max_train_images is not None:
            cmd += f"  # reproduce uses the first {self.budget.max_train_images} train images only"
        return cmd

    # ------------------------------------------------------------------ evaluations
    def eval_config(self, adapt: str = "pqgd", timing: bool = True) -> Any:
        from maqp.adapt.pqgd import PQGDConfig
        from maqp.patch import EvalConfig

        b = self.budget
        return EvalConfig(batch_size=8, n_scales=b.eval_scales, n_positions=b.eval_positions, seed=self.cfg.seed,
                          adapt=adapt, pqgd=PQGDConfig(), timing=timing, timing_repeats=b.timing_repeats,
                          timing_warmup=b.timing_warmup)

    def eval_patch(self, d: DataPlan, network: str, init: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(evaluate_patch result, patch info)`` of the (d, network, init) patch on d's test split (cached)."""
        key = (d.tag, network, init)
        patch, pinfo = self.patch(d, network, init)
        if key in self._evals:
            return self._evals[key], pinfo
        from maqp.patch import evaluate_patch

        model, ident = self.model(network)
        x_te, _ = self.inputs(d, "test", ident, self.budget.max_test_images)
        ecfg = self.eval_config()
        cache = Path(pinfo["dir"]) / f"eval_{identity_hash([ecfg.to_dict(), pinfo['sha256'], x_te.shape[0]])}.json"
        if cache.is_file():
            ev = json.loads(cache.read_text())
        else:
            self.log(f"  Q-ACC of {NETWORKS[network]} init={init}: {ecfg.n_scales} scales × {ecfg.n_positions} "
                     f"positions × {x_te.shape[0]} test images, PQGD N_i = {ecfg.pqgd.iterations}")
            ev = evaluate_patch(model, x_te, patch, ecfg, device=self.device)
            _write_json(cache, ev)
        self._evals[key] = ev
        return ev, pinfo

    def eval_glmbs(self, d: DataPlan, network: str, gcfg: Any, timing: bool) -> tuple[dict[str, Any], dict[str, Any]]:
        """GLMBS Q-ACC of the hdpos patch with GLMBS settings ``gcfg`` (+ its runtimes with ``timing``), cached per
        settings: Table 4's balanced run and Table 5's adaptive N_i = 1 run share one evaluation."""
        patch, pinfo = self.patch(d, network, "hdpos")
        model, ident = self.model(network)
        x_te, _ = self.inputs(d, "test", ident, self.budget.max_test_images)
        ecfg = self.eval_config(timing=False)
        ev = self._cached(
            Path(pinfo["dir"]) / f"glmbs_{identity_hash([gcfg.to_dict(), ecfg.to_dict(), pinfo['sha256'], x_te.shape[0]])}.json",
            lambda: evaluate_glmbs(model, x_te, patch, gcfg, ecfg),
            f"  GLMBS Q-ACC of {NETWORKS[network]}: balance={gcfg.balance} eps_mode={gcfg.eps_mode} N_i={gcfg.iterations}",
        )
        if timing:
            tcfg = self.eval_config(timing=True)
            ev = dict(ev) | self._cached(
                Path(pinfo["dir"]) / f"glmbs_time_{identity_hash([gcfg.to_dict(), tcfg.to_dict(), pinfo['sha256']])}.json",
                lambda: time_glmbs(model, x_te, patch, gcfg, tcfg),
                f"  GLMBS runtime of {NETWORKS[network]}: {tcfg.timing_repeats} repeats after {tcfg.timing_warmup}",
            )
        return ev, pinfo

    def _cached(self, path: Path, compute: Callable[[], dict[str, Any]], message: str) -> dict[str, Any]:
        key = ("file", str(path))
        if key not in self._evals:
            if path.is_file():
                self._evals[key] = json.loads(path.read_text())
            else:
                self.log(message)
                self._evals[key] = compute()
                _write_json(path, self._evals[key])
        return self._evals[key]

    # ------------------------------------------------------------------ jobs
    def run_job(self, job: Job) -> dict[str, Any]:
        assert job.data is not None
        d = job.data
        model, ident = self.model(job.network)
        t0 = time.perf_counter()
        metrics: dict[str, Any] = {}
        detail: dict[str, Any] = {}
        patch_info: dict[str, Any] | None = None
        equivalent: list[str] = []
        if job.table in (1, 2):
            oa = self.oacc(d, job.network)
            ev, patch_info = self.eval_patch(d, job.network, "hdpos")
            metrics = {
                "oacc": _pct(oa["test_reference"]["o_acc"]),
                "oacc_all": _pct(oa["all_reference"]["o_acc"]),
                "oacc_consistent": _pct(oa["test_consistent"]["o_acc"]),
                "oacc_all_consistent": _pct(oa["all_consistent"]["o_acc"]),
                "qacc": _pct(ev["qacc_pqgd"]),
                "qacc_aqp": _pct(ev["qacc"]),
                "qacc_per_image": _pct(ev["qacc_pqgd_per_image"]),
                "runtime": ev.get("runtime_pqgd_batch_s"),
                "runtime_frame": ev.get("runtime_pqgd_frame_s"),
                "runtime_aqp": ev.get("runtime_aqp_batch_s"),
                "runtime_aqp_frame": ev.get("runtime_aqp_frame_s"),
            }
            detail = {"oacc": oa, "qacc_eval": dict(ev)}
            equivalent = [self._evaluate_command(ident, d, "test"), patch_info["equivalent_command"],
                          self._patch_eval_command(ident, d, patch_info["dir"])]
        elif job.table == 3:
            ev, patch_info = self.eval_patch(d, job.network, job.variant)
            metrics = {"qacc": _pct(ev["qacc_pqgd"]), "qacc_aqp": _pct(ev["qacc"]),
                       "qacc_per_image": _pct(ev["qacc_pqgd_per_image"]),
                       "runtime": ev.get("runtime_pqgd_batch_s"), "runtime_frame": ev.get("runtime_pqgd_frame_s")}
            detail = {"qacc_eval": dict(ev)}
            equivalent = [patch_info["equivalent_command"], self._patch_eval_command(ident, d, patch_info["dir"])]
        elif job.table in (4, 5):
            from maqp.adapt import GLMBSConfig

            patch, _ = self.patch(d, job.network, "hdpos")
            # the value bound of the projection: the paper's valid range [0, 1], i.e. the patch's own range (the
            # union of its RGB and depth ranges when a budget trains the depth patch in [-1, 1])
            vclip = (min(patch.rgb_range[0], patch.depth_range[0]), max(patch.rgb_range[1], patch.depth_range[1]))
            common = {"modalities": ident["modalities"], "value_clip": vclip}
            if job.table == 4:
                gcfg = GLMBSConfig(balance="none" if job.variant == "unbalanced" else "step", eps_mode="adaptive",
                                   **common)
            else:
                ni = NI_BOUND if job.variant.endswith("_ni5") else 1
                mode = job.variant.removesuffix("_ni5")
                gcfg = GLMBSConfig(balance="step", eps_mode=mode, iterations=ni, **common)
            ev, patch_info = self.eval_glmbs(d, job.network, gcfg, timing=job.table == 5)
            metrics = {"qacc": _pct(ev["qacc"]), "qacc_aqp": _pct(ev["qacc_aqp"]),
                       "qacc_per_image": _pct(ev["qacc_per_image"]), "rho": ev["rho_mean"],
                       "rho_post": ev["rho_post_mean"], "iterations": gcfg.iterations,
                       "depth_beyond_static_eps": ev["depth_beyond_static_eps"],
                       "depth_at_static_eps": ev["depth_at_static_eps"],
                       "runtime": ev.get("runtime_batch_s"), "runtime_frame": ev.get("runtime_frame_s")}
            detail = {"glmbs_eval": {k: v for k, v in ev.items() if k != "ratios"}, "ratios": ev["ratios"]}
            equivalent = [patch_info["equivalent_command"]]
        else:  # pragma: no cover - tables are validated
            raise ConfigError(f"unknown table {job.table}")
        return {"metrics": metrics, "detail": detail, "patch": patch_info, "weights": ident,
                "dataset": self.data_info(d, ident), "equivalent_commands": equivalent,
                "wall_s": time.perf_counter() - t0}

    def _evaluate_command(self, ident: dict[str, Any], d: DataPlan, split: str) -> str:
        parts = ["maqp", "evaluate", "--weights", str(ident["file"] or ident["path"]), "--arch", ident["arch"],
                 "--dataset", d.name]
        if d.root:
            parts += ["--root", d.root]
        for k, v in d.kwargs.items():
            parts += ["--data-opt", f"{k}={json.dumps(v)}"]
        return shlex.join(parts + ["--split", split, "--width-decode", "reference", "--json"])

    def _patch_eval_command(self, ident: dict[str, Any], d: DataPlan, pdir: str) -> str:
        b = self.budget
        parts = ["maqp", "patch", "evaluate", "--patch", pdir, "--arch", ident["arch"], "--weights",
                 str(ident["file"] or ident["path"]), "--dataset", d.name]
        if d.root:
            parts += ["--root", d.root]
        for k, v in d.kwargs.items():
            parts += ["--data-opt", f"{k}={json.dumps(v)}"]
        return shlex.join(parts + ["--split", "test", "--scales", str(b.eval_scales), "--positions",
                                   str(b.eval_positions), "--seed", str(self.cfg.seed), "--json"])


# ==================================================================================================== GLMBS eval
def evaluate_glmbs(model: Any, x: Any, patch: Any, gcfg: Any, ecfg: Any) -> dict[str, Any]:
    """Q-ACC of ``patch`` on ``x`` (N×C×S×S test inputs) after GLMBS with settings ``gcfg``.

    The placements are :func:`maqp.patch.placement_schedule` of ``ecfg`` (the same as :func:`maqp.patch.
    evaluate_patch`), the square patch mask stands in for the hand mask (spec A15) and the unpatched depth of each
    test image is the measured depth of ε'(d). Returns ``qacc`` (the code's batch mean), ``qacc_per_image``,
    ``qacc_aqp``, ``rho_mean`` / ``rho_post_mean`` (mean of the per-frame ρ where defined, :class:`maqp.adapt.
    RhoMeter`), ``depth_beyond_static_eps`` / ``depth_at_static_eps`` (fractions of adapted depth pixels whose
    perturbation exceeds / reaches ε: where a static bound binds), the per-image ``ratios`` and, with
    ``ecfg.timing``, ``runtime_batch_s`` / ``runtime_frame_s`` of [paste + GLMBS + forward + ratio].
    """
    import torch

    from maqp.adapt import GLMBS, RhoMeter
    from maqp.patch import QAccMeter, paste_patches, placement_schedule, qacc_ratios
    from maqp.patch.patches import modality_channels

    n, c, h, w = x.shape
    glmbs = GLMBS(model, gcfg)
    has_depth = bool(modality_channels(c)[0])
    schedule = placement_schedule(n, h, patch.size, ecfg.n_scales, ecfg.n_positions, ecfg.min_scale,
                                  ecfg.max_scale, ecfg.seed)
    p = patch.to(x.device)

    def q_of(inp: torch.Tensor) -> torch.Tensor:
        o = model(inp)
        return o[0] if isinstance(o, (tuple, list)) else o["pos"]

    def one(xb: torch.Tensor, pl: Any) -> tuple[torch.Tensor, torch.Tensor, Any, torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            x_adv, m = paste_patches(xb, p, pl)
        res = glmbs(x_adv, m, None, depth_ref=xb[:, 0:1] if has_depth else None)
        with torch.no_grad():
            r = qacc_ratios(q_of(res.x_adv), m)
        return r, x_adv, res, m, xb

    m_adapt, m_aqp, rho = QAccMeter(), QAccMeter(), RhoMeter()
    beyond = at = total = 0
    eps = float(gcfg.eps)
    t0 = time.perf_counter()
    for pl in schedule:
        for a in range(0, n, ecfg.batch_size):
            b = min(n, a + ecfg.batch_size)
            r, x_adv, res, m, _ = one(x[a:b], pl.subset(a, b))
            with torch.no_grad():
                m_aqp.update(qacc_ratios(q_of(x_adv), m))
            m_adapt.update(r)
            rho.update(res)
            if has_depth:
                delta = (res.x_adv[:, 0:1] - x_adv[:, 0:1]).abs()
                inside = m > 0.5
                total += int(inside.sum())
                beyond += int(((delta > eps + 1e-6) & inside).sum())
                at += int(((delta >= eps - 1e-6) & inside).sum())
    out: dict[str, Any] = {
        "qacc": m_adapt.batch_mean, "qacc_per_image": m_adapt.per_image, "qacc_aqp": m_aqp.batch_mean,
        "qacc_aqp_per_image": m_aqp.per_image, "ratios": m_adapt.ratios,
        "rho_mean": rho.mean if rho.count else None, "rho_post_mean": rho.post_mean if rho.count else None,
        "rho_count": rho.count, "rho_skipped": rho.skipped,
        "depth_beyond_static_eps": beyond / total if total else None,
        "depth_at_static_eps": at / total if total else None,
        "n_images": n, "n_placements": m_adapt.n, "n_batches": len(m_adapt.batch_means),
        "eval_wall_s": time.perf_counter() - t0, "glmbs": gcfg.to_dict(), "eval": ecfg.to_dict(),
    }
    if ecfg.timing:
        out.update(time_glmbs(model, x, patch, gcfg, ecfg))
    return out


def time_glmbs(model: Any, x: Any, patch: Any, gcfg: Any, ecfg: Any) -> dict[str, float]:
    """Wall time (s, warm-up excluded) of [paste + GLMBS + forward + ratio] for a batch of 8 (``runtime_batch_s``)
    and one frame (``runtime_frame_s``), the patch at scale 0.5 — as :func:`maqp.patch.evaluate.time_pipeline`."""
    import torch

    from maqp.adapt import GLMBS
    from maqp.patch import paste_patches, placement_schedule, qacc_ratios
    from maqp.patch.patches import modality_channels

    n, c, h, _ = x.shape
    glmbs = GLMBS(model, gcfg)
    has_depth = bool(modality_channels(c)[0])
    p = patch.to(x.device)

    def one(xb: torch.Tensor, pl: Any) -> None:
        with torch.no_grad():
            x_adv, m = paste_patches(xb, p, pl)
        res = glmbs(x_adv, m, None, depth_ref=xb[:, 0:1] if has_depth else None)
        with torch.no_grad():
            o = model(res.x_adv)
            qacc_ratios(o[0] if isinstance(o, (tuple, list)) else o["pos"], m)

    def sync() -> None:
        if x.is_cuda:
            torch.cuda.synchronize()

    out: dict[str, float] = {}
    for label, bs in (("batch", 8), ("frame", 1)):
        xb = x[torch.arange(bs, device=x.device) % n]
        pl = placement_schedule(bs, h, patch.size, 1, 1, 0.5, 0.5, seed=ecfg.seed)[0]
        for _ in range(ecfg.timing_warmup):
            one(xb, pl)
        sync()
        t1 = time.perf_counter()
        for _ in range(max(1, ecfg.timing_repeats)):
            one(xb, pl)
        sync()
        out[f"runtime_{label}_s"] = (time.perf_counter() - t1) / max(1, ecfg.timing_repeats)
    return out


# ==================================================================================================== driver
def _status(path: Path) -> str | None:
    """The ``status`` of a run JSON, or None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text()).get("status")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None


def _not_run_doc(plan: Plan, job: Job, reason: str) -> dict[str, Any]:
    return {"format": RUN_FORMAT, "status": "not_run", "reason": reason, "table": job.table, "network": job.network,
            "network_display": NETWORKS[job.network], "variant": job.variant, "budget": plan.budget.to_dict(),
            "dataset": job.data.to_dict() if job.data else None, "command": plan.config.canonical_command(),
            "argv": plan.config.command, "created": _now()}


def run_reproduce(config: ReproduceConfig, log: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Validate, run every job of the plan (skipping finished ones with ``resume``), then render the tables.

    Returns the tables document (:func:`maqp.experiments.tables.build_tables`). Writes ``OUT/manifest.json``,
    ``OUT/runs/table<T>/<network>__<variant>.json``, ``OUT/patches/...``, ``OUT/tables.md`` and
    ``OUT/tables.json``.
    """
    import torch

    say = log or (lambda s: None)
    plan = make_plan(config)
    cfg = plan.config
    out = plan.out
    work = Path(cfg.work) if cfg.work else out
    if cfg.overwrite and out.is_dir():
        shutil.rmtree(out / "runs", ignore_errors=True)
        for sub in ("patches", "networks"):
            shutil.rmtree(work / sub, ignore_errors=True)
        for f in ("manifest.json", "tables.md", "tables.json"):
            (out / f).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    say(plan.summary())
    manifest = {
        "format": MANIFEST_FORMAT, "budget": plan.budget.to_dict(), "config": asdict(cfg),
        "command": cfg.canonical_command(), "argv": cfg.command, "started": _now(), "env": _env(),
        "networks": {k: asdict(v) for k, v in plan.networks.items()}, "unavailable": plan.unavailable,
        "data": {str(t): (d.to_dict() if d else None) for t, d in plan.data.items()},
        "data_reasons": {str(t): r for t, r in plan.data_reasons.items()},
        "jobs": [j.key for j in plan.jobs],
    }
    _write_json(out / "manifest.json", manifest)
    runner = _Runner(plan, say)
    todo: list[Job] = []
    for job in plan.jobs:
        path = job.path(out)
        if job.reason is not None:
            if not (cfg.resume and _status(path) == "ok"):  # --resume with fewer --networks keeps finished rows
                _write_json(path, _not_run_doc(plan, job, job.reason))
            continue
        if cfg.resume and _status(path) == "ok":
            say(f"[{job.key}] done (resume)")
            continue
        todo.append(job)
    if cfg.executor == "ray":
        from maqp.experiments.executor import run_jobs_ray

        run_jobs_ray(plan, runner, todo, say)
    else:
        for job in todo:
            execute_job(plan, runner, job, say)
    manifest["finished"] = _now()
    _write_json(out / "manifest.json", manifest)
    return rebuild_tables(out)


def execute_job(plan: Plan, runner: "_Runner", job: Job, say: Callable[[str], None]) -> str:
    """Run one job with ``runner`` and write its JSON (``ok``, or ``failed`` with the traceback); returns the status.
    The one job runner of both executors (serial here, Ray in :mod:`maqp.experiments.executor`)."""
    cfg = plan.config
    path = job.path(plan.out)
    say(f"[{job.key}] {NETWORKS[job.network]} {job.variant} on {job.data.label if job.data else '?'}")
    started = _now()
    try:
        res = runner.run_job(job)
    except Exception as e:  # noqa: BLE001 - one failed job must not lose the others; recorded with its traceback
        doc = _not_run_doc(plan, job, f"failed: {e}")
        doc["status"] = "failed"
        doc["traceback"] = traceback.format_exc()
        _write_json(path, doc)
        say(f"[{job.key}] FAILED: {e}")
        return "failed"
    doc = {
        "format": RUN_FORMAT, "status": "ok", "table": job.table, "network": job.network,
        "network_display": NETWORKS[job.network], "variant": job.variant, **res,
        "budget": plan.budget.to_dict(),
        "seeds": {"patch": cfg.seed, "placements": cfg.seed, "split": 123,
                  "synthetic": job.data.kwargs.get("seed") if job.data else None},
        "command": cfg.canonical_command(), "argv": cfg.command,
        "identity": _job_identity(plan, job, res["weights"]["sha256"]),
        "started": started, "finished": _now(), "env": _env(),
    }
    _write_json(path, doc)
    m = res["metrics"]
    say(f"[{job.key}] " + ", ".join(f"{k} {v:.4g}" for k, v in m.items() if isinstance(v, (int, float))))
    return "ok"


def rebuild_tables(results: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Render ``tables.md`` + ``tables.json`` from the run JSONs in ``results`` (no model, no data needed).

    Written to ``out`` (default: ``results``). DataError when ``results`` holds no run JSON.
    """
    from maqp.experiments.tables import build_tables, render_markdown

    src = Path(results)
    if not (src / "runs").is_dir() or not any((src / "runs").rglob("*.json")):
        raise DataError(f"--from-results {src}: no run results (expected {src}/runs/table<N>/*.json from an "
                        "earlier `maqp reproduce --out DIR`)")
    doc = build_tables(src)
    dst = Path(out) if out is not None else src
    dst.mkdir(parents=True, exist_ok=True)
    _write_json(dst / "tables.json", doc)
    (dst / "tables.md").write_text(render_markdown(doc))
    return doc


__all__ = [
    "BUDGETS",
    "Budget",
    "DataPlan",
    "Job",
    "NetworkPlan",
    "Plan",
    "PUBLIC_BUDGETS",
    "ReproduceConfig",
    "evaluate_glmbs",
    "execute_job",
    "get_budget",
    "time_glmbs",
    "make_plan",
    "parse_networks",
    "parse_tables",
    "parse_weights",
    "rebuild_tables",
    "run_reproduce",
    "zoo_entry",
]
