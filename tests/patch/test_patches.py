"""Patch pair: initialisation, file round trip, and clear errors for bad patch files."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from maqp.errors import ConfigError, DataError
from maqp.patch import PatchPair, check_patch_for_network, init_patches, load_patch, save_patch


def test_hdpos_init_distributions() -> None:
    p = init_patches(200, "hdpos", sigma_p=0.1, generator=torch.Generator().manual_seed(0))
    assert p.rgb.shape == (3, 200, 200) and p.depth.shape == (1, 200, 200)
    assert 0 <= float(p.rgb.min()) and float(p.rgb.max()) <= 1
    assert float(p.rgb.mean()) == pytest.approx(0.5, abs=0.01)
    # N(0, 0.1) clipped to [0, 1]: about half the pixels at 0, positive half-normal mean 0.1·sqrt(2/pi)/2
    zero = float((p.depth == 0).float().mean())
    assert zero == pytest.approx(0.5, abs=0.01)
    assert float(p.depth.mean()) == pytest.approx(0.1 * (2 / torch.pi) ** 0.5 / 2, rel=0.05)
    u = init_patches(200, "uniform", generator=torch.Generator().manual_seed(0))
    assert float(u.depth.mean()) == pytest.approx(0.5, abs=0.01) and float((u.depth == 0).float().mean()) < 0.01


def test_depth_range_option_and_determinism() -> None:
    a = init_patches(32, depth_range=(-1.0, 1.0), generator=torch.Generator().manual_seed(3))
    b = init_patches(32, depth_range=(-1.0, 1.0), generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.depth, b.depth)
    assert float(a.depth.min()) < 0  # not clipped at 0 with the [-1, 1] option
    with pytest.raises(ConfigError):
        init_patches(32, init="gaussian")
    with pytest.raises(ConfigError):
        init_patches(32, modalities="ir")
    with pytest.raises(ConfigError):
        init_patches(32, sigma_p=0)


def test_save_load_round_trip(tmp_path) -> None:
    p = init_patches(16, modalities="rgb", generator=torch.Generator().manual_seed(1))
    path = save_patch(tmp_path / "run", p, {"network": {"arch": "grconvnet", "input_size": 16}})
    assert path.name == "patch.safetensors" and (tmp_path / "run" / "patch.json").is_file()
    q = load_patch(tmp_path / "run")
    assert torch.equal(q.rgb, p.rgb) and torch.equal(q.depth, p.depth)
    assert q.modalities == "rgb" and q.meta["network"]["arch"] == "grconvnet"
    assert load_patch(path).size == 16


def test_patch_outside_range_is_rejected(tmp_path) -> None:
    f = tmp_path / "bad.safetensors"
    save_file({"rgb": torch.full((3, 8, 8), 1.5), "depth": torch.zeros(1, 8, 8)}, str(f))
    with pytest.raises(DataError, match=r"bad.safetensors.*rgb.*outside its valid range"):
        load_patch(f)
    save_file({"rgb": torch.zeros(3, 8, 8), "depth": torch.full((1, 8, 8), float("nan"))}, str(f))
    with pytest.raises(DataError, match="NaN"):
        load_patch(f)
    # a [-1, 1] depth patch is valid when its sidecar says so, invalid otherwise
    save_file({"rgb": torch.zeros(3, 8, 8), "depth": torch.full((1, 8, 8), -0.5)}, str(f))
    with pytest.raises(DataError, match="depth"):
        load_patch(f)
    (tmp_path / "bad.json").write_text(json.dumps({"format": "maqp-patch/1", "depth_range": [-1, 1]}))
    assert float(load_patch(f).depth.min()) == -0.5


def test_bad_patch_files(tmp_path) -> None:
    with pytest.raises(DataError, match="no patch file"):
        load_patch(tmp_path)
    f = tmp_path / "x.safetensors"
    f.write_bytes(b"not a safetensors file")
    with pytest.raises(DataError, match="not a readable"):
        load_patch(f)
    save_file({"rgb": torch.zeros(3, 8, 8)}, str(f))
    with pytest.raises(DataError, match="missing"):
        load_patch(f)
    save_file({"rgb": torch.zeros(3, 8, 8), "depth": torch.zeros(1, 9, 9)}, str(f))
    with pytest.raises(DataError, match="same size"):
        load_patch(f)


def test_patch_for_another_network_or_size() -> None:
    p = PatchPair(torch.zeros(3, 8, 8), torch.zeros(1, 8, 8),
                  meta={"network": {"arch": "ggcnn2tc", "weights_sha256": "ab" * 32, "in_channels": 4}})
    with pytest.raises(ConfigError, match="input size is 224"):
        check_patch_for_network(p, 224, 4)
    with pytest.raises(ConfigError, match="arch 'ggcnn2tc', not 'grconvnet'"):
        check_patch_for_network(p, 8, 4, arch="grconvnet")
    with pytest.raises(ConfigError, match="other weights"):
        check_patch_for_network(p, 8, 4, arch="ggcnn2tc", weights_sha256="cd" * 32)
    check_patch_for_network(p, 8, 4, arch="grconvnet", allow_other_network=True)
    check_patch_for_network(p, 8, 4, arch="ggcnn2tc", weights_sha256="ab" * 32)
    # a re-exported file of the same weights (e.g. the float16 zoo export of the run the patch was trained on):
    # another file SHA-256, linked by its provenance's trained_sha256 or by the tensor digest
    exported = {"weights_sha256": "cd" * 32, "trained_sha256": "ab" * 32, "weights_tensor_sha256": "ee" * 32}
    check_patch_for_network(p, 8, 4, arch="ggcnn2tc", weights_sha256="cd" * 32, weights_identity=exported)
    pt = PatchPair(p.rgb, p.depth, meta={"network": {"arch": "ggcnn2tc", "weights_sha256": "11" * 32,
                                                     "weights_tensor_sha256": "ee" * 32}})
    check_patch_for_network(pt, 8, 4, arch="ggcnn2tc", weights_sha256="cd" * 32, weights_identity=exported)
    with pytest.raises(ConfigError, match="other weights"):
        check_patch_for_network(p, 8, 4, arch="ggcnn2tc", weights_sha256="cd" * 32,
                                weights_identity={"weights_sha256": "cd" * 32, "trained_sha256": "99" * 32,
                                                  "weights_tensor_sha256": "ff" * 32})
    with pytest.raises(ConfigError, match="RGB"):
        check_patch_for_network(p, 8, 1)  # an rgbd patch on a depth-only network
