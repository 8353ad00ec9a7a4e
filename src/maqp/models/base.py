"""``ModelConfig`` and the ``GraspModel`` base class shared by every grasp network."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from maqp.errors import ConfigError

__all__ = ["ModelConfig", "GraspModel", "default_preprocessing", "size_rule_from", "validate_input_scale",
           "OUTPUT_NAMES"]

OUTPUT_NAMES: tuple[str, str, str, str] = ("pos", "cos", "sin", "width")

_DEPTH_NORM = "clip(d - mean(d), -1, 1) [m]"
_RGB_NORM = "x/255 - mean(x)"


def default_preprocessing(in_channels: int = 4) -> dict[str, Any]:
    """The input normalisation every network (and every pretrained file here) expects (spec §0 fact 1, §2.4).

    A fresh dict on each call. ``channel_order``: 4 → depth, r, g, b; 1 → depth; 3 → r, g, b; any other count
    has no defined meaning in the data pipeline and is listed as ``c0..c{n-1}``.
    """
    order = {4: ["depth", "r", "g", "b"], 1: ["depth"], 3: ["r", "g", "b"]}.get(
        in_channels, [f"c{i}" for i in range(in_channels)]
    )
    return {"depth": _DEPTH_NORM, "rgb": _RGB_NORM, "channel_order": order}


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """What a network is and what it expects. ``get_model_config(name)`` gives the defaults; ``model.config`` the
    values a built instance uses.

    Attributes:
        name: registry name (``ggcnn``, ``ggcnn2``, ``ggcnn2tc``, ``grconvnet``, ``fcgnet``, ``seresunet``).
        input_size: the side S the network is used at (300 for the GG-CNN family, 224 otherwise).
        width_scale_train: the width-target normaliser it is trained with (150 for the GG-CNN family, S/2 else).
        in_channels: input channels (4 = depth + RGB, 1 = depth, 3 = RGB).
        channel_size: the ``channel_size`` constructor argument (fcgnet / seresunet: 32 only).
        dropout, prob: the head-dropout flag and probability (used by grconvnet, fcgnet, seresunet only).
        input_scale: the resolution the network runs at, as a fraction of its input's: ``forward`` resizes an
            N×C×H×W input to :meth:`net_side` (H)×(W) (bilinear, antialiased), runs the layers there and resizes
            the four outputs back to H×W (bilinear). 1.0 (every architecture's default and every public
            checkpoint) runs the layers on the input itself. A smaller value widens the receptive field in input
            pixels: the zoo GG-CNN uses 0.32 (300 → 96), where the input gradient of one output pixel spans 181 px
            of the crop instead of 45.
        size_rule: ``size_rule(side) -> None`` when the network maps a side×side input to side×side outputs, else
            an error message (applied to height and width separately).
        preprocessing: input normalisation, see ``default_preprocessing``.
        description: one line about the architecture.
        paper: the paper that introduced it.
    """

    name: str
    input_size: int
    width_scale_train: float
    in_channels: int = 4
    channel_size: int = 32
    dropout: bool = False
    prob: float = 0.0
    input_scale: float = 1.0
    size_rule: Callable[[int], str | None] | None = field(default=None, compare=False, repr=False)
    preprocessing: dict[str, Any] = field(default_factory=default_preprocessing, compare=False)
    description: str = ""
    paper: str = ""

    def check_size(self, side: int) -> str | None:
        """None when ``side`` is a valid input side, else the reason it is not."""
        if side < 1:
            return f"side {side} is not positive"
        if self.input_scale != 1.0:
            if self.net_side(side) > 0:
                return None
            return (f"no side near {side} × input_scale {self.input_scale:g} = {side * self.input_scale:.1f} "
                    f"suits the network")
        return None if self.size_rule is None else self.size_rule(side)

    def net_side(self, side: int) -> int:
        """The side the layers run at for an input side ``side``: ``side`` itself at ``input_scale`` 1, else the
        valid side nearest to ``side × input_scale`` (the larger one on a tie); 0 when there is none."""
        if self.input_scale == 1.0:
            return side if self.size_rule is None or self.size_rule(side) is None else 0
        target = max(1, round(side * self.input_scale))
        if self.size_rule is None:
            return target
        for d in range(0, max(target, 64)):
            for cand in (target + d, target - d):
                if cand >= 1 and self.size_rule(cand) is None:
                    return cand
        return 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly view (for weight sidecars); ``size_rule`` is left out."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "size_rule"}
        d["preprocessing"] = {k: (list(v) if isinstance(v, list) else v) for k, v in self.preprocessing.items()}
        return d


class GraspModel(nn.Module):
    """Base class of the grasp networks: ``forward(x) -> (pos, cos, sin, width)``, each N×1×H×W for x N×C×H×W.

    Subclasses set ``default_config`` (done by ``@register_model``), build their layers, call ``_finish_init()``
    and implement ``_forward``. ``forward`` runs ``check_input`` first (shape-only, cheap).
    """

    default_config: ClassVar[ModelConfig]
    #: channel_size must be a multiple of this (e.g. 4 for GG-CNN's cs/4 layers)
    channel_size_multiple: ClassVar[int] = 1
    #: the only channel_size the architecture supports (hard-coded channel counts), or None
    fixed_channel_size: ClassVar[int | None] = None
    #: whether ``dropout`` is honoured (the GG-CNN family creates the Dropout modules but never calls them)
    uses_dropout: ClassVar[bool] = True
    #: the module that reads the input (its weight's dim 1 is in_channels); used in load-error hints
    input_layer: ClassVar[str] = "conv1"

    def __init__(self, in_channels: int = 4, channel_size: int = 32, dropout: bool = False, prob: float = 0.0) -> None:
        super().__init__()
        base = type(self).default_config
        _validate_args(base.name, in_channels, channel_size, prob, type(self))
        self.config: ModelConfig = dataclasses.replace(
            base,
            in_channels=in_channels,
            channel_size=channel_size,
            dropout=bool(dropout),
            prob=float(prob),
            preprocessing=default_preprocessing(in_channels),
        )
        self.dropout = bool(dropout)
        if self.dropout and not type(self).uses_dropout:
            warnings.warn(
                f"{base.name}: dropout=True is ignored: this architecture creates its Dropout modules but never "
                "applies them (as in the reference code)",
                UserWarning,
                stacklevel=3,
            )

    # -- to be provided by subclasses
    def _forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _finish_init(self) -> None:
        from maqp.models.layers import xavier_init_

        xavier_init_(self)

    # -- public API
    def check_input(self, x: torch.Tensor) -> None:
        """Raise ConfigError unless ``x`` is N×C×H×W with C = in_channels and H, W sizes this network maps to
        themselves (e.g. GG-CNN needs 300: a 224 input would give 228×228 maps)."""
        name = self.config.name
        if not isinstance(x, torch.Tensor) or x.dim() != 4:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ConfigError(f"{name}: input must be an N×C×H×W tensor, got {shape}")
        _, c, h, w = x.shape
        if c != self.config.in_channels:
            raise ConfigError(
                f"{name}: input has {c} channels but the model was built with in_channels="
                f"{self.config.in_channels} (channel order {self.config.preprocessing['channel_order']})"
            )
        for axis, side in (("height", h), ("width", w)):
            err = self.config.check_size(int(side))
            if err is not None:
                raise ConfigError(f"{name}: input {axis} {side} is unusable: {err}")

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """x N×C×H×W → (pos, cos, sin, width), each N×1×H×W raw linear outputs (at ``config.input_scale`` ≠ 1 the
        layers run on a resized copy and the outputs are resized back, differentiably)."""
        self.check_input(x)
        if self.config.input_scale == 1.0:
            return self._forward(x)
        return _run_rescaled(self._forward, x, self.config)

    def predict(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Same as ``forward`` as a dict ``{'pos','cos','sin','width'}`` (no grad mode change: callers decide)."""
        return dict(zip(OUTPUT_NAMES, self(x)))

    def _heads(
        self, x: torch.Tensor, heads: tuple[nn.Module, nn.Module, nn.Module, nn.Module]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Apply the four output heads, each behind its own Dropout when the dropout flag is honoured and set."""
        if self.dropout and type(self).uses_dropout:
            drops = (self.dropout_pos, self.dropout_cos, self.dropout_sin, self.dropout_wid)
            return tuple(h(d(x)) for h, d in zip(heads, drops))  # type: ignore[return-value]
        return tuple(h(x) for h in heads)  # type: ignore[return-value]

    def _make_dropouts(self, prob: float) -> None:
        self.dropout_pos = nn.Dropout(p=prob)
        self.dropout_cos = nn.Dropout(p=prob)
        self.dropout_sin = nn.Dropout(p=prob)
        self.dropout_wid = nn.Dropout(p=prob)


def _run_rescaled(
    fn: Callable[[torch.Tensor], tuple[torch.Tensor, ...]], x: torch.Tensor, cfg: ModelConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``fn`` on x resized to ``cfg.net_side`` (bilinear, antialiased when shrinking), outputs resized back to x's
    H×W (bilinear). Both resizes map the full extent onto the full extent (align_corners False)."""
    h, w = int(x.shape[-2]), int(x.shape[-1])
    size = (cfg.net_side(h), cfg.net_side(w))
    y = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=size[0] < h or size[1] < w)
    outs = fn(y)
    return tuple(F.interpolate(o, size=(h, w), mode="bilinear", align_corners=False) for o in outs)  # type: ignore


def validate_input_scale(name: str, input_scale: Any) -> float:
    """``input_scale`` as a float in (0, 4]; ConfigError naming the model otherwise."""
    if isinstance(input_scale, bool) or not isinstance(input_scale, (int, float)) or not (
        0.0 < float(input_scale) <= 4.0
    ):
        raise ConfigError(f"{name}: input_scale must be a number in (0, 4], got {input_scale!r}")
    return float(input_scale)


def _validate_args(name: str, in_channels: Any, channel_size: Any, prob: Any, cls: type[GraspModel]) -> None:
    if isinstance(in_channels, bool) or not isinstance(in_channels, int) or in_channels < 1:
        raise ConfigError(f"{name}: in_channels must be a positive int, got {in_channels!r}")
    if isinstance(channel_size, bool) or not isinstance(channel_size, int) or channel_size < 1:
        raise ConfigError(f"{name}: channel_size must be a positive int, got {channel_size!r}")
    if cls.fixed_channel_size is not None and channel_size != cls.fixed_channel_size:
        raise ConfigError(
            f"{name}: channel_size must be {cls.fixed_channel_size} (its inner channel counts are hard-coded), "
            f"got {channel_size}"
        )
    if channel_size % cls.channel_size_multiple:
        raise ConfigError(
            f"{name}: channel_size must be a multiple of {cls.channel_size_multiple}, got {channel_size}"
        )
    if isinstance(prob, bool) or not isinstance(prob, (int, float)) or not 0.0 <= float(prob) <= 1.0:
        raise ConfigError(f"{name}: prob must be a dropout probability in [0, 1], got {prob!r}")


def size_rule_from(output_side: Callable[[int], int], side: int, *, multiple: int = 1, hint: str = "") -> str | None:
    """Generic size rule: ``side`` must be a multiple of ``multiple`` and ``output_side(side)`` must equal it.

    ``output_side`` returns the output side for an input side (≤ 0 when some layer would get an empty map).
    Use through ``functools.partial(size_rule_from, output_side, multiple=..., hint=...)`` (picklable).
    """
    tail = f"; {hint}" if hint else ""
    if side % multiple:
        return f"the side must be a multiple of {multiple}{tail}"
    out = output_side(side)
    if out != side:
        detail = "a layer would get an empty map" if out <= 0 else f"the outputs would be {out}×{out}"
        return f"the network does not map {side} to {side} ({detail}){tail}"
    return None
