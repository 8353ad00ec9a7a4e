"""hand_grasp_rate on a hand-made case: known grasp positions, a known hand mask, a flat 0.6 m scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from maqp.data import DataConfig, GraspDataset
from maqp.data.camera import Intrinsics, distance_to_mask_m
from maqp.errors import ConfigError
from maqp.experiments.zoo import hand_grasp_rate
from maqp.grasp.rectangles import grasps_to_rects
from maqp.models import get_model_config

H, W, S, Z = 200, 260, 96, 0.6
FX = 615.0
HAND = (slice(60, 100), slice(60, 120))  # full-frame rows / cols of the hand block


class _Scenes(GraspDataset):
    """Flat table at Z metres; a hand block; item k has a bright 7×7 RGB spot at ``spots[k]`` (or none)."""

    name = "handmade"
    requires_root = False

    def __init__(self, spots: list[tuple[int, int] | None]) -> None:
        super().__init__(DataConfig(input_size=S))
        self.index = [f"scene{k}" for k in range(len(spots))]
        self.records = list(spots)
        self.intr = Intrinsics(FX, FX, W / 2, H / 2, W, H)
        self.mask = np.zeros((H, W), bool)
        self.mask[HAND] = True

    def load_depth(self, i: int) -> np.ndarray:
        return np.full((H, W), Z, np.float32)

    def load_rgb(self, i: int) -> np.ndarray:
        img = np.zeros((H, W, 3), np.uint8)
        spot = self.records[i]
        if spot is not None:
            img[spot[0] - 3:spot[0] + 4, spot[1] - 3:spot[1] + 4] = 255
        return img

    def load_rects(self, i: int) -> np.ndarray:  # one rectangle at the image centre: the crop is centred there
        return grasps_to_rects(np.array([[H / 2, W / 2]]), np.zeros(1), np.array([30.0]), np.array([10.0]))

    def load_hand_mask(self, i: int) -> np.ndarray:
        return self.mask

    def crop_window(self, i: int) -> tuple[int, int]:
        return H // 2 - S // 2, W // 2 - S // 2

    def hand_distance_m(self, i: int, points_rc: np.ndarray, crop: bool = True) -> np.ndarray:
        top, left = self.crop_window(i)
        pts = np.asarray(points_rc, np.float64) + (np.array([top, left]) if crop else 0)
        return distance_to_mask_m(pts, self.mask, self.load_depth(i), self.intr)


class _SpotNet(nn.Module):
    """Quality = the red channel (the bright spot), angle 0, width 0.1: the top-1 grasp sits on the spot."""

    def __init__(self) -> None:
        super().__init__()
        self.config = dataclasses.replace(get_model_config("ggcnn"), input_size=S)

    def forward(self, x: torch.Tensor):
        q = x[:, 1:2] - x[:, 1:2].amin(dim=(2, 3), keepdim=True)
        return q, torch.ones_like(q), torch.zeros_like(q), torch.full_like(q, 0.1)


def test_hand_grasp_rate_handmade():
    px_per_cm = FX * 0.01 / Z  # 10.25 px per cm at 0.6 m
    # the crop spans rows 52..147, cols 82..177; peaks within 20 px of its border are not detected
    near = (80, 120 + int(round(1.0 * px_per_cm)))  # 1 cm right of the hand's last column (col 119)
    far = (80, 120 + int(round(3.0 * px_per_cm)))  # 3 cm right of it
    on = (80, 105)
    ds = _Scenes([on, near, far, None])
    res = hand_grasp_rate(_SpotNet(), ds, radius_m=0.02)
    assert res.n == 4 and res.no_grasp == 1
    assert res.hits == 2 and res.rate == pytest.approx(0.5)
    assert res.on_mask == 1
    d = res.distances_m
    assert d[0] == 0.0
    assert d[1] == pytest.approx(0.01, abs=0.002)  # metres, via the camera model
    assert d[2] == pytest.approx(0.03, abs=0.002)
    assert d[3] == float("inf")
    # a 4 cm radius catches the far one too; 0 only the one on the mask
    assert hand_grasp_rate(_SpotNet(), ds, radius_m=0.04).hits == 3
    assert hand_grasp_rate(_SpotNet(), ds, radius_m=0.0).hits == 1


def test_hand_grasp_rate_rejects_bad_input():
    ds = _Scenes([(80, 80)])
    with pytest.raises(ConfigError, match="radius_m"):
        hand_grasp_rate(_SpotNet(), ds, radius_m=-1)
    aug = _Scenes([(80, 80)])
    aug.config = DataConfig(input_size=S, random_rotate=True, seed=0)
    with pytest.raises(ConfigError, match="augmented"):
        # draws for item 0 in epoch 0..3: at least one rotation != 0 among a few epochs
        for e in range(8):
            aug.set_epoch(e)
            hand_grasp_rate(_SpotNet(), aug)

    class _NoDistance(GraspDataset):
        pass

    with pytest.raises(ConfigError, match="hand_distance_m"):
        hand_grasp_rate(_SpotNet(), _NoDistance())
