"""Hand masks for mask-aware patch training: the photo split, the mask bank, batched deterministic sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from maqp.errors import ConfigError, DataError
from maqp.patch import init_patches, insert_patch_through_mask
from maqp.patch.paste import (
    HandMaskConfig,
    build_hand_mask_bank,
    dilate_masks,
    load_hand_masks,
    sample_hand_masks,
    split_hand_photos,
    synthetic_hand_silhouette,
)

S = 48


def _photo_folder(tmp_path, n: int = 6, two_hands: tuple[int, ...] = (1,)):
    (tmp_path / "masks").mkdir()
    (tmp_path / "images").mkdir()
    for i in range(n):
        m = np.zeros((120, 160), np.uint8)
        m[20 + i:90, 30:70 + 5 * i] = 255  # one hand
        if i in two_hands:
            m[30:100, 110:150] = 255  # a second hand in the same photo
        Image.fromarray(m).save(tmp_path / "masks" / f"{i:02d}.png")
        Image.fromarray(np.zeros((120, 160, 3), np.uint8)).save(tmp_path / "images" / f"{i:02d}.jpg")
    return tmp_path


def test_split_is_deterministic_disjoint_and_complete(tmp_path) -> None:
    root = _photo_folder(tmp_path, 7)
    a = split_hand_photos(root, 0.5, seed=3)
    b = split_hand_photos(root, 0.5, seed=3)
    assert a == b
    assert not set(a.train) & set(a.eval)
    assert sorted(a.train + a.eval) == [f"{i:02d}" for i in range(7)]
    assert len(a.train) == 4 and list(a.train) == sorted(a.train)
    seeds = {split_hand_photos(root, 0.5, seed=s).train for s in range(6)}
    assert len(seeds) > 1
    # extreme fractions keep at least one photo on each side; 0 and 1 put everything on one side
    assert len(split_hand_photos(root, 0.01).train) == 1 and len(split_hand_photos(root, 0.99).eval) == 1
    assert split_hand_photos(root, 1.0).eval == () and split_hand_photos(root, 0.0).train == ()
    assert a.part("all") == tuple(f"{i:02d}" for i in range(7))
    with pytest.raises(ConfigError):
        split_hand_photos(root, 1.5)


def test_a_folder_without_masks_is_a_one_line_error_naming_it(tmp_path) -> None:
    (tmp_path / "images").mkdir()
    with pytest.raises(DataError) as e:
        split_hand_photos(tmp_path)
    assert str(tmp_path) in str(e.value) and "masks" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(DataError, match=str(tmp_path)):
        build_hand_mask_bank(0, photos_root=tmp_path)


def test_load_masks_splits_components_and_the_bank_records_files(tmp_path) -> None:
    root = _photo_folder(tmp_path, 4, two_hands=(1,))
    hands = load_hand_masks(root, ["01", "02"])
    assert [k for k, _ in hands] == ["01#0", "01#1", "02#0"]
    assert all(m.dtype == bool and m.any() for _, m in hands)
    sp = split_hand_photos(root, 0.5, seed=0)
    bank = build_hand_mask_bank(2, root, sp.train, seed=0, canvas=64, photo_split=sp)
    assert bank.canvases.shape[1:] == (1, 64, 64) and len(bank) == 2 + sum(len(load_hand_masks(root, [s]))
                                                                            for s in sp.train)
    info = bank.info
    assert info["photos"]["files"] == [f"masks/{s}.png" for s in sp.train]
    assert info["photos"]["split"]["eval"] == list(sp.eval) and info["synthetic"]["n"] == 2
    with pytest.raises(ConfigError):
        build_hand_mask_bank(0)


def test_synthetic_silhouette_is_a_centred_hand_with_an_arm_to_the_edge() -> None:
    m = synthetic_hand_silhouette(np.random.default_rng(0), 96)
    assert m.dtype == bool and m.any()
    rr, cc = np.nonzero(m)
    assert m[:, 0].any()  # the forearm reaches the canvas edge (it leaves the image)
    assert not m[:, -1].any() and not m[0].any() and not m[-1].any()  # the fingers do not
    a = synthetic_hand_silhouette(np.random.default_rng(5), 96)
    b = synthetic_hand_silhouette(np.random.default_rng(5), 96)
    assert np.array_equal(a, b)


def test_sampling_is_deterministic_per_generator_and_masks_are_not_empty() -> None:
    bank = build_hand_mask_bank(4, seed=0, canvas=64)
    x = torch.zeros(8, 4, S, S)
    x[:, 0, 16:32, 16:32] = -0.05  # an object 5 cm above the table
    a = sample_hand_masks(bank, x, torch.Generator().manual_seed(7))
    b = sample_hand_masks(bank, x, torch.Generator().manual_seed(7))
    c = sample_hand_masks(bank, x, torch.Generator().manual_seed(8))
    assert a.shape == (8, 1, S, S) and a.dtype == torch.bool
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert bool(a.flatten(1).any(dim=1).all())
    # placed over the object more often with over_prob 1 than with 0
    obj = (x[:, 0:1] < -0.01)
    n = 64
    xs = x[:1].expand(n, -1, -1, -1)
    ob = obj[:1].expand(n, -1, -1, -1)
    over = sample_hand_masks(bank, xs, torch.Generator().manual_seed(0), HandMaskConfig(over_prob=1.0))
    beside = sample_hand_masks(bank, xs, torch.Generator().manual_seed(0), HandMaskConfig(over_prob=0.0))
    frac_over = float((over & ob).flatten(1).any(dim=1).float().mean())
    frac_beside = float((beside & ob).flatten(1).any(dim=1).float().mean())
    assert frac_over > frac_beside and frac_over > 0.8
    # larger hands cover more pixels; dilation grows the mask by a border
    small = sample_hand_masks(bank, x, torch.Generator().manual_seed(1), HandMaskConfig(length_frac=(0.2, 0.2)))
    big = sample_hand_masks(bank, x, torch.Generator().manual_seed(1), HandMaskConfig(length_frac=(0.8, 0.8)))
    assert float(big.float().mean()) > float(small.float().mean())
    dil = sample_hand_masks(bank, x, torch.Generator().manual_seed(1), HandMaskConfig(length_frac=(0.2, 0.2),
                                                                                      dilate_px=2))
    assert torch.equal(dil, dilate_masks(small, 2)) and bool((dil | ~small).all())
    with pytest.raises(ConfigError):
        HandMaskConfig(length_frac=(0.0, 0.5))


def test_the_patch_is_revealed_through_the_hand_mask_only() -> None:
    bank = build_hand_mask_bank(3, seed=1, canvas=64)
    x = torch.randn(4, 4, S, S, generator=torch.Generator().manual_seed(0))
    m = sample_hand_masks(bank, x, torch.Generator().manual_seed(2))
    p = init_patches(S, generator=torch.Generator().manual_seed(0))
    xa = insert_patch_through_mask(x, p, m)
    mm = m.expand(-1, 4, -1, -1)
    assert torch.equal(xa[~mm], x[~mm])
    full, _ = p.as_input(4)
    assert torch.equal(xa[mm], full[None].expand(4, -1, -1, -1)[mm])
