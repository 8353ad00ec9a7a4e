"""timm-style model registry, pretrained-tag table and strict, explained state-dict loading.

The registry is filled once at import time by ``@register_model`` in the architecture modules (import
``maqp.models``, which imports them all); nothing else mutates it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import torch

from maqp.errors import ConfigError, WeightsError
from maqp.models.base import GraspModel, ModelConfig, default_preprocessing, validate_input_scale

__all__ = [
    "register_model",
    "list_models",
    "get_model_config",
    "get_model_class",
    "create_model",
    "load_state_dict_checked",
    "match_architectures",
    "PretrainedConfig",
    "PRETRAINED",
    "get_pretrained_config",
    "list_pretrained",
]

_REGISTRY: dict[str, type[GraspModel]] = {}


def register_model(config: ModelConfig) -> Callable[[type[GraspModel]], type[GraspModel]]:
    """Class decorator: ``@register_model(ModelConfig(name=..., ...))`` sets ``cls.default_config`` and registers
    ``cls`` under ``config.name``. A second registration of the same name raises ConfigError."""

    def deco(cls: type[GraspModel]) -> type[GraspModel]:
        if not (isinstance(cls, type) and issubclass(cls, GraspModel)):
            raise ConfigError(f"register_model({config.name!r}): {cls!r} is not a GraspModel subclass")
        if config.name in _REGISTRY:
            raise ConfigError(f"register_model: a model named {config.name!r} is already registered")
        cls.default_config = config
        _REGISTRY[config.name] = cls
        return cls

    return deco


def list_models() -> list[str]:
    """Registered model names, in registration (paper) order."""
    return list(_REGISTRY)


def get_model_class(name: str) -> type[GraspModel]:
    """The GraspModel subclass registered as ``name``; ConfigError naming the known ones otherwise."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown model {name!r}; known models: {', '.join(list_models())}") from None


def get_model_config(name: str) -> ModelConfig:
    """Default ``ModelConfig`` of model ``name`` (4 input channels, its default channel_size); a fresh copy."""
    cfg = get_model_class(name).default_config
    return dataclasses.replace(cfg, preprocessing=default_preprocessing(cfg.in_channels))


def create_model(
    name: str,
    in_channels: int = 4,
    channel_size: int | None = None,
    dropout: bool = False,
    prob: float = 0.0,
    pretrained: str | os.PathLike[str] | None = None,
    input_scale: float = 1.0,
) -> GraspModel:
    """Build model ``name`` (Xavier-initialised); with ``pretrained=PATH`` load that safetensors file strictly.

    ``channel_size=None`` takes the model's default (32). ``input_scale`` (default 1: the layers run on the input
    itself) is the resolution the layers run at as a fraction of the input's (:class:`ModelConfig`); it changes
    no weight. Errors: ConfigError for a bad name or argument,
    WeightsError when the file is missing, unreadable or does not fit (the message lists every bad key).
    The model is returned in training mode, as ``nn.Module`` does; call ``.eval()`` for inference.

    >>> import torch
    >>> net = create_model("ggcnn2", in_channels=4).eval()
    >>> pos, cos, sin, width = net(torch.zeros(1, 4, 96, 96))  # fully convolutional: any fitting side
    >>> tuple(pos.shape)
    (1, 1, 96, 96)
    """
    cls = get_model_class(name)
    cs = cls.default_config.channel_size if channel_size is None else channel_size
    scale = validate_input_scale(name, input_scale)
    model = cls(in_channels=in_channels, channel_size=cs, dropout=dropout, prob=prob)
    if scale != 1.0:
        model.config = dataclasses.replace(model.config, input_scale=scale)
        if model.config.net_side(model.config.input_size) <= 0:
            raise ConfigError(f"{name}: input_scale {scale:g} leaves no usable side for its "
                              f"{model.config.input_size}-px input")
    if pretrained is not None:
        state_dict = _read_safetensors(pretrained)
        load_state_dict_checked(model, state_dict, source=str(pretrained))
    return model


def _read_safetensors(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    p = Path(path)
    if not p.is_file():
        hint = ""
        if str(path) in PRETRAINED:
            hint = (
                f" ({str(path)!r} is a pretrained tag: pass the path of its file "
                f"{PRETRAINED[str(path)].filename})"
            )
        raise WeightsError(f"pretrained: no such file {p}{hint}")
    try:
        return load_file(str(p), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise WeightsError(
            f"pretrained: {p} is not a readable safetensors file ({e}); convert foreign checkpoints "
            "(.pt/.pth pickles) with maqp.weights.import_checkpoint first"
        ) from None


def _fmt_shape(shape: torch.Size | tuple[int, ...]) -> str:
    return "(" + ",".join(str(int(s)) for s in shape) + ")"


def _mismatch_hint(model: GraspModel, key: str, file_shape: tuple[int, ...], model_shape: tuple[int, ...]) -> str:
    if len(file_shape) != len(model_shape):
        return " — different architecture?"
    differs = [i for i, (a, b) in enumerate(zip(file_shape, model_shape)) if a != b]
    if key == f"{type(model).input_layer}.weight" and differs == [1]:
        return f" — wrong channel count? (the file takes in_channels={file_shape[1]})"
    if not any(i >= 2 for i in differs):  # only channel dims differ (or a 1-D bias / BN vector)
        return " — wrong channel_size?"
    return " — different architecture?"


def load_state_dict_checked(
    model: GraspModel, state_dict: Mapping[str, Any], *, source: str | None = None, max_listed: int = 12
) -> None:
    """Load ``state_dict`` into ``model`` strictly (every key present, no extra key, every shape equal).

    Raises WeightsError listing the missing, unexpected and shape-mismatched keys, e.g.
    ``conv1.weight: file (16,1,9,9) vs model (16,4,9,9) — wrong channel count?``, plus the registered
    architectures whose key set the file matches. ``source`` (a file name) is quoted in the message.
    """
    where = f" from {source}" if source else ""
    target = model.state_dict()
    bad_values = [k for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if bad_values:
        raise WeightsError(f"weights{where}: entries are not tensors: {', '.join(map(str, bad_values[:max_listed]))}")
    missing = [k for k in target if k not in state_dict]
    unexpected = [k for k in state_dict if k not in target]
    mismatched: list[str] = []
    for k, t in target.items():
        if k not in state_dict:
            continue
        v = state_dict[k]
        if tuple(v.shape) != tuple(t.shape):
            hint = _mismatch_hint(model, k, tuple(v.shape), tuple(t.shape))
            mismatched.append(f"{k}: file {_fmt_shape(v.shape)} vs model {_fmt_shape(t.shape)}{hint}")
        elif v.dtype.is_floating_point != t.dtype.is_floating_point:
            mismatched.append(f"{k}: file dtype {v.dtype} vs model dtype {t.dtype}")
    if missing or unexpected or mismatched:
        cfg = model.config
        lines = [
            f"weights{where} do not fit {cfg.name}(in_channels={cfg.in_channels}, channel_size={cfg.channel_size}): "
            f"{len(missing)} missing, {len(unexpected)} unexpected, {len(mismatched)} shape-mismatched keys"
        ]
        for label, items in (("missing", missing), ("unexpected", unexpected), ("mismatched", mismatched)):
            if items:
                more = f" … (+{len(items) - max_listed} more)" if len(items) > max_listed else ""
                sep = "\n    " if label == "mismatched" else ", "
                lines.append(f"  {label}:{' ' if sep == ', ' else sep}{sep.join(items[:max_listed])}{more}")
        if unexpected and all(k.startswith("module.") for k in unexpected):
            lines.append("  hint: the keys carry a 'module.' prefix (DataParallel): strip it")
        elif missing or unexpected:
            matches = [n for n in match_architectures(state_dict) if n != cfg.name]
            if matches:
                lines.append(f"  hint: the file's keys match architecture(s): {', '.join(matches)}")
        raise WeightsError("\n".join(lines))
    try:
        model.load_state_dict(dict(state_dict), strict=True)
    except RuntimeError as e:  # pragma: no cover - the checks above cover what strict loading rejects
        raise WeightsError(f"weights{where}: {e}") from None


def match_architectures(state_dict: Mapping[str, Any]) -> list[str]:
    """Registered model names whose state-dict key set equals the keys of ``state_dict`` (shapes ignored).

    Models are built on the meta device, so this allocates no weights.
    """
    keys = set(state_dict)
    names = []
    for name, cls in _REGISTRY.items():
        with torch.device("meta"):
            m = cls()
        if set(m.state_dict()) == keys:
            names.append(name)
    return names


# ---------------------------------------------------------------------------------------------- pretrained tags
@dataclass(frozen=True, kw_only=True)
class PretrainedConfig:
    """A known third-party pretrained file: how to build the network it fits, and where it comes from.

    Files are not shipped with the package; users pass the path: ``create_model(**cfg.create_kwargs(),
    pretrained=path_to(cfg.filename))``.
    """

    tag: str
    arch: str
    in_channels: int
    channel_size: int = 32
    dropout: bool = False
    prob: float = 0.0
    filename: str
    trained_on: str
    source: str
    licence: str
    #: width decode of the reference evaluation (×150 for every file here)
    width_decode_reference: float = 150.0
    notes: str = ""

    def create_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``create_model`` that build the matching architecture (without ``pretrained``)."""
        return {
            "name": self.arch,
            "in_channels": self.in_channels,
            "channel_size": self.channel_size,
            "dropout": self.dropout,
            "prob": self.prob,
        }

    @property
    def model_config(self) -> ModelConfig:
        """``ModelConfig`` of the matching instance (in_channels, channel_size, dropout applied)."""
        return dataclasses.replace(
            get_model_config(self.arch),
            in_channels=self.in_channels,
            channel_size=self.channel_size,
            dropout=self.dropout,
            prob=self.prob,
            preprocessing=default_preprocessing(self.in_channels),
        )


_BSD_MORRISON = "BSD-3-Clause, © 2018 Douglas Morrison"
PRETRAINED: Mapping[str, PretrainedConfig] = MappingProxyType(
    {
        p.tag: p
        for p in (
            PretrainedConfig(
                tag="grconvnet3_cornell_rgbd_ch16",
                arch="grconvnet",
                in_channels=4,
                channel_size=16,
                dropout=True,
                prob=0.1,
                filename="grconvnet3_cornell_rgbd_ch16.safetensors",
                trained_on="Cornell, random 90/10 split (seed 123)",
                source="skumra/robotic-grasping @ 183c6f68c44c1c7ff0f07707e2db6fcfd6840d2d: "
                "trained-models/cornell-randsplit-rgbd-grconvnet3-drop1-ch16/epoch_30_iou_0.97",
                licence="BSD-3-Clause, © 2019 Sulabh Kumra, RIT",
                notes="width trained as width/(S/2) = /112, reference decode ×150",
            ),
            PretrainedConfig(
                tag="ggcnn2tc_cornell_rgbd",
                arch="ggcnn2tc",
                in_channels=4,
                filename="ggcnn2tc_cornell_rgbd.safetensors",
                trained_on="Cornell",
                source="sawyermade/ggcnn @ f971117871b228879370b162cafd63b51414036e: "
                "output/models/ggcnn2_50_dc_default/epoch_37_iou_0.95",
                licence="BSD-3-Clause, © 2018 Douglas Morrison, ACRV/QUT",
            ),
            PretrainedConfig(
                tag="ggcnn_cornell_depth",
                arch="ggcnn",
                in_channels=1,
                filename="ggcnn_cornell_depth.safetensors",
                trained_on="Cornell",
                source="official GG-CNN release file ggcnn_epoch_23_cornell_statedict.pt "
                "(copy in SteveHao74/ggcnn_shahao @ 37da810)",
                licence=_BSD_MORRISON,
            ),
            PretrainedConfig(
                tag="ggcnn2_cornell_depth",
                arch="ggcnn2",
                in_channels=1,
                filename="ggcnn2_cornell_depth.safetensors",
                trained_on="Cornell",
                source="official release file epoch_50_cornell_statedict.pt (copy in SteveHao74/ggcnn_shahao @ 37da810)",
                licence=_BSD_MORRISON,
            ),
        )
    }
)


def list_pretrained() -> list[str]:
    """Known pretrained tags."""
    return list(PRETRAINED)


def get_pretrained_config(tag: str) -> PretrainedConfig:
    """The ``PretrainedConfig`` of ``tag``; ConfigError naming the known tags otherwise."""
    try:
        return PRETRAINED[tag]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown pretrained tag {tag!r}; known tags: {', '.join(PRETRAINED)}") from None
