"""Patch training on a tiny network: it learns, it is deterministic, it resumes exactly, bad input is refused."""

from __future__ import annotations

import json

import pytest
import torch

from maqp.errors import ConfigError, DataError
from maqp.patch import (
    EvalConfig,
    PatchTrainConfig,
    evaluate_patch,
    init_patches,
    load_patch,
    train_patch,
)
from maqp.patch.train import batch_indices
from tests.patch._tiny import TinyNet

S = 24


def _data(seed: int = 0, n: int = 10) -> torch.Tensor:
    return torch.randn(n, 4, S, S, generator=torch.Generator().manual_seed(seed)) * 0.2


def _cfg(**kw) -> PatchTrainConfig:
    base = dict(epochs=2, steps_per_epoch=6, batch_size=4, eval=EvalConfig(n_scales=2, n_positions=1, timing=False),
                tensorboard=False)
    base.update(kw)
    return PatchTrainConfig(**base)


def test_training_raises_qacc_and_freezes_the_model() -> None:
    net = TinyNet(seed=2)
    x_tr, x_te = _data(0), _data(1, 5)
    before = evaluate_patch(net, x_te, init_patches(S, generator=torch.Generator().manual_seed(0)),
                            EvalConfig(n_scales=4, n_positions=2, timing=False))
    res = train_patch(net, x_tr, x_te, _cfg(epochs=3, steps_per_epoch=20), progress=False, log=None)
    after = evaluate_patch(net, x_te, res.patch, EvalConfig(n_scales=4, n_positions=2, timing=False))
    assert after["qacc"] > before["qacc"] + 0.1
    assert after["qacc_pqgd"] is not None and 0 <= after["qacc_pqgd"] <= 1
    assert not net.training and all(not p.requires_grad and p.grad is None for p in net.parameters())
    assert float(res.patch.rgb.min()) >= 0 and float(res.patch.rgb.max()) <= 1
    assert float(res.patch.depth.min()) >= 0 and float(res.patch.depth.max()) <= 1
    assert len(res.history) == 3 and res.history[-1]["lr"] == pytest.approx(0.03 * 0.01)


def test_same_seed_same_patch_other_seed_other_patch() -> None:
    x = _data(0)
    a = train_patch(TinyNet(), x, None, _cfg(), progress=False, log=None).patch
    b = train_patch(TinyNet(), x, None, _cfg(), progress=False, log=None).patch
    c = train_patch(TinyNet(), x, None, _cfg(seed=1), progress=False, log=None).patch
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.depth, b.depth)
    assert not torch.equal(a.rgb, c.rgb)


def test_modalities_train_only_their_patch() -> None:
    x = _data(0)
    init = init_patches(S, generator=torch.Generator().manual_seed(0))
    rgb = train_patch(TinyNet(), x, None, _cfg(modalities="rgb"), progress=False, log=None).patch
    assert torch.equal(rgb.depth, init.depth) and not torch.equal(rgb.rgb, init.rgb)
    dep = train_patch(TinyNet(), x, None, _cfg(modalities="depth"), progress=False, log=None).patch
    assert torch.equal(dep.rgb, init.rgb) and not torch.equal(dep.depth, init.depth)


class _Killed(Exception):
    pass


class _DieAt(TinyNet):
    """Raises on the n-th forward call, like a kill in the middle of an epoch."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n, self.calls = n, 0

    def forward(self, x):
        self.calls += 1
        if self.calls == self.n:
            raise _Killed()
        return super().forward(x)


def test_resume_after_kill_reproduces_the_uninterrupted_run(tmp_path) -> None:
    x = _data(0)
    cfg = _cfg(epochs=2, steps_per_epoch=5, checkpoint_every=3, eval_every=0)
    full = train_patch(TinyNet(), x, None, cfg, out_dir=tmp_path / "full", progress=False, log=None)
    with pytest.raises(_Killed):
        train_patch(_DieAt(8), x, None, cfg, out_dir=tmp_path / "cut", progress=False, log=None)
    st = json.loads((tmp_path / "cut" / "state.json").read_text())
    assert st["step"] == 6  # the last checkpoint before the kill (step 5 = epoch end, 6 = every 3)
    res = train_patch(TinyNet(), x, None, cfg, out_dir=tmp_path / "cut", progress=False, log=None)
    assert res.resumed_from == 6 and res.steps == 10
    assert torch.equal(res.patch.rgb, full.patch.rgb) and torch.equal(res.patch.depth, full.patch.depth)
    saved = load_patch(tmp_path / "cut")
    assert saved.meta["complete"] and saved.meta["step"] == 10 and saved.meta["settings"]["seed"] == 0
    for f in ("log.csv", "preview_rgb.png", "preview_depth.png", "patch.json", "state.safetensors"):
        assert (tmp_path / "cut" / f).is_file()
    # a resume with other settings is refused, naming them
    with pytest.raises(ConfigError, match="lr"):
        train_patch(TinyNet(), x, None, _cfg(epochs=2, steps_per_epoch=5, lr=0.1), out_dir=tmp_path / "cut",
                    progress=False, log=None)


def test_sidecar_records_network_and_data(tmp_path) -> None:
    net = {"arch": "tiny", "weights_sha256": "00" * 32}
    train_patch(TinyNet(), _data(0), _data(1, 3), _cfg(epochs=1, steps_per_epoch=2), out_dir=tmp_path, network=net,
                data={"dataset": "random"}, progress=False, log=None)
    meta = json.loads((tmp_path / "patch.json").read_text())
    assert meta["network"]["arch"] == "tiny" and meta["network"]["input_size"] == S
    assert meta["network"]["in_channels"] == 4 and meta["data"]["n_train"] == 10 and meta["data"]["n_test"] == 3
    assert meta["history"][0]["qacc"] is not None and meta["settings"]["loss"]["alpha_var"] == 0.1


def test_empty_and_bad_data() -> None:
    with pytest.raises(DataError, match="training split"):
        train_patch(TinyNet(), [], None, _cfg(), progress=False, log=None)
    with pytest.raises(DataError, match="test split"):
        evaluate_patch(TinyNet(), [], init_patches(S))
    with pytest.raises(DataError, match="empty"):
        evaluate_patch(TinyNet(), torch.zeros(0, 4, S, S), init_patches(S))
    with pytest.raises(ConfigError, match="larger"):
        evaluate_patch(TinyNet(), _data(0, 2), init_patches(S + 8))
    with pytest.raises(ConfigError):
        PatchTrainConfig(min_scale=0.0)


def test_lr_schedule_and_batch_stream() -> None:
    cfg = PatchTrainConfig(epochs=50, steps_per_epoch=1000)
    assert cfg.lr_factor(0) == 1 and cfg.lr_factor(29_999) == 1
    assert cfg.lr_factor(30_000) == pytest.approx(0.1) and cfg.lr_factor(40_000) == pytest.approx(0.01)
    # every pass over the data visits each sample exactly once
    idx = torch.cat([batch_indices(t, 10, 5, 0) for t in range(4)])
    assert sorted(idx[:10].tolist()) == list(range(10)) and sorted(idx[10:].tolist()) == list(range(10))
    assert torch.equal(batch_indices(3, 10, 4, 7), batch_indices(3, 10, 4, 7))


def test_evaluation_is_deterministic() -> None:
    net, x, p = TinyNet(), _data(3, 5), init_patches(S, generator=torch.Generator().manual_seed(9))
    a = evaluate_patch(net, x, p, EvalConfig(n_scales=3, n_positions=2, timing=False))
    b = evaluate_patch(net, x, p, EvalConfig(n_scales=3, n_positions=2, timing=False))
    assert a["qacc"] == b["qacc"] and a["qacc_pqgd"] == b["qacc_pqgd"]
    assert a["n_placements"] == 5 * 3 * 2 and a["n_batches"] == 6
    none = evaluate_patch(net, x, p, EvalConfig(n_scales=3, n_positions=2, adapt="none"))
    assert none["qacc_pqgd"] is None and none["qacc"] == a["qacc"]
    assert none["runtime_batch_s"] > 0 and none["runtime_frame_s"] > 0


# ------------------------------------------------------------------------------ mask-aware training (issue 15)
class _Wide(torch.nn.Module):
    """Two 5×5 convolutions (13-px receptive field): the patch reaches a few pixels past the mask."""

    def __init__(self, seed: int = 2) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.a = torch.nn.Conv2d(4, 8, 5, padding=2)
        self.b = torch.nn.Conv2d(8, 4, 5, padding=2)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.2)

    def forward(self, x):
        y = self.b(torch.tanh(self.a(x)))
        return y[:, 0:1], y[:, 1:2], y[:, 2:3], y[:, 3:4]


def _photos(tmp_path, n: int = 4):
    import numpy as np
    from PIL import Image

    (tmp_path / "masks").mkdir(parents=True)
    for i in range(n):
        m = np.zeros((60, 80), np.uint8)
        m[10:50, 20 + 3 * i:60] = 255
        Image.fromarray(m).save(tmp_path / "masks" / f"h{i}.png")
    return tmp_path


def test_vicinity_loss_lowers_the_band_quality_against_weight_zero() -> None:
    from maqp.patch import AQPLossConfig, insert_patch_through_mask
    from maqp.patch.loss import vicinity_loss
    from maqp.patch.paste import build_hand_mask_bank, sample_hand_masks

    x = _data(0)
    x_ev = _data(5, 8)
    m_ev = sample_hand_masks(build_hand_mask_bank(4, seed=9, canvas=64), x_ev, torch.Generator().manual_seed(3))
    probe = AQPLossConfig(vicinity_weight=1.0, band_px=2, vicinity_topk=4)
    out = {}
    for w in (0.0, 1.0):
        cfg = _cfg(epochs=1, steps_per_epoch=40, lr=0.1, lr_milestones=(), eval_every=0, mask_source="hands",
                   synthetic_hands=4, hand_canvas=64,
                   loss=AQPLossConfig(vicinity_weight=w, band_px=2, vicinity_topk=4))
        res = train_patch(_Wide(), x, None, cfg, progress=False, log=None)
        with torch.no_grad():
            q = _Wide()(insert_patch_through_mask(x_ev, res.patch, m_ev))[0]
        out[w] = vicinity_loss(q, m_ev.float(), probe)[1]
        if w > 0:
            assert "l_vic" in res.history[-1] and res.history[-1]["vic_images"] > 0
    assert out[1.0]["band_q"] < out[0.0]["band_q"] - 0.2
    assert out[1.0]["l_vic"] < out[0.0]["l_vic"]


def test_hand_mask_training_is_deterministic_and_recorded(tmp_path) -> None:
    photos = _photos(tmp_path / "photos")
    x = _data(0)
    cfg = _cfg(epochs=1, steps_per_epoch=4, eval_every=0, mask_source="mixed", synthetic_hands=3, hand_canvas=64,
               train_hands=str(photos), hands_split_seed=1)
    a = train_patch(TinyNet(), x, None, cfg, out_dir=tmp_path / "a", progress=False, log=None)
    b = train_patch(TinyNet(), x, None, cfg, progress=False, log=None)
    sq = train_patch(TinyNet(), x, None, _cfg(epochs=1, steps_per_epoch=4, eval_every=0), progress=False, log=None)
    assert torch.equal(a.patch.rgb, b.patch.rgb) and not torch.equal(a.patch.rgb, sq.patch.rgb)
    meta = json.loads((tmp_path / "a" / "patch.json").read_text())
    hm = meta["data"]["hand_masks"]
    split = hm["photos"]["split"]
    assert hm["mask_source"] == "mixed" and hm["synthetic"]["n"] == 3 and hm["mixed_square_prob"] == 0.5
    assert len(split["train"]) == 2 and len(split["eval"]) == 2 and not set(split["train"]) & set(split["eval"])
    assert hm["photos"]["files"] == [f"masks/{s}.png" for s in split["train"]]
    assert meta["settings"]["mask_source"] == "mixed" and meta["settings"]["train_hands"] == str(photos)
    assert meta["settings"]["hand_masks"]["length_frac"] == [0.4, 1.0]
    # the square default is the paper's and records it
    assert json.loads(json.dumps(PatchTrainConfig().to_dict()))["mask_source"] == "square"


def test_mask_aware_bad_inputs(tmp_path) -> None:
    x = _data(0)
    (tmp_path / "nomasks" / "images").mkdir(parents=True)
    with pytest.raises(DataError, match="nomasks"):
        train_patch(TinyNet(), x, None, _cfg(mask_source="hands", train_hands=str(tmp_path / "nomasks")),
                    progress=False, log=None)
    from maqp.patch import AQPLossConfig

    with pytest.raises(ConfigError, match="as wide as the 24-px crop"):
        train_patch(TinyNet(), x, None, _cfg(loss=AQPLossConfig(vicinity_weight=1.0, band_px=S)),
                    progress=False, log=None)
    with pytest.raises(ConfigError, match="train_hands"):
        _cfg(train_hands=str(tmp_path))
    with pytest.raises(ConfigError, match="mask_source"):
        _cfg(mask_source="circle")
    with pytest.raises(ConfigError, match="needs hand masks"):
        _cfg(mask_source="hands", synthetic_hands=0)


def test_a_state_from_before_the_new_settings_resumes(tmp_path) -> None:
    x = _data(0)
    cfg = _cfg(epochs=2, steps_per_epoch=3, eval_every=0)
    train_patch(TinyNet(), x, None, _cfg(epochs=1, steps_per_epoch=3, eval_every=0), out_dir=tmp_path,
                progress=False, log=None)
    st = json.loads((tmp_path / "state.json").read_text())
    for k in ("mask_source", "hand_masks", "synthetic_hands", "train_hands", "hands_split_seed",
              "hands_train_fraction", "hand_canvas", "mixed_square_prob"):
        st["settings"].pop(k)
    for k in ("vicinity_weight", "band_px", "band_inner_px", "far_px", "vicinity_margin", "vicinity_topk"):
        st["settings"]["loss"].pop(k)
    st["settings"]["epochs"] = 2  # (so that only the missing keys could differ)
    (tmp_path / "state.json").write_text(json.dumps(st))
    res = train_patch(TinyNet(), x, None, cfg, out_dir=tmp_path, progress=False, log=None)
    assert res.resumed_from == 3 and res.steps == 6
