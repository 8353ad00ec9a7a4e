"""``TrainConfig``: every setting of a grasp-network training run, defaults = the paper's (spec §1.0).

Paper / QFAAP ``train_grasping_network.py``: Adam with lr 1e-3 and no scheduler, batch 8, 50 epochs of 1000 batches
(exactly 1000 here: the reference loop does 999, spec §7 item 7), random rotate + zoom, the sum of four smooth-L1
losses (MSE as the dougsm GG-CNN option), dropout p = 0.1 for the nets that honour it, a seeded (123) image-wise
90/10 split, validation O-ACC on the 10 % every epoch (deterministic, unaugmented: spec §7 item 8).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from maqp.errors import ConfigError

__all__ = ["TrainConfig", "LOSSES", "WIDTH_DECODES", "RESUME_FREE_FIELDS", "CONFIG_FORMAT"]

LOSSES = ("smooth_l1", "mse")
WIDTH_DECODES = ("reference", "consistent")
CONFIG_FORMAT = "maqp-train-config/1"

#: fields that may differ between a run and its ``--resume`` (they do not change the trajectory of the weights:
#: ``epochs`` may be raised to extend a run, the others are about where/how it runs and what it prints).
RESUME_FREE_FIELDS = frozenset(
    {
        "epochs",
        "out",
        "device",
        "num_workers",
        "resume",
        "overwrite",
        "quiet",
        "progress",
        "checkpoint_every_steps",
        "val_batch_size",
        "command",
        "replica_digest_dir",
    }
)


@dataclass
class TrainConfig:
    """One training run of a grasp network.

    Attributes:
        arch: model registry name (``maqp.models.list_models()``).
        dataset: dataset registry name (``cornell``, ``jacquard``, ``ocid``, ``synthetic``).
        out: output folder (``config.json``, ``metrics.csv``, ``tb/``, ``last``/``best.safetensors`` + sidecars,
            ``resume/``).
        root: dataset root folder (None for datasets that need none, e.g. ``synthetic``).
        dataset_kwargs: extra keyword arguments of ``create_dataset`` (e.g. ``{'num_scenes': 64}``).
        in_channels: 4 = depth + RGB, 1 = depth, 3 = RGB.
        channel_size: network width; None → the architecture's default.
        dropout, prob: head dropout (paper: on, p = 0.1); only passed to the nets that honour it.
        input_size: crop side S; None → the model's default (300 GG-CNN family, 224 otherwise).
        input_scale: resolution the network's layers run at, as a fraction of the crop's (``ModelConfig``); None →
            1 (the layers see the crop itself). Recorded in the sidecar, so ``load_model`` rebuilds it.
        width_scale: width-target normaliser in pixels; None → the model's ``width_scale_train`` at its default
            input size, S/2 at any other size (150 = 300/2 for the GG-CNN family, 112 = 224/2 otherwise).
        lr, batch_size, epochs, steps_per_epoch: Adam learning rate, per-process batch, epochs, optimiser steps
            per epoch (counted exactly). Under ``torchrun`` the global batch is ``batch_size × world_size``.
        loss: ``'smooth_l1'`` (QFAAP, sum of four, beta 1) or ``'mse'`` (sum of four, dougsm GG-CNN).
        augment: random rotation in {0, π/2, π, 3π/2} and zoom U(0.5, 1) on the training split.
        train_fraction, split_seed: the seeded image-wise split (spec §2.6: 0.9, 123).
        seed: seed of the weight init, the data order, the augmentation draws and dropout.
        val_every: validate every this many epochs (and always after the last one); 0 → never.
        val_batch_size: batch size of the validation forward passes (does not change the result).
        width_decode: width decoding of the validation O-ACC (``'reference'`` ×150, ``'consistent'`` ×width_scale).
        num_workers: DataLoader worker processes for the training split.
        device: ``'cpu'``, ``'cuda'`` or ``'cuda:N'`` (under torchrun with CUDA each rank uses ``cuda:LOCAL_RANK``).
        init_from: a weights file to start from (fine-tuning), loaded strictly.
        resume: continue the run already in ``out`` (bit-exactly, from its last saved state).
        overwrite: replace the run already in ``out``.
        checkpoint_every_steps: save the resume state every this many steps (and at every epoch end); 0 → only at
            epoch ends.
        deterministic: ``torch.use_deterministic_algorithms`` during the run (warn-only where an op has no
            deterministic kernel).
        quiet: no progress bar and no log lines.
        progress: show a progress bar (only on a terminal).
        command: the command line that started the run (recorded in the weight sidecars).
        replica_digest_dir: testing aid: every rank writes the SHA-256 of its final weights here.
    """

    arch: str
    dataset: str
    out: str
    root: str | None = None
    dataset_kwargs: dict[str, Any] = field(default_factory=dict)
    in_channels: int = 4
    channel_size: int | None = None
    dropout: bool = True
    prob: float = 0.1
    input_size: int | None = None
    input_scale: float | None = None
    width_scale: float | None = None
    lr: float = 1e-3
    batch_size: int = 8
    epochs: int = 50
    steps_per_epoch: int = 1000
    loss: str = "smooth_l1"
    augment: bool = True
    train_fraction: float = 0.9
    split_seed: int = 123
    seed: int = 0
    val_every: int = 1
    val_batch_size: int = 8
    width_decode: str = "reference"
    num_workers: int = 0
    device: str = "cpu"
    init_from: str | None = None
    resume: bool = False
    overwrite: bool = False
    checkpoint_every_steps: int = 100
    deterministic: bool = True
    quiet: bool = False
    progress: bool = True
    command: str | None = None
    replica_digest_dir: str | None = None

    # ------------------------------------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the field for any invalid value (names are checked against the
        registries when the run starts)."""
        for name in ("arch", "dataset", "out"):
            v = getattr(self, name)
            if not isinstance(v, (str, Path)) or not str(v):
                raise ConfigError(f"TrainConfig.{name}: a non-empty name is required, got {v!r}")
        _int(self, "in_channels", 1)
        if self.in_channels not in (1, 3, 4):
            raise ConfigError(
                f"TrainConfig.in_channels: must be 4 (depth + RGB), 1 (depth) or 3 (RGB), got {self.in_channels}"
            )
        if self.channel_size is not None:
            _int(self, "channel_size", 1)
        if self.input_size is not None:
            _int(self, "input_size", 2)
        _int(self, "batch_size", 1)
        _int(self, "epochs", 1)
        _int(self, "steps_per_epoch", 1)
        _int(self, "val_every", 0)
        _int(self, "val_batch_size", 1)
        _int(self, "num_workers", 0)
        _int(self, "checkpoint_every_steps", 0)
        _int(self, "seed", 0)
        _int(self, "split_seed", 0)
        _pos_float(self, "lr")
        if self.width_scale is not None:
            _pos_float(self, "width_scale")
        if self.input_scale is not None:
            from maqp.models.base import validate_input_scale

            validate_input_scale("TrainConfig.input_scale (--input-scale)", self.input_scale)
        if isinstance(self.prob, bool) or not isinstance(self.prob, (int, float)) or not 0.0 <= self.prob < 1.0:
            raise ConfigError(f"TrainConfig.prob: must be a dropout probability in [0, 1), got {self.prob!r}")
        if not isinstance(self.train_fraction, (int, float)) or not 0.0 < float(self.train_fraction) < 1.0:
            raise ConfigError(f"TrainConfig.train_fraction: must be in (0, 1), got {self.train_fraction!r}")
        if self.loss not in LOSSES:
            raise ConfigError(f"TrainConfig.loss (--loss): must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if self.width_decode not in WIDTH_DECODES:
            raise ConfigError(
                f"TrainConfig.width_decode: must be one of {', '.join(WIDTH_DECODES)}, got {self.width_decode!r}"
            )
        if not isinstance(self.dataset_kwargs, dict):
            raise ConfigError(f"TrainConfig.dataset_kwargs: must be a dict, got {type(self.dataset_kwargs).__name__}")
        try:
            json.dumps(self.dataset_kwargs)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"TrainConfig.dataset_kwargs: must be JSON-serialisable ({e})") from e
        try:
            dev = torch.device(self.device)
        except (RuntimeError, TypeError) as e:
            raise ConfigError(f"TrainConfig.device (--device): not a torch device: {self.device!r}") from e
        if dev.type not in ("cpu", "cuda"):
            raise ConfigError(f"TrainConfig.device (--device): only 'cpu' and 'cuda[:N]' are supported, got "
                              f"{self.device!r}")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"TrainConfig.device (--device): {self.device!r} requested but CUDA is not available; "
                              "use --device cpu")
        if self.resume and self.overwrite:
            raise ConfigError("--resume and --overwrite exclude each other: resume continues the run in the output "
                              "folder, overwrite replaces it")

    def normalized(self) -> "TrainConfig":
        """A validated copy with paths made absolute (so a resumed run compares equal from any directory)."""
        self.validate()
        c = dataclasses.replace(self, dataset_kwargs=dict(self.dataset_kwargs))
        c.out = str(Path(c.out).expanduser().resolve())
        if c.root is not None:
            c.root = str(Path(c.root).expanduser().resolve())
        if c.init_from is not None:
            c.init_from = str(Path(c.init_from).expanduser().resolve())
        if c.replica_digest_dir is not None:
            c.replica_digest_dir = str(Path(c.replica_digest_dir).expanduser().resolve())
        c.prob = float(c.prob)
        c.lr = float(c.lr)
        c.train_fraction = float(c.train_fraction)
        if c.width_scale is not None:
            c.width_scale = float(c.width_scale)
        if c.input_scale is not None:
            c.input_scale = float(c.input_scale)
        return c

    # ------------------------------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict of every field."""
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, Path):
                d[k] = str(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`ConfigError` naming ``source``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"{source}: unknown training settings {unknown} (written by another maqp version?)")
        missing = [n for n in ("arch", "dataset", "out") if n not in d]
        if missing:
            raise ConfigError(f"{source}: missing training settings {missing}")
        return cls(**d)

    def identity(self) -> dict[str, Any]:
        """The settings that define the run's trajectory (everything but :data:`RESUME_FREE_FIELDS`)."""
        return {k: v for k, v in self.to_dict().items() if k not in RESUME_FREE_FIELDS}

    def differences(self, other: "TrainConfig") -> list[str]:
        """``'field: mine != theirs'`` for every identity field that differs from ``other``."""
        a, b = self.identity(), other.identity()
        return [f"{k}: {b.get(k)!r} (saved run) != {a.get(k)!r} (now)" for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k)]


def _int(c: TrainConfig, name: str, lo: int) -> None:
    v = getattr(c, name)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"TrainConfig.{name} (--{name.replace('_', '-')}): expected an integer >= {lo}, got {v!r}")


def _pos_float(c: TrainConfig, name: str) -> None:
    v = getattr(c, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or float(v) <= 0:
        raise ConfigError(f"TrainConfig.{name} (--{name.replace('_', '-')}): expected a positive number, got {v!r}")
