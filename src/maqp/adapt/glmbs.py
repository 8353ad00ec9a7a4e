"""GLMBS: gradient-balanced, distance-adaptive patch shape adaptation (spec §5.5, paper §IV-C, Eq. 15–19, Alg. 1).

Given the clean normalised input x (N×C×S×S, depth first), a per-pixel hand mask M_h (N×1×S×S) and a patch pair,
:class:`GLMBS` computes

1. ``x' = x(1 − M) + p·M`` — the full S×S patch aligned to the crop, revealed through the mask (spec A17), with
   :func:`maqp.patch.insert_patch_through_mask`;
2. ``N_i`` iterations (default 1) of PQGD on ``x''`` (``x''_0 = x'``), each with one backward pass to the input:

   * ``L = −Σ_i E_{M_i}(Q̂_i)``, Q̂ the per-image min–max-normalised ``pos`` (``loss_mean='all'``: the code's
     mean over all pixels);
   * per image, over the **whole image** (Eq. 15–16): ``S_rgb = ‖g_rgb‖₂ / 3`` (L2 over all 3·H·W entries,
     divided by 3, not √3), ``S_d = ‖g_d‖₂``, ``ρ = S_d / S_rgb``;
   * reweighting (Eq. 17–18, the paper's choice): ``w_rgb = ρ``, ``w_d = 1`` — the RGB gradient is scaled to
     approach the depth gradient;
   * the step (spec §5.5 / A6: under a sign step a scalar weight is a no-op, sign(ρ·g) = sign(g)):
     ``balance='step'`` (default) ``x_rgb −= α·w_rgb·sign(g_rgb)``, ``x_d −= α·w_d·sign(g_d)``;
     ``balance='grad'``: ``x −= α·b / max_M|b|`` with ``b = [w_d g_d; w_rgb g_rgb]`` (joint L∞ normalisation per
     image over the mask pixels, where the step is applied); ``balance='none'``: w = 1, plain PQGD;
   * projection inside the mask only: RGB within ``x'_rgb ± ε``; depth within ``x'_d ± ε'(d)`` per pixel, Eq. 19,
     ``ε'(d) = ε·(1 + λ·(d − d_min)/(d_max − d_min))`` with d the *unpatched* measured depth (``depth_ref``, or
     channel 0 of the clean input) and d_min/d_max per image over its valid pixels (``eps_mode='static'``:
     ε'(d) = ε); then the value bounds ``value_clip`` inside the mask; outside the mask ``x'' = x'`` bit for bit.

The step and projection are :func:`maqp.adapt.pqgd.pqgd_update`, so ``balance='none', eps_mode='static'`` is
bitwise :func:`maqp.adapt.pqgd.pqgd`, and ``balance='step'`` with ρ = 1 reduces exactly to it.

Conventions for the edge cases (never a crash, never a silent wrong number):

* **ρ undefined → NaN**, with ``rho_valid`` False: an empty mask (the loss does not depend on the input), a network
  with one modality (1-channel depth or 3-channel RGB), ``S_rgb = 0``, or a non-finite input, and before any
  iteration ran. The weight then used is w_rgb = 1. Dataset means must use ``nanmean`` (:class:`RhoMeter`), so an
  undefined ρ never pulls a mean towards 1.
* **Empty mask** (no hand): that image is returned unchanged (``x_adv = x' = x``), ``mask_empty`` is True; when
  no image of the batch has a mask pixel, no forward/backward pass runs (``iterations == 0``).
* **Full-frame mask**: handled like any other mask (the min–max normalisation is over the whole map).
* **Non-finite network input** (NaN/inf anywhere in x'): that image is returned unchanged and flagged in
  ``input_invalid``; its values are replaced by 0 for the forward pass only, so it cannot contaminate the batch.
* **Non-finite measured depth** (``depth_ref`` NaN/inf, or 0 with ``zero_depth_invalid``): those pixels are
  excluded from d_min/d_max and get the bound ε; an image without two distinct valid depths gets ε everywhere.
* Only the modalities the patch pastes are adapted (``modalities``; a 4-channel network with an RGB-only patch
  keeps its depth channel exactly).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Union

import torch
from torch import nn

from maqp.adapt.pqgd import pqgd_update
from maqp.errors import ConfigError
from maqp.core.ops import insert_patch_through_mask, minmax_normalise
from maqp.core.patchpair import MODALITIES, PatchPair, check_choice, modalities_for, modality_channels

logger = logging.getLogger(__name__)

#: guard of ρ = S_d / max(S_rgb, tiny); S_rgb at or below it makes ρ undefined (NaN)
RHO_TINY = 1e-12

BALANCES: tuple[str, ...] = ("step", "grad", "none")
EPS_MODES: tuple[str, ...] = ("adaptive", "static")
RHO_MODES: tuple[str, ...] = ("per_image", "fixed")
LOSS_MEANS: tuple[str, ...] = ("mask", "all")

ValueClip = Union[str, tuple[float, float], None]


@dataclass
class GLMBSConfig:
    """GLMBS settings; defaults are the paper's (N_i = 1, α = δ_pqgd = 0.008, ε = 8/255, λ = 1, w_rgb = ρ).

    ``value_clip``: ``(0.0, 1.0)`` the paper's valid range (default), ``'input_range'`` (alias ``'input'``) the
    code's per-image ``[min(x'), max(x')]``, ``'unit'`` = (0, 1), a ``(lo, hi)`` pair, or None (no bound).
    ``rho_mode='fixed'`` weights with ``rho_fixed`` (e.g. a calibration mean, spec A5) but still measures and
    reports the per-image ρ. ``modalities`` (None: those the patch pastes, or all the network has when the input
    is passed already patched) says which channels are adapted. ``zero_depth_invalid``: treat ``depth_ref == 0``
    as "no reading" (raw metres); leave False for normalised depth, where 0 is a valid value.
    ``measure_final_rho``: one extra backward pass at x''_N to report ρ after the adaptation (``rho_final``).
    """

    iterations: int = 1
    alpha: float = 0.008
    eps: float = 8 / 255
    balance: str = "step"
    eps_mode: str = "adaptive"
    lam: float = 1.0
    value_clip: ValueClip = (0.0, 1.0)
    loss_mean: str = "mask"
    rho_mode: str = "per_image"
    rho_fixed: float = 1.0
    minmax_eps: float = 1e-8
    modalities: str | None = None
    zero_depth_invalid: bool = False
    measure_final_rho: bool = False

    def __post_init__(self) -> None:
        check_choice("glmbs balance", self.balance, BALANCES)
        check_choice("glmbs eps_mode", self.eps_mode, EPS_MODES)
        check_choice("glmbs rho_mode", self.rho_mode, RHO_MODES)
        check_choice("glmbs loss_mean", self.loss_mean, LOSS_MEANS)
        if self.modalities is not None:
            check_choice("glmbs modalities", self.modalities, MODALITIES)
        if not isinstance(self.iterations, int) or isinstance(self.iterations, bool) or self.iterations < 0:
            raise ConfigError(f"glmbs iterations must be an integer >= 0, got {self.iterations!r}")
        for name in ("alpha", "eps", "lam", "minmax_eps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"glmbs {name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.rho_fixed) and self.rho_fixed >= 0):
            raise ConfigError(f"glmbs rho_fixed must be a finite number >= 0, got {self.rho_fixed!r}")
        if isinstance(self.value_clip, list):
            self.value_clip = tuple(self.value_clip)  # type: ignore[assignment]
        vc = self.value_clip
        if isinstance(vc, str):
            if vc not in ("input_range", "input", "unit", "none"):
                raise ConfigError(f"glmbs value_clip={vc!r} is not 'input_range', 'unit', None or a (lo, hi) pair")
        elif vc is not None:
            if len(vc) != 2 or not all(isinstance(v, (int, float)) for v in vc) or not vc[0] <= vc[1]:
                raise ConfigError(f"glmbs value_clip={vc!r} must be a (lo, hi) pair of numbers with lo <= hi")
            self.value_clip = (float(vc[0]), float(vc[1]))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class GLMBSResult:
    """What :class:`GLMBS` returns. Per-image tensors are (N,), on the input's device.

    * ``x_adv`` N×C×S×S: x''_N (detached); ``x_patched``: x' (the input after the patch insertion).
    * ``rho``: the sensitivity ratio S_d / S_rgb at x' (iteration 1, Eq. 15–16); NaN where undefined.
    * ``rho_post``: the ratio after balancing, ``S_d·w_d / (S_rgb·w_rgb)`` of the reweighted gradients of
      iteration 1 — 1 by construction for per-image step/grad balance, ρ for ``balance='none'``, ρ/ρ_fixed for
      ``rho_mode='fixed'``.
    * ``rho_valid``, ``mask_empty``, ``input_invalid``: bool flags (see the module docstring).
    * ``iterations``: the number of PQGD iterations that ran (0 when no image had a usable mask).
    * ``loss_history`` / ``rho_history``: one (N,) tensor per iteration, the per-image loss −E_M(Q̂) and ρ
      measured at x''_{t−1}.
    * ``rho_final``: ρ measured at x''_N (only with ``measure_final_rho``), else None.
    """

    x_adv: torch.Tensor
    x_patched: torch.Tensor
    rho: torch.Tensor
    rho_post: torch.Tensor
    rho_valid: torch.Tensor
    mask_empty: torch.Tensor
    input_invalid: torch.Tensor
    iterations: int
    loss_history: list[torch.Tensor] = field(default_factory=list)
    rho_history: list[torch.Tensor] = field(default_factory=list)
    rho_final: torch.Tensor | None = None


def _as_mask(mask: torch.Tensor, x: torch.Tensor, name: str = "mask") -> torch.Tensor:
    """``mask`` (N×1×H×W, N×H×W, 1×H×W or H×W; bool or float, > 0.5 = inside) as an N×1×H×W bool tensor."""
    if not isinstance(mask, torch.Tensor):
        raise ConfigError(f"glmbs: {name} must be a tensor, got {type(mask).__name__}")
    n, _, h, w = x.shape
    m = mask
    if m.ndim == 2:
        m = m[None, None]
    elif m.ndim == 3:
        m = m[:, None]
    if m.ndim != 4 or m.shape[1] != 1 or tuple(m.shape[2:]) != (h, w) or m.shape[0] not in (1, n):
        raise ConfigError(f"glmbs: {name} {tuple(mask.shape)} does not match the input {tuple(x.shape)} (need N×1×H×W)")
    m = m if m.dtype == torch.bool else m > 0.5
    return m.to(x.device).expand(n, 1, h, w)


def _channel_flags(n_channels: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(C,) bool tensors ``(is_depth, is_rgb)`` of the network input layout."""
    d_ch, rgb_ch = modality_channels(n_channels)
    is_d = torch.zeros(n_channels, dtype=torch.bool, device=device)
    is_rgb = torch.zeros(n_channels, dtype=torch.bool, device=device)
    is_d[d_ch] = True
    is_rgb[rgb_ch] = True
    return is_d, is_rgb


def masked_quality_loss(
    q_raw: torch.Tensor, mask: torch.Tensor, loss_mean: str = "mask", norm_eps: float = 1e-8
) -> torch.Tensor:
    """Per-image PQGD loss (N,): ``−E_{M_i}(Q̂_i)`` (``'mask'``, 0 for an empty mask) or ``−mean_HW(Q̂_i·M_i)``
    (``'all'``), Q̂ the per-image min–max normalisation of ``q_raw`` (N×1×H×W) with ``norm_eps`` in the
    denominator. The sum over images is :func:`maqp.adapt.pqgd.quality_loss`."""
    qn = minmax_normalise(q_raw, norm_eps)
    m = mask.to(qn.dtype)
    if loss_mean == "mask":
        per = (qn * m).sum(dim=(-2, -1)) / m.sum(dim=(-2, -1)).clamp_min(1.0)
    elif loss_mean == "all":
        per = (qn * m).mean(dim=(-2, -1))
    else:
        raise ConfigError(f"glmbs: loss_mean={loss_mean!r} is not 'mask' or 'all'")
    return -per.flatten(1).sum(1)


def input_gradient(
    model: nn.Module, x: torch.Tensor, mask: torch.Tensor, loss_mean: str = "mask", norm_eps: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(g N×C×H×W, per-image loss (N,))``: the gradient of ``Σ_i L_i`` with respect to the input only.

    ``torch.autograd.grad`` is taken with respect to ``x`` alone, so no parameter ``.grad`` is created or changed.
    """
    with torch.enable_grad():
        xi = x.detach().requires_grad_(True)
        out = model(xi)
        q = out["pos"] if isinstance(out, dict) else out[0]
        per = masked_quality_loss(q, mask, loss_mean, norm_eps)
        (g,) = torch.autograd.grad(per.sum(), xi)
    return g, per.detach()


def modality_sensitivity(g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 15 per image over the whole image: ``(S_d, S_rgb)``, each (N,).

    ``S_d = ‖g_d‖₂`` (depth channel) and ``S_rgb = ‖g_rgb‖₂ / 3`` (L2 norm over all 3·H·W RGB entries, divided by
    3). A modality the network does not take gives NaN.
    """
    n, c = g.shape[:2]
    d_ch, rgb_ch = modality_channels(c)
    nan = torch.full((n,), float("nan"), dtype=g.dtype, device=g.device)
    s_d = g[:, d_ch].flatten(1).norm(dim=1) if d_ch else nan
    s_rgb = g[:, rgb_ch].flatten(1).norm(dim=1) / 3.0 if rgb_ch else nan
    return s_d, s_rgb


def sensitivity_ratio(g: torch.Tensor, usable: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 16: ``(ρ, valid)``, each (N,): ``ρ = S_d / max(S_rgb, tiny)``; NaN (valid False) where a modality is
    missing, ``S_rgb <= tiny`` (:data:`RHO_TINY`), or ``usable`` (N,) bool is False."""
    s_d, s_rgb = modality_sensitivity(g)
    valid = torch.isfinite(s_d) & torch.isfinite(s_rgb) & (s_rgb > RHO_TINY)
    if usable is not None:
        valid = valid & usable
    rho = s_d / s_rgb.clamp_min(RHO_TINY)
    return torch.where(valid, rho, torch.full_like(rho, float("nan"))), valid


def adaptive_depth_bound(
    depth: torch.Tensor, eps: float = 8 / 255, lam: float = 1.0, zero_invalid: bool = False
) -> torch.Tensor:
    """Eq. 19 per pixel: ``ε'(d) = ε·(1 + λ·(d − d_min)/(d_max − d_min))``, N×1×H×W (from N×1×H×W or N×H×W).

    ``d_min``/``d_max`` per image over the valid pixels (finite, and non-zero with ``zero_invalid``); invalid pixels,
    and every pixel of an image with ``d_max = d_min`` or fewer than two valid values, get ε. Affine-invariant in d
    (raw metres or normalised depth give the same bound). With λ = 1 the bound spans [ε, 2ε], far pixels larger.
    """
    d = depth[:, None] if depth.ndim == 3 else depth
    if d.ndim != 4 or d.shape[1] != 1:
        raise ConfigError(f"glmbs: depth_ref must be N×1×H×W or N×H×W, got {tuple(depth.shape)}")
    d = d.detach()
    valid = torch.isfinite(d)
    if zero_invalid:
        valid = valid & (d != 0)
    inf = torch.full_like(d, float("inf"))
    d_min = torch.where(valid, d, inf).amin(dim=(1, 2, 3), keepdim=True)
    d_max = torch.where(valid, d, -inf).amax(dim=(1, 2, 3), keepdim=True)
    span = d_max - d_min  # inf/NaN when the image has no valid pixel
    span_ok = torch.isfinite(span) & (span > 0)
    ok = valid & span_ok
    frac = (d - d_min) / torch.where(span_ok, span, torch.ones_like(span))
    frac = torch.where(ok, frac, torch.zeros_like(frac)).clamp(0.0, 1.0)
    return eps * (1.0 + lam * frac)


def _bad_training_modules(model: nn.Module) -> list[str]:
    kinds = (nn.modules.batchnorm._BatchNorm, nn.modules.dropout._DropoutNd)
    return [name or type(m).__name__ for name, m in model.named_modules() if m.training and isinstance(m, kinds)]


class GLMBS:
    """Gradient-level modality balancing shape adaptation (torchattacks style: settings in, ``__call__`` applies).

    ``model`` is used as is (not copied, not modified): gradients are taken with respect to the input only, so
    no parameter gradient is created. BatchNorm/Dropout layers must be in eval mode (``model.eval()`` or
    :func:`maqp.patch.freeze`); otherwise ConfigError.
    """

    def __init__(self, model: nn.Module, config: GLMBSConfig | None = None) -> None:
        self.model = model
        self.config = config if config is not None else GLMBSConfig()
        if not isinstance(self.config, GLMBSConfig):
            raise ConfigError(f"GLMBS: config must be a GLMBSConfig, got {type(self.config).__name__}")

    def __repr__(self) -> str:
        return f"GLMBS({type(self.model).__name__}, {self.config})"

    def _value_clip(self) -> ValueClip:
        vc = self.config.value_clip
        return "input" if vc == "input_range" else vc

    def _gradient(self, x: torch.Tensor, m: torch.Tensor, finite: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.config
        x_safe = torch.where(finite[:, None, None, None], x, torch.zeros_like(x)) if not bool(finite.all()) else x
        return input_gradient(self.model, x_safe, m, cfg.loss_mean, cfg.minmax_eps)

    def __call__(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        patch: PatchPair | None = None,
        depth_ref: torch.Tensor | None = None,
    ) -> GLMBSResult:
        """Adapt the patch to the hand in each image.

        ``x`` N×C×S×S normalised network input (C = 4: depth, R, G, B; 1: depth; 3: RGB) — the clean input when
        ``patch`` is given, else the already patched x'. ``mask`` N×1×S×S bool (per-pixel hand mask). ``patch``:
        a :class:`PatchPair` of side S, inserted through the mask. ``depth_ref`` N×1×S×S (or N×S×S): the unpatched
        measured depth for ε'(d) (raw or normalised); defaults to channel 0 of the clean ``x`` and is required when
        the input is passed already patched with ``eps_mode='adaptive'`` and an adapted depth channel.
        """
        cfg = self.config
        if not isinstance(x, torch.Tensor) or x.ndim != 4:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ConfigError(f"GLMBS: x must be an N×C×H×W tensor, got {shape}")
        if not x.is_floating_point():
            raise ConfigError(f"GLMBS: x must be a floating-point tensor, got {x.dtype}")
        bad = _bad_training_modules(self.model)
        if bad:
            raise ConfigError(
                f"GLMBS: the model has layers in training mode ({', '.join(bad[:3])}); call model.eval() "
                "(or maqp.patch.freeze(model)) so that the adaptation neither updates BatchNorm statistics nor "
                "randomises the gradient with dropout"
            )
        n, c, h, w = x.shape
        is_d, is_rgb = _channel_flags(c, x.device)  # also validates C ∈ {1, 3, 4}
        m = _as_mask(mask, x)

        x = x.detach()
        if patch is not None:
            if not isinstance(patch, PatchPair):
                raise ConfigError(f"GLMBS: patch must be a PatchPair or None, got {type(patch).__name__}")
            mods = cfg.modalities or patch.modalities
            x0 = insert_patch_through_mask(x, patch, m, modalities=mods).detach()
        else:
            mods = cfg.modalities or ("rgbd" if c == 4 else "depth" if c == 1 else "rgb")
            x0 = x
        use_d, use_rgb = modalities_for(c, mods)
        adapt = (is_d & use_d) | (is_rgb & use_rgb)  # (C,) channels that are adapted

        # ε map N×C×H×W: ε on RGB, ε'(d) on depth
        eps_map = torch.full((1, c, 1, 1), float(cfg.eps), dtype=x.dtype, device=x.device).expand(n, c, h, w)
        if use_d and cfg.eps_mode == "adaptive":
            if depth_ref is None:
                if patch is None:
                    raise ConfigError(
                        "GLMBS: eps_mode='adaptive' needs the unpatched depth: pass depth_ref (N×1×H×W) when x is "
                        "already patched (patch=None), or pass the clean x with the patch"
                    )
                depth_ref = x[:, 0:1]
            if not isinstance(depth_ref, torch.Tensor):
                raise ConfigError(f"GLMBS: depth_ref must be a tensor, got {type(depth_ref).__name__}")
            dref = depth_ref[:, None] if depth_ref.ndim == 3 else depth_ref
            if dref.ndim != 4 or dref.shape[1] != 1 or dref.shape[0] not in (1, n) or tuple(dref.shape[2:]) != (h, w):
                raise ConfigError(
                    f"GLMBS: depth_ref {tuple(depth_ref.shape)} does not match the input {tuple(x.shape)} "
                    "(need N×1×H×W)"
                )
            dref = dref.to(device=x.device, dtype=x.dtype)
            eps_d = adaptive_depth_bound(dref, float(cfg.eps), float(cfg.lam), cfg.zero_depth_invalid)
            eps_map = torch.where(is_d[None, :, None, None], eps_d.expand(n, 1, h, w), eps_map)

        finite = torch.isfinite(x0).flatten(1).all(1)
        mask_empty = ~m.flatten(1).any(1)
        m_eff = m & finite[:, None, None, None]
        usable = finite & ~mask_empty
        if not bool(finite.all()):
            logger.warning("GLMBS: %d image(s) with a non-finite input left unchanged", int((~finite).sum()))

        nan = torch.full((n,), float("nan"), dtype=x.dtype, device=x.device)
        result = GLMBSResult(
            x_adv=x0,
            x_patched=x0,
            rho=nan,
            rho_post=nan.clone(),
            rho_valid=torch.zeros(n, dtype=torch.bool, device=x.device),
            mask_empty=mask_empty,
            input_invalid=~finite,
            iterations=0,
        )
        if cfg.iterations == 0 or not bool(usable.any()):
            return result

        vclip = self._value_clip()
        if vclip is not None and not isinstance(vclip, str):
            vclip = (float(vclip[0]), float(vclip[1]))
        adapt4 = adapt[None, :, None, None]
        xt = x0
        for t in range(cfg.iterations):
            g, per_loss = self._gradient(xt, m_eff, finite)
            rho, valid = sensitivity_ratio(g, usable)
            if cfg.balance == "none":
                w_rgb = torch.ones_like(rho)
            elif cfg.rho_mode == "fixed":
                w_rgb = torch.full_like(rho, float(cfg.rho_fixed))
            else:
                w_rgb = torch.where(valid, rho, torch.ones_like(rho))
            w = torch.where(is_rgb[None, :], w_rgb[:, None], torch.ones_like(w_rgb)[:, None])  # N×C (w_d = 1)
            w = w * adapt[None, :].to(w.dtype)
            if cfg.balance == "grad":
                b = g * w[:, :, None, None]
                peak = (b.abs() * m_eff.to(b.dtype)).flatten(1).amax(1)
                direction = b / torch.where(peak > 0, peak, torch.ones_like(peak))[:, None, None, None]
                step: torch.Tensor | float = cfg.alpha * adapt4.to(x.dtype)
            else:
                direction = torch.sign(g)
                step = (cfg.alpha * w)[:, :, None, None]
            if t == 0:
                result.rho, result.rho_valid = rho, valid
                s_d, s_rgb = modality_sensitivity(g)
                post = s_d / (s_rgb * w_rgb).clamp_min(RHO_TINY)
                result.rho_post = torch.where(valid, post, nan)
            result.loss_history.append(per_loss)
            result.rho_history.append(rho)
            new = pqgd_update(xt, x0, direction, m_eff, step, eps_map, vclip)
            xt = torch.where(adapt4, new, x0)
        result.x_adv = xt
        result.iterations = cfg.iterations
        if cfg.measure_final_rho:
            g, _ = self._gradient(xt, m_eff, finite)
            result.rho_final = sensitivity_ratio(g, usable)[0]
        if logger.isEnabledFor(logging.DEBUG):
            logger.debug(
                "GLMBS: %d image(s), rho=%s (mean %.4f), rho_post mean %.4f, loss %s -> done in %d iteration(s)",
                n,
                [round(v, 4) for v in result.rho.tolist()],
                float(torch.nanmean(result.rho)),
                float(torch.nanmean(result.rho_post)),
                [round(v, 4) for v in result.loss_history[0].tolist()],
                result.iterations,
            )
        return result


def glmbs(
    model: nn.Module,
    x: torch.Tensor,
    mask: torch.Tensor,
    patch: PatchPair | None = None,
    depth_ref: torch.Tensor | None = None,
    config: GLMBSConfig | None = None,
) -> GLMBSResult:
    """Functional form: ``GLMBS(model, config)(x, mask, patch, depth_ref)``."""
    return GLMBS(model, config)(x, mask, patch, depth_ref)


class RhoMeter:
    """Running dataset means of ρ and of the post-balance ratio (Table 4 reports one ρ per model).

    Undefined values (NaN: no hand, one modality, ...) are skipped and counted separately.
    """

    def __init__(self) -> None:
        self._sum = 0.0
        self._sum_post = 0.0
        self.count = 0
        self.skipped = 0

    def update(self, result: GLMBSResult) -> None:
        valid = result.rho_valid & torch.isfinite(result.rho) & torch.isfinite(result.rho_post)
        self._sum += float(result.rho[valid].double().sum())
        self._sum_post += float(result.rho_post[valid].double().sum())
        k = int(valid.sum())
        self.count += k
        self.skipped += int(valid.numel()) - k

    @property
    def mean(self) -> float:
        """Mean ρ over the images with a defined ρ (NaN before any)."""
        return self._sum / self.count if self.count else float("nan")

    @property
    def post_mean(self) -> float:
        """Mean post-balance ratio over the same images (NaN before any)."""
        return self._sum_post / self.count if self.count else float("nan")

    def summary(self) -> dict[str, float | int]:
        return {"rho_mean": self.mean, "rho_post_mean": self.post_mean, "count": self.count, "skipped": self.skipped}


__all__ = [
    "BALANCES",
    "EPS_MODES",
    "GLMBS",
    "GLMBSConfig",
    "GLMBSResult",
    "RHO_TINY",
    "RhoMeter",
    "adaptive_depth_bound",
    "glmbs",
    "input_gradient",
    "masked_quality_loss",
    "modality_sensitivity",
    "sensitivity_ratio",
]
