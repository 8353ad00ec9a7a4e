"""Dataset configuration (spec §2.4): crop size, channel selection, normalisation and augmentation."""

from __future__ import annotations

import math
from dataclasses import dataclass

from maqp.errors import ConfigError

__all__ = ["DataConfig", "CHANNELS", "RGB_NORMS"]

#: channel selections and the number of input channels they give (depth is always channel 0 of 'rgbd').
CHANNELS = {"rgbd": 4, "depth": 1, "rgb": 3}
#: RGB normalisations: 'zero_center' = x/255 - mean(x) (every reference loader), 'unit' = x/255.
RGB_NORMS = ("zero_center", "unit")


@dataclass
class DataConfig:
    """How a dataset turns a stored sample into a network input and training maps.

    Defaults are the reference ones (deterministic, zero-centred RGB, 224 px crops, width targets / (S/2)).

    Attributes:
        input_size: side S of the square network input (300 for GG-CNN/GG-CNN2, 224 for the others).
        channels: ``'rgbd'`` (4 channels, depth first), ``'depth'`` (1) or ``'rgb'`` (3).
        rgb_norm: ``'zero_center'`` (``x/255 - mean(x)``, one scalar mean) or ``'unit'`` (``x/255``).
        random_rotate: draw the rotation uniformly from {0, pi/2, pi, 3pi/2} (else 0).
        random_zoom: draw the zoom factor from ``U(zoom_range)`` (else 1).
        zoom_range: ``(low, high)`` of the zoom factor, ``0 < low <= high <= 1``.
        width_scale: width-target normaliser in pixels; ``None`` -> ``input_size / 2`` (skumra/QFAAP).
        seed: augmentation seed. With a seed the draws of item ``i`` are a pure function of
            ``(seed, epoch, i)`` (see :meth:`maqp.data.GraspDataset.set_epoch`); ``None`` draws fresh OS entropy.
        strict_depth: refuse (DataError) depth that does not look like metres - a median valid reading above 20 m
            (millimetres) or readings above 10 km (``1e30``) - instead of warning (see
            :meth:`maqp.data.GraspDataset.sample`; ``maqp evaluate --strict-depth``).
    """

    input_size: int = 224
    channels: str = "rgbd"
    rgb_norm: str = "zero_center"
    random_rotate: bool = False
    random_zoom: bool = False
    zoom_range: tuple[float, float] = (0.5, 1.0)
    width_scale: float | None = None
    seed: int | None = None
    strict_depth: bool = False

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the offending field for any invalid value."""
        if isinstance(self.input_size, bool) or not isinstance(self.input_size, int) or self.input_size < 2:
            raise ConfigError(f"DataConfig.input_size: expected an integer >= 2, got {self.input_size!r}")
        if self.channels not in CHANNELS:
            raise ConfigError(f"DataConfig.channels: expected one of {sorted(CHANNELS)}, got {self.channels!r}")
        if self.rgb_norm not in RGB_NORMS:
            raise ConfigError(f"DataConfig.rgb_norm: expected one of {list(RGB_NORMS)}, got {self.rgb_norm!r}")
        try:
            lo, hi = (float(v) for v in self.zoom_range)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"DataConfig.zoom_range: expected (low, high), got {self.zoom_range!r}") from e
        if not (0.0 < lo <= hi <= 1.0):
            raise ConfigError(f"DataConfig.zoom_range: need 0 < low <= high <= 1, got {self.zoom_range!r}")
        if self.width_scale is not None:
            ws = float(self.width_scale)
            if not math.isfinite(ws) or ws <= 0:
                raise ConfigError(f"DataConfig.width_scale: expected a positive number or None, got "
                                  f"{self.width_scale!r}")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)
                                      or self.seed < 0):
            raise ConfigError(f"DataConfig.seed: expected a non-negative integer or None, got {self.seed!r}")
        if not isinstance(self.strict_depth, bool):
            raise ConfigError(f"DataConfig.strict_depth: expected True or False, got {self.strict_depth!r}")

    @property
    def in_channels(self) -> int:
        """Number of input channels of ``x`` (4, 1 or 3)."""
        return CHANNELS[self.channels]

    @property
    def effective_width_scale(self) -> float:
        """``width_scale``, or ``input_size / 2`` when it is ``None``."""
        return float(self.input_size) / 2.0 if self.width_scale is None else float(self.width_scale)

    @property
    def augmenting(self) -> bool:
        """True when any random augmentation is on."""
        return bool(self.random_rotate or self.random_zoom)
