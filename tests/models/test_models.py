"""Architectures: parameter/key inventories (spec Appendix A/B), shapes, size rules, init, weight sharing."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from maqp.errors import ConfigError
from maqp.models import OUTPUT_NAMES, create_model, get_model_config, list_models

ALL = ["ggcnn", "ggcnn2", "ggcnn2tc", "grconvnet", "fcgnet", "seresunet"]

# spec Appendix B (4-channel input; parameters only, BN running stats are buffers)
PARAMS = {
    ("ggcnn", 32): 70_196,
    ("ggcnn2", 32): 72_484,
    ("ggcnn2tc", 32): 72_484,
    ("grconvnet", 32): 1_900_900,
    ("grconvnet", 16): 479_156,
    ("fcgnet", 32): 2_194_180,
    ("seresunet", 32): 16_404_260,
}
KEYS = {"ggcnn": 20, "ggcnn2": 24, "ggcnn2tc": 24, "grconvnet": 115, "fcgnet": 183, "seresunet": 195}

HEADS = [f"{h}_output.{p}" for h in ("pos", "cos", "sin", "width") for p in ("weight", "bias")]

# spec Appendix A, cs = 32, 4 input channels (ConvTranspose weights are (in, out, k, k))
SHAPES = {
    "ggcnn": {
        "conv1.weight": (32, 4, 9, 9),
        "conv2.weight": (16, 32, 5, 5),
        "conv3.weight": (8, 16, 3, 3),
        "convt1.weight": (8, 8, 3, 3),
        "convt2.weight": (8, 16, 5, 5),
        "convt3.weight": (16, 32, 9, 9),
        "pos_output.weight": (1, 32, 2, 2),
        "width_output.bias": (1,),
    },
    "ggcnn2": {
        "features.0.weight": (16, 4, 11, 11),
        "features.2.weight": (16, 16, 5, 5),
        "features.5.weight": (16, 16, 5, 5),
        "features.7.weight": (16, 16, 5, 5),
        "features.10.weight": (32, 16, 5, 5),
        "features.12.weight": (32, 32, 5, 5),
        "features.15.weight": (16, 32, 3, 3),
        "features.18.weight": (16, 16, 3, 3),
        "cos_output.weight": (1, 16, 1, 1),
    },
    "ggcnn2tc": {  # ../shared/weights/ggcnn2tc_cornell_rgbd.arch.json
        "features.0.weight": (16, 4, 11, 11),
        "features.12.weight": (32, 32, 5, 5),
        "features.14.weight": (32, 16, 3, 3),
        "features.16.weight": (16, 16, 3, 3),
        "sin_output.weight": (1, 16, 1, 1),
    },
    "grconvnet": {
        "conv1.weight": (32, 4, 9, 9),
        "conv2.weight": (64, 32, 4, 4),
        "conv3.weight": (128, 64, 4, 4),
        "res3.conv2.weight": (128, 128, 3, 3),
        "res5.bn1.running_var": (128,),
        "conv4.weight": (128, 64, 4, 4),
        "conv5.weight": (64, 32, 4, 4),
        "conv6.weight": (32, 32, 9, 9),
        "pos_output.weight": (1, 32, 2, 2),
        "bn5.num_batches_tracked": (),
    },
    "fcgnet": {
        "up1.upsample.0.conv.weight": (64, 128, 1, 1),
        "up1.upsample.0.bn.weight": (64,),
        "up2.upsample.0.conv.weight": (32, 64, 1, 1),
        "up3.upsample.0.conv.weight": (32, 32, 1, 1),
        "resbody1.conv1.conv.weight": (64, 128, 3, 3),
        "resbody1.conv2.conv.weight": (32, 32, 3, 3),
        "resbody1.conv3.conv.weight": (32, 32, 3, 3),
        "resbody1.conv4.conv.weight": (64, 64, 1, 1),
        "conv0.weight": (32, 32, 2, 2),
        "conv0.bias": (32,),
        "conv1.weight": (32, 4, 9, 9),
        "conv3.weight": (128, 64, 4, 4),
        "res0.conv1.conv.weight": (128, 128, 3, 3),
        "res0.conv2.conv.weight": (64, 64, 3, 3),
        "res0.conv4.conv.weight": (128, 128, 1, 1),
        "res4.conv1.weight": (128, 128, 3, 3),
        "conv4.weight": (128, 64, 3, 3),
        "conv5.weight": (64, 32, 4, 4),
        "conv6.weight": (32, 32, 9, 9),
        "width_output.weight": (1, 32, 2, 2),
    },
    "seresunet": {
        "conv1.weight": (32, 4, 9, 9),
        "conv3.weight": (128, 64, 4, 4),
        "seres1.conv2.weight": (64, 64, 3, 3),
        "seres4.conv3.weight": (512, 512, 1, 1),
        "seres2.se.fc.0.weight": (8, 128),
        "seres3.se.fc.2.weight": (256, 16),
        "max_pool1.maxpool_conv.1.double_conv.0.weight": (256, 128, 3, 3),
        "max_pool2.maxpool_conv.1.double_conv.4.weight": (512,),
        "up1.conv.double_conv.0.weight": (512, 1024, 3, 3),
        "up1.conv.double_conv.3.weight": (256, 512, 3, 3),
        "up4.conv.double_conv.0.weight": (64, 128, 3, 3),
        "up4.conv.double_conv.3.weight": (32, 64, 3, 3),
        "conv6.weight": (32, 32, 9, 9),
        "pos_output.weight": (1, 32, 3, 3),
    },
}

# modules without bias in the reference (their `.bias` key must not exist)
NO_BIAS = {
    "fcgnet": ["up1.upsample.0.conv", "resbody1.conv1.conv", "res0.conv4.conv"],
    "seresunet": ["seres1.conv1", "seres4.conv3", "seres2.se.fc.0", "seres2.se.fc.2"],
}


def meta_model(name: str, **kw) -> nn.Module:
    with torch.device("meta"):
        return create_model(name, **kw)


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_list_models_has_all_six():
    assert list_models() == ALL


@pytest.mark.parametrize("name,cs", sorted(PARAMS))
def test_parameter_counts(name, cs):
    assert n_params(meta_model(name, channel_size=cs)) == PARAMS[(name, cs)]


@pytest.mark.parametrize("name", ALL)
def test_state_dict_key_count_and_heads(name):
    keys = list(meta_model(name).state_dict())
    assert len(keys) == KEYS[name]
    assert len(set(keys)) == len(keys)
    assert keys[-8:] == HEADS  # heads are registered last (Dropout modules carry no keys)


@pytest.mark.parametrize("name", ALL)
def test_appendix_a_shapes(name):
    sd = meta_model(name).state_dict()
    for key, shape in SHAPES[name].items():
        assert key in sd, key
        assert tuple(sd[key].shape) == shape, key
    for mod in NO_BIAS.get(name, []):
        assert f"{mod}.weight" in sd and f"{mod}.bias" not in sd


def test_grconvnet_key_order_is_registration_order():
    keys = list(meta_model("grconvnet").state_dict())
    prefixes = []
    for k in keys:
        p = k.split(".")[0]
        if not prefixes or prefixes[-1] != p:
            prefixes.append(p)
    expected = ["conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "res1", "res2", "res3", "res4", "res5",
                "conv4", "bn4", "conv5", "bn5", "conv6", "pos_output", "cos_output", "sin_output", "width_output"]
    assert prefixes == expected
    assert len([k for k in keys if k.endswith("num_batches_tracked")]) == 15


def test_fcgnet_key_order_starts_with_upsamplers():
    prefixes = []
    for k in meta_model("fcgnet").state_dict():
        p = k.split(".")[0]
        if not prefixes or prefixes[-1] != p:
            prefixes.append(p)
    assert prefixes[:6] == ["up1", "up2", "up3", "resbody1", "conv0", "conv1"]
    assert prefixes.index("res0") == prefixes.index("bn3") + 1


VALID = [
    ("ggcnn", 300, 32),
    ("ggcnn2", 300, 32),
    ("ggcnn2", 224, 32),
    ("ggcnn2tc", 300, 32),
    ("grconvnet", 224, 32),
    ("grconvnet", 300, 16),
    ("fcgnet", 224, 32),
    ("seresunet", 224, 32),
]


@pytest.mark.parametrize("name,size,cs", VALID)
def test_output_shapes_at_valid_sizes(name, size, cs):
    torch.manual_seed(0)
    m = create_model(name, channel_size=cs).eval()
    with torch.inference_mode():
        out = m(torch.randn(1, 4, size, size))
        pred = m.predict(torch.randn(1, 4, size, size))
    assert isinstance(out, tuple) and len(out) == 4
    for t in out:
        assert t.shape == (1, 1, size, size)
        assert torch.isfinite(t).all()
    assert list(pred) == list(OUTPUT_NAMES)
    assert all(v.shape == (1, 1, size, size) for v in pred.values())


def test_non_square_input():
    m = create_model("grconvnet", channel_size=8).eval()
    with torch.inference_mode():
        out = m(torch.randn(2, 4, 32, 48))
    assert all(t.shape == (2, 1, 32, 48) for t in out)


@pytest.mark.parametrize(
    "name,size,needle",
    [
        ("ggcnn", 224, "228"),
        ("ggcnn", 301, "multiple of 12"),
        ("ggcnn2", 226, "multiple of 4"),
        ("grconvnet", 225, "multiple of 4"),
        ("fcgnet", 222, "multiple of 4"),
        ("seresunet", 200, "multiple of 16"),
        ("seresunet", 300, "multiple of 16"),
    ],
)
def test_bad_input_size_raises(name, size, needle):
    m = meta_model(name)
    with pytest.raises(ConfigError) as ei:
        m.check_input(torch.empty(1, 4, size, size, device="meta"))
    msg = str(ei.value)
    assert name in msg and str(size) in msg and needle in msg
    # forward runs the same check before any computation
    with pytest.raises(ConfigError):
        m(torch.empty(1, 4, size, size, device="meta"))


def test_ggcnn_really_gives_228_for_224():
    m = create_model("ggcnn", channel_size=8).eval()
    with torch.inference_mode():
        out = m._forward(torch.zeros(1, 4, 224, 224))  # bypass check_input: the reason it exists
    assert out[0].shape[-1] == 228
    assert get_model_config("ggcnn").check_size(300) is None


@pytest.mark.parametrize("name", ALL)
def test_size_rule_matches_the_real_output(name):
    """The shape-only rule must agree with what the layers actually produce."""
    cs = 32 if name in ("fcgnet", "seresunet") else 8
    m = create_model(name, in_channels=1, channel_size=cs).eval()
    cfg = m.config
    sizes = (16, 32, 48) if name == "seresunet" else range(12, 41)  # seresunet: the accepted sides only
    with torch.inference_mode():
        for s in sizes:
            try:
                side = m._forward(torch.zeros(1, 1, s, s))[0].shape[-1]
            except RuntimeError:
                side = None
            if cfg.check_size(s) is None:
                assert side == s, (name, s)
            else:
                assert side != s, (name, s)


def test_wrong_rank_and_channel_count():
    m = meta_model("ggcnn2")
    with pytest.raises(ConfigError, match="N×C×H×W"):
        m.check_input(torch.empty(4, 300, 300, device="meta"))
    with pytest.raises(ConfigError, match="3 channels but the model was built with in_channels=4"):
        m.check_input(torch.empty(1, 3, 300, 300, device="meta"))


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("c", [1, 3, 4])
def test_channel_counts(name, c):
    size = 36 if name == "ggcnn" else 32
    cs = 32 if name in ("fcgnet", "seresunet") else 8
    m = create_model(name, in_channels=c, channel_size=cs).eval()
    assert m.config.in_channels == c
    assert len(m.config.preprocessing["channel_order"]) == c
    w = m.state_dict()[f"{type(m).input_layer}.weight"]
    assert w.shape[1] == c
    with torch.inference_mode():
        out = m(torch.randn(1, c, size, size))
    assert all(t.shape == (1, 1, size, size) for t in out)


def test_xavier_uniform_init():
    torch.manual_seed(0)
    m = create_model("ggcnn")
    checked = 0
    for mod in m.modules():
        if isinstance(mod, (nn.Conv2d, nn.ConvTranspose2d)):
            w = mod.weight
            rf = w[0, 0].numel()
            bound = math.sqrt(6.0 / ((w.shape[0] + w.shape[1]) * rf))
            assert w.abs().max() <= bound + 1e-7
            if w.numel() > 500:  # large tensors reach close to the bound
                assert w.abs().max() > 0.9 * bound
            checked += 1
    assert checked == 10
    # conv1's Xavier bound (0.0454) is below PyTorch's default kaiming bound (1/sqrt(324) = 0.0556)
    assert m.conv1.weight.abs().max() < 1 / math.sqrt(4 * 81) * 0.85


def _count_calls(model: nn.Module, names: list[str]) -> dict[str, int]:
    counts = dict.fromkeys(names, 0)
    for n in names:
        model.get_submodule(n).register_forward_hook(lambda *_a, n=n: counts.__setitem__(n, counts[n] + 1))
    return counts


def test_fcgnet_shared_and_unused_modules():
    m = create_model("fcgnet").eval()
    counts = _count_calls(m, ["resbody1", "res0", "up3", "res1", "up1", "up2", "conv6"])
    with torch.inference_mode():
        m(torch.randn(1, 4, 32, 32))
    assert counts == {"resbody1": 5, "res0": 0, "up3": 0, "res1": 1, "up1": 1, "up2": 1, "conv6": 1}


def test_seresunet_shared_and_unused_modules():
    m = create_model("seresunet").eval()
    counts = _count_calls(m, ["seres1", "seres2", "seres3", "seres4", "conv6", "up1", "up4"])
    with torch.inference_mode():
        m(torch.randn(1, 4, 32, 32))
    assert counts == {"seres1": 1, "seres2": 2, "seres3": 2, "seres4": 1, "conv6": 0, "up1": 1, "up4": 1}


def test_ggcnn2_upsampling_is_bilinear_align_corners():
    m = create_model("ggcnn2", channel_size=8)
    for i in (14, 17):
        up = m.features[i]
        x = torch.randn(1, 8 if i == 14 else 4, 5, 5)
        ref = torch.nn.functional.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
        assert torch.equal(up(x), ref)
    tc = create_model("ggcnn2tc")
    for i in (14, 16):
        layer = tc.features[i]
        assert isinstance(layer, nn.ConvTranspose2d)
        assert (layer.kernel_size, layer.stride, layer.padding, layer.output_padding) == ((3, 3), (2, 2), (1, 1), (1, 1))


def test_dropout_flag_only_where_used():
    x = torch.randn(1, 4, 32, 32)
    g = create_model("grconvnet", channel_size=8, dropout=True, prob=0.5)
    g.train()
    with torch.no_grad():
        a, b = g(x)[0], g(x)[0]
    assert not torch.equal(a, b)  # head dropout active in training mode
    g.eval()
    with torch.no_grad():
        assert torch.equal(g(x)[0], g(x)[0])
    with pytest.warns(UserWarning, match="ignored"):
        gg = create_model("ggcnn2", channel_size=8, dropout=True, prob=0.5)
    gg.train()
    with torch.no_grad():
        assert torch.equal(gg(x)[0], gg(x)[0])  # the GG-CNN family never applies its Dropout modules
    assert isinstance(gg.dropout_pos, nn.Dropout) and gg.dropout_pos.p == 0.5


def test_backward_to_input():
    m = create_model("ggcnn2", channel_size=8).eval().requires_grad_(False)
    x = torch.randn(2, 4, 32, 32, requires_grad=True)
    m(x)[0].sum().backward()
    assert x.grad is not None and x.grad.shape == x.shape and x.grad.abs().sum() > 0
