"""Temporal reuse of the GLMBS adaptation over a stream of frames.

Per frame, the ``maqp`` protection pays ``forward + backward`` (the GLMBS step) plus the protected forward. In a
stream the hand moves little between frames, so :class:`TemporalReuse` keeps the *adapted* patch of the last frame
on which GLMBS ran (the "reference" frame) and, while the hand mask stays close to that frame's mask, reveals the
adapted patch through the *new* mask instead of adapting again: such a frame costs one forward.

The GLMBS step runs again (a "refresh") when any of these holds, compared with the reference frame's mask on the
network input (S×S, after the reveal dilation):

* ``IoU(mask, reference mask) < min_iou``;
* the mask centroid moved more than ``max_shift_px`` network pixels;
* ``every_k`` frames passed since the refresh (``every_k = 1``: every frame, i.e. no reuse);
* there is no reference (first frame, or after :meth:`TemporalReuse.reset`).

The pipeline resets the state on every frame that does not reach the protection stage (a failed, late or missing
mask, an invalid frame, no hand in the crop), so a stale adaptation is never carried across a gap: the next frame
with a hand refreshes. Every safety stage after the protection (zeroing on the dilated *current* mask, the
frame-resolution hand check) runs on every frame as before, whichever patch was revealed.

A refresh always adapts the *trained* patch, never the reused one, so the perturbation stays within GLMBS's ε of
the trained patch however long the stream runs (re-adapting an adapted patch would drift by ε per refresh).

Usage (the DRD loop or any per-frame loop)::

    tr = TemporalReuse(TemporalReuseConfig(every_k=5))
    reason = tr.refresh_reason(mask)            # None → reuse
    if reason is None:
        x_p = tr.reveal(x, mask)                # the adapted patch through the new mask
    else:
        x_adv = glmbs(insert(x, patch, mask), mask).x_adv
        tr.store(x_adv, mask, patch_input, channel_mask)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch

from maqp.errors import ConfigError

__all__ = ["TemporalReuseConfig", "TemporalReuse", "mask_iou", "mask_centroid"]


@dataclass
class TemporalReuseConfig:
    """When to reuse the last adaptation (module docstring).

    Attributes:
        every_k: refresh at least every ``k`` frames (1 = adapt on every frame: no reuse, the paper's pipeline).
        min_iou: refresh when the IoU of the hand mask with the reference mask drops below this (0 < v <= 1).
        max_shift_px: refresh when the mask centroid moved more than this many network-input pixels (>= 0).
    """

    every_k: int = 5
    min_iou: float = 0.8
    max_shift_px: float = 4.0

    def __post_init__(self) -> None:
        k = self.every_k
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ConfigError(f"TemporalReuseConfig.every_k must be an integer >= 1, got {k!r}")
        v = self.min_iou
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 < float(v) <= 1.0):
            raise ConfigError(f"TemporalReuseConfig.min_iou must lie in (0, 1], got {v!r}")
        self.min_iou = float(v)
        s = self.max_shift_px
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not (math.isfinite(s) and s >= 0):
            raise ConfigError(f"TemporalReuseConfig.max_shift_px must be a finite number >= 0, got {s!r}")
        self.max_shift_px = float(s)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _plane(mask: torch.Tensor) -> torch.Tensor:
    """``mask`` 1×1×S×S, 1×S×S or S×S → bool S×S."""
    m = mask
    while m.ndim > 2:
        if m.shape[0] != 1:
            raise ConfigError(f"TemporalReuse: one mask at a time (1×1×S×S), got {tuple(mask.shape)}")
        m = m[0]
    return m if m.dtype == torch.bool else m > 0.5


def mask_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    """IoU of two bool masks of one shape (1.0 when both are empty)."""
    a, b = _plane(a), _plane(b)
    union = int((a | b).sum())
    return 1.0 if union == 0 else int((a & b).sum()) / union


def mask_centroid(mask: torch.Tensor) -> tuple[float, float] | None:
    """``(row, col)`` mean of the mask's pixels, None for an empty mask."""
    m = _plane(mask)
    idx = m.nonzero()
    if idx.numel() == 0:
        return None
    c = idx.float().mean(0)
    return float(c[0]), float(c[1])


class TemporalReuse:
    """The state of the reuse over one stream (module docstring). Not thread-safe: one per stream."""

    def __init__(self, config: TemporalReuseConfig | None = None) -> None:
        self.config = config if config is not None else TemporalReuseConfig()
        if not isinstance(self.config, TemporalReuseConfig):
            raise ConfigError(f"TemporalReuse: config must be a TemporalReuseConfig, got {type(self.config).__name__}")
        self.refreshes = 0
        self.reuses = 0
        self.resets = 0
        self._patch: torch.Tensor | None = None  # C×S×S: the adapted patch (trained patch outside the mask)
        self._cmask: torch.Tensor | None = None  # C bool: the channels the patch pastes
        self._mask: torch.Tensor | None = None  # S×S bool: the reference frame's mask
        self._centroid: tuple[float, float] | None = None
        self._age = 0  # frames since the refresh

    def __repr__(self) -> str:
        return (f"TemporalReuse({self.config}, refreshes={self.refreshes}, reuses={self.reuses}, "
                f"resets={self.resets})")

    @property
    def has_reference(self) -> bool:
        return self._patch is not None

    def reset(self) -> None:
        """Forget the reference: the next frame with a hand refreshes (a gap, a failed or missing mask)."""
        if self._patch is not None:
            self.resets += 1
        self._patch = self._cmask = self._mask = None
        self._centroid = None
        self._age = 0

    def refresh_reason(self, mask: torch.Tensor) -> str | None:
        """Why this frame must run GLMBS again (``'first'``, ``'every_k'``, ``'iou 0.71'``, ``'shift 5.2px'``,
        ``'size'``), or None when the reference may be reused. Counts nothing; :meth:`reveal` / :meth:`store` do."""
        if self._patch is None or self._mask is None:
            return "first"
        cfg = self.config
        m = _plane(mask).to(self._mask.device)
        if m.shape != self._mask.shape:
            return "size"
        if self._age + 1 >= cfg.every_k:
            return "every_k"
        iou = mask_iou(m, self._mask)
        if iou < cfg.min_iou:
            return f"iou {iou:.2f}"
        c = mask_centroid(m)
        if c is None or self._centroid is None:
            return "empty"
        shift = math.hypot(c[0] - self._centroid[0], c[1] - self._centroid[1])
        if shift > cfg.max_shift_px:
            return f"shift {shift:.1f}px"
        return None

    def reveal(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``x`` 1×C×S×S with the stored adapted patch revealed through ``mask`` (1×1×S×S) — the input of the
        protected forward on a reused frame."""
        from maqp.patch import insert_patch_through_mask

        if self._patch is None or self._cmask is None:
            raise ConfigError("TemporalReuse.reveal: no adapted patch stored yet (call refresh_reason first)")
        self._age += 1
        self.reuses += 1
        return insert_patch_through_mask(x, self._patch, mask, channel_mask=self._cmask).detach()

    def store(self, x_adv: torch.Tensor, mask: torch.Tensor, patch_input: torch.Tensor,
              channel_mask: torch.Tensor) -> None:
        """Keep the adaptation of a refresh frame: ``x_adv`` 1×C×S×S (GLMBS output), ``mask`` 1×1×S×S (the mask it
        was adapted through), ``patch_input`` C×S×S and ``channel_mask`` C (``PatchPair.as_input``)."""
        m = _plane(mask).to(x_adv.device)
        if x_adv.ndim != 4 or x_adv.shape[0] != 1 or tuple(x_adv.shape[2:]) != tuple(m.shape):
            raise ConfigError(f"TemporalReuse.store: x_adv {tuple(x_adv.shape)} does not match the mask "
                              f"{tuple(m.shape)}")
        p = patch_input.to(device=x_adv.device, dtype=x_adv.dtype)
        self._patch = torch.where(m[None], x_adv[0].detach(), p)
        self._cmask = channel_mask.to(x_adv.device)
        self._mask = m.clone()
        self._centroid = mask_centroid(m)
        self._age = 0
        self.refreshes += 1

    def stats(self) -> dict[str, Any]:
        """Counts so far and the config (for a run's summary)."""
        n = self.refreshes + self.reuses
        return {"refreshes": self.refreshes, "reuses": self.reuses, "resets": self.resets,
                "reuse_fraction": None if n == 0 else self.reuses / n, "config": self.config.to_dict()}
