"""The patch pair type and the channel layout it is pasted into: the primitives that both :mod:`maqp.patch` (HDPOS
training, Q-ACC) and :mod:`maqp.adapt` (GLMBS, PQGD) build on, so that neither imports the other's internals.

:mod:`maqp.patch` re-exports every name here (``maqp.patch.PatchPair is maqp.core.PatchPair``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from maqp.errors import ConfigError, DataError

__all__ = ["Init", "Modalities", "INITS", "MODALITIES", "CHANNEL_MODALITIES", "channels_name", "check_choice",
           "modality_channels", "modalities_for", "PatchPair"]

Init = Literal["hdpos", "uniform"]
Modalities = Literal["rgbd", "rgb", "depth"]
INITS: tuple[str, ...] = ("hdpos", "uniform")
MODALITIES: tuple[str, ...] = ("rgbd", "rgb", "depth")


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``choices``, else raise :class:`ConfigError` naming ``name``."""
    if value not in choices:
        raise ConfigError(f"{name}={value!r} is not one of {', '.join(choices)}")
    return value


def modality_channels(in_channels: int) -> tuple[list[int], list[int]]:
    """Channel indices ``(depth_channels, rgb_channels)`` of a network input with ``in_channels`` channels.

    4 → ``([0], [1, 2, 3])`` (depth first, DESIGN.md); 1 → depth only; 3 → RGB only.
    """
    if in_channels == 4:
        return [0], [1, 2, 3]
    if in_channels == 1:
        return [0], []
    if in_channels == 3:
        return [], [0, 1, 2]
    raise ConfigError(f"in_channels={in_channels}: a patch needs a 1- (depth), 3- (RGB) or 4-channel (RGBD) input")


#: the input modalities of a network by its number of input channels (depth first: DESIGN.md)
CHANNEL_MODALITIES = {4: "rgbd", 1: "depth", 3: "rgb"}


def channels_name(in_channels: int) -> str:
    """``4 → 'rgbd'``, ``1 → 'depth'``, ``3 → 'rgb'`` (a network's modalities, a dataset's ``channels``);
    ConfigError for any other channel count.

    >>> channels_name(4), channels_name(1)
    ('rgbd', 'depth')
    """
    ch = CHANNEL_MODALITIES.get(int(in_channels))
    if ch is None:
        raise ConfigError(f"networks with {in_channels} input channels are not supported (use 1, 3 or 4)")
    return ch


def modalities_for(in_channels: int, modalities: str) -> tuple[bool, bool]:
    """``(use_depth, use_rgb)`` for ``modalities`` on an ``in_channels`` network; error if the network lacks one."""
    check_choice("modalities", modalities, MODALITIES)
    d_ch, rgb_ch = modality_channels(in_channels)
    use_d = modalities in ("rgbd", "depth")
    use_rgb = modalities in ("rgbd", "rgb")
    if use_d and not d_ch:
        raise ConfigError(f"modalities={modalities!r} needs a depth channel, but the network takes {in_channels} (RGB)")
    if use_rgb and not rgb_ch:
        raise ConfigError(f"modalities={modalities!r} needs RGB channels, but the network takes {in_channels} (depth)")
    return use_d, use_rgb


@dataclass
class PatchPair:
    """An RGB patch ``rgb`` (3×P×P) and a depth patch ``depth`` (1×P×P) in normalised input space.

    ``modalities`` says which of the two is pasted ('rgbd', 'rgb' or 'depth'); ``meta`` is the JSON sidecar
    (settings, network identity, data split, history) when loaded from a file.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    modalities: str = "rgbd"
    rgb_range: tuple[float, float] = (0.0, 1.0)
    depth_range: tuple[float, float] = (0.0, 1.0)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_choice("modalities", self.modalities, MODALITIES)
        if self.rgb.ndim != 3 or self.rgb.shape[0] != 3:
            raise ConfigError(f"rgb patch must be 3×P×P, got {tuple(self.rgb.shape)}")
        if self.depth.ndim != 3 or self.depth.shape[0] != 1:
            raise ConfigError(f"depth patch must be 1×P×P, got {tuple(self.depth.shape)}")
        if self.rgb.shape[1:] != self.depth.shape[1:] or self.rgb.shape[1] != self.rgb.shape[2]:
            raise ConfigError(
                f"rgb {tuple(self.rgb.shape)} and depth {tuple(self.depth.shape)} patches must be square and the same size"
            )
        self.rgb_range = (float(self.rgb_range[0]), float(self.rgb_range[1]))
        self.depth_range = (float(self.depth_range[0]), float(self.depth_range[1]))

    @property
    def size(self) -> int:
        """The side P of the patch."""
        return int(self.rgb.shape[-1])

    def as_input(self, in_channels: int, modalities: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The patch in the network's channel layout: ``(patch C×P×P, channel_mask (C,) bool)``.

        Channels of a modality that is not pasted hold zeros and are False in ``channel_mask``. Differentiable
        with respect to ``rgb`` and ``depth``.
        """
        mods = self.modalities if modalities is None else modalities
        use_d, use_rgb = modalities_for(in_channels, mods)
        d_ch, rgb_ch = modality_channels(in_channels)
        parts: list[torch.Tensor] = []
        flags: list[bool] = []
        if in_channels == 4:
            parts, flags = [self.depth, self.rgb], [use_d] + [use_rgb] * 3
        elif in_channels == 1:
            parts, flags = [self.depth], [use_d]
        else:
            parts, flags = [self.rgb], [use_rgb] * 3
        assert len(flags) == len(d_ch) + len(rgb_ch)
        patch = torch.cat(parts, dim=0)
        return patch, torch.tensor(flags, dtype=torch.bool, device=patch.device)

    def trained(self) -> list[torch.Tensor]:
        """The tensors that ``modalities`` pastes (and training optimises): [rgb], [depth] or [rgb, depth]."""
        out = []
        if self.modalities in ("rgbd", "rgb"):
            out.append(self.rgb)
        if self.modalities in ("rgbd", "depth"):
            out.append(self.depth)
        return out

    @torch.no_grad()
    def clamp_(self) -> "PatchPair":
        """Clip both patches in place to their value ranges (the patches only, never the image)."""
        self.rgb.clamp_(*self.rgb_range)
        self.depth.clamp_(*self.depth_range)
        return self

    def detach(self) -> "PatchPair":
        """A copy with detached, contiguous tensors (same ranges, modalities and meta)."""
        return PatchPair(
            self.rgb.detach().clone().contiguous(),
            self.depth.detach().clone().contiguous(),
            self.modalities,
            self.rgb_range,
            self.depth_range,
            dict(self.meta),
        )

    def to(self, device: torch.device | str) -> "PatchPair":
        return PatchPair(
            self.rgb.to(device), self.depth.to(device), self.modalities, self.rgb_range, self.depth_range, self.meta
        )

    def validate(self, source: str = "patch") -> "PatchPair":
        """Raise :class:`DataError` naming ``source`` if a value is non-finite or outside its range."""
        for name, t, (lo, hi) in (("rgb", self.rgb, self.rgb_range), ("depth", self.depth, self.depth_range)):
            if not torch.isfinite(t).all():
                raise DataError(f"{source}: the {name} patch contains NaN or inf values")
            tmin, tmax = float(t.min()), float(t.max())
            if tmin < lo - 1e-6 or tmax > hi + 1e-6:
                raise DataError(
                    f"{source}: the {name} patch has values in [{tmin:.4g}, {tmax:.4g}], outside its valid range "
                    f"[{lo:g}, {hi:g}]; patches must be clipped to their range (re-train or clip it)"
                )
        return self
