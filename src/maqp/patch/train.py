"""HDPOS patch training (spec §4, paper Algorithm 1, first half).

One Adam (amsgrad) optimiser holds the trained patches of ``modalities``; each step pastes them into a batch of
training inputs through one shared mask (one scale per batch, one offset per image), computes L_aqp on the frozen
network's quality map, steps, and clips the patches (only the patches) to their ranges. The learning rate is
multiplied by ``lr_gamma`` at each fraction of the schedule in ``lr_milestones`` (0.6 and 0.8 of 50 epochs =
epochs 30 and 40, as the reference ``MultiStepLR``).

Mask sources (issue 15, item 2; ``mask_source``): ``'square'`` (default, the paper's reproduction) pastes the
resized patch as a square (:func:`maqp.patch.paste.paste_patches`); ``'hands'`` reveals the full S×S patch through
a random hand-shaped mask per image with :func:`maqp.patch.paste.insert_patch_through_mask` — the function the
pipeline uses — the masks drawn from a bank of synthetic hand silhouettes (``synthetic_hands``) and the hand masks
of the *training* part of a photo folder (``train_hands``, split by :func:`maqp.patch.paste.split_hand_photos`
with ``hands_split_seed`` / ``hands_train_fraction``; the evaluation uses the other part), randomly scaled,
rotated, mirrored and placed partly over objects (:class:`maqp.patch.paste.HandMaskConfig`); ``'mixed'``: each
image gets the square (probability ``mixed_square_prob``, default 0.5) or a hand mask. The sidecar's
``data.hand_masks`` records the source, the synthetic seed and count, and the photo files and split used.

Reproducibility: the batch of step ``t`` (indices from a stream of seeded permutations of the training set) and its
placement (a generator seeded from ``(seed, t)``) depend only on ``seed`` and ``t``, so a run resumed from a
checkpoint makes exactly the steps an uninterrupted run would have made.

Output directory: ``patch.safetensors`` + ``patch.json`` (every setting, the network's identity, the data split,
per-epoch history), ``state.safetensors`` + ``state.json`` (optimiser state, step, for resuming), ``log.csv``,
``preview_rgb.png`` / ``preview_depth.png`` and, with TensorBoard installed, ``tb/``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.data import Dataset

from maqp.errors import ConfigError, DataError
from maqp.patch.evaluate import EvalConfig, evaluate_patch, freeze, stack_inputs
from maqp.patch.loss import AQPLossConfig, aqp_loss, total_variation
from maqp.patch.paste import (
    MASK_SOURCES,
    HandMaskConfig,
    build_hand_mask_bank,
    insert_patch_through_mask,
    paste_patches,
    sample_hand_masks,
    sample_placement,
    split_hand_photos,
)
from maqp.patch.patches import (
    INITS,
    MODALITIES,
    PatchPair,
    check_choice,
    init_patches,
    modalities_for,
    modality_channels,
    save_patch,
    save_tensors,
    write_json,
)
from maqp.patch.preview import save_previews

STATE_FORMAT = "maqp-patch-state/1"


@dataclass
class PatchTrainConfig:
    """Patch-training settings; defaults are the paper's / reference's (spec §4.1, §4.2)."""

    epochs: int = 50
    steps_per_epoch: int = 1000  # the reference's nominal batches_per_epoch (its loop makes 999)
    batch_size: int = 8
    lr: float = 0.03
    lr_depth: float | None = None  # per-modality lr (None: same as lr)
    amsgrad: bool = True
    lr_milestones: tuple[float, ...] = (0.6, 0.8)
    lr_gamma: float = 0.1
    init: str = "hdpos"
    modalities: str = "rgbd"
    sigma_p: float = 0.1
    rgb_range: tuple[float, float] = (0.0, 1.0)
    depth_range: tuple[float, float] = (0.0, 1.0)
    min_scale: float = 0.1
    max_scale: float = 1.0
    loss: AQPLossConfig = field(default_factory=AQPLossConfig)
    seed: int = 0
    eval: EvalConfig = field(default_factory=lambda: EvalConfig(n_positions=1, timing=False))
    eval_every: int = 1  # epochs; 0 = no per-epoch evaluation
    checkpoint_every: int = 50  # steps (also at every epoch end); 0 = epoch ends only
    tensorboard: bool = True
    # mask-aware training (module docstring; 'square' = the paper)
    mask_source: str = "square"
    hand_masks: HandMaskConfig = field(default_factory=HandMaskConfig)
    synthetic_hands: int = 64
    train_hands: str | None = None
    hands_split_seed: int = 0
    hands_train_fraction: float = 0.5
    hand_canvas: int = 256
    mixed_square_prob: float = 0.5

    def __post_init__(self) -> None:
        check_choice("init", self.init, INITS)
        check_choice("modalities", self.modalities, MODALITIES)
        check_choice("mask_source", self.mask_source, MASK_SOURCES)
        if isinstance(self.hand_masks, dict):
            hm = dict(self.hand_masks)
            if "length_frac" in hm:
                hm["length_frac"] = tuple(hm["length_frac"])
            self.hand_masks = HandMaskConfig(**hm)
        if self.mask_source == "square" and self.train_hands is not None:
            raise ConfigError("train_hands (--train-hands) is only used with mask_source 'hands' or 'mixed'")
        if self.mask_source != "square" and int(self.synthetic_hands) <= 0 and self.train_hands is None:
            raise ConfigError(f"mask_source {self.mask_source!r} needs hand masks: synthetic_hands > 0 "
                              "(--synthetic-hands) and/or a photo folder (--train-hands)")
        if int(self.synthetic_hands) < 0:
            raise ConfigError(f"synthetic_hands must be >= 0, got {self.synthetic_hands}")
        if not 0.0 <= float(self.mixed_square_prob) <= 1.0:
            raise ConfigError(f"mixed_square_prob must be in [0, 1], got {self.mixed_square_prob}")
        if self.train_hands is not None:
            self.train_hands = str(self.train_hands)
        for k in ("epochs", "steps_per_epoch", "batch_size"):
            if getattr(self, k) < 1:
                raise ConfigError(f"{k} must be >= 1, got {getattr(self, k)}")
        if self.lr <= 0 or (self.lr_depth is not None and self.lr_depth <= 0):
            raise ConfigError("learning rates must be > 0")
        if not (0 < self.min_scale <= self.max_scale <= 1):
            raise ConfigError(f"scale range ({self.min_scale}, {self.max_scale}) must satisfy 0 < min <= max <= 1")
        if any(not 0 <= f <= 1 for f in self.lr_milestones):
            raise ConfigError(f"lr_milestones {self.lr_milestones} must be fractions of the schedule in [0, 1]")
        self.rgb_range = (float(self.rgb_range[0]), float(self.rgb_range[1]))
        self.depth_range = (float(self.depth_range[0]), float(self.depth_range[1]))
        self.lr_milestones = tuple(float(f) for f in self.lr_milestones)

    @property
    def total_steps(self) -> int:
        return self.epochs * self.steps_per_epoch

    def lr_factor(self, step: int) -> float:
        """The learning-rate factor at global step ``step`` (0-based)."""
        k = sum(1 for f in self.lr_milestones if step >= round(f * self.total_steps))
        return self.lr_gamma**k

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lr_milestones"] = list(self.lr_milestones)
        d["rgb_range"] = list(self.rgb_range)
        d["depth_range"] = list(self.depth_range)
        d["hand_masks"]["length_frac"] = list(self.hand_masks.length_frac)
        return d

    def identity(self) -> dict[str, Any]:
        """The settings that must match for a resume (everything that changes the optimisation)."""
        d = self.to_dict()
        for k in ("eval", "eval_every", "checkpoint_every", "tensorboard"):
            d.pop(k)
        return d


@dataclass
class PatchTrainResult:
    patch: PatchPair
    history: list[dict[str, Any]]
    out_dir: Path | None
    steps: int
    train_wall_s: float
    resumed_from: int = 0
    #: stopped by Ctrl-C after step ``steps``, whose checkpoint was saved (resume: the same command again)
    interrupted: bool = False


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> torch.Tensor:
    """Indices of step ``step``'s batch: positions ``[step·B, (step+1)·B)`` of a stream of seeded permutations
    of ``range(n)`` (one per pass over the data, like a reshuffling loader that never restarts mid-epoch)."""
    pos = torch.arange(step * batch_size, (step + 1) * batch_size)
    passes, within = pos // n, pos % n
    out = torch.empty(batch_size, dtype=torch.long)
    for k in torch.unique(passes).tolist():
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed) * 1_000_003 + 7919 * int(k) + 1))
        sel = passes == k
        out[sel] = perm[within[sel]]
    return out


def step_generator(step: int, seed: int) -> torch.Generator:
    """The generator of step ``step``'s placement (scale and offsets)."""
    return torch.Generator().manual_seed((int(seed) * 2_654_435_761 + 97 * int(step) + 12345) % (2**63))


def tv_tensor(patch: PatchPair) -> torch.Tensor:
    """The tensor TV is taken over: the concatenated trained patches (4×P×P for rgbd, depth first)."""
    if patch.modalities == "rgbd":
        return torch.cat([patch.depth, patch.rgb], 0)
    return patch.rgb if patch.modalities == "rgb" else patch.depth


def _make_optimizer(patch: PatchPair, cfg: PatchTrainConfig) -> tuple[torch.optim.Optimizer, list[float]]:
    groups, base = [], []
    if patch.modalities in ("rgbd", "rgb"):
        groups.append({"params": [patch.rgb], "lr": cfg.lr})
        base.append(cfg.lr)
    if patch.modalities in ("rgbd", "depth"):
        lr_d = cfg.lr if cfg.lr_depth is None else cfg.lr_depth
        groups.append({"params": [patch.depth], "lr": lr_d})
        base.append(lr_d)
    return torch.optim.Adam(groups, lr=cfg.lr, amsgrad=cfg.amsgrad), base


def _opt_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"{pid}.{k}"] = v.detach().float() if v.is_floating_point() else v.detach().double()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, scalars


def _load_opt(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], scalars: dict[str, Any]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v.float() if k != "step" else v.float()
    for key, v in scalars.items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    sd["state"] = state
    opt.load_state_dict(sd)


def _write_csv(path: Path, history: list[dict[str, Any]]) -> None:
    if not history:
        return
    keys: list[str] = []
    for h in history:
        for k in h:
            if k not in keys:
                keys.append(k)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for h in history:
        w.writerow({k: h.get(k, "") for k in keys})
    from maqp.patch.patches import _atomic_write_bytes

    _atomic_write_bytes(path, buf.getvalue().encode())


def _open_tb(out: Path, purge_step: int) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # pragma: no cover - tensorboard is an optional extra
        return None
    return SummaryWriter(str(out / "tb"), purge_step=purge_step if purge_step > 0 else None)


def train_patch(
    model: nn.Module,
    train_data: torch.Tensor | Dataset,
    test_data: torch.Tensor | Dataset | None = None,
    config: PatchTrainConfig | None = None,
    out_dir: str | Path | None = None,
    resume: bool = True,
    network: dict[str, Any] | None = None,
    data: dict[str, Any] | None = None,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
    train_copies: int = 1,
    display: Any = None,
    ddp: Any = None,
) -> PatchTrainResult:
    """Train an HDPOS patch pair for ``model`` (frozen in place: ``eval()``, no parameter grads).

    ``train_data`` / ``test_data`` are N×C×S×S tensors or datasets of samples with ``'x'`` (read once into memory;
    ``train_copies`` reads of an augmented dataset give that many augmented versions). ``network`` and ``data``
    are recorded in the sidecar (arch, weights sha256, input size…; dataset, root, split). With ``out_dir`` and
    ``resume``, an existing ``state.json`` there is resumed (its settings and network must match).

    Progress (``progress``; or the caller's :class:`maqp.progress.Progress` ``display``) covers the steps and the
    per-epoch evaluation. Ctrl-C (SIGINT, main thread): the current step (and its epoch-end evaluation) finishes,
    its checkpoint is written and the result has ``interrupted=True``; a second Ctrl-C exits at once.
    ``ddp``: a :class:`maqp.patch.distributed.PatchDDP` under torchrun (each rank runs the network on its share
    of every global batch, the patch gradient is all-reduced; only rank 0 writes and evaluates).
    """
    cfg = config or PatchTrainConfig()
    if ddp is not None:
        ddp.check(cfg)
    say = log or (lambda s: None)
    x_train = stack_inputs(train_data, "the training split", copies=train_copies)
    x_test = stack_inputs(test_data, "the test split") if test_data is not None else None
    n, c, h, w = x_train.shape
    if h != w:
        raise DataError(f"training inputs must be square, got {h}×{w}")
    if x_test is not None and tuple(x_test.shape[1:]) != (c, h, w):
        raise DataError(f"test inputs {tuple(x_test.shape[1:])} differ from training inputs {(c, h, w)}")
    modalities_for(c, cfg.modalities)
    cfg.loss.check_size(h)  # a vicinity band wider than the crop: refuse before anything long
    freeze(model)
    size = h
    network = dict(network or {})
    network.setdefault("in_channels", c)
    network.setdefault("input_size", size)
    data = dict(data or {})
    data.setdefault("n_train", int(n))
    data.setdefault("n_test", int(x_test.shape[0]) if x_test is not None else 0)
    bank = None
    if cfg.mask_source == "square":
        data["hand_masks"] = {"mask_source": "square"}
    else:
        split = None
        if cfg.train_hands is not None:
            split = split_hand_photos(cfg.train_hands, cfg.hands_train_fraction, cfg.hands_split_seed)
            if not split.train:
                raise ConfigError(f"--train-hands {cfg.train_hands}: the split (fraction {cfg.hands_train_fraction}, "
                                  f"seed {cfg.hands_split_seed}) leaves no photo for training")
        bank = build_hand_mask_bank(cfg.synthetic_hands, cfg.train_hands, None if split is None else split.train,
                                    seed=cfg.seed, canvas=cfg.hand_canvas, photo_split=split)
        data["hand_masks"] = {"mask_source": cfg.mask_source, **bank.info,
                              "placement": asdict(cfg.hand_masks),
                              "mixed_square_prob": cfg.mixed_square_prob if cfg.mask_source == "mixed" else None}
    d_ch = modality_channels(c)[0]
    depth_channel = d_ch[0] if d_ch else None

    out = Path(out_dir) if out_dir is not None else None
    start_step, history, train_wall = 0, [], 0.0
    acc: dict[str, float] = {}
    patch = init_patches(
        size, cfg.init, cfg.modalities, cfg.sigma_p, cfg.rgb_range, cfg.depth_range,
        generator=torch.Generator().manual_seed(int(cfg.seed)),
    )
    for t in patch.trained():
        t.requires_grad_(True)
    opt, base_lrs = _make_optimizer(patch, cfg)

    if out is not None and resume and (out / "state.json").is_file():
        start_step, history, train_wall, acc = _resume(out, cfg, network, patch, opt)
        say(f"resuming {out} at step {start_step}/{cfg.total_steps}")
    if start_step >= cfg.total_steps:
        say(f"{out}: already trained for {cfg.total_steps} steps")
        return PatchTrainResult(patch.detach(), history, out, start_step, train_wall, start_step)

    wout = out if ddp is None or ddp.is_main else None  # under torchrun only rank 0 writes and evaluates
    if wout is None:
        x_test = None
    tb = _open_tb(wout, start_step) if (wout is not None and cfg.tensorboard) else None

    def checkpoint(step: int) -> None:
        if wout is None:
            return
        meta = _sidecar(cfg, network, data, history, step, train_wall)
        save_patch(out / "patch.safetensors", patch.detach(), meta)
        tens, scal = _opt_tensors(opt)
        save_tensors(out / "state.safetensors", tens or {"_empty": torch.zeros(1)})
        write_json(
            out / "state.json",
            {
                "format": STATE_FORMAT,
                "step": step,
                "train_wall_s": train_wall,
                "epoch_acc": acc,
                "history": history,
                "settings": cfg.identity(),
                "network": network,
                "optimizer_scalars": scal,
            },
        )

    from maqp.interrupt import GracefulInterrupt

    bar = _Progress(progress, cfg.total_steps, start_step, log, display)
    step = start_step
    interrupted, saved = False, start_step
    interrupt = GracefulInterrupt("the current step").__enter__()
    try:
        t_epoch0 = time.perf_counter()
        steps_this_epoch = 0
        while step < cfg.total_steps:
            t0 = time.perf_counter()
            f = cfg.lr_factor(step)
            for g, b in zip(opt.param_groups, base_lrs):
                g["lr"] = b * f
            idx = batch_indices(step, n, cfg.batch_size, cfg.seed)
            xb = x_train[idx]
            gen = step_generator(step, cfg.seed)
            pl = sample_placement(len(idx), size, patch.size, cfg.min_scale, cfg.max_scale, gen)
            x_adv, m = reveal_batch(xb, patch, pl, cfg, bank, gen, depth_channel)
            if ddp is not None:  # this rank's share of the global batch (maqp.patch.distributed)
                x_adv, m = ddp.local(x_adv), ddp.local(m)
            out_maps = model(x_adv)
            q = out_maps[0] if isinstance(out_maps, (tuple, list)) else out_maps["pos"]
            tvt = tv_tensor(patch)
            loss, parts = aqp_loss(q, m, tvt, cfg.loss)
            if ddp is not None:
                tv_term = cfg.loss.gamma_tv * total_variation(tvt).clamp_min(cfg.loss.tv_floor)
                loss = ddp.local_loss(loss, tv_term, m.shape[0], len(idx))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if ddp is not None:
                ddp.all_reduce_grads(patch.trained())
                parts = ddp.reduce_parts(parts, m.shape[0], len(idx))
            opt.step()
            patch.clamp_()
            if not math.isfinite(parts["loss"]):
                raise ConfigError(f"patch training diverged at step {step} (loss {parts['loss']})")
            train_wall += time.perf_counter() - t0
            steps_this_epoch += 1
            for k, v in parts.items():
                acc[k] = acc.get(k, 0.0) + v
            acc["n"] = acc.get("n", 0.0) + 1
            step += 1
            if tb is not None and step % 10 == 0:
                for k, v in parts.items():
                    tb.add_scalar(f"train/{k}", v, step)
                tb.add_scalar("train/lr", cfg.lr * f, step)
            bar.update(step, parts)
            if step % cfg.steps_per_epoch == 0:
                epoch = step // cfg.steps_per_epoch
                span = time.perf_counter() - t_epoch0
                row: dict[str, Any] = {"epoch": epoch, "step": step, "lr": cfg.lr * f}
                cnt = max(acc.pop("n", 1.0), 1.0)
                row.update({k: v / cnt for k, v in acc.items()})
                acc = {}
                row["train_wall_s"] = train_wall
                row["steps_per_s"] = steps_this_epoch / span if span > 0 else float("nan")
                if x_test is not None and cfg.eval_every and (epoch % cfg.eval_every == 0 or step == cfg.total_steps):
                    ev = evaluate_patch(model, x_test, patch.detach(), cfg.eval,
                                        progress=bar.phase("evaluation", f"epoch {epoch}"))
                    for k in ("qacc", "qacc_per_image", "qacc_pqgd", "qacc_pqgd_per_image", "n_placements", "eval_wall_s"):
                        row[k] = ev[k]
                    if tb is not None:
                        tb.add_scalar("eval/qacc", ev["qacc"], step)
                        if ev["qacc_pqgd"] is not None:
                            tb.add_scalar("eval/qacc_pqgd", ev["qacc_pqgd"], step)
                history.append(row)
                bar.epoch(row)
                checkpoint(step)
                if wout is not None:
                    _write_csv(wout / "log.csv", history)
                    save_previews(patch.detach(), wout)
                t_epoch0 = time.perf_counter()
                steps_this_epoch = 0
                saved = step
            elif cfg.checkpoint_every and step % cfg.checkpoint_every == 0:
                checkpoint(step)
                saved = step
            if (interrupt.requested if ddp is None else ddp.any(interrupt.requested)):
                if saved != step:
                    checkpoint(step)
                interrupted = True
                break
    finally:
        interrupt.__exit__()
        if step >= cfg.total_steps:
            bar.done()
        bar.close()
        if tb is not None:
            tb.close()
    return PatchTrainResult(patch.detach(), history, out, step, train_wall, start_step, interrupted=interrupted)


def reveal_batch(x: torch.Tensor, patch: PatchPair, placement: Any, cfg: PatchTrainConfig, bank: Any,
                 generator: torch.Generator, depth_channel: int | None = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """One training batch's patched inputs and masks (N×C×S×S, N×1×S×S float) for ``cfg.mask_source``.

    ``'square'``: :func:`paste_patches` at ``placement``. ``'hands'``: a hand mask per image from ``bank``
    (:func:`sample_hand_masks`, drawn from ``generator`` after the placement), the full patch revealed through it
    by :func:`insert_patch_through_mask`. ``'mixed'``: both, then per image the square with probability
    ``cfg.mixed_square_prob`` (one more draw from ``generator``).
    """
    if cfg.mask_source == "square":
        return paste_patches(x, patch, placement)
    hm = sample_hand_masks(bank, x, generator, cfg.hand_masks, depth_channel)
    x_hand = insert_patch_through_mask(x, patch, hm)
    m_hand = hm.to(x.dtype)
    if cfg.mask_source == "hands":
        return x_hand, m_hand
    x_sq, m_sq = paste_patches(x, patch, placement)
    use_sq = (torch.rand(x.shape[0], generator=generator) < float(cfg.mixed_square_prob)).to(x.device)
    sel = use_sq[:, None, None, None]
    return torch.where(sel, x_sq, x_hand), torch.where(sel, m_sq, m_hand)


def _sidecar(
    cfg: PatchTrainConfig, network: dict[str, Any], data: dict[str, Any], history: list[dict[str, Any]], step: int,
    train_wall: float,
) -> dict[str, Any]:
    return {
        "settings": cfg.to_dict(),
        "network": network,
        "data": data,
        "history": history,
        "step": step,
        "epoch": step // cfg.steps_per_epoch,
        "complete": step >= cfg.total_steps,
        "train_wall_s": train_wall,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }


def _with_defaults(have: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    out = dict(have)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = {**v, **out[k]}
    return out


def _resume(
    out: Path, cfg: PatchTrainConfig, network: dict[str, Any], patch: PatchPair, opt: torch.optim.Optimizer
) -> tuple[int, list[dict[str, Any]], float, dict[str, float]]:
    from safetensors.torch import load_file

    from maqp.patch.patches import load_patch

    try:
        st = json.loads((out / "state.json").read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{out / 'state.json'}: invalid JSON ({e}); delete the folder or pass a new --out") from e
    if st.get("format") != STATE_FORMAT:
        raise DataError(f"{out / 'state.json'}: not a patch-training state ({st.get('format')!r})")
    want = json.loads(json.dumps(cfg.identity()))
    # a state written before a setting existed ran with that setting's default
    have = _with_defaults(st.get("settings", {}), json.loads(json.dumps(PatchTrainConfig().identity())))
    diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    if diff:
        raise ConfigError(
            f"{out}: cannot resume, these settings differ from the saved run: {', '.join(diff)} "
            "(use the same settings, a new --out, or --no-resume to start over)"
        )
    for k in ("arch", "weights_sha256", "input_size", "in_channels"):
        if k in network and k in st.get("network", {}) and network[k] != st["network"][k]:
            raise ConfigError(f"{out}: cannot resume, the network's {k} differs from the saved run's")
    saved = load_patch(out / "patch.safetensors")
    if saved.size != patch.size:
        raise ConfigError(f"{out}: saved patch is {saved.size} px, the inputs are {patch.size} px")
    with torch.no_grad():
        patch.rgb.copy_(saved.rgb)
        patch.depth.copy_(saved.depth)
    tens = {k: v for k, v in load_file(str(out / "state.safetensors")).items() if k != "_empty"}
    _load_opt(opt, tens, st.get("optimizer_scalars", {}))
    return int(st["step"]), list(st.get("history", [])), float(st.get("train_wall_s", 0.0)), dict(st.get("epoch_acc", {}))


def epoch_line(row: dict[str, Any]) -> str:
    """One human-readable line for an epoch's history row."""
    msg = f"epoch {row['epoch']} (step {row['step']}): loss {row.get('loss', float('nan')):.4f}, {row.get('steps_per_s', 0):.2f} steps/s"
    if row.get("qacc") is not None:
        msg += f"  Q-ACC {100 * row['qacc']:.1f} %"
        if row.get("qacc_pqgd") is not None:
            msg += f"  after PQGD {100 * row['qacc_pqgd']:.1f} %"
    return msg


class _Progress:
    """The steps and the per-epoch evaluations as phases of a :class:`maqp.progress.Progress` (the caller's, or
    one of its own: a live bar on a terminal, a line per phase otherwise); epoch lines above the bar, or through
    ``log`` without one."""

    def __init__(self, enabled: bool, total: int, start: int, log: Callable[[str], None] | None = None,
                 display: Any = None) -> None:
        from maqp.progress import Progress

        self._own = display is None
        self._p = Progress(enabled=enabled) if display is None else display
        self._log = log
        self._p.finish("preparing")
        self._p.start("patch train", total, start)

    def update(self, step: int, parts: dict[str, float]) -> None:
        self._p.update("patch train", step, f"loss {parts['loss']:.3f} E(Q̂) {parts['mean_q']:.3f}")

    def phase(self, name: str, info: str = "") -> Callable[[int, int], None]:
        """``cb(done, total)`` for :func:`evaluate_patch`."""
        started = [False]

        def cb(done: int, total: int) -> None:
            if not started[0]:
                self._p.start(name, total, done, info)
                started[0] = True
            self._p.update(name, done)
            if done >= total:
                self._p.finish(name, info)

        return cb

    def epoch(self, row: dict[str, Any]) -> None:
        if self._p.mode == "rich":
            self._p.log(epoch_line(row))
        elif self._log is not None:
            self._log(epoch_line(row))

    def done(self) -> None:
        self._p.finish("patch train")

    def close(self) -> None:
        if self._own:
            self._p.close()
