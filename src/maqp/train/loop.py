"""``train(config) -> TrainSummary``: the grasp-network training loop (spec §1.0, §2.4, §2.6, §3, §7 items 6–8).

Determinism and resume. Everything random is a pure function of the run seed and a counter:

* the weight init: ``torch.manual_seed(seed)`` right before the model is built;
* the data order: :class:`maqp.train.sampler.SampleStream` (pass ``p`` = a permutation seeded by ``(seed, p)``;
  step ``s`` reads a fixed slice of the stream);
* the augmentation draws: ``DataConfig.seed = seed`` and ``set_epoch(pass)`` before each item, so item ``i`` of pass
  ``p`` gets the draws of ``(seed, p, i)`` in whatever process loads it;
* dropout: the global torch generator is re-seeded from ``(seed, step, rank)`` before every step.

So a run resumed at step ``s`` (weights, Adam moments and counters restored from ``resume/``) replays exactly the
steps an uninterrupted run would have done. ``torch.use_deterministic_algorithms`` is on during the run (warn-only).
The caller's global RNG states (torch, CUDA, numpy, python) are restored when ``train`` returns.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from maqp.errors import ConfigError, DataError, WeightsError
from maqp.train.config import CONFIG_FORMAT, TrainConfig
from maqp.train.distributed import DistContext, setup_distributed
from maqp.interrupt import GracefulInterrupt
from maqp.progress import Progress
from maqp.train.logs import MetricsCSV, TensorBoardLog
from maqp.train.losses import LOSS_TERMS, grasp_loss
from maqp.train.sampler import SampleStream, StepBatchSampler, StreamDataset
from maqp.train.state import (
    atomic_write_text,
    capture_rng,
    load_state,
    optimizer_from_flat,
    restore_rng,
    save_state,
    split_model_tensors,
)

__all__ = ["TrainComponents", "TrainSummary", "build_components", "train", "state_dict_sha256", "RUN_FILES"]

#: what a run writes into its output folder (``--overwrite`` removes exactly these)
RUN_FILES = ("config.json", "metrics.csv", "last.safetensors", "last.json", "best.safetensors", "best.json",
             "tb", "resume")
_CHANNELS = {4: "rgbd", 1: "depth", 3: "rgb"}


# ---------------------------------------------------------------------------------------------- components
@dataclass
class TrainComponents:
    """What a run trains and validates on (built by :func:`build_components`; tests may pass their own).

    Attributes:
        build_model: builds the network (called right after ``torch.manual_seed(seed)``); the module must have a
            ``.config`` (``maqp.models.ModelConfig``) for the validation's width decode.
        train_set: map-style dataset of sample dicts (``'x'`` C×S×S, ``'pos','cos','sin','width'`` 1×S×S, …),
            augmented; ``set_epoch(p)`` (if present) keys its augmentation draws.
        val_set: the validation split, unaugmented (None → no validation).
        evaluate: ``evaluate(model, val_set) -> O-ACC in [0, 1]`` (model in eval mode afterwards is fine).
        collate: batches a list of sample dicts.
        model_meta: weight-sidecar fields (arch, in_channels, channel_size, input_size, preprocessing,
            width_scale_train, input_scale, dropout, prob).
        data_info: dataset facts for the log and the sidecar provenance.
    """

    build_model: Callable[[], nn.Module]
    train_set: Any
    val_set: Any | None
    evaluate: Callable[[nn.Module, Any], float]
    collate: Callable[[list[dict[str, Any]]], dict[str, Any]]
    model_meta: dict[str, Any] = field(default_factory=dict)
    data_info: dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainSummary:
    """What a run did. ``best_oacc`` / ``last_oacc`` are None when no validation ran."""

    out: str
    arch: str
    steps: int
    epochs_done: int
    start_step: int
    world_size: int
    final_loss: float | None
    last_oacc: float | None
    best_oacc: float | None
    best_epoch: int | None
    last_weights: str | None
    best_weights: str | None
    elapsed_s: float
    tensorboard: bool
    weights_sha256: str
    #: stopped by Ctrl-C: the resume state of step ``steps`` was saved (``maqp train --out OUT --resume``)
    interrupted: bool = False

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _resolve_width_scale(cfg: TrainConfig, default_input: int, default_ws: float, input_size: int) -> float:
    if cfg.width_scale is not None:
        return float(cfg.width_scale)
    return float(default_ws) if input_size == default_input else input_size / 2.0


def build_components(cfg: TrainConfig) -> TrainComponents:
    """Resolve the names in ``cfg`` with the registries and build the model factory, splits and evaluator.

    Raises:
        ConfigError: unknown architecture / dataset, an input size the architecture cannot take.
        DataError: a dataset too small for the split, a bad root.
    """
    import warnings

    from maqp.data import DataConfig, collate_samples, create_dataset, seeded_split
    from maqp.evaluation import OAccConfig, evaluate_oacc
    from maqp.models import create_model, get_model_class, get_model_config, list_models

    if cfg.arch not in list_models():
        raise ConfigError(f"--arch: unknown architecture {cfg.arch!r}; known: {', '.join(list_models())}")
    _check_dataset_name(cfg.dataset)
    cfg, _ = _init_channel_size(cfg)
    mcls = get_model_class(cfg.arch)
    mcfg = get_model_config(cfg.arch)
    s = int(cfg.input_size or mcfg.input_size)
    scale = 1.0 if cfg.input_scale is None else float(cfg.input_scale)
    mcfg = dataclasses.replace(mcfg, input_scale=scale)
    err = mcfg.check_size(s)
    if err is not None:
        raise ConfigError(f"--input-size {s}: {cfg.arch} cannot take it: {err}")
    cs = int(cfg.channel_size or mcfg.channel_size)
    ws = _resolve_width_scale(cfg, mcfg.input_size, mcfg.width_scale_train, s)
    channels = _CHANNELS[cfg.in_channels]
    use_dropout = bool(cfg.dropout and getattr(mcls, "uses_dropout", True))
    prob = float(cfg.prob) if use_dropout else 0.0

    train_dc = DataConfig(input_size=s, channels=channels, random_rotate=cfg.augment, random_zoom=cfg.augment,
                          width_scale=ws, seed=cfg.seed)
    val_dc = DataConfig(input_size=s, channels=channels, random_rotate=False, random_zoom=False, width_scale=ws,
                        seed=cfg.seed)
    kwargs = dict(cfg.dataset_kwargs)
    train_set = create_dataset(cfg.dataset, cfg.root, split="all", config=train_dc, **kwargs)
    n = len(train_set)
    where = f" at {cfg.root}" if cfg.root else ""
    try:
        seeded_split(n, cfg.train_fraction, cfg.split_seed)
    except DataError as e:
        raise DataError(
            f"dataset {cfg.dataset!r}{where} has {n} image(s): too few for the {cfg.train_fraction:g} train / "
            f"{1 - cfg.train_fraction:g} validation split ({e})"
        ) from None
    train_set.apply_split("train", cfg.train_fraction, cfg.split_seed)
    val_set = create_dataset(cfg.dataset, cfg.root, split="all", config=val_dc, **kwargs)
    if len(val_set) != n:
        raise DataError(f"dataset {cfg.dataset!r}{where}: two loads gave {n} and {len(val_set)} items")
    val_set.apply_split("test", cfg.train_fraction, cfg.split_seed)

    def build_model() -> nn.Module:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # we only pass dropout to nets that honour it
            m = create_model(cfg.arch, in_channels=cfg.in_channels, channel_size=cs, dropout=use_dropout, prob=prob,
                             input_scale=scale)
        # the instance records the crop side and width normaliser it is trained with (sidecar + 'consistent' decode)
        m.config = dataclasses.replace(m.config, input_size=s, width_scale_train=ws)
        return m

    oacc_cfg = OAccConfig(width_decode=cfg.width_decode, batch_size=cfg.val_batch_size)

    def evaluate(model: nn.Module, dataset: Any, progress: Callable[[int], None] | None = None) -> float:
        device = next(model.parameters()).device
        return float(evaluate_oacc(model, dataset, oacc_cfg, device=device, progress=progress).o_acc)

    meta = {
        "arch": cfg.arch,
        "in_channels": cfg.in_channels,
        "channel_size": cs,
        "input_size": s,
        "width_scale_train": ws,
        "input_scale": scale,
        "dropout": use_dropout,
        "prob": prob,
    }
    info = {"n": n, "n_train": len(train_set), "n_val": len(val_set), "channels": channels}
    return TrainComponents(build_model, train_set, val_set, evaluate, collate_samples, meta, info)


def _check_dataset_name(name: str) -> None:
    import maqp.data as data

    lister = getattr(data, "list_datasets", None)
    if lister is None:
        return  # create_dataset reports unknown names itself
    known = list(lister())
    if name not in known:
        raise ConfigError(f"--dataset: unknown dataset {name!r}; known: {', '.join(known)}")


# ---------------------------------------------------------------------------------------------- utilities
def state_dict_sha256(sd: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the sorted keys, dtypes, shapes and bytes of a state dict (replica / determinism checks)."""
    h = hashlib.sha256()
    for k in sorted(sd):
        t = sd[k].detach().cpu().contiguous()
        h.update(k.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _step_seed(seed: int, step: int, rank: int) -> int:
    ss = np.random.SeedSequence([0x64726F70, int(seed), int(step), int(rank)])  # "drop"
    return int(ss.generate_state(1, np.uint64)[0] & np.uint64(0x7FFF_FFFF_FFFF_FFFF))


@contextlib.contextmanager
def _preserved_global_state(deterministic: bool, device: torch.device) -> Iterator[None]:
    rng_t, rng_s = capture_rng()
    prev_det = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    prev_cudnn = (torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
    try:
        if deterministic:
            if device.type == "cuda":
                os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
                torch.backends.cudnn.deterministic = True
                torch.backends.cudnn.benchmark = False
            torch.use_deterministic_algorithms(True, warn_only=True)
        yield
    finally:
        torch.use_deterministic_algorithms(prev_det, warn_only=prev_warn)
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = prev_cudnn
        restore_rng(rng_t, rng_s)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _read_run_config(path: Path) -> TrainConfig:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: unreadable run config ({e}); use --overwrite to replace the run") from e
    if not isinstance(doc, dict) or doc.get("format") != CONFIG_FORMAT or not isinstance(doc.get("config"), dict):
        raise ConfigError(f"{path}: not a maqp training run config; choose another --out or pass --overwrite")
    return TrainConfig.from_dict(doc["config"], source=str(path))


def _check_out(cfg: TrainConfig) -> TrainConfig | None:
    """Validate the output folder against ``cfg`` (read-only); returns the saved run's config if any."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        if cfg.overwrite:
            return None
        saved = _read_run_config(cfg_path)
        if not cfg.resume:
            raise ConfigError(
                f"--out {out} already holds a training run ({saved.arch} on {saved.dataset}); pass --resume to "
                "continue it, --overwrite to replace it, or choose another --out"
            )
        diffs = cfg.differences(saved)
        if diffs:
            raise ConfigError(
                f"--resume: the run in {out} was started with different settings:\n  " + "\n  ".join(diffs)
                + "\nresume with the same settings, or pass --overwrite to start a new run there"
            )
        return saved
    if cfg.resume:
        raise ConfigError(f"--resume: {out} holds no training run (no config.json); drop --resume to start one")
    if out.is_dir() and any(out.iterdir()) and not cfg.overwrite:
        raise ConfigError(f"--out {out}: the folder is not empty and holds no maqp training run; choose an empty "
                          "or new folder (or pass --overwrite, which removes only maqp run files)")
    return None


def _clear_run(out: Path) -> None:
    for name in RUN_FILES:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
    _remove_debris(out, None)


def _is_tmp_of_run_file(p: Path) -> bool:
    """``.NAME.<random>.tmp`` of a run file NAME: what an interrupted atomic save leaves (weights, state, logs)."""
    n = p.name
    return n.startswith(".") and n.endswith(".tmp") and any(n.startswith(f".{f}.") for f in RUN_FILES)


def _remove_debris(out: Path, committed: str | None) -> list[Path]:
    """Remove what killed saves leave in a run folder: temporary files of the run files, and in ``resume/`` every
    temporary file and every tensor file other than the ``committed`` one (named by ``state.json``; None: all of
    them, as no state was committed). Returns the removed paths."""
    removed: list[Path] = []
    if out.is_dir():
        removed += [p for p in out.iterdir() if p.is_file() and _is_tmp_of_run_file(p)]
    folder = out / "resume"
    if folder.is_dir():
        removed += [p for p in folder.glob(".*.tmp") if p.is_file()]
        removed += [p for p in folder.glob("step_*.safetensors") if p.is_file() and p.name != committed]
    for p in removed:
        p.unlink(missing_ok=True)
    return removed


def _load_init(model: nn.Module, cfg: TrainConfig) -> str:
    """Load ``cfg.init_from`` strictly into ``model``; returns the file's SHA-256."""
    from maqp.models import load_state_dict_checked
    from maqp.weights import load_weights

    path = Path(cfg.init_from)  # type: ignore[arg-type]
    if not path.is_file():
        raise WeightsError(f"--init-from {path}: no such file")
    sd, meta = load_weights(path)
    arch = meta.get("arch") if isinstance(meta, Mapping) else None
    if arch is not None and arch != cfg.arch:
        raise WeightsError(f"--init-from {path}: the file holds {arch!r} weights, not {cfg.arch!r} (see --arch)")
    load_state_dict_checked(model, sd, source=f"--init-from {path}")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _init_channel_size(cfg: TrainConfig) -> tuple[TrainConfig, str | None]:
    """``channel_size=None`` + ``init_from``: take the width from the file's sidecar, else from its weight shapes
    (so the real skumra GR-ConvNet ch16 file fine-tunes without --channel-size). Returns (config, note)."""
    if cfg.channel_size is not None or cfg.init_from is None:
        return cfg, None
    from maqp.weights import infer_channels, load_weights

    try:
        sd, meta = load_weights(cfg.init_from)
        if meta.get("arch") not in (None, cfg.arch):
            return cfg, None  # _load_init reports the architecture mismatch
        cs = meta.get("channel_size")
        source = "its sidecar"
        if cs is None:
            cs = infer_channels(cfg.arch, sd).get("channel_size")
            source = "its weight shapes"
    except Exception:  # noqa: BLE001 - the strict load later reports what is wrong with the file
        return cfg, None
    if isinstance(cs, int) and not isinstance(cs, bool) and cs > 0:
        return dataclasses.replace(cfg, channel_size=cs), f"channel_size {cs} taken from --init-from ({source})"
    return cfg, None


# ---------------------------------------------------------------------------------------------- the loop
def train(
    config: TrainConfig,
    components: TrainComponents | None = None,
    log: Callable[[str], None] | None = None,
    progress: Progress | None = None,
) -> TrainSummary:
    """Train a grasp network as configured; see the module docstring for determinism and resume.

    Ctrl-C (SIGINT, in the main thread) stops the run cleanly: the current step (and its epoch-end validation)
    finishes, the resume state of that step is saved, the resume command is printed on stderr and the summary has
    ``interrupted=True``; a second Ctrl-C exits at once (:class:`maqp.interrupt.GracefulInterrupt`).

    Args:
        config: the run settings (``config.out`` is the output folder).
        components: the model factory / datasets / evaluator (default: :func:`build_components`).
        log: where log lines go (default: stderr on rank 0, nothing with ``quiet``).
        progress: a :class:`maqp.progress.Progress` the caller opened (the CLI opens it before the imports);
            default: one of the run's own (``config.progress``, ``config.quiet``).

    Returns:
        :class:`TrainSummary`.

    Raises:
        ConfigError, DataError, WeightsError: bad names, a dataset too small for the split, an output folder
        holding another run, a checkpoint that does not fit the architecture, a diverging loss.
    """
    cfg, note = _init_channel_size(config.normalized())
    ctx = setup_distributed(cfg.device)
    try:
        with _preserved_global_state(cfg.deterministic, ctx.device):
            return _train(cfg, ctx, components, log, note, progress)
    finally:
        ctx.close()


def _agree(ctx: DistContext, fn: Callable[[], Any]) -> Any:
    """Run ``fn`` on every rank; if it raises on any rank, raise on all (no rank is left waiting)."""
    err: BaseException | None = None
    result = None
    try:
        result = fn()
    except Exception as e:  # noqa: BLE001 - re-raised below, after the other ranks know
        err = e
    if not ctx.all_agree(err is None):
        if err is not None:
            raise err
        raise ConfigError("another rank failed while preparing the run (see its error)")
    return result


def _train(cfg: TrainConfig, ctx: DistContext, components: TrainComponents | None,
           log_fn: Callable[[str], None] | None, note: str | None = None,
           progress: Progress | None = None) -> TrainSummary:
    out = Path(cfg.out)
    device = ctx.device
    bar: Progress | None = progress if ctx.is_main else None

    def log(msg: str) -> None:
        if not ctx.is_main or cfg.quiet:
            return
        if log_fn is not None:
            log_fn(msg)
        elif bar is not None and bar.mode == "rich":
            bar.log(msg)
        else:
            print(msg, file=sys.stderr, flush=True)

    saved = _agree(ctx, lambda: _check_out(cfg))
    if note:
        log(note)
    comps = _agree(ctx, lambda: components if components is not None else build_components(cfg))
    state = _agree(ctx, lambda: load_state(out) if saved is not None else None)

    # model, optimiser
    torch.manual_seed(cfg.seed)
    model = comps.build_model()
    model.to(device)
    model.train()
    init_sha = None
    if cfg.init_from is not None and state is None:
        init_sha = _agree(ctx, lambda: _load_init(model, cfg))
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    spe = cfg.steps_per_epoch
    total = cfg.epochs * spe
    start_step = 0
    sc: dict[str, Any] = {"best_oacc": None, "best_epoch": None, "last_oacc": None, "elapsed_s": 0.0,
                          "epoch_sums": [0.0] * 5, "epoch_count": 0, "final_loss": None}
    if state is not None:
        doc, tensors = state

        def restore() -> None:
            if doc.get("arch") != cfg.arch:
                raise WeightsError(f"{out / 'resume'}: the saved state holds {doc.get('arch')!r} weights, not "
                                   f"{cfg.arch!r}")
            if int(doc.get("world_size", 1)) != ctx.world_size:
                raise ConfigError(f"--resume: the run was saved with {doc.get('world_size')} process(es); resume it "
                                  f"with the same number (now {ctx.world_size}) to continue bit-exactly")
            if int(doc["step"]) > total:
                raise ConfigError(f"--resume: the run is at step {doc['step']}, beyond --epochs {cfg.epochs} × "
                                  f"--steps-per-epoch {spe} = {total}; raise --epochs")
            from maqp.models import load_state_dict_checked

            load_state_dict_checked(model, split_model_tensors(tensors), source=f"{out / 'resume'} ({doc['tensors']})")
            try:
                optimizer.load_state_dict(optimizer_from_flat(tensors, doc["optimizer"]))
            except (ValueError, KeyError, RuntimeError) as e:
                raise WeightsError(f"{out / 'resume'}: the optimiser state does not fit the model ({e})") from e

        _agree(ctx, restore)
        start_step = int(doc["step"])
        for k in sc:
            if k in doc:
                sc[k] = doc[k]
        restore_rng(tensors, doc["rng"])
        init_sha = doc.get("init_from_sha256")
    n_train = len(comps.train_set)

    # the output folder: rank 0 writes, after every rank has checked it
    if ctx.is_main:
        if cfg.overwrite:
            _clear_run(out)
        elif saved is not None:  # resuming: leftovers of a killed save (e.g. a tensor file never committed)
            debris = _remove_debris(out, str(state[0].get("tensors")) if state is not None else None)
            if debris:
                log(f"removed {len(debris)} leftover file(s) of an interrupted save: "
                    f"{', '.join(p.name for p in debris[:4])}")
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "config.json", json.dumps(
            {"format": CONFIG_FORMAT, "created": _now(), "config": cfg.to_dict(), "data": comps.data_info},
            indent=1))
    ctx.barrier()

    if start_step >= total:
        log(f"the run in {out} is complete ({start_step} steps); nothing to do")
        return _summary(cfg, ctx, model, start_step, start_step, sc, tb_ok=False)

    metrics = MetricsCSV(out / "metrics.csv")
    tb: TensorBoardLog | None = None
    if ctx.is_main:
        metrics.truncate_after(start_step)
        tb = TensorBoardLog(out / "tb", purge_step=start_step + 1 if start_step else None, log=log)
    tb_ok = tb is not None and tb.writer is not None

    ddp_model: nn.Module = model
    if ctx.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp_model = DDP(model, device_ids=[device.index] if device.type == "cuda" else None, static_graph=True)

    stream = SampleStream(n_train, cfg.seed)
    loader = torch.utils.data.DataLoader(
        StreamDataset(comps.train_set, stream),
        batch_sampler=StepBatchSampler(start_step, total, cfg.batch_size, ctx.world_size, ctx.rank),
        collate_fn=comps.collate,
        num_workers=cfg.num_workers,
        pin_memory=device.type == "cuda",
        generator=torch.Generator().manual_seed(_step_seed(cfg.seed, start_step, ctx.rank)),
    )

    what = "resuming at step %d" % start_step if start_step else "starting"
    log(f"{what}: {cfg.arch} on {cfg.dataset} ({n_train} train / {len(comps.val_set or [])} validation images), "
        f"{cfg.epochs} epochs × {spe} steps, batch {cfg.batch_size} × {ctx.world_size} process(es), {cfg.loss} loss, "
        f"lr {cfg.lr:g}, device {device}, out {out}")
    if cfg.batch_size * ctx.world_size > n_train:
        log(f"note: the global batch ({cfg.batch_size * ctx.world_size}) exceeds the {n_train} training images: "
            "batches repeat images")

    own_bar = bar is None
    if bar is None:
        bar = Progress(enabled=ctx.is_main and cfg.progress and not cfg.quiet)
    bar.finish("preparing")
    bar.start("train", total, start_step)
    n_val = len(comps.val_set or [])
    interrupt = GracefulInterrupt("the current step")
    interrupt.__enter__()
    committed = start_step
    interrupted = False
    t_session = time.perf_counter()
    elapsed_before = float(sc["elapsed_s"])
    sums = torch.tensor(sc["epoch_sums"], dtype=torch.float64)
    count = int(sc["epoch_count"])
    step = start_step
    try:
        for batch in loader:
            torch.manual_seed(_step_seed(cfg.seed, step, ctx.rank))
            x = batch["x"].to(device, non_blocking=True)
            target = {k: batch[k].to(device, non_blocking=True) for k in LOSS_TERMS}
            pred = ddp_model(x)
            loss, terms = grasp_loss(pred, target, cfg.loss)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            # the Ctrl-C flag rides on the loss all-reduce, so every rank stops after the same step
            flag = torch.tensor([1.0 if interrupt.requested else 0.0], dtype=torch.float64)
            vec = ctx.all_mean(torch.cat([loss.detach().reshape(1).cpu().to(torch.float64), terms.detach().cpu()
                                          .to(torch.float64), flag]))
            stop, vec = bool(vec[-1] > 0), vec[:-1]
            if not bool(torch.isfinite(vec).all()):
                raise ConfigError(f"training diverged: the loss is {float(vec[0])} at step {step + 1}; lower --lr "
                                  "or check the data")
            optimizer.step()
            step += 1
            sums += vec
            count += 1
            lr = float(optimizer.param_groups[0]["lr"])
            if tb is not None:
                tb.scalars(step, {"train/loss": float(vec[0]), **{f"train/loss_{n}": float(v) for n, v in
                                                                  zip(LOSS_TERMS, vec[1:].tolist())},
                                  "train/lr": lr})
            epoch = (step - 1) // spe
            bar.update("train", step, f"epoch {epoch + 1}/{cfg.epochs}, loss {float(vec[0]):.4f}")
            sc["final_loss"] = float(vec[0])
            elapsed = elapsed_before + time.perf_counter() - t_session

            if step % spe == 0:  # ------------------------------------------------------------ epoch end
                mean = (sums / max(count, 1)).tolist()
                val = None
                if comps.val_set is not None and cfg.val_every and (
                        (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs):
                    v = _evaluate(comps, model, bar, "validation O-ACC", n_val, f"epoch {epoch + 1}") \
                        if ctx.is_main else 0.0
                    model.train()
                    val = ctx.broadcast_float(v)
                    sc["last_oacc"] = val
                    if sc["best_oacc"] is None or val > sc["best_oacc"]:
                        sc["best_oacc"], sc["best_epoch"] = val, epoch + 1
                        if ctx.is_main:
                            _save_weights(out / "best.safetensors", model, cfg, comps, epoch + 1, step, val, sc,
                                          init_sha)
                sums.zero_()
                count = 0
                sc["epoch_sums"], sc["epoch_count"] = [0.0] * 5, 0
                sc["elapsed_s"] = elapsed_before + time.perf_counter() - t_session
                if ctx.is_main:
                    _save_weights(out / "last.safetensors", model, cfg, comps, epoch + 1, step, val, sc, init_sha)
                    metrics.append({"epoch": epoch + 1, "step": step, "loss": mean[0],
                                    **{f"loss_{n}": m for n, m in zip(LOSS_TERMS, mean[1:])},
                                    "val_oacc": val, "best_oacc": sc["best_oacc"], "lr": lr,
                                    "time_s": round(sc["elapsed_s"], 3)})
                    if tb is not None:
                        if val is not None:
                            tb.scalars(step, {"val/o_acc": val})
                        tb.flush()
                    _commit(out, step, model, optimizer, cfg, ctx, sc, init_sha)
                committed = step
                vs = "" if val is None else f", val O-ACC {100 * val:.1f}% (best {100 * sc['best_oacc']:.1f}% " \
                                            f"@ epoch {sc['best_epoch']})"
                log(f"epoch {epoch + 1}/{cfg.epochs} step {step}: loss {mean[0]:.4f} (pos {mean[1]:.4f}, cos "
                    f"{mean[2]:.4f}, sin {mean[3]:.4f}, width {mean[4]:.4f}){vs}, {sc['elapsed_s']:.1f}s")
                ctx.barrier()
            elif cfg.checkpoint_every_steps and step % cfg.checkpoint_every_steps == 0:
                if ctx.is_main:
                    sc["epoch_sums"], sc["epoch_count"] = sums.tolist(), count
                    sc["elapsed_s"] = elapsed
                    _commit(out, step, model, optimizer, cfg, ctx, sc, init_sha)
                    if tb is not None:
                        tb.flush()
                committed = step
            if stop or interrupt.requested and not ctx.enabled:
                if committed != step:
                    if ctx.is_main:
                        sc["epoch_sums"], sc["epoch_count"] = sums.tolist(), count
                        sc["elapsed_s"] = elapsed_before + time.perf_counter() - t_session
                        _commit(out, step, model, optimizer, cfg, ctx, sc, init_sha)
                        if tb is not None:
                            tb.flush()
                    committed = step
                    ctx.barrier()
                interrupted = True
                break
    finally:
        interrupt.__exit__()
        if step >= total:
            bar.finish("train")
        if own_bar:
            bar.close()
        if tb is not None:
            tb.close()

    # DDP broadcasts rank 0's buffers (BN running statistics) before every forward, so after the last step each
    # rank still holds the statistics of its own last batch: hand rank 0's (the saved ones) to every replica.
    ctx.broadcast_buffers(model)
    summary = _summary(cfg, ctx, model, start_step, step, sc, tb_ok=tb_ok)
    if interrupted:
        summary.interrupted = True
        if ctx.is_main:
            words = cfg.command.split()[:3] if cfg.command else []
            prog = "python -m maqp.train" if words[:3] == ["python", "-m", "maqp.train"] else "maqp train"
            print(f"interrupted: saved the resume state of step {step}/{total} (epoch {step // spe + 1}, step "
                  f"{step - step // spe * spe} of {spe}) to {out / 'resume'}; continue with:\n"
                  f"  {prog} --out {shlex.quote(str(out))} --resume", file=sys.stderr, flush=True)
    if cfg.replica_digest_dir:
        d = Path(cfg.replica_digest_dir)
        d.mkdir(parents=True, exist_ok=True)
        atomic_write_text(d / f"rank{ctx.rank}.json", json.dumps(
            {"rank": ctx.rank, "world_size": ctx.world_size, "step": step, "sha256": summary.weights_sha256}))
    ctx.barrier()
    return summary


def _evaluate(comps: TrainComponents, model: nn.Module, bar: Progress, name: str, n: int, info: str) -> float:
    """``comps.evaluate`` with a progress phase (evaluators that take ``progress=`` get a per-image callback)."""
    import inspect

    try:
        takes = "progress" in inspect.signature(comps.evaluate).parameters
    except (TypeError, ValueError):
        takes = False
    bar.start(name, n, info=info)
    t = time.perf_counter()
    v = comps.evaluate(model, comps.val_set, progress=lambda k: bar.update(name, k)) if takes else \
        comps.evaluate(model, comps.val_set)
    bar.finish(name, f"{info}: O-ACC {100 * v:.1f} % in {time.perf_counter() - t:.0f} s")
    return v


def _commit(out: Path, step: int, model: nn.Module, optimizer: torch.optim.Optimizer, cfg: TrainConfig,
            ctx: DistContext, sc: Mapping[str, Any], init_sha: str | None) -> None:
    save_state(out, step, model.state_dict(), optimizer.state_dict(), {
        "arch": cfg.arch,
        "world_size": ctx.world_size,
        "epoch": step // cfg.steps_per_epoch,
        "saved": _now(),
        "init_from_sha256": init_sha,
        **{k: sc[k] for k in ("best_oacc", "best_epoch", "last_oacc", "elapsed_s", "epoch_sums", "epoch_count",
                              "final_loss")},
    })


def _save_weights(path: Path, model: nn.Module, cfg: TrainConfig, comps: TrainComponents, epoch: int, step: int,
                  val: float | None, sc: Mapping[str, Any], init_sha: str | None) -> None:
    from maqp.weights import save_weights

    mcfg = getattr(model, "config", None)
    preprocessing = dict(getattr(mcfg, "preprocessing", {}) or {})
    meta = {
        **comps.model_meta,
        "preprocessing": preprocessing,
        "provenance": {
            "source": "maqp train" + (f" --init-from {cfg.init_from}" if cfg.init_from else ""),
            "sha256": init_sha,  # of the --init-from file (None when trained from scratch)
            "created": _now(),
            "command": cfg.command,
            "init_from": cfg.init_from,
        },
        "training": {
            "dataset": cfg.dataset,
            "root": cfg.root,
            "dataset_kwargs": cfg.dataset_kwargs,
            "split": {"train_fraction": cfg.train_fraction, "split_seed": cfg.split_seed},
            "data_seed": cfg.seed,
            "seed": cfg.seed,
            "loss": cfg.loss,
            "lr": cfg.lr,
            "batch_size": cfg.batch_size,
            "augment": cfg.augment,
            "epoch": epoch,
            "epochs": cfg.epochs,
            "step": step,
            "steps_per_epoch": cfg.steps_per_epoch,
            "val_oacc": val,
            "best_oacc": sc.get("best_oacc"),
            "width_decode": cfg.width_decode,
        },
    }
    save_weights(path, {k: v.detach().cpu() for k, v in model.state_dict().items()}, meta)


def _summary(cfg: TrainConfig, ctx: DistContext, model: nn.Module, start: int, step: int, sc: Mapping[str, Any],
             tb_ok: bool) -> TrainSummary:
    out = Path(cfg.out)
    last = out / "last.safetensors"
    best = out / "best.safetensors"
    return TrainSummary(
        out=str(out),
        arch=cfg.arch,
        steps=step,
        epochs_done=step // cfg.steps_per_epoch,
        start_step=start,
        world_size=ctx.world_size,
        final_loss=sc.get("final_loss"),
        last_oacc=sc.get("last_oacc"),
        best_oacc=sc.get("best_oacc"),
        best_epoch=sc.get("best_epoch"),
        last_weights=str(last) if last.is_file() else None,
        best_weights=str(best) if best.is_file() else None,
        elapsed_s=float(sc.get("elapsed_s") or 0.0),
        tensorboard=tb_ok,
        weights_sha256=state_dict_sha256(model.state_dict()),
    )
