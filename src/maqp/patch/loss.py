"""The AQP loss L_aqp = L_q + β·L_d + γ·max(L_tv, floor) (spec §4.1, §4.2; paper Eq. 3–6, A11, A12).

Two modes:

* ``mode='paper'`` (default): masked statistics of the per-image min–max-normalised quality map Q̂ over patch
  pixels only: ``L_q = mean_N(−E_M(Q̂) + α·Var_M(Q̂))`` (population variance, differentiable),
  ``L_d = mean_N |min_M Q̂ − max_{¬M} Q̂|`` (0 for an image whose patch covers it entirely).
* ``mode='qfaap-code'``: the public reference code's statistics exactly: ``L_q = −mean_all(Q̂·M) +
  α·float(mean_N var_HW(Q̂·M))`` (whole-map mean and population variance, the variance detached),
  ``L_d = mean_N |min_HW(Q̂·M) − max_HW(Q̂·(1−M))|`` (the min includes the zeros outside the patch).

Extension (off by default): ``soft_weight·L_s`` with ``L_s = −mean_N E_M[sigmoid((Q̂ − 0.5)/τ)]``, a smooth
surrogate of Q-ACC itself (which counts patch pixels with Q̂ > 0.5).

In both, ``L_tv`` is the anisotropic L1 total variation of the un-resized patch, per element (with the code's
``+1e-6`` inside the absolute values), and the TV term only acts while it exceeds its floor.

Extension (off by default, issue 15 item 3): ``vicinity_weight·L_v``, a hinge on the **raw** (un-normalised)
predicted quality in a band around the revealed mask, relative to the best quality far from it
(:func:`vicinity_loss`): ``L_v = mean_N relu(top-k-mean_band(q) − top-k-mean_far(q) + margin)``. The band is the mask
dilated by ``band_px`` minus the mask dilated by ``band_inner_px``; "far" is everything outside the mask dilated by
``far_px`` (default ``band_px``). Dilations are square max-pools (Chebyshev distance), batched. The top-k mean (the
mean of the ``vicinity_topk`` largest values) is a smooth, differentiable stand-in for the maximum that is not biased
by the region's size, unlike a log-sum-exp. The hinge both lowers the band and raises the far peak until the band's
best grasp is ``margin`` below the far one: the robot's grasp then goes away from the hand. Images whose band or far
region is empty do not count. Pixels only: the training inputs carry no intrinsics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from maqp.errors import ConfigError
from maqp.core.ops import minmax_normalise  # noqa: F401 - moved to maqp.core (re-exported here)

LOSS_MODES: tuple[str, ...] = ("paper", "qfaap-code")


@dataclass
class AQPLossConfig:
    """Weights of L_aqp; defaults are the reference's (α 0.1, β 0.1 on L_d, γ 0.5 on max(L_tv, 0.1))."""

    mode: str = "paper"
    alpha_var: float = 0.1
    beta_diff: float = 0.1
    gamma_tv: float = 0.5
    tv_floor: float = 0.1
    norm_eps: float = 1e-8  # ε in the min–max denominator ('paper' mode; the code mode has none)
    # extension (not in the paper; 0 = off): a smooth surrogate of Q-ACC itself,
    # L_s = −mean_N E_M[sigmoid((Q̂ − 0.5)/τ)], added with weight soft_weight
    soft_weight: float = 0.0
    soft_tau: float = 0.05
    # extension (not in the paper; 0 = off): the vicinity hinge on the raw quality (module docstring)
    vicinity_weight: float = 0.0
    band_px: int = 16
    band_inner_px: int = 0
    far_px: int | None = None
    vicinity_margin: float = 0.1
    vicinity_topk: int = 16

    def __post_init__(self) -> None:
        if self.mode not in LOSS_MODES:
            raise ConfigError(f"loss mode {self.mode!r} is not one of {', '.join(LOSS_MODES)}")
        if self.soft_tau <= 0:
            raise ConfigError(f"soft_tau={self.soft_tau} must be > 0")
        for k in ("alpha_var", "beta_diff", "gamma_tv", "tv_floor", "norm_eps", "soft_weight", "vicinity_weight",
                  "vicinity_margin"):
            if getattr(self, k) < 0:
                raise ConfigError(f"loss weight {k}={getattr(self, k)} must be >= 0")
        if int(self.band_px) < 1:
            raise ConfigError(f"band_px={self.band_px} must be >= 1 pixel")
        if not 0 <= int(self.band_inner_px) < int(self.band_px):
            raise ConfigError(f"band_inner_px={self.band_inner_px} must be in [0, band_px={self.band_px})")
        if self.far_px is not None and int(self.far_px) < int(self.band_px):
            raise ConfigError(f"far_px={self.far_px} must be >= band_px={self.band_px}")
        if int(self.vicinity_topk) < 1:
            raise ConfigError(f"vicinity_topk={self.vicinity_topk} must be >= 1")

    def check_size(self, size: int) -> None:
        """ConfigError when the vicinity term is on and its band does not fit an S = ``size`` crop."""
        if self.vicinity_weight > 0:
            check_band_fits(self, size)

    def to_dict(self) -> dict[str, float | str]:
        return asdict(self)


def total_variation(patch: torch.Tensor) -> torch.Tensor:
    """Anisotropic L1 TV of a C×P×P patch per element: ``(Σ|Δ_col + 1e-6| + Σ|Δ_row + 1e-6|) / numel`` (code)."""
    if patch.ndim != 3:
        raise ConfigError(f"total_variation: patch must be C×P×P, got {tuple(patch.shape)}")
    dc = (patch[:, :, 1:] - patch[:, :, :-1] + 1e-6).abs().sum()
    dr = (patch[:, 1:, :] - patch[:, :-1, :] + 1e-6).abs().sum()
    return (dc + dr) / patch.numel()


def check_band_fits(config: AQPLossConfig, size: int) -> None:
    """ConfigError when the vicinity band (``band_px``, ``far_px``) is as wide as an S = ``size`` crop or wider."""
    widest = max(int(config.band_px), int(config.far_px or 0))
    if widest >= int(size):
        raise ConfigError(f"the vicinity band ({widest} px: --band-px / far_px) is as wide as the {size}-px crop or "
                          f"wider; use a band narrower than the network input")


def _dilate(m: torch.Tensor, px: int) -> torch.Tensor:
    """Square (Chebyshev) dilation of N×1×H×W float masks by ``px``: two 1-D max-pools (separable, O(px) per
    pixel instead of O(px²))."""
    if px <= 0:
        return m
    k = 2 * int(px) + 1
    m = F.max_pool2d(m, (k, 1), stride=1, padding=(int(px), 0))
    return F.max_pool2d(m, (1, k), stride=1, padding=(0, int(px)))


def _topk_mean(q: torch.Tensor, region: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of the ``k`` largest values of ``q`` (N×1×H×W) inside ``region`` (bool, same shape), per image (N,),
    and whether the region is non-empty (N,) bool (the mean is 0 there)."""
    flat = torch.where(region, q, torch.full_like(q, float("-inf"))).flatten(1)
    top = flat.topk(min(int(k), flat.shape[1]), dim=1).values
    ok = torch.isfinite(top)
    cnt = ok.sum(dim=1)
    s = torch.where(ok, top, torch.zeros_like(top)).sum(dim=1)
    return s / cnt.clamp_min(1), cnt > 0


def vicinity_loss(q_raw: torch.Tensor, mask: torch.Tensor, config: AQPLossConfig | None = None
                  ) -> tuple[torch.Tensor, dict[str, float]]:
    """The vicinity hinge (module docstring) of raw quality maps ``q_raw`` (N×1×H×W) around masks ``mask``
    (N×1×H×W); returns ``(L_v, parts)`` with ``l_vic``, ``band_q`` / ``far_q`` (the mean top-k raw quality of the
    band / far region) and ``vic_images`` (images that count). Differentiable with respect to ``q_raw``.

    Raises ConfigError when the band does not fit the maps.
    """
    cfg = config or AQPLossConfig()
    if q_raw.shape != mask.shape or q_raw.ndim != 4 or q_raw.shape[1] != 1:
        raise ConfigError(f"vicinity_loss: q {tuple(q_raw.shape)} and mask {tuple(mask.shape)} must be N×1×H×W")
    check_band_fits(cfg, min(q_raw.shape[-2:]))
    m = (mask > 0.5).to(q_raw.dtype).detach()
    outer = _dilate(m, int(cfg.band_px)) > 0.5
    inner = _dilate(m, int(cfg.band_inner_px)) > 0.5
    band = outer & ~inner
    far_px = int(cfg.band_px if cfg.far_px is None else cfg.far_px)
    far = ~outer if far_px == int(cfg.band_px) else ~(_dilate(m, far_px) > 0.5)
    b, b_ok = _topk_mean(q_raw, band, cfg.vicinity_topk)
    f, f_ok = _topk_mean(q_raw, far, cfg.vicinity_topk)
    ok = b_ok & f_ok
    hinge = torch.relu(b - f + float(cfg.vicinity_margin))
    n_ok = int(ok.sum())
    loss = torch.where(ok, hinge, torch.zeros_like(hinge)).sum() / max(n_ok, 1)
    sel = ok if n_ok else torch.ones_like(ok)
    parts = {"l_vic": float(loss.detach()), "band_q": float(b.detach()[sel].mean()),
             "far_q": float(f.detach()[sel].mean()), "vic_images": float(n_ok)}
    return loss, parts


def aqp_loss(
    q_raw: torch.Tensor,
    mask: torch.Tensor,
    patch: torch.Tensor,
    config: AQPLossConfig | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_aqp of raw quality maps ``q_raw`` (N×1×H×W) under patch masks ``mask`` (N×1×H×W, {0,1}).

    ``patch`` is the un-resized C×P×P tensor the TV term is taken over (for HDPOS the concatenated 4×P×P pair of
    the trained modalities). Returns ``(loss, parts)`` where ``parts`` holds the float values of ``loss``, ``l_q``,
    ``l_d``, ``l_tv``, ``mean_q`` and ``var_q`` (patch-pixel statistics).
    """
    cfg = config or AQPLossConfig()
    if q_raw.shape != mask.shape or q_raw.ndim != 4 or q_raw.shape[1] != 1:
        raise ConfigError(f"aqp_loss: q {tuple(q_raw.shape)} and mask {tuple(mask.shape)} must both be N×1×H×W")
    m = mask.to(q_raw.dtype)
    n_in = m.sum(dim=(-2, -1))  # N×1
    if bool((n_in <= 0).any()):
        raise ConfigError("aqp_loss: a patch mask is empty")
    inside = m > 0.5
    if cfg.mode == "paper":
        qn = minmax_normalise(q_raw, cfg.norm_eps)
        mean = (qn * m).sum(dim=(-2, -1)) / n_in  # N×1
        var = (((qn - mean[..., None, None]) ** 2) * m).sum(dim=(-2, -1)) / n_in
        l_q = (-mean + cfg.alpha_var * var).mean()
        q_min_in = torch.where(inside, qn, torch.full_like(qn, float("inf"))).amin(dim=(-2, -1))
        q_max_out = torch.where(inside, torch.full_like(qn, float("-inf")), qn).amax(dim=(-2, -1))
        has_out = torch.isfinite(q_max_out)
        diff = torch.where(has_out, (q_min_in - torch.where(has_out, q_max_out, q_min_in)).abs(), torch.zeros_like(q_min_in))
        l_d = diff.mean()
        mean_q, var_q = float(mean.detach().mean()), float(var.detach().mean())
    else:
        qn = minmax_normalise(q_raw, 0.0)
        masked = qn * m
        var_hw = masked.var(dim=(-2, -1), unbiased=False)  # per image, over the whole map
        l_q = -masked.mean() + cfg.alpha_var * float(var_hw.detach().mean())
        l_d = (masked.amin(dim=(-2, -1)) - (qn * (1 - m)).amax(dim=(-2, -1))).abs().mean()
        mean_q = float(((qn.detach() * m).sum(dim=(-2, -1)) / n_in).mean())
        var_q = float(var_hw.detach().mean())
    l_tv = total_variation(patch)
    loss = l_q + cfg.beta_diff * l_d + cfg.gamma_tv * l_tv.clamp_min(cfg.tv_floor)
    l_s = torch.zeros(())
    if cfg.soft_weight > 0:
        soft = torch.sigmoid((qn - 0.5) / cfg.soft_tau)
        l_s = -((soft * m).sum(dim=(-2, -1)) / n_in).mean()
        loss = loss + cfg.soft_weight * l_s
    vic: dict[str, float] = {}
    if cfg.vicinity_weight > 0:
        l_v, vic = vicinity_loss(q_raw, mask, cfg)
        loss = loss + cfg.vicinity_weight * l_v
    parts = {
        "loss": float(loss.detach()),
        "l_q": float(l_q.detach()),
        "l_d": float(l_d.detach()),
        "l_tv": float(l_tv.detach()),
        "l_soft": float(l_s.detach()),
        "mean_q": mean_q,
        "var_q": var_q,
        **vic,
    }
    return loss, parts
