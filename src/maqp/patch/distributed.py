"""Data-parallel patch training across processes: ``torchrun --nproc-per-node N -m maqp.cli.main patch train ...``.

Every rank holds the whole training set, the frozen network and the same patch. At step ``t`` every rank builds the
same global batch (the indices and placements depend only on ``seed`` and ``t``) and pastes the patch into all of
it — cheap, and it keeps the random draws of hand masks identical — then runs the network forward and backward on
its own contiguous share of the images only (the expensive part). The loss of a rank is its share of the global
objective::

    L = (1/N) Σ_i l_i + γ·max(TV(patch), floor)          (aqp_loss: batch means of per-image terms + TV)
    L_r = (n_r / N) · mean_{i ∈ r}(l_i) + γ·max(TV, floor) / W

so the gradients summed over the ``W`` ranks (one ``all_reduce`` of the patch gradient per step, gloo on CPU, nccl
on CUDA) are the gradient of ``L`` — the single-process gradient at the same global batch, up to the order of
floating-point sums. Every rank then makes the same Adam step, so the patches stay identical without a broadcast;
the logged loss parts are the same weighted sums. Only rank 0 writes files (checkpoints, log, previews,
TensorBoard) and evaluates; Ctrl-C on any rank stops every rank after the same step.

Not supported (a ConfigError before training): ``vicinity_weight > 0`` (its mean runs over the images whose band
is valid, a count that differs between shards) and a global batch smaller than the number of ranks.
"""

from __future__ import annotations

from typing import Any, Iterable

import torch
import torch.distributed as dist

from maqp.errors import ConfigError
from maqp.train.distributed import DistContext, setup_distributed

__all__ = ["PatchDDP", "shard_bounds"]


def shard_bounds(n: int, world: int, rank: int) -> tuple[int, int]:
    """``[lo, hi)`` of rank ``rank``'s contiguous share of ``n`` items (the first ``n % world`` ranks get one more)."""
    base, rem = divmod(int(n), int(world))
    lo = rank * base + min(rank, rem)
    return lo, lo + base + (1 if rank < rem else 0)


class PatchDDP:
    """The hooks :func:`maqp.patch.train.train_patch` calls under ``torchrun`` (module docstring)."""

    def __init__(self, ctx: DistContext) -> None:
        self.ctx = ctx

    @classmethod
    def from_env(cls, device: str = "cpu") -> "PatchDDP | None":
        """A PatchDDP when torchrun started this process with ``WORLD_SIZE > 1`` (the process group is initialised
        here), else None."""
        ctx = setup_distributed(device)
        return cls(ctx) if ctx.enabled else None

    @property
    def rank(self) -> int:
        return self.ctx.rank

    @property
    def world(self) -> int:
        return self.ctx.world_size

    @property
    def is_main(self) -> bool:
        return self.ctx.is_main

    def check(self, cfg: Any) -> None:
        if float(getattr(cfg.loss, "vicinity_weight", 0.0) or 0.0) > 0:
            raise ConfigError("data-parallel patch training does not support --vicinity-weight > 0 (its mean runs "
                              "over the images with a valid band, which differs between ranks); train on one process")
        if int(cfg.batch_size) < self.world:
            raise ConfigError(f"--batch-size {cfg.batch_size} is smaller than the {self.world} processes: every rank "
                              "needs at least one image of the global batch")

    def local(self, t: torch.Tensor) -> torch.Tensor:
        """This rank's contiguous share of a global batch (first dimension)."""
        lo, hi = shard_bounds(t.shape[0], self.world, self.rank)
        return t[lo:hi]

    def local_loss(self, loss: torch.Tensor, tv_term: torch.Tensor, n_local: int, n_global: int) -> torch.Tensor:
        """``L_r`` from this rank's ``aqp_loss`` value (batch mean over its images + the TV term ``tv_term``)."""
        return (loss - tv_term) * (float(n_local) / float(n_global)) + tv_term / float(self.world)

    def all_reduce_grads(self, params: Iterable[torch.Tensor]) -> None:
        """Sum the gradients of ``params`` over the ranks (a missing gradient counts as zeros)."""
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)

    def reduce_parts(self, parts: dict[str, float], n_local: int, n_global: int) -> dict[str, float]:
        """The logged loss parts of the global batch: the ``n_local / n_global``-weighted sum over the ranks."""
        keys = sorted(parts)
        t = torch.tensor([float(parts[k]) for k in keys], dtype=torch.float64, device=self.ctx.device)
        t *= float(n_local) / float(n_global)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return {k: float(v) for k, v in zip(keys, t.cpu().tolist())}

    def any(self, flag: bool) -> bool:
        """True when ``flag`` holds on some rank (e.g. a Ctrl-C), so that every rank stops after the same step."""
        return not self.ctx.all_agree(not flag)

    def close(self) -> None:
        self.ctx.close()
