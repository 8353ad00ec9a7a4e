"""Plain PQGD: the sign step, the ε projection (scalar and per pixel), per-modality steps, value bounds, mask."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from maqp.adapt.pqgd import channel_steps, pqgd, quality_gradient
from maqp.errors import ConfigError
from maqp.patch.loss import minmax_normalise
from tests.patch._tiny import TinyNet

W = torch.tensor([0.5, -1.0, 2.0, 0.25])  # per-channel weights of the linear quality map: sign = +, -, +, +


class Linear(nn.Module):
    """pos = Σ_c w_c x_c per pixel (a 1×1 convolution), so d pos_p / d x_{c,p} = w_c."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(4, 1, 1, bias=False)
        with torch.no_grad():
            self.conv.weight.copy_(W.view(1, 4, 1, 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        q = self.conv(x)
        return q, q, q, q


def _setup(n: int = 2, s: int = 10):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, 4, s, s, generator=g) * 0.5 + 0.25
    # the min and max of the quality map sit outside the mask, so inside pixels only see their own term
    x[:, :, 0, 0] = torch.where(W > 0, -5.0, 5.0)
    x[:, :, -1, -1] = torch.where(W > 0, 5.0, -5.0)
    mask = torch.zeros(n, 1, s, s, dtype=torch.bool)
    mask[:, :, 3:7, 2:8] = True
    return x, mask


def _masked_quality(net: nn.Module, z: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-sample mean of the min-max normalised quality inside ``mask`` (N)."""
    with torch.no_grad():
        q = minmax_normalise(net(z)[0], 1e-8)
    return (q * mask).sum(dim=(1, 2, 3)) / mask.sum(dim=(1, 2, 3))


def test_sign_step_inside_mask_only() -> None:
    x, mask = _setup()
    out = pqgd(Linear(), x, mask, eps=8 / 255, alpha=0.008, iterations=1)
    m4 = mask.expand_as(x)
    want = x + 0.008 * torch.sign(W).view(1, 4, 1, 1)  # minimising -E(Q) moves along +sign(w)
    assert torch.allclose(out[m4], want[m4], atol=1e-7)
    assert torch.equal(out[~m4], x[~m4])


def test_eps_projection_binds_with_several_iterations() -> None:
    x, mask = _setup()
    out = pqgd(Linear(), x, mask, eps=0.03, alpha=0.02, iterations=5, value_clip=None)
    m4 = mask.expand_as(x)
    want = x + 0.03 * torch.sign(W).view(1, 4, 1, 1)
    assert torch.allclose(out[m4], want[m4], atol=1e-6)
    assert float((out - x).abs().max()) <= 0.03 + 1e-6


def test_per_pixel_eps_map() -> None:
    x, mask = _setup()
    g = torch.Generator().manual_seed(1)
    eps_map = torch.rand(x.shape[0], 1, *x.shape[2:], generator=g) * 0.05  # e.g. GLMBS's eps'(d), shared by channels
    out = pqgd(Linear(), x, mask, alpha=0.1, iterations=3, eps_map=eps_map, value_clip=None)
    d = (out - x).abs()
    m4 = mask.expand_as(x)
    assert torch.allclose(d[m4], eps_map.expand_as(x)[m4], atol=1e-6)
    assert float(d[~m4].max()) == 0.0


def test_per_modality_step_sizes() -> None:
    x, mask = _setup()
    out = pqgd(Linear(), x, mask, alpha=0.008, alpha_depth=0.0, alpha_rgb=0.004)
    m = mask[:, 0]
    assert torch.equal(out[:, 0], x[:, 0])  # depth frozen
    assert torch.allclose((out - x)[:, 1:].abs().permute(1, 0, 2, 3)[:, m], torch.full((3, int(m.sum())), 0.004), atol=1e-7)
    steps = channel_steps(4, 0.008, alpha_depth=0.02)
    assert steps.flatten().tolist() == pytest.approx([0.02, 0.008, 0.008, 0.008])
    with pytest.raises(ConfigError):
        channel_steps(4, -1.0)


def test_value_clip_modes() -> None:
    x, mask = _setup()
    x = x.clone()
    x[:, 2][mask[:, 0]] = 0.999  # channel 2 moves up (w > 0)
    unit = pqgd(Linear(), x, mask, alpha=0.008, value_clip="unit")
    assert float(unit[:, 2][mask[:, 0]].max()) == pytest.approx(1.0)
    free = pqgd(Linear(), x, mask, alpha=0.008, value_clip=None)
    assert float(free[:, 2][mask[:, 0]].max()) == pytest.approx(1.007)
    inp = pqgd(Linear(), x, mask, alpha=0.008, value_clip="input")
    per_img_max = x.flatten(1).amax(1)
    assert bool((inp.flatten(1).amax(1) <= per_img_max + 1e-7).all())


def test_model_parameters_get_no_gradient_and_input_untouched() -> None:
    net = TinyNet()
    x, mask = _setup(3, 12)
    x0 = x.clone()
    pqgd(net, x, mask)
    assert all(p.grad is None for p in net.parameters())
    assert torch.equal(x, x0)


def test_pqgd_raises_masked_quality_on_a_nonlinear_net() -> None:
    net = TinyNet(seed=3).eval()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(4, 4, 16, 16, generator=g) * 0.3
    mask = torch.zeros(4, 1, 16, 16, dtype=torch.bool)
    mask[:, :, 4:12, 4:12] = True

    out = pqgd(net, x, mask, alpha=1e-3, eps=1e-3)
    assert bool((_masked_quality(net, out, mask) > _masked_quality(net, x, mask)).all())


def test_loss_means_give_the_same_sign_step_and_shapes_are_derived() -> None:
    net = TinyNet(seed=1)
    g = torch.Generator().manual_seed(2)
    for s in (9, 30):  # any input size, any batch (no hard-coded 224 / batch size)
        x = torch.randn(3, 4, s, s, generator=g)
        mask = torch.zeros(3, 1, s, s)
        mask[:, :, 2:7, 1:5] = 1
        a = pqgd(net, x, mask, loss_mean="mask")
        b = pqgd(net, x, mask, loss_mean="all")
        assert torch.equal(a, b)
        g1, _ = quality_gradient(net, x, mask)
        assert g1.shape == x.shape
    with pytest.raises(ConfigError, match="mask"):
        pqgd(net, x, torch.ones(3, 2, s, s))


def test_pqgd_through_a_network_run_at_a_reduced_input_scale() -> None:
    """The resize in and out of an ``input_scale`` network is differentiable: PQGD still raises the masked quality
    and changes only masked pixels (the zoo GG-CNN runs at 0.32)."""
    from maqp.models import create_model

    torch.manual_seed(0)
    net = create_model("ggcnn", channel_size=8, input_scale=0.5).eval()
    g = torch.Generator().manual_seed(5)
    x = torch.rand(2, 4, 48, 48, generator=g) - 0.5
    mask = torch.zeros(2, 1, 48, 48, dtype=torch.bool)
    mask[:, :, 12:36, 12:36] = True

    out = pqgd(net, x, mask, alpha=0.02, eps=0.02, iterations=3)
    m4 = mask.expand_as(x)
    assert torch.equal(out[~m4], x[~m4]) and float((out - x).abs()[m4].max()) > 0
    assert bool((_masked_quality(net, out, mask) > _masked_quality(net, x, mask)).all())


def test_pqgd_class_is_the_functional_form_with_a_config() -> None:
    from maqp.adapt import PQGD, PQGDConfig
    from maqp.adapt.pqgd import pqgd_from_config

    net = TinyNet(seed=5).eval().requires_grad_(False)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(2, 4, 16, 16, generator=g)
    mask = torch.zeros(2, 1, 16, 16, dtype=torch.bool)
    mask[:, :, 4:11, 3:9] = True
    cfg = PQGDConfig(eps=0.03, alpha=0.01, iterations=3, alpha_rgb=0.0)
    out = PQGD(net, cfg)(x, mask)
    assert torch.equal(out, pqgd(net, x, mask, eps=0.03, alpha=0.01, iterations=3, alpha_rgb=0.0))
    assert torch.equal(out, pqgd_from_config(net, x, mask, cfg))
    assert torch.equal(out[:, 1:], x[:, 1:])  # alpha_rgb 0 freezes RGB
    assert "PQGD(TinyNet" in repr(PQGD(net, cfg))
    with pytest.raises(ConfigError, match="PQGDConfig"):
        PQGD(net, {"eps": 0.1})  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="iterations"):
        PQGD(net, PQGDConfig(iterations=-1))(x, mask)
