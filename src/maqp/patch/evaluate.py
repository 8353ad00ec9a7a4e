"""Q-ACC of a patch pair on a test set, with a deterministic placement schedule, plain PQGD and runtimes.

Numbers (spec §3.4, §3.5): ``qacc`` / ``qacc_per_image`` for the pasted patch (AQP), ``qacc_pqgd`` /
``qacc_pqgd_per_image`` after PQGD with the square patch mask standing in for the hand mask (the paper's table
number). The ``qacc*`` values are the code's batch mean; ``*_per_image`` the mean over all evaluated placements.
Runtimes are wall time, warm-up excluded, for a batch of 8 and for one frame, of [paste + forward + ratio] (AQP)
and [paste + PQGD iterations + forward + ratio] (PQGD).

Mask source (``EvalConfig.mask_source``): ``'square'`` (default) pastes the resized patch as squares on the
placement schedule; ``'hands'`` reveals the full patch through ``n_scales × n_positions`` random hand masks per
image (:func:`maqp.patch.paste.sample_hand_masks` from a ``hand_bank``, seeded from ``seed`` and the schedule
index), as the pipeline reveals it through a segmented hand; Q-ACC and PQGD then use the hand mask.

Vicinity (``EvalConfig.vicinity``, issue 15 item 1): per evaluated image, the ring statistics of
:func:`maqp.evaluation.vicinity.vicinity_metrics` around the pasted square / revealed mask, in **pixels** (the
inputs carry no intrinsics: ``radius = r · vicinity_px_per_m``, 2 cm → 20 px by default), on the raw network
quality (``pos``, not smoothed). Both maps are zeroed on the mask, as the pipeline does, so ``vs_zero`` compares
"patch + zeroing" with "zeroing alone" (the clean map zeroed on the same mask) and ``vs_clean`` with the clean map.
Results: ``vicinity = {'geometry': 'px', 'radii_m', 'radii_px', 'aqp': aggregate, 'pqgd': aggregate}``
(:func:`maqp.evaluation.vicinity.aggregate_vicinity`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from maqp.adapt.pqgd import PQGDConfig, pqgd
from maqp.errors import ConfigError, DataError
from maqp.patch.paste import (
    HandMaskConfig,
    Placement,
    insert_patch_through_mask,
    paste_patches,
    placement_schedule,
    sample_hand_masks,
)
from maqp.patch.patches import PatchPair
from maqp.patch.qacc import QAccMeter, qacc_ratios

ADAPT_MODES: tuple[str, ...] = ("none", "pqgd")
EVAL_MASK_SOURCES: tuple[str, ...] = ("square", "hands")


@dataclass
class EvalConfig:
    """Evaluation schedule: ``n_scales`` stratified scales × ``n_positions`` seeded offsets per image."""

    batch_size: int = 8
    n_scales: int = 8
    n_positions: int = 4
    min_scale: float = 0.1
    max_scale: float = 1.0
    seed: int = 0
    adapt: str = "pqgd"
    pqgd: PQGDConfig = field(default_factory=PQGDConfig)
    timing: bool = True
    timing_repeats: int = 5
    timing_warmup: int = 2
    mask_source: str = "square"
    hand_masks: HandMaskConfig = field(default_factory=HandMaskConfig)
    vicinity: bool = True
    vicinity_radii_m: tuple[float, ...] = (0.02, 0.05)
    vicinity_px_per_m: float = 1000.0

    def __post_init__(self) -> None:
        if self.adapt not in ADAPT_MODES:
            raise ConfigError(f"adapt={self.adapt!r} is not one of {', '.join(ADAPT_MODES)}")
        if self.mask_source not in EVAL_MASK_SOURCES:
            raise ConfigError(f"mask_source={self.mask_source!r} is not one of {', '.join(EVAL_MASK_SOURCES)}")
        self.vicinity_radii_m = tuple(float(r) for r in self.vicinity_radii_m)
        if not self.vicinity_radii_m or any(not r > 0 for r in self.vicinity_radii_m):
            raise ConfigError(f"vicinity radii must be positive metres, got {self.vicinity_radii_m}")
        if not self.vicinity_px_per_m > 0:
            raise ConfigError(f"vicinity_px_per_m must be > 0, got {self.vicinity_px_per_m}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def stack_inputs(data: torch.Tensor | Dataset, what: str = "data", copies: int = 1) -> torch.Tensor:
    """The network inputs of ``data`` as one N×C×S×S float tensor (a tensor is returned as is).

    A dataset is read ``copies`` times (so an augmented dataset yields ``copies`` augmented versions of each
    sample). Raises :class:`DataError` naming ``what`` if it is empty.
    """
    if isinstance(data, torch.Tensor):
        x = data
    else:
        n = len(data)  # type: ignore[arg-type]
        if n == 0:
            raise DataError(f"{what} is empty: no samples to use (check the dataset root and the split)")
        xs = []
        for k in range(max(1, copies)):
            if copies > 1 and hasattr(data, "set_epoch"):
                data.set_epoch(k)  # a seeded augmented dataset draws pass k's augmentations from (seed, k, i)
            for i in range(n):
                s = data[i]
                xs.append(s["x"] if isinstance(s, dict) else s)
        x = torch.stack([torch.as_tensor(t, dtype=torch.float32) for t in xs])
    if x.ndim != 4 or x.shape[0] == 0:
        raise DataError(f"{what} is empty or not N×C×H×W (got {tuple(x.shape)})")
    return x.float()


def pqgd_steps_for(patch: PatchPair, cfg: PQGDConfig) -> tuple[float | None, float | None]:
    """``(alpha_depth, alpha_rgb)`` for PQGD on ``patch``: a modality that is not pasted is frozen (step 0)."""
    a_d = cfg.alpha_depth
    a_rgb = cfg.alpha_rgb
    if patch.modalities == "rgb":
        a_d = 0.0
    if patch.modalities == "depth":
        a_rgb = 0.0
    return a_d, a_rgb


def _quality(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    out = model(x)
    return out[0] if isinstance(out, (tuple, list)) else out["pos"]


def run_batch(
    model: nn.Module, x: torch.Tensor, patch: PatchPair, placement: Placement | None, adapt: str,
    pqgd_cfg: PQGDConfig, mask: torch.Tensor | None = None, maps: dict[str, Any] | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Ratios (N,) for one batch: AQP, and after PQGD (None when ``adapt='none'``).

    The patch is pasted at ``placement``, or revealed through ``mask`` (N×1×S×S) when given. With a ``maps`` dict,
    the raw quality maps are left there (``'mask'``, ``'q_aqp'``, ``'q_pqgd'``: N×1×S×S, detached)."""
    with torch.no_grad():
        if mask is not None:
            x_adv, m = insert_patch_through_mask(x, patch, mask), mask.to(x.dtype)
        else:
            assert placement is not None
            x_adv, m = paste_patches(x, patch, placement)
        q = _quality(model, x_adv)
        r_aqp = qacc_ratios(q, m)
    if maps is not None:
        maps.update(mask=m.detach(), q_aqp=q.detach())
    if adapt == "none":
        return r_aqp, None
    a_d, a_rgb = pqgd_steps_for(patch, pqgd_cfg)
    x2 = pqgd(
        model,
        x_adv,
        m,
        eps=pqgd_cfg.eps,
        alpha=pqgd_cfg.alpha,
        iterations=pqgd_cfg.iterations,
        alpha_depth=a_d,
        alpha_rgb=a_rgb,
        value_clip=tuple(pqgd_cfg.value_clip) if isinstance(pqgd_cfg.value_clip, list) else pqgd_cfg.value_clip,
        loss_mean=pqgd_cfg.loss_mean,
        norm_eps=pqgd_cfg.norm_eps,
    )
    with torch.no_grad():
        q2 = _quality(model, x2)
        r_pqgd = qacc_ratios(q2, m)
    if maps is not None:
        maps["q_pqgd"] = q2.detach()
    return r_aqp, r_pqgd


def _time(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    if torch.cuda.is_available():  # pragma: no cover - CPU project; kept for honest GPU timings
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / max(1, repeats)


def time_pipeline(
    model: nn.Module, x: torch.Tensor, patch: PatchPair, cfg: EvalConfig
) -> dict[str, float]:
    """Wall-time per call (s) of the AQP and PQGD pipelines for a batch of 8 and for one frame (warm-up excluded)."""
    n = x.shape[0]
    s = x.shape[-1]
    out: dict[str, float] = {}
    for label, bs in (("batch", 8), ("frame", 1)):
        xb = x[torch.arange(bs) % n]
        pl = placement_schedule(bs, s, patch.size, 1, 1, 0.5, 0.5, seed=cfg.seed)[0]
        out[f"runtime_aqp_{label}_s"] = _time(
            lambda: run_batch(model, xb, patch, pl, "none", cfg.pqgd), cfg.timing_repeats, cfg.timing_warmup
        )
        if cfg.adapt == "pqgd":
            out[f"runtime_pqgd_{label}_s"] = _time(
                lambda: run_batch(model, xb, patch, pl, "pqgd", cfg.pqgd), cfg.timing_repeats, cfg.timing_warmup
            )
    key = "pqgd" if cfg.adapt == "pqgd" else "aqp"
    out["runtime_batch_s"] = out[f"runtime_{key}_batch_s"]
    out["runtime_frame_s"] = out[f"runtime_{key}_frame_s"]
    return out


def _vicinity_records(maps: dict[str, Any], q_clean: torch.Tensor, cfg: EvalConfig, out: dict[str, list]) -> None:
    """Per-image ring records of one batch (module docstring) appended to ``out['aqp']`` / ``out['pqgd']``."""
    import numpy as np

    from maqp.evaluation.vicinity import hand_distance_map, vicinity_metrics

    m = maps["mask"].detach().cpu().numpy()[:, 0] > 0.5
    qc = q_clean.detach().float().cpu().numpy()[:, 0]
    qs = {k: maps[f"q_{k}"].detach().float().cpu().numpy()[:, 0] for k in ("aqp", "pqgd") if f"q_{k}" in maps}
    for i in range(m.shape[0]):
        dm = hand_distance_map(m[i], geometry="px")
        zero = np.where(m[i], 0.0, qc[i])
        for k, q in qs.items():
            out[k].append(vicinity_metrics(np.where(m[i], 0.0, q[i]), m[i], q_zero=zero, q_clean=qc[i],
                                           radii_m=cfg.vicinity_radii_m, px_per_m=cfg.vicinity_px_per_m,
                                           distance=dm))


def hand_schedule(bank: Any, x: torch.Tensor, cfg: EvalConfig) -> list[torch.Tensor]:
    """The evaluation's hand masks: ``n_scales × n_positions`` draws of N×1×S×S masks for the images of ``x``, the
    j-th from a generator seeded with ``(seed, j)`` (deterministic; independent of the batch size)."""
    from maqp.patch.patches import modality_channels

    d_ch = modality_channels(x.shape[1])[0]
    out = []
    for j in range(cfg.n_scales * cfg.n_positions):
        g = torch.Generator().manual_seed(int(cfg.seed) * 1_000_003 + 7777 + j)
        out.append(sample_hand_masks(bank, x.cpu(), g, cfg.hand_masks, d_ch[0] if d_ch else None).to(x.device))
    return out


def evaluate_patch(
    model: nn.Module,
    test_data: torch.Tensor | Dataset,
    patch: PatchPair,
    config: EvalConfig | None = None,
    device: torch.device | str | None = None,
    hand_bank: Any = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Q-ACC of ``patch`` on ``test_data`` (N×C×S×S tensor or a dataset of samples with ``'x'``).

    Returns a dict with ``qacc``, ``qacc_per_image``, ``qacc_pqgd``, ``qacc_pqgd_per_image`` (None without PQGD),
    ``n_images``, ``n_placements``, ``n_batches``, the runtimes (``runtime_batch_s``, ``runtime_frame_s`` and the
    per-pipeline ones), ``vicinity`` (module docstring; with ``config.vicinity``), ``mask_source`` and ``eval``
    (the settings). The model is put in eval mode with frozen parameters. ``hand_bank``
    (:class:`maqp.patch.paste.HandMaskBank`) is required for ``mask_source='hands'``. ``progress(done, total)``
    is called after every batch (``total`` = placements × batches, + the batches of the clean pass with
    ``vicinity``).
    """
    cfg = config or EvalConfig()
    x = stack_inputs(test_data, "the test split")
    dev = torch.device(device) if device is not None else x.device
    x = x.to(dev)
    p = patch.to(dev)
    freeze(model)
    n, c, h, w = x.shape
    if h != w:
        raise DataError(f"test inputs must be square, got {h}×{w}")
    hands = cfg.mask_source == "hands"
    if hands and hand_bank is None:
        raise ConfigError("evaluate_patch: mask_source='hands' needs a hand_bank "
                          "(maqp.patch.paste.build_hand_mask_bank)")
    if hands and p.size != h:
        raise ConfigError(f"evaluate_patch: revealing through hand masks needs a patch of the input size ({h} px), "
                          f"got {p.size} px")
    schedule: list[Any] = (hand_schedule(hand_bank, x, cfg) if hands else
                           placement_schedule(n, h, p.size, cfg.n_scales, cfg.n_positions, cfg.min_scale,
                                              cfg.max_scale, cfg.seed))
    m_aqp, m_pqgd = QAccMeter(), QAccMeter()
    by_scale: dict[float, list[QAccMeter]] = {}
    vic: dict[str, list] = {"aqp": [], "pqgd": []}
    q_clean = None
    t0 = time.perf_counter()
    n_b = -(-n // cfg.batch_size)
    total, done = len(schedule) * n_b + (n_b if cfg.vicinity else 0), 0
    if progress is not None:
        progress(0, total)
    if cfg.vicinity:
        with torch.no_grad():
            q_clean = torch.cat([_quality(model, x[a:a + cfg.batch_size]) for a in range(0, n, cfg.batch_size)])
        done = n_b
        if progress is not None:
            progress(done, total)
    for pl in schedule:
        key = -1.0 if hands else round(pl.scale, 4)
        sm = by_scale.setdefault(key, [QAccMeter(), QAccMeter()])
        for a in range(0, n, cfg.batch_size):
            b = min(n, a + cfg.batch_size)
            maps: dict[str, Any] | None = {} if cfg.vicinity else None
            if hands:
                r_aqp, r_pqgd = run_batch(model, x[a:b], p, None, cfg.adapt, cfg.pqgd, mask=pl[a:b], maps=maps)
            else:
                r_aqp, r_pqgd = run_batch(model, x[a:b], p, pl.subset(a, b), cfg.adapt, cfg.pqgd, maps=maps)
            if maps is not None and q_clean is not None:
                _vicinity_records(maps, q_clean[a:b], cfg, vic)
            m_aqp.update(r_aqp)
            sm[0].update(r_aqp)
            if r_pqgd is not None:
                m_pqgd.update(r_pqgd)
                sm[1].update(r_pqgd)
            done += 1
            if progress is not None:
                progress(done, total)
    eval_s = time.perf_counter() - t0
    res: dict[str, Any] = {
        "qacc": m_aqp.batch_mean,
        "qacc_per_image": m_aqp.per_image,
        "qacc_pqgd": m_pqgd.batch_mean if cfg.adapt == "pqgd" else None,
        "qacc_pqgd_per_image": m_pqgd.per_image if cfg.adapt == "pqgd" else None,
        "n_images": n,
        "n_placements": m_aqp.n,
        "n_batches": len(m_aqp.batch_means),
        "eval_wall_s": eval_s,
        "by_scale": [
            {"scale": None if hands else k, "qacc_per_image": v[0].per_image,
             "qacc_pqgd_per_image": v[1].per_image if v[1].n else None}
            for k, v in sorted(by_scale.items())
        ],
        "mask_source": cfg.mask_source,
    }
    if cfg.vicinity:
        from maqp.evaluation.vicinity import aggregate_vicinity

        res["vicinity"] = {
            "geometry": "px", "radii_m": list(cfg.vicinity_radii_m),
            "radii_px": [r * cfg.vicinity_px_per_m for r in cfg.vicinity_radii_m],
            "note": "pixel rings (no intrinsics): radius = r_m x px_per_m; raw pos maps zeroed on the mask; "
                    "vs_zero = the clean map zeroed on the same mask",
            "aqp": aggregate_vicinity(vic["aqp"]),
            "pqgd": aggregate_vicinity(vic["pqgd"]) if vic["pqgd"] else None,
        }
    if hands:
        res["hand_masks"] = dict(getattr(hand_bank, "info", {}) or {})
    if cfg.timing:
        res.update(time_pipeline(model, x, p, cfg))
    res["eval"] = cfg.to_dict()
    return res


def freeze(model: nn.Module) -> nn.Module:
    """Put ``model`` in eval mode with ``requires_grad_(False)`` on every parameter (in place); returns it."""
    model.eval()
    model.requires_grad_(False)
    return model
