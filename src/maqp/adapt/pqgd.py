"""Plain PQGD, the shape-adaptation step of QFAAP (spec §5.1, paper Eq. 8–10), generalised for GLMBS.

One iteration t (x''₀ = x', the patched input):

1. ``L = Σ_i −E_{M_i}(Q̂_i)`` with Q̂ the per-image min–max-normalised raw ``pos`` of ``model(x''_{t−1})``
   (``loss_mean='all'``: the code's mean over all pixels instead; under a sign step both give the same update).
2. ``g = ∂L/∂x''_{t−1}`` (one backward pass to the input; the model's parameters get no gradient).
3. ``x̃ = x''_{t−1} − α_c · sign(g)`` with a per-channel step: ``alpha_depth`` on the depth channel and
   ``alpha_rgb`` on the RGB channels (both default to ``alpha``; 0 freezes a modality).
4. Projection inside the mask M only: ``δ = clip(x̃ − x', −ε, ε)`` (``eps`` a float or a per-pixel map, e.g. the
   GLMBS ε'(d)), then ``x''_t = clip(x' + δ, lo, hi)`` with the value bounds ``value_clip``; outside M,
   ``x''_t = x'``.

The building blocks :func:`quality_gradient`, :func:`channel_steps` and :func:`pqgd_update` are public so that
GLMBS can compute its sensitivity ratio from ``g`` and choose its own step (direction and sizes).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Union

import torch
from torch import nn

from maqp.errors import ConfigError

ValueClip = Union[str, tuple[float, float], tuple[torch.Tensor, torch.Tensor], None]


@dataclass
class PQGDConfig:
    """PQGD settings; defaults are the reference's (ε 8/255, α 0.008, 1 iteration, code value bounds)."""

    eps: float = 8 / 255
    alpha: float = 0.008
    iterations: int = 1
    alpha_depth: float | None = None
    alpha_rgb: float | None = None
    value_clip: str | tuple[float, float] | None = "input"
    loss_mean: str = "mask"
    norm_eps: float = 1e-8

    def to_dict(self) -> dict:
        return asdict(self)


def _mask4(mask: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The mask as N×1×H×W bool, checked against ``x``."""
    m = mask
    if m.ndim == 3:
        m = m[:, None]
    if m.ndim != 4 or m.shape[1] != 1 or m.shape[0] not in (1, x.shape[0]) or m.shape[2:] != x.shape[2:]:
        raise ConfigError(f"pqgd: mask {tuple(mask.shape)} does not match the input {tuple(x.shape)} (need N×1×H×W)")
    return (m > 0.5 if m.dtype != torch.bool else m).to(x.device)


def quality_loss(q_raw: torch.Tensor, mask: torch.Tensor, loss_mean: str = "mask", norm_eps: float = 1e-8) -> torch.Tensor:
    """``Σ_i −E_{M_i}(Q̂_i)`` (``'mask'``) or ``−Σ_i mean_HW(Q̂_i·M_i)`` (``'all'``); Q̂ per-image min–max."""
    from maqp.core.ops import minmax_normalise

    qn = minmax_normalise(q_raw, norm_eps)
    m = mask.to(qn.dtype)
    if loss_mean == "mask":
        per = (qn * m).sum(dim=(-2, -1)) / m.sum(dim=(-2, -1)).clamp_min(1.0)
    elif loss_mean == "all":
        per = (qn * m).mean(dim=(-2, -1))
    else:
        raise ConfigError(f"pqgd: loss_mean={loss_mean!r} is not 'mask' or 'all'")
    return -per.sum()


def quality_gradient(
    model: nn.Module, x: torch.Tensor, mask: torch.Tensor, loss_mean: str = "mask", norm_eps: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(g, loss)``: the gradient N×C×H×W of the PQGD loss with respect to the input ``x``, and the loss.

    Only the input gets a gradient (``torch.autograd.grad``), so model parameters accumulate nothing.
    """
    with torch.enable_grad():
        xi = x.detach().requires_grad_(True)
        out = model(xi)
        q = out[0] if isinstance(out, (tuple, list)) else out["pos"]
        loss = quality_loss(q, _mask4(mask, x), loss_mean, norm_eps)
        (g,) = torch.autograd.grad(loss, xi)
    return g, loss.detach()


def channel_steps(
    n_channels: int,
    alpha: float = 0.008,
    alpha_depth: float | None = None,
    alpha_rgb: float | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The per-channel step sizes (1×C×1×1): ``alpha_depth`` on the depth channel, ``alpha_rgb`` on RGB."""
    from maqp.core.patchpair import modality_channels

    d_ch, rgb_ch = modality_channels(n_channels)
    a = torch.full((n_channels,), float(alpha), dtype=dtype, device=device)
    if alpha_depth is not None:
        a[d_ch] = float(alpha_depth)
    if alpha_rgb is not None:
        a[rgb_ch] = float(alpha_rgb)
    if bool((a < 0).any()):
        raise ConfigError(f"pqgd: step sizes must be >= 0, got {a.tolist()}")
    return a.view(1, n_channels, 1, 1)


def value_bounds(x0: torch.Tensor, value_clip: ValueClip) -> tuple[torch.Tensor | float, torch.Tensor | float] | None:
    """Value bounds of the projection: ``'input'`` = per-image min/max of the patched input x' over all channels
    and pixels (the code uses the whole batch tensor, identical for one frame); ``'unit'`` = [0, 1]; a pair of
    floats or of tensors broadcastable to x; ``None`` = no value bound."""
    if value_clip is None or value_clip == "none":
        return None
    if value_clip == "input":
        flat = x0.detach().flatten(1)
        return flat.amin(1).view(-1, 1, 1, 1), flat.amax(1).view(-1, 1, 1, 1)
    if value_clip == "unit":
        return 0.0, 1.0
    if isinstance(value_clip, str):
        raise ConfigError(f"pqgd: value_clip={value_clip!r} is not 'input', 'unit', None or a (lo, hi) pair")
    lo, hi = value_clip
    return lo, hi


def pqgd_update(
    x: torch.Tensor,
    x0: torch.Tensor,
    direction: torch.Tensor,
    mask: torch.Tensor,
    step: torch.Tensor | float,
    eps: torch.Tensor | float = 8 / 255,
    value_clip: ValueClip = "input",
) -> torch.Tensor:
    """One projected step: ``x̃ = x − step·direction``; inside ``mask``: ``clip(x0 + clip(x̃ − x0, −ε, ε), lo, hi)``,
    outside: ``x0``. ``step`` and ``eps`` are floats or tensors broadcastable to x (per channel / per pixel)."""
    m = _mask4(mask, x0)
    adv = x - step * direction
    eps_t = torch.as_tensor(eps, dtype=x0.dtype, device=x0.device)
    if bool((eps_t < 0).any()):
        raise ConfigError("pqgd: eps must be >= 0")
    delta = torch.maximum(torch.minimum(adv - x0, eps_t), -eps_t)
    out = x0 + delta
    b = value_bounds(x0, value_clip)
    if b is not None:
        lo = torch.as_tensor(b[0], dtype=x0.dtype, device=x0.device)
        hi = torch.as_tensor(b[1], dtype=x0.dtype, device=x0.device)
        out = torch.maximum(torch.minimum(out, hi), lo)
    return torch.where(m, out, x0).detach()


class PQGD:
    """Plain PQGD (torchattacks style, the shape of :class:`maqp.adapt.GLMBS`): settings in, ``__call__`` refines.

    ``model`` is used as is (gradients are taken with respect to the input only); the caller freezes it
    (``eval()``, ``requires_grad_(False)``: :func:`maqp.patch.freeze`).

    >>> import torch
    >>> conv = torch.nn.Conv2d(4, 1, 3, padding=1).eval().requires_grad_(False)
    >>> net = lambda x: (conv(x),)                     # a grasp network returns (pos, cos, sin, width)
    >>> x, mask = torch.rand(2, 4, 8, 8), torch.zeros(2, 1, 8, 8, dtype=torch.bool)
    >>> mask[:, :, 2:5, 2:5] = True
    >>> x2 = PQGD(net, PQGDConfig(iterations=2))(x, mask)
    >>> bool((x2 == x)[~mask.expand_as(x)].all()), bool(((x2 - x).abs() <= 8 / 255 + 1e-6).all())
    (True, True)
    """

    def __init__(self, model: nn.Module, config: PQGDConfig | None = None) -> None:
        self.model = model
        self.config = config if config is not None else PQGDConfig()
        if not isinstance(self.config, PQGDConfig):
            raise ConfigError(f"PQGD: config must be a PQGDConfig, got {type(self.config).__name__}")

    def __repr__(self) -> str:
        return f"PQGD({type(self.model).__name__}, {self.config})"

    def __call__(self, x_adv: torch.Tensor, mask: torch.Tensor, eps_map: torch.Tensor | None = None) -> torch.Tensor:
        """Refine the patched input ``x_adv`` (N×C×H×W) inside ``mask`` (N×1×H×W) with ``config.iterations`` sign
        steps. ``eps_map`` (broadcastable to N×C×H×W) overrides ``config.eps`` per pixel/channel. Returns x''_N
        (detached); ``x_adv`` is not modified."""
        cfg = self.config
        if cfg.iterations < 0:
            raise ConfigError(f"pqgd: iterations must be >= 0, got {cfg.iterations}")
        value_clip = tuple(cfg.value_clip) if isinstance(cfg.value_clip, list) else cfg.value_clip
        x0 = x_adv.detach()
        steps = channel_steps(x0.shape[1], cfg.alpha, cfg.alpha_depth, cfg.alpha_rgb, x0.device, x0.dtype)
        bound = eps_map if eps_map is not None else cfg.eps
        m = _mask4(mask, x0)
        x = x0
        for _ in range(cfg.iterations):
            g, _ = quality_gradient(self.model, x, m, cfg.loss_mean, cfg.norm_eps)
            x = pqgd_update(x, x0, torch.sign(g), m, steps, bound, value_clip)
        return x


def pqgd(
    model: nn.Module,
    x_adv: torch.Tensor,
    mask: torch.Tensor,
    eps: float | torch.Tensor = 8 / 255,
    alpha: float = 0.008,
    iterations: int = 1,
    alpha_depth: float | None = None,
    alpha_rgb: float | None = None,
    eps_map: torch.Tensor | None = None,
    value_clip: ValueClip = "input",
    loss_mean: str = "mask",
    norm_eps: float = 1e-8,
) -> torch.Tensor:
    """Functional form: ``PQGD(model, PQGDConfig(eps, alpha, iterations, ...))(x_adv, mask, eps_map)``.

    ``eps_map`` (broadcastable to N×C×H×W) overrides the scalar ``eps`` per pixel/channel. Returns x''_N
    (detached); ``x_adv`` is not modified. The caller freezes the model (``eval()``, ``requires_grad_(False)``).
    """
    cfg = PQGDConfig(eps=eps, alpha=alpha, iterations=iterations, alpha_depth=alpha_depth,  # type: ignore[arg-type]
                     alpha_rgb=alpha_rgb, value_clip=value_clip, loss_mean=loss_mean,  # type: ignore[arg-type]
                     norm_eps=norm_eps)
    return PQGD(model, cfg)(x_adv, mask, eps_map)


def pqgd_from_config(model: nn.Module, x_adv: torch.Tensor, mask: torch.Tensor, config: PQGDConfig) -> torch.Tensor:
    """:func:`pqgd` with the settings of a :class:`PQGDConfig` (``PQGD(model, config)(x_adv, mask)``)."""
    return PQGD(model, config)(x_adv, mask)
