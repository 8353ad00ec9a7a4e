"""L_aqp: masked ('paper') statistics and the reference code's statistics, on hand-computed maps."""

from __future__ import annotations

import pytest
import torch

from maqp.errors import ConfigError
from maqp.patch import AQPLossConfig, aqp_loss, total_variation


def _example() -> tuple[torch.Tensor, torch.Tensor]:
    # one 2×3 map with raw values 0..5 -> normalised v/5; the patch is the left column {0, 3} -> {0, 0.6}
    q = torch.tensor([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])[None, None]
    m = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])[None, None]
    return q, m


def test_paper_mode_hand_computed() -> None:
    q, m = _example()
    patch = torch.zeros(4, 3, 3)  # TV ≈ 1e-6, below the floor -> 0.5·0.1
    cfg = AQPLossConfig(norm_eps=0.0)
    loss, parts = aqp_loss(q, m, patch, cfg)
    mean, var = 0.3, 0.09  # patch values {0, 0.6}: mean 0.3, population variance 0.09
    l_q = -mean + 0.1 * var
    l_d = abs(0.0 - 1.0)  # min inside 0, max outside 1.0 (raw 5)
    assert parts["l_q"] == pytest.approx(l_q)
    assert parts["l_d"] == pytest.approx(l_d)
    assert parts["mean_q"] == pytest.approx(mean) and parts["var_q"] == pytest.approx(var)
    assert float(loss) == pytest.approx(l_q + 0.1 * l_d + 0.5 * 0.1, abs=1e-6)


def test_code_mode_hand_computed() -> None:
    q, m = _example()
    patch = torch.zeros(3, 3, 3)
    loss, parts = aqp_loss(q, m, patch, AQPLossConfig(mode="qfaap-code"))
    masked = torch.tensor([0.0, 0.0, 0.0, 0.6, 0.0, 0.0])
    mean_all = float(masked.mean())  # 0.1: the whole-map mean, not the patch mean
    var_all = float(masked.var(unbiased=False))  # 0.05
    l_q = -mean_all + 0.1 * var_all
    l_d = abs(0.0 - 1.0)  # min of Q·M includes the outside zeros; max of Q·(1-M) is 5/5
    assert parts["l_q"] == pytest.approx(l_q)
    assert parts["l_d"] == pytest.approx(l_d)
    assert float(loss) == pytest.approx(l_q + 0.1 * l_d + 0.5 * 0.1, abs=1e-6)


def test_code_mode_variance_has_no_gradient_paper_mode_does() -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 1, 5, 5, generator=g)
    m = torch.zeros(2, 1, 5, 5)
    m[:, :, 1:4, 1:4] = 1
    patch = torch.rand(4, 5, 5, generator=g)
    grads = {}
    for alpha in (0.0, 5.0):
        for mode in ("paper", "qfaap-code"):
            qq = q.clone().requires_grad_(True)
            loss, _ = aqp_loss(qq, m, patch, AQPLossConfig(mode=mode, alpha_var=alpha, beta_diff=0.0))
            loss.backward()
            grads[(mode, alpha)] = qq.grad.clone()
    assert torch.equal(grads[("qfaap-code", 0.0)], grads[("qfaap-code", 5.0)])
    assert not torch.allclose(grads[("paper", 0.0)], grads[("paper", 5.0)])


def test_tv_and_its_floor() -> None:
    p = torch.zeros(1, 2, 2)
    p[0, 0, 1] = 1.0
    # col diffs: (1-0), (0-0); row diffs: (0-0), (0-1) -> |1+e| + |e| + |e| + |-1+e| ≈ 2, / numel 4
    assert float(total_variation(p)) == pytest.approx(0.5, abs=1e-5)
    q, m = torch.arange(4.0).view(1, 1, 2, 2), torch.tensor([[[[1.0, 0.0], [0.0, 0.0]]]])
    rough = torch.rand(4, 6, 6, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    loss, parts = aqp_loss(q, m, rough)
    loss.backward()
    assert parts["l_tv"] > 0.1 and rough.grad.abs().sum() > 0
    smooth = torch.full((4, 6, 6), 0.5, requires_grad=True)
    loss, parts = aqp_loss(q, m, smooth)
    loss.backward()
    assert parts["l_tv"] < 0.1 and (smooth.grad is None or smooth.grad.abs().sum() == 0)


def test_patch_covering_whole_image_has_no_difference_term() -> None:
    q = torch.randn(1, 1, 4, 4)
    m = torch.ones(1, 1, 4, 4)
    _, parts = aqp_loss(q, m, torch.zeros(4, 4, 4))
    assert parts["l_d"] == 0.0


def test_bad_config_and_shapes() -> None:
    with pytest.raises(ConfigError, match="mode"):
        AQPLossConfig(mode="nope")
    with pytest.raises(ConfigError):
        AQPLossConfig(gamma_tv=-1)
    with pytest.raises(ConfigError, match="empty"):
        aqp_loss(torch.randn(1, 1, 3, 3), torch.zeros(1, 1, 3, 3), torch.zeros(4, 3, 3))


def test_soft_qacc_surrogate_term() -> None:
    q, m = _example()  # patch values {0, 0.6}
    base = AQPLossConfig(norm_eps=0.0)
    soft = AQPLossConfig(norm_eps=0.0, soft_weight=2.0, soft_tau=0.1)
    l0, _ = aqp_loss(q, m, torch.zeros(4, 3, 3), base)
    l1, parts = aqp_loss(q, m, torch.zeros(4, 3, 3), soft)
    want = -(torch.sigmoid(torch.tensor(-5.0)) + torch.sigmoid(torch.tensor(1.0))) / 2
    assert parts["l_soft"] == pytest.approx(float(want), abs=1e-6)
    assert float(l1 - l0) == pytest.approx(2.0 * float(want), abs=1e-6)
    with pytest.raises(ConfigError):
        AQPLossConfig(soft_tau=0.0)


def _band_example() -> tuple[torch.Tensor, torch.Tensor]:
    """An 12×12 map: mask at [5:7, 5:7]; a 0.8 peak right next to it (in a 2-px band), a 0.5 peak far away."""
    q = torch.zeros(1, 1, 12, 12)
    q[0, 0, 5, 7] = 0.8  # 1 px from the mask (Chebyshev)
    q[0, 0, 0, 11] = 0.5  # far
    m = torch.zeros(1, 1, 12, 12)
    m[0, 0, 5:7, 5:7] = 1.0
    return q, m


def test_vicinity_hinge_hand_computed_and_its_gradient() -> None:
    from maqp.patch.loss import vicinity_loss

    q, m = _band_example()
    q.requires_grad_(True)
    cfg = AQPLossConfig(vicinity_weight=1.0, band_px=2, vicinity_margin=0.1, vicinity_topk=1)
    loss, parts = vicinity_loss(q, m, cfg)
    assert parts["band_q"] == pytest.approx(0.8) and parts["far_q"] == pytest.approx(0.5)
    assert float(loss.detach()) == pytest.approx(0.8 - 0.5 + 0.1)
    loss.backward()
    g = q.grad[0, 0]
    assert float(g[5, 7]) == pytest.approx(1.0) and float(g[0, 11]) == pytest.approx(-1.0)  # band down, far up
    assert int((g != 0).sum()) == 2
    # top-k mean: k = 4 averages the band's 4 largest values (0.8 and three zeros)
    l4, p4 = vicinity_loss(q.detach(), m, AQPLossConfig(vicinity_weight=1.0, band_px=2, vicinity_topk=4))
    assert p4["band_q"] == pytest.approx(0.2)
    # satisfied hinge: the band already 0.1 below the far peak -> 0
    q2 = q.detach().clone()
    q2[0, 0, 5, 7] = 0.3
    l2, _ = vicinity_loss(q2, m, cfg)
    assert float(l2) == 0.0
    # inner px: a band starting 2 px out misses the peak 1 px from the mask
    _, p3 = vicinity_loss(q.detach(), m, AQPLossConfig(vicinity_weight=1.0, band_px=3, band_inner_px=1,
                                                       vicinity_topk=1))
    assert p3["band_q"] == pytest.approx(0.0)


def test_vicinity_term_is_off_by_default_and_adds_its_weight() -> None:
    q, m = _band_example()
    base, p0 = aqp_loss(q, m, torch.zeros(4, 12, 12))
    assert "l_vic" not in p0
    on, p1 = aqp_loss(q, m, torch.zeros(4, 12, 12), AQPLossConfig(vicinity_weight=2.0, band_px=2, vicinity_topk=1))
    assert float(on - base) == pytest.approx(2.0 * p1["l_vic"]) and p1["l_vic"] == pytest.approx(0.4)
    assert p1["loss"] == pytest.approx(float(on))


def test_vicinity_band_wider_than_the_crop_and_bad_settings() -> None:
    from maqp.patch.loss import vicinity_loss

    q, m = _band_example()
    with pytest.raises(ConfigError, match="as wide as the 12-px crop"):
        aqp_loss(q, m, torch.zeros(4, 12, 12), AQPLossConfig(vicinity_weight=1.0, band_px=12))
    with pytest.raises(ConfigError, match="crop"):
        vicinity_loss(q, m, AQPLossConfig(band_px=4, far_px=20))
    with pytest.raises(ConfigError, match="crop"):
        AQPLossConfig(vicinity_weight=1.0, band_px=224).check_size(224)
    AQPLossConfig(band_px=224).check_size(224)  # off: not checked
    for bad in ({"band_px": 0}, {"band_px": 4, "band_inner_px": 4}, {"band_px": 4, "far_px": 2},
                {"vicinity_topk": 0}, {"vicinity_weight": -1.0}):
        with pytest.raises(ConfigError):
            AQPLossConfig(**bad)
    # a mask whose band covers the rest of the map: no far region, the image does not count
    full = torch.ones(1, 1, 12, 12)
    full[0, 0, 0, 0] = 0.0
    l, p = vicinity_loss(q, full, AQPLossConfig(vicinity_weight=1.0, band_px=2))
    assert float(l) == 0.0 and p["vic_images"] == 0.0
