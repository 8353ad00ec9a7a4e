"""``input_scale``: the layers run on a resized copy of the input, the four maps are resized back."""

import json
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from maqp.errors import ConfigError, WeightsError
from maqp.models import create_model, get_model_config
from maqp.weights import load_model, load_weights, save_weights

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
from _fakes import write_cornell  # noqa: E402


def test_net_side_is_the_nearest_valid_side():
    c = get_model_config("ggcnn")
    assert c.net_side(300) == 300 and c.check_size(224) is not None  # scale 1: GG-CNN needs a multiple of 12
    import dataclasses

    h = dataclasses.replace(c, input_scale=0.48)
    assert h.net_side(300) == 144  # 300 × 0.48 = 144, a side GG-CNN maps to itself
    assert h.net_side(300) == 144 and h.net_side(224) in (108, 120)  # 107.5 → the nearest multiple of 12
    assert h.check_size(224) is None  # any side with a valid inner side is accepted
    assert dataclasses.replace(c, input_scale=0.5).net_side(300) == 156  # 150: tie between 144 and 156 → larger
    g2 = dataclasses.replace(get_model_config("ggcnn2"), input_scale=0.5)
    assert g2.net_side(300) == 152  # multiples of 4


def test_forward_resizes_in_and_out_and_matches_the_manual_composition():
    torch.manual_seed(0)
    m = create_model("ggcnn", channel_size=8, input_scale=0.48).eval()
    x = torch.randn(2, 4, 300, 300)
    with torch.no_grad():
        outs = m(x)
        y = F.interpolate(x, size=(144, 144), mode="bilinear", align_corners=False, antialias=True)
        ref = [F.interpolate(o, size=(300, 300), mode="bilinear", align_corners=False) for o in m._forward(y)]
    assert all(o.shape == (2, 1, 300, 300) for o in outs)
    for a, b in zip(outs, ref):
        torch.testing.assert_close(a, b)
    plain = create_model("ggcnn", channel_size=8)
    plain.load_state_dict(m.state_dict())  # same weights: the scale is not a parameter
    with torch.no_grad():
        assert not torch.allclose(plain.eval()(x)[0], outs[0])


def test_input_gradient_flows_through_both_resizes():
    m = create_model("ggcnn", channel_size=8, input_scale=0.48).eval()
    x = torch.rand(1, 4, 300, 300, requires_grad=True)
    m(x)[0][0, 0, 150, 150].backward()
    g = x.grad.abs().sum((0, 1))
    assert torch.isfinite(g).all() and g.sum() > 0
    rows = torch.nonzero(g.sum(1) > 0).flatten()
    # the receptive field in input pixels is about 1/0.48 times the network's own (45 px)
    assert int(rows.max() - rows.min() + 1) > 80


@pytest.mark.parametrize("bad", [0, -0.5, 5.0, True, "0.5", float("nan")])
def test_bad_input_scale_is_refused(bad):
    with pytest.raises(ConfigError, match="input_scale"):
        create_model("ggcnn", input_scale=bad)


def test_sidecar_input_scale_is_restored_and_checked(tmp_path):
    m = create_model("ggcnn", channel_size=8, input_scale=0.48)
    p = tmp_path / "w.safetensors"
    meta = {"arch": "ggcnn", "in_channels": 4, "channel_size": 8, "input_scale": 0.48}
    save_weights(p, m.state_dict(), meta)
    back = load_model(p)
    assert back.config.input_scale == 0.48
    x = torch.randn(1, 4, 300, 300)
    with torch.no_grad():
        torch.testing.assert_close(back(x)[0], m.eval()(x)[0])
    sd, _ = load_weights(p)
    save_weights(p, sd, dict(meta, input_scale=-1))
    with pytest.raises(WeightsError, match=r"w\.safetensors.*input_scale"):
        load_model(p)


def test_train_records_input_scale_and_load_model_rebuilds_it(tmp_path):
    from maqp.cli.main import build_app

    root = write_cornell(tmp_path / "c", 12)
    out = tmp_path / "run"
    r = CliRunner().invoke(build_app(), [
        "train", "--arch", "ggcnn", "--channel-size", "8", "--dataset", "cornell", "--root", str(root),
        "--input-size", "48", "--input-scale", "0.5", "--batch-size", "2", "--steps-per-epoch", "2", "--epochs", "1",
        "--quiet", "--out", str(out)])
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "last.json").read_text())
    assert meta["input_scale"] == 0.5 and meta["input_size"] == 48
    m = load_model(out / "last.safetensors")
    assert m.config.input_scale == 0.5 and m.config.net_side(48) == 24
    r = CliRunner().invoke(build_app(), [
        "train", "--arch", "ggcnn", "--dataset", "cornell", "--root", str(root), "--input-scale", "0",
        "--quiet", "--out", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "input_scale" in r.output and "Traceback" not in r.output, r.output


def test_sidecar_input_size_is_checked_at_the_recorded_scale(tmp_path):
    """50 px is no GG-CNN side at scale 1 (not a multiple of 12) but is at 0.5 (→ 24 px inside)."""
    m = create_model("ggcnn", channel_size=8)
    p = tmp_path / "w.safetensors"
    base = {"arch": "ggcnn", "in_channels": 4, "channel_size": 8, "input_size": 50}
    save_weights(p, m.state_dict(), dict(base, input_scale=0.5))
    back = load_model(p)
    assert back.config.input_size == 50 and back.config.net_side(50) == 24
    assert back(torch.zeros(1, 4, 50, 50))[0].shape == (1, 1, 50, 50)
    save_weights(p, m.state_dict(), base)
    with pytest.raises(WeightsError, match="input_size 50 is invalid"):
        load_model(p)
