"""The bundled model zoo: grasp networks trained by maqp itself on hand-free synthetic RGBD scenes.

Every entry is a :class:`ZooRecipe` (architecture, width, training budget, data seeds) and, when bundled, a weight
file ``maqp/zoo/NAME.safetensors`` with its sidecar ``NAME.json`` (the training sidecar plus a ``zoo`` block with
the measured figures) and a model card ``NAME.md``. Files larger than about 3 MB are stored in float16
(``storage_dtype`` in the sidecar); :func:`load_zoo_model` / ``load_model('zoo:NAME')`` upcast them to float32.

An entry that is not bundled (SE-ResUNet: 16 M parameters, 65 MB in float32, ~5 s per training step on 2 CPU
cores) is produced on demand with
``maqp zoo train NAME`` into the user zoo folder (``$MAQP_ZOO_DIR``, default ``~/.cache/maqp/zoo``), where
:func:`zoo_path` finds it afterwards.

Training data: ``maqp data synth --out DIR --num N --seed 1`` with the recipe's ``num_scenes`` N (1500; GG-CNN and GG-CNN2
3000 — scene k is the same in both folders) (single object, no hand), cropped
to 320×320 windows around the grasp centre (:func:`maqp.experiments.zoo.crop_scene_folder`; the network crops are
the same windows as on the full frames), seeded 90/10 split (123) for validation; held-out evaluation on fresh
seeds (:data:`HELDOUT_SEEDS`). The grasp labels are those of maqp 0.2 (``labels`` 2 in ``scenes.json``: dense
rectangles along every graspable segment and on every tool head that fits the gripper); the 0.1 zoo was trained and
scored with the sparser version-1 labels.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from maqp.errors import ConfigError, WeightsError

if TYPE_CHECKING:  # pragma: no cover
    from maqp.models import GraspModel

__all__ = ["ZooRecipe", "ZooEntry", "ZOO_DIR", "HELDOUT_SEEDS", "TRAIN_DATA", "ZOO_PREFIX", "recipes",
           "get_recipe", "list_zoo", "zoo_path", "user_zoo_dir", "load_zoo_model", "resolve_zoo_spec", "zoo_patch_dir",
           "zoo_patch_candidates", "zoo_patch_path", "list_zoo_patches"]

#: the folder of the bundled files (inside the installed package)
ZOO_DIR = Path(__file__).resolve().parent
#: ``load_model('zoo:NAME')`` resolves ``NAME`` through this registry
ZOO_PREFIX = "zoo:"
#: seeds of the held-out synthetic evaluation sets (200 scenes each): single object, clutter, single object + hand
HELDOUT_SEEDS = {"single": 1001, "clutter": 1002, "hands": 1003}
#: the training scenes of the recipes (``maqp data synth --num 1500 --seed 1``, hand-free, one object); a recipe's
#: ``num_scenes`` overrides the count (:meth:`ZooRecipe.train_data`)
TRAIN_DATA = {"num_scenes": 1500, "seed": 1, "clutter": False, "hands": "none", "crop": 320, "labels": 2}


@dataclass(frozen=True)
class ZooRecipe:
    """How a zoo model is trained (``maqp zoo train NAME`` replays it) and how it is stored.

    Attributes:
        name: zoo name (``<arch>_synth_rgbd[_chN]``).
        arch: model registry name.
        channel_size: network width (None → the architecture's default).
        steps: optimiser steps (batch ``batch_size``), ``steps_per_epoch`` per validation epoch.
        lr, batch_size, seed, loss: Adam learning rate, batch, run seed, loss (the paper's: 1e-3, 8, smooth-L1).
        anneal_steps, anneal_lr: a second stage (``maqp train --init-from`` the first stage's best weights) of
            ``anneal_steps`` steps at the lower rate ``anneal_lr``, validated every ``anneal_steps_per_epoch``
            steps; the bundled weights are the best validation O-ACC over both stages. 0 disables it.
        amp: mixed-precision compute of the training forward pass (``'bf16'`` autocast: float32 weights, about
            2.5× faster on CPUs with AMX; ``'none'``: plain float32). The saved weights are float32 either way.
        input_scale: resolution the network's layers run at, as a fraction of the crop's
            (:class:`maqp.models.ModelConfig`; 1 = the crop itself).
        num_scenes: training scenes, ``maqp data synth --num num_scenes --seed 1`` (scene k is the same in every
            such folder: a larger one extends a smaller one).
        bundled: whether the weight file ships with the package (else it is produced on demand).
        fp16: stored in float16 (files above ~3 MB).
        note: one line for ``maqp zoo list`` / the card.
    """

    name: str
    arch: str
    channel_size: int | None
    steps: int
    steps_per_epoch: int = 250
    lr: float = 1e-3
    anneal_steps: int = 0
    anneal_lr: float = 1e-4
    anneal_steps_per_epoch: int = 125
    batch_size: int = 8
    seed: int = 0
    loss: str = "smooth_l1"
    amp: str = "bf16"
    num_scenes: int = 1500
    input_scale: float = 1.0
    bundled: bool = True
    fp16: bool = False
    note: str = ""

    def __post_init__(self) -> None:
        if self.anneal_steps < 0 or (self.anneal_steps and self.anneal_steps % self.anneal_steps_per_epoch):
            raise ConfigError(f"ZooRecipe {self.name}: anneal_steps must be a non-negative multiple of "
                              f"anneal_steps_per_epoch ({self.anneal_steps_per_epoch})")
        if isinstance(self.num_scenes, bool) or int(self.num_scenes) != self.num_scenes or self.num_scenes < 20:
            raise ConfigError(f"ZooRecipe {self.name}: num_scenes must be an integer >= 20, got {self.num_scenes!r}")
        if self.amp not in ("bf16", "fp16", "none"):
            raise ConfigError(f"ZooRecipe {self.name}: amp must be bf16, fp16 or none, got {self.amp!r}")

    @property
    def epochs(self) -> int:
        return max(1, -(-self.steps // self.steps_per_epoch))

    def train_data(self) -> dict:
        """The training scenes of this recipe: :data:`TRAIN_DATA` with its own ``num_scenes``."""
        return dict(TRAIN_DATA, num_scenes=int(self.num_scenes))

    def data_command(self) -> str:
        """The command that renders this recipe's training scenes."""
        return f"maqp data synth --out DIR --num {int(self.num_scenes)} --seed {TRAIN_DATA['seed']}"

    def train_command(self) -> str:
        """The one command that reproduces this model (after rendering the training scenes)."""
        return f"maqp zoo train {self.name} --data DIR"


_RECIPES: tuple[ZooRecipe, ...] = (
    ZooRecipe("ggcnn2_synth_rgbd", "ggcnn2", None, steps=1750, anneal_steps=250, num_scenes=3000,
              note="GG-CNN2, 300 px crops, 3000 training scenes"),
    ZooRecipe("ggcnn_synth_rgbd", "ggcnn", 64, steps=1500, anneal_steps=250, num_scenes=3000, input_scale=0.32,
              note="GG-CNN at channel_size 64 with its layers at input_scale 0.32 (the 300 px crop seen at 96 px), "
                   "3000 training scenes"),
    ZooRecipe("grconvnet_synth_rgbd_ch16", "grconvnet", 16, steps=1750, anneal_steps=250,
              note="GR-ConvNet at channel_size 16 (32 is ~4x the CPU cost per step)"),
    ZooRecipe("fcgnet_synth_rgbd", "fcgnet", None, steps=1750, anneal_steps=250, fp16=True,
              note="FCG-Net (2.2 M params, float16 storage)"),
    ZooRecipe("seresunet_synth_rgbd", "seresunet", None, steps=5000, bundled=False, fp16=True,
              note="SE-ResUNet (16.4 M params): produced on demand by `maqp zoo train`"),
)


def recipes() -> tuple[ZooRecipe, ...]:
    """Every zoo recipe, bundled or not (an immutable tuple)."""
    return _RECIPES


def get_recipe(name: str) -> ZooRecipe:
    """The recipe called ``name``; ConfigError listing the names otherwise."""
    for r in _RECIPES:
        if r.name == name:
            return r
    raise ConfigError(f"unknown zoo model {name!r}; known: {', '.join(r.name for r in _RECIPES)}")


def user_zoo_dir() -> Path:
    """Where on-demand zoo models are written and found: ``$MAQP_ZOO_DIR`` or ``~/.cache/maqp/zoo``."""
    env = os.environ.get("MAQP_ZOO_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "maqp" / "zoo"


def _candidates(name: str) -> list[Path]:
    return [ZOO_DIR / f"{name}.safetensors", user_zoo_dir() / f"{name}.safetensors"]


def zoo_path(name: str) -> Path:
    """The weight file of zoo model ``name``: the bundled file, else the on-demand one in :func:`user_zoo_dir`.

    ConfigError for an unknown name; WeightsError (with the command that produces it) when no file exists.
    """
    r = get_recipe(name)
    for p in _candidates(r.name):
        if p.is_file():
            return p
    where = "is not bundled with this package" if not r.bundled else "is missing from the installed package"
    raise WeightsError(f"zoo model {name!r} {where} and was not found in {user_zoo_dir()}: produce it with "
                       f"`{r.data_command()}` "
                       f"then `{r.train_command()}` (writes {user_zoo_dir() / (r.name + '.safetensors')})")


def resolve_zoo_spec(path: str | os.PathLike[str]) -> Path:
    """``'zoo:NAME'`` → :func:`zoo_path`; anything else is returned as a Path unchanged."""
    s = os.fspath(path)
    if isinstance(s, str) and s.startswith(ZOO_PREFIX):
        name = s[len(ZOO_PREFIX):]
        if not name:
            raise ConfigError(f"{s!r}: name a zoo model after 'zoo:' (see `maqp zoo list`)")
        return zoo_path(name)
    return Path(s)


@dataclass
class ZooEntry:
    """One row of :func:`list_zoo`: the recipe, where its file is (None if absent), its size, and the figures
    recorded in the sidecar's ``zoo`` block (empty when absent)."""

    name: str
    arch: str
    channel_size: int | None
    bundled: bool
    path: str | None
    size_bytes: int | None
    storage_dtype: str | None
    metrics: dict[str, Any]
    note: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _read_zoo_block(path: Path) -> tuple[dict[str, Any], str | None]:
    side = path.with_suffix(".json")
    if not side.is_file():
        return {}, None
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise WeightsError(f"zoo sidecar {side} is not readable JSON ({e})") from None
    block = meta.get("zoo") if isinstance(meta, dict) else None
    return (dict(block.get("metrics", {})) if isinstance(block, dict) else {}), meta.get("storage_dtype")


def list_zoo() -> list[ZooEntry]:
    """Every recipe with its file (bundled or on demand) if present, size and measured figures."""
    out = []
    for r in _RECIPES:
        p = next((c for c in _candidates(r.name) if c.is_file()), None)
        metrics, dtype = _read_zoo_block(p) if p is not None else ({}, None)
        out.append(ZooEntry(r.name, r.arch, r.channel_size, r.bundled, None if p is None else str(p),
                            None if p is None else p.stat().st_size, dtype, metrics, r.note))
    return out


def zoo_patch_dir() -> Path:
    """The folder of the bundled patches (``maqp/zoo/patches``)."""
    return ZOO_DIR / "patches"


def _patch_dirs() -> list[Path]:
    """Where zoo patches are looked up, in order: the package's :func:`zoo_patch_dir`, then ``patches/`` in the user
    zoo folder (``$MAQP_ZOO_DIR``, where the on-demand zoo models live too)."""
    return [zoo_patch_dir(), user_zoo_dir() / "patches"]


def zoo_patch_candidates(name: str) -> list[Path]:
    """Every existing ``NAME.safetensors`` patch file of zoo model ``name``, in lookup order (bundled first)."""
    return [d / f"{name}.safetensors" for d in _patch_dirs() if (d / f"{name}.safetensors").is_file()]


def zoo_patch_path(name: str) -> Path | None:
    """The first patch of zoo model ``name`` (``maqp/zoo/patches/NAME.safetensors``, else the user zoo folder's
    ``patches/NAME.safetensors``), or None.

    >>> zoo_patch_path("grconvnet_synth_rgbd_ch16").name
    'grconvnet_synth_rgbd_ch16.safetensors'
    """
    c = zoo_patch_candidates(name)
    return c[0] if c else None


def list_zoo_patches() -> list[str]:
    """Names of the zoo models that have a patch (bundled or in the user zoo folder)."""
    names: set[str] = set()
    for d in _patch_dirs():
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.safetensors"))
    return sorted(names)


def load_zoo_model(name: str) -> GraspModel:
    """The zoo network ``name`` in float32 and eval mode, loaded strictly (``load_model(zoo_path(name))``)."""
    from maqp.weights import load_model

    return load_model(zoo_path(name))
