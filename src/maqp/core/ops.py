"""Tensor operations shared by :mod:`maqp.patch` and :mod:`maqp.adapt`: per-image min–max normalisation of quality
maps and revealing a patch through a per-pixel mask (re-exported by :mod:`maqp.patch.loss` /
:mod:`maqp.patch.paste`).
"""

from __future__ import annotations

import torch

from maqp.core.patchpair import PatchPair
from maqp.errors import ConfigError

__all__ = ["minmax_normalise", "resolve_patch", "insert_patch_through_mask"]


def minmax_normalise(q: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
    """Per-image min–max normalisation of N×1×H×W (or N×H×W) maps over (H, W), clamped to [0, 1].

    With ``eps = 0`` (the Q-ACC definition, spec §3.4) a flat map gives 0 everywhere instead of NaN;
    with ``eps > 0`` the denominator is ``max − min + eps``.
    """
    mn = q.amin(dim=(-2, -1), keepdim=True)
    mx = q.amax(dim=(-2, -1), keepdim=True)
    d = mx - mn
    if eps > 0:
        out = (q - mn) / (d + eps)
    else:
        flat = d <= 0
        out = torch.where(flat, torch.zeros_like(q), (q - mn) / torch.where(flat, torch.ones_like(d), d))
    return out.clamp(0.0, 1.0)


def resolve_patch(patch: PatchPair | torch.Tensor, c: int, channel_mask: torch.Tensor | None = None,
                  modalities: str | None = None, *, who: str = "patch") -> tuple[torch.Tensor, torch.Tensor]:
    """The C×H×W patch tensor and the C-element bool channel mask for a ``c``-channel input: a :class:`PatchPair`
    maps itself (``modalities``), a tensor is taken as is with ``channel_mask`` (default: every channel).
    Raises :class:`ConfigError` (prefixed by ``who``) when the patch is not C×H×W."""
    if isinstance(patch, PatchPair):
        p, cmask = patch.as_input(c, modalities)
    else:
        p = patch
        cmask = channel_mask if channel_mask is not None else torch.ones(c, dtype=torch.bool)
    if p.ndim != 3 or p.shape[0] != c:
        raise ConfigError(f"{who}: patch {tuple(p.shape)} does not match a {c}-channel input")
    return p, cmask


def insert_patch_through_mask(
    x: torch.Tensor,
    patch: PatchPair | torch.Tensor,
    mask: torch.Tensor,
    channel_mask: torch.Tensor | None = None,
    modalities: str | None = None,
) -> torch.Tensor:
    """Reveal a full-size patch through a per-pixel mask (spec A17, Eq. 7/12/13): ``x' = x(1−M) + p·M``.

    ``x`` is N×C×S×S, ``patch`` a :class:`PatchPair` or C×S×S tensor aligned to the crop (no resizing: its side
    must equal S), ``mask`` N×1×S×S (or 1×S×S / S×S), bool or float (values > 0.5 count as inside). Pixels outside
    the mask and unpasted channels are ``x`` unchanged. Differentiable with respect to the patch.
    """
    if x.ndim != 4:
        raise ConfigError(f"insert_patch_through_mask: x must be N×C×H×W, got {tuple(x.shape)}")
    n, c, h, w = x.shape
    p, cmask = resolve_patch(patch, c, channel_mask, modalities, who="insert_patch_through_mask")
    if tuple(p.shape[1:]) != (h, w):
        raise ConfigError(
            f"insert_patch_through_mask: the patch is {p.shape[1]}×{p.shape[2]} but the input is {h}×{w}; the full "
            "patch is aligned to the crop, not resized (spec A17)"
        )
    m = mask
    if m.ndim == 2:
        m = m[None, None]
    elif m.ndim == 3:
        m = m[:, None] if m.shape[0] == n and n != 1 else m[None]
    if m.ndim != 4 or m.shape[1] != 1 or tuple(m.shape[2:]) != (h, w) or m.shape[0] not in (1, n):
        raise ConfigError(f"insert_patch_through_mask: mask {tuple(mask.shape)} does not match input {tuple(x.shape)}")
    m = (m > 0.5) if m.dtype != torch.bool else m
    m = m.to(x.device)
    sel = m & cmask.to(x.device)[None, :, None, None]
    return torch.where(sel, p.to(device=x.device, dtype=x.dtype)[None], x)
