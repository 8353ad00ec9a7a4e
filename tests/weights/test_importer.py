"""import_checkpoint: the four published legacy checkpoints (real data) and synthetic ones."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from maqp.errors import ConfigError, WeightsError
from maqp.weights import inspect_checkpoint, load_model, load_weights, read_checkpoint, sha256_file, sidecar_path

# original file → (our arch, reference safetensors, in_channels, channel_size, whole module?)
REAL = {
    "grconvnet3_cornell_rgbd_ch16_epoch_30_iou_0.97": ("grconvnet", "grconvnet3_cornell_rgbd_ch16", 4, 16, True),
    "ggcnn2tc_rgbd_epoch_37_iou_0.95": ("ggcnn2tc", "ggcnn2tc_cornell_rgbd", 4, 32, True),
    "ggcnn_epoch_23_cornell_statedict.pt": ("ggcnn", "ggcnn_cornell_depth", 1, 32, False),
    "ggcnn2_epoch_50_cornell_statedict.pt": ("ggcnn2", "ggcnn2_cornell_depth", 1, 32, False),
}


def _reference(shared_weights: Path, name: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(shared_weights / f"{name}.safetensors"))


def _assert_bit_identical(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> None:
    assert set(got) == set(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype, k
        assert torch.equal(got[k], v), k


@pytest.mark.realdata
@pytest.mark.parametrize("original", sorted(REAL))
def test_read_checkpoint_real_files_bit_identical(shared_weights: Path, original: str) -> None:
    arch, ref, cin, cs, whole = REAL[original]
    c = inspect_checkpoint(shared_weights / "original" / original)
    assert c.format == "legacy" and c.trailing_bytes == 0
    assert (c.module_class is not None) == whole
    _assert_bit_identical(c.state_dict, _reference(shared_weights, ref))


@pytest.mark.realdata
def test_grconvnet_module_facts(shared_weights: Path) -> None:
    """Spec §1.3: whole GenerativeResnet pickle, dropout=1, p=0.1, 115 keys, 479,156 parameters."""
    c = inspect_checkpoint(shared_weights / "original" / "grconvnet3_cornell_rgbd_ch16_epoch_30_iou_0.97")
    assert c.module_class == "inference.models.grconvnet3.GenerativeResnet"
    assert c.module_attributes["dropout"] == 1 and c.dropout_p == pytest.approx(0.1)
    assert len(c.state_dict) == 115
    assert sum(v.numel() for k, v in c.state_dict.items() if "running" not in k and "num_batches" not in k) == 479156
    assert c.state_dict["bn1.num_batches_tracked"].dtype == torch.int64


@pytest.fixture
def models():  # type: ignore[no-untyped-def]
    """maqp.models (the import tests skip until it exists; the read_checkpoint tests above do not need it)."""
    return pytest.importorskip("maqp.models")


@pytest.mark.realdata
@pytest.mark.parametrize("original", sorted(REAL))
def test_import_real_checkpoints(shared_weights: Path, tmp_path: Path, original: str, models) -> None:
    arch, ref, cin, cs, whole = REAL[original]
    from maqp.weights import import_checkpoint

    src = shared_weights / "original" / original
    out = import_checkpoint(src, arch, tmp_path / f"{ref}.safetensors")
    sd, meta = load_weights(out)
    _assert_bit_identical(sd, _reference(shared_weights, ref))
    cfg = models.get_model_config(arch)
    assert meta["format"] == "maqp-weights/1"
    assert (meta["arch"], meta["in_channels"], meta["channel_size"]) == (arch, cin, cs)
    assert meta["input_size"] == cfg.input_size and meta["width_scale_train"] == cfg.width_scale_train
    assert meta["preprocessing"]["channel_order"][0] == "depth"
    prov = meta["provenance"]
    assert prov["sha256"] == sha256_file(src) and Path(prov["source"]) == src.resolve()
    assert prov["created"] and prov["command"] and prov["source_format"] == "legacy"
    if arch == "grconvnet":
        assert meta["dropout"] is True and meta["prob"] == pytest.approx(0.1)
    net = load_model(out)
    assert (net.config.name, net.config.in_channels, net.config.channel_size) == (arch, cin, cs)


@pytest.mark.realdata
def test_import_real_wrong_arch_lists_keys(shared_weights: Path, tmp_path: Path, models) -> None:
    from maqp.weights import import_checkpoint

    src = shared_weights / "original" / "ggcnn2tc_rgbd_epoch_37_iou_0.95"
    out = tmp_path / "x.safetensors"
    with pytest.raises(WeightsError, match=r"(?s)do not fit ggcnn2\(.*missing: features\.15\.weight.*unexpected: "
                                           r"features\.14\.weight.*ggcnn2tc"):
        import_checkpoint(src, "ggcnn2", out)
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ synthetic
def _net(arch: str = "grconvnet", cin: int = 4, cs: int = 8) -> torch.nn.Module:
    from maqp.models import create_model

    torch.manual_seed(1)
    return create_model(arch, in_channels=cin, channel_size=cs)


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
@pytest.mark.parametrize("wrap", ["plain", "dict", "dataparallel"])
def test_import_synthetic_state_dicts(tmp_path: Path, legacy: bool, wrap: str, models) -> None:
    from maqp.weights import import_checkpoint

    sd = _net().state_dict()
    obj: object = {
        "plain": sd,
        "dict": {"epoch": 4, "optimizer": {"lr": 0.001}, "model_state_dict": sd},
        "dataparallel": {f"module.{k}": v for k, v in sd.items()},
    }[wrap]
    src = tmp_path / "ck.pth"
    torch.save(obj, src, _use_new_zipfile_serialization=not legacy)
    out = import_checkpoint(src, "auto" if wrap == "plain" else "grconvnet", tmp_path / "out.safetensors")
    got, meta = load_weights(out)
    _assert_bit_identical(got, sd)
    assert (meta["arch"], meta["in_channels"], meta["channel_size"]) == ("grconvnet", 4, 8)
    assert meta["provenance"]["source_format"] == ("legacy" if legacy else "zip")
    assert meta["provenance"]["source_container"] == ("model_state_dict" if wrap == "dict" else None)


@pytest.mark.parametrize("legacy", [False, True], ids=["zip", "legacy"])
def test_import_foreign_whole_module(tmp_path: Path, legacy: bool, models) -> None:
    """A QFAAP-style whole-module pickle (class from a user module, Dropout children with p=0.1)."""
    from maqp.weights import import_checkpoint
    from tests.weights._helpers import GenerativeResnet

    torch.manual_seed(2)
    net = GenerativeResnet(input_channels=4, channel_size=8)
    src = tmp_path / "epoch_03_iou_0.50"
    torch.save(net, src, _use_new_zipfile_serialization=not legacy)
    out = import_checkpoint(src, "ggcnn", tmp_path / "ggcnn.safetensors")
    got, meta = load_weights(out)
    _assert_bit_identical(got, net.state_dict())
    assert meta["provenance"]["source_class"] == "tests.weights._helpers.GenerativeResnet"
    # GG-CNN never applies its Dropout modules, so the imported file records none
    assert (meta["in_channels"], meta["channel_size"], meta["dropout"], meta["prob"]) == (4, 8, False, 0.0)
    x = torch.randn(1, 4, 300, 300)
    ours = load_model(out)
    with torch.no_grad():
        pos = ours(x)[0]
        ref = net.pos_output(torch.relu(net.convt3(torch.relu(net.convt2(torch.relu(net.convt1(
            torch.relu(net.conv3(torch.relu(net.conv2(torch.relu(net.conv1(x)))))))))))))
    assert torch.allclose(pos, ref, atol=1e-5)


def test_import_explicit_channels_and_errors(tmp_path: Path, models) -> None:
    from maqp.weights import import_checkpoint

    src = tmp_path / "ck.pt"
    torch.save(_net("ggcnn", 1, 16).state_dict(), src)
    with pytest.raises(WeightsError, match=r"conv1\.weight: file \(16,1,9,9\) vs model \(16,4,9,9\)"):
        import_checkpoint(src, "ggcnn", tmp_path / "a.safetensors", in_channels=4)
    with pytest.raises(WeightsError, match="wrong channel_size"):
        import_checkpoint(src, "ggcnn", tmp_path / "a.safetensors", channel_size=32)
    with pytest.raises(ConfigError, match="unknown model"):
        import_checkpoint(src, "resnet50", tmp_path / "a.safetensors")
    with pytest.raises(ConfigError, match="must end in .safetensors"):
        import_checkpoint(src, "ggcnn", tmp_path / "a.pt")
    with pytest.raises(WeightsError, match="checkpoint not found"):
        import_checkpoint(tmp_path / "none.pt", "ggcnn", tmp_path / "a.safetensors")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.pt"]
    out = import_checkpoint(src, "ggcnn", tmp_path / "a.safetensors", in_channels=1, channel_size=16)
    meta = json.loads(sidecar_path(out).read_text())
    assert (meta["in_channels"], meta["channel_size"]) == (1, 16)


def test_import_non_strict_records_missing_keys(tmp_path: Path, models) -> None:
    from maqp.weights import import_checkpoint

    sd = _net("ggcnn", 1, 32).state_dict()
    partial = {k: v for k, v in sd.items() if not k.startswith("width_output")}
    partial["extra.weight"] = torch.zeros(1)
    src = tmp_path / "partial.pt"
    torch.save(partial, src)
    with pytest.raises(WeightsError, match="missing: width_output.weight"):
        import_checkpoint(src, "ggcnn", tmp_path / "a.safetensors")
    with pytest.warns(UserWarning, match="strict=False"):
        out = import_checkpoint(src, "ggcnn", tmp_path / "a.safetensors", strict=False)
    got, meta = load_weights(out)
    assert sorted(meta["provenance"]["missing_keys"]) == ["width_output.bias", "width_output.weight"]
    assert meta["provenance"]["unexpected_keys"] == ["extra.weight"]
    assert torch.equal(got["conv1.weight"], sd["conv1.weight"]) and "extra.weight" not in got


@pytest.mark.realdata
def test_module_walk_order_matches_our_grconvnet(shared_weights: Path, models) -> None:
    """The state dict reassembled from the pickled GenerativeResnet lists keys in nn.Module order (= ours)."""
    c = inspect_checkpoint(shared_weights / "original" / "grconvnet3_cornell_rgbd_ch16_epoch_30_iou_0.97")
    with torch.device("meta"):
        ours = models.create_model("grconvnet", in_channels=4, channel_size=16).state_dict()
    assert list(c.state_dict) == list(ours)
    assert all(tuple(c.state_dict[k].shape) == tuple(v.shape) for k, v in ours.items())


def test_pickled_maqp_model_is_refused_with_a_hint(tmp_path: Path, models) -> None:
    """Whole-module pickles of maqp models carry a functools.partial (size rule): refused, pointing to safetensors."""
    from maqp.errors import UnsafePickleError

    p = tmp_path / "ours.pt"
    torch.save(_net("ggcnn2", 1, 32), p)
    with pytest.raises(UnsafePickleError, match="calls functools.partial.*save_weights"):
        read_checkpoint(p)


@pytest.mark.realdata
def test_real_checkpoint_limit_is_a_total_not_per_tensor(shared_weights: Path) -> None:
    """GR-ConvNet: 1.9 MB in 115 tensors of at most 147 KB each: refused under a 1 MiB total, read under 4 MiB."""
    from maqp.weights.limits import ImportLimits

    src = shared_weights / "original" / "grconvnet3_cornell_rgbd_ch16_epoch_30_iou_0.97"
    sd = read_checkpoint(src, limits=ImportLimits(max_bytes=4 << 20))
    assert max(v.numel() * v.element_size() for v in sd.values()) < 150_000
    _assert_bit_identical(sd, _reference(shared_weights, "grconvnet3_cornell_rgbd_ch16"))
    with pytest.raises(WeightsError, match=r"storages declare 1(\.\d+)? MiB .*max_bytes=1 MiB"):
        read_checkpoint(src, limits=ImportLimits(max_bytes=1 << 20))


def test_import_refuses_existing_out_unless_overwrite(tmp_path: Path, models) -> None:
    from maqp.weights import import_checkpoint

    src = tmp_path / "ck.pt"
    torch.save(_net("ggcnn", 1, 16).state_dict(), src)
    out = import_checkpoint(src, "ggcnn", tmp_path / "a.safetensors")
    first = (out.read_bytes(), sidecar_path(out).read_text())
    with pytest.raises(ConfigError, match="already exist; pass --overwrite"):
        import_checkpoint(src, "ggcnn", out)
    assert (out.read_bytes(), sidecar_path(out).read_text()) == first
    torch.save(_net("ggcnn", 1, 16).state_dict() | {"conv1.bias": torch.ones(16)}, src)
    import_checkpoint(src, "ggcnn", out, overwrite=True)
    assert load_weights(out)[0]["conv1.bias"].tolist() == [1.0] * 16
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.safetensors", "ck.pt"]
