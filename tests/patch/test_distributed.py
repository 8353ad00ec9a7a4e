"""Data-parallel patch training: 2 CPU processes (gloo) give the patch of one process at the same global batch."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
from torch import nn

from maqp.patch.distributed import shard_bounds


class TinyNet(nn.Module):
    """A 4-channel → quality-map network small enough for a few steps in a test."""

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Conv2d(4, 6, 3, padding=1)
        self.b = nn.Conv2d(6, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor]:
        return (self.b(torch.relu(self.a(x))),)


def _setup(seed: int = 0) -> tuple[nn.Module, torch.Tensor, object]:
    from maqp.patch import PatchTrainConfig
    from maqp.patch.evaluate import EvalConfig

    torch.manual_seed(seed)
    model = TinyNet()
    x = torch.rand(6, 4, 32, 32, generator=torch.Generator().manual_seed(1))
    cfg = PatchTrainConfig(epochs=1, steps_per_epoch=4, batch_size=5, seed=3, eval_every=0, tensorboard=False,
                           checkpoint_every=0, eval=EvalConfig(n_positions=1, timing=False))
    return model, x, cfg


def _rank(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    from maqp.patch import train_patch
    from maqp.patch.distributed import PatchDDP

    ddp = PatchDDP.from_env("cpu")
    assert ddp is not None and ddp.world == world
    model, x, cfg = _setup()
    try:
        res = train_patch(model, x, None, cfg, out_dir=Path(out) / "ddp", progress=False, log=None, ddp=ddp)
        torch.save({"rgb": res.patch.rgb, "depth": res.patch.depth}, Path(out) / f"rank{rank}.pt")
    finally:
        ddp.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_shard_bounds_cover_the_batch() -> None:
    for n in (2, 5, 8):
        for w in (1, 2, 3):
            if n < w:
                continue
            b = [shard_bounds(n, w, r) for r in range(w)]
            assert b[0][0] == 0 and b[-1][1] == n and all(b[i][1] == b[i + 1][0] for i in range(w - 1))


@pytest.mark.slow
def test_two_gloo_processes_give_the_single_process_patch(tmp_path: Path) -> None:
    import torch.multiprocessing as mp

    from maqp.patch import train_patch

    torch.set_num_threads(1)
    model, x, cfg = _setup()
    single = train_patch(model, x, None, cfg, out_dir=tmp_path / "single", progress=False, log=None)
    mp.start_processes(_rank, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True, start_method="fork")
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    from maqp.patch import init_patches

    init = init_patches(32, cfg.init, cfg.modalities, cfg.sigma_p, cfg.rgb_range, cfg.depth_range,
                        generator=torch.Generator().manual_seed(int(cfg.seed)))
    for k in ("rgb", "depth"):
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0)  # the ranks stay identical
        ref = getattr(single.patch, k)
        assert (ref - getattr(init, k)).abs().max() > 1e-3  # the 4 steps moved the patch
        torch.testing.assert_close(r0[k], ref, rtol=1e-5, atol=1e-5)
    # only rank 0 wrote the run folder, with the same step count and loss log as the single process
    assert (tmp_path / "ddp" / "patch.safetensors").is_file() and (tmp_path / "ddp" / "state.json").is_file()
    import json

    h_ddp = json.loads((tmp_path / "ddp" / "state.json").read_text())["history"]
    h_one = json.loads((tmp_path / "single" / "state.json").read_text())["history"]
    assert len(h_ddp) == len(h_one) == 1
    assert h_ddp[0]["loss"] == pytest.approx(h_one[0]["loss"], rel=1e-5)


def test_unsupported_settings_are_refused() -> None:
    from maqp.errors import ConfigError
    from maqp.patch.distributed import PatchDDP
    from maqp.train.distributed import DistContext

    ddp = PatchDDP(DistContext(rank=0, world_size=2))
    _, _, cfg = _setup()
    cfg.batch_size = 1
    with pytest.raises(ConfigError, match="smaller than the 2 processes"):
        ddp.check(cfg)
    cfg.batch_size = 4
    cfg.loss.vicinity_weight = 1.0
    with pytest.raises(ConfigError, match="vicinity-weight"):
        ddp.check(cfg)
