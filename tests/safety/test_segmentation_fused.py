"""The fused (default) hand segmenter: fallback without MediaPipe, depth gate, seeds, tracking, confidence."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
from torch import nn

from maqp.models.base import ModelConfig
from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
from maqp.safety.segmentation import (
    HandSegmenter,
    SegmentationConfigError,
    SegmentationDependencyError,
    SegmentationError,
    create_segmenter,
)
from maqp.safety.segmentation.fused import FusedConfig, FusedSegmenter, border_components

HAS_MP = importlib.util.find_spec("mediapipe") is not None
HAS_CV2 = importlib.util.find_spec("cv2") is not None
H, W = 120, 160
SKIN = (205, 145, 115)  # inside the Chai-Ngan YCrCb box
GLOVE = (40, 70, 200)  # blue: not skin
TABLE = (120, 128, 135)
Z_TABLE, Z_HAND = 0.60, 0.52


def scene(hands: list[np.ndarray], colour=SKIN, objects: list[tuple[np.ndarray, tuple[int, int, int]]] = (),
          seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(rgb, depth): a grey table at 0.6 m, ``hands`` (bool masks) of ``colour`` at 0.52 m, ``objects`` (mask,
    colour) standing 4 cm high; mild sensor noise so colour models have variance."""
    rng = np.random.default_rng(seed)
    rgb = np.empty((H, W, 3), np.float32)
    rgb[:] = TABLE
    depth = np.full((H, W), Z_TABLE, np.float32)
    for m, c in objects:
        rgb[m] = c
        depth[m] = Z_TABLE - 0.04
    for m in hands:
        rgb[m] = colour
        depth[m] = Z_HAND
    rgb += rng.normal(0, 4, rgb.shape)
    depth += rng.normal(0, 0.0005, depth.shape).astype(np.float32)
    return np.clip(rgb, 0, 255).astype(np.uint8), depth


def arm_from_bottom(c0: int = 60, c1: int = 85, top: int = 45) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[top:, c0:c1] = True  # forearm from the bottom border
    m[top - 20:top + 5, c0 - 8:c1 + 8] = True  # the hand, wider than the arm
    return m


def recall(pred: np.ndarray, gt: np.ndarray) -> float:
    return float((pred & gt).sum()) / max(int(gt.sum()), 1)


def fallback(**kw) -> FusedSegmenter:
    return FusedSegmenter(landmarks="off", **kw)


# ------------------------------------------------------------------------------------------- registry / config
def test_default_is_fused_and_falls_back_without_mediapipe():
    seg = create_segmenter("default")
    assert isinstance(seg, FusedSegmenter) and seg.name == "fused"
    if not HAS_MP:
        assert seg.landmark_source == "none"  # the documented colour/depth fallback
        with pytest.raises(SegmentationDependencyError, match="mediapipe"):
            FusedSegmenter(landmarks="mediapipe")
    seg.close()


def test_config_errors():
    with pytest.raises(SegmentationConfigError, match="recall_bias"):
        FusedSegmenter(recall_bias=1.5)
    with pytest.raises(SegmentationConfigError, match="unknown option"):
        FusedSegmenter(recal_bias=0.5)
    with pytest.raises(SegmentationConfigError, match="detector_passes"):
        FusedConfig(detector_passes="full+sideways")
    with pytest.raises(SegmentationConfigError, match="landmark_fn"):
        FusedSegmenter(landmark_fn=3)
    assert FusedConfig(detector_passes="full+pad").detector_passes == ("full", "pad")


# ------------------------------------------------------------------------------------------- fallback (CI path)
@pytest.mark.parametrize("use_depth", [True, False])
def test_fallback_finds_a_skin_hand(use_depth):
    gt = arm_from_bottom()
    rgb, depth = scene([gt])
    r = fallback().segment_result(rgb, depth if use_depth else None)
    assert r.mask.shape == (H, W) and r.mask.dtype == bool
    assert recall(r.mask, gt) >= 0.97
    assert r.mask.sum() < 2.0 * gt.sum()  # grown to the hand, not the table
    assert r.confidence is not None and 0.0 < r.confidence <= 1.0
    assert r.info["depth"] == ("plane" if use_depth else "none")


def test_empty_table_is_empty_with_full_confidence():
    rgb, depth = scene([])
    for d in (depth, None):
        r = fallback().segment_result(rgb, d)
        assert not r.mask.any()
        assert r.confidence == pytest.approx(1.0)


def test_without_opencv_growth_the_seed_shapes_are_used():
    gt = arm_from_bottom()
    rgb, depth = scene([gt])
    r = fallback(grow="none").segment_result(rgb, depth)
    assert recall(r.mask, gt) >= 0.97


@pytest.mark.skipif(not HAS_CV2, reason="opencv-python-headless (the 'segmentation' extra) is not installed")
def test_grabcut_path_runs():
    gt = arm_from_bottom()
    rgb, _ = scene([gt])
    r = fallback(grow="grabcut").segment_result(rgb)
    assert recall(r.mask, gt) >= 0.97


def test_recall_knob_is_monotone():
    gt = arm_from_bottom()
    rgb, depth = scene([gt])
    areas = [int(fallback(recall_bias=b).segment(rgb, depth).sum()) for b in (0.0, 0.5, 1.0)]
    assert areas[0] <= areas[1] <= areas[2]


# ------------------------------------------------------------------------------------------- edge cases
def test_gloved_hand_with_a_glove_coloured_object_next_to_it():
    """Depth: the blue glove enters from the border (a seed whatever its colour); the blue box next to it stands
    on the table apart from the border and is not marked. Without depth and without landmarks, a glove is not
    skin: the colour fallback does not see it (documented limit; the confidence is not raised by it)."""
    hand = arm_from_bottom(60, 85, 50)
    box = np.zeros((H, W), bool)
    box[35:70, 100:125] = True  # 7 px beside the hand
    rgb, depth = scene([hand], colour=GLOVE, objects=[(box, GLOVE)])
    m = fallback().segment(rgb, depth)
    assert recall(m, hand) >= 0.95
    assert (m & box).sum() <= 0.05 * box.sum()
    assert not fallback().segment(rgb, None).any()


def test_glove_object_with_landmark_seeds_and_no_depth():
    """Landmarks on the glove, no depth: the glove is marked; a same-coloured object within the search band may be
    marked too (recall first) — with depth it is cut away."""
    hand = arm_from_bottom(60, 85, 50)
    box = np.zeros((H, W), bool)
    box[35:70, 100:125] = True
    rgb, depth = scene([hand], colour=GLOVE, objects=[(box, GLOVE)])
    lm = fake_landmarks(wrist=(80, 72), mcp=(45, 72))
    seg = FusedSegmenter(landmark_fn=lambda img: (lm[None], np.array([0.95])))
    assert seg.landmark_source == "landmark_fn"
    m_rgb = seg.segment(rgb)
    seg.reset()
    m_rgbd = seg.segment(rgb, depth)
    hand_part = hand & (np.arange(H)[:, None] < 95)  # the drawn shape stops 0.3 scales beyond the wrist
    assert recall(m_rgb, hand_part) >= 0.85 and recall(m_rgbd, hand) >= 0.95
    assert (m_rgbd & box).sum() <= 0.05 * box.sum()


def fake_landmarks(wrist: tuple[float, float], mcp: tuple[float, float]) -> np.ndarray:
    """21 landmarks of a straight open hand: wrist -> middle MCP axis, fingers continuing it, (row, col)."""
    w, m = np.array(wrist, float), np.array(mcp, float)
    axis = m - w
    perp = np.array([-axis[1], axis[0]]) / max(np.hypot(*axis), 1e-9)
    s = float(np.hypot(*axis))
    lm = np.zeros((21, 2))
    lm[0] = w
    for f, off in enumerate((-0.45, -0.15, 0.0, 0.15, 0.3)):  # thumb, index, middle, ring, little
        base = m + perp * off * s if f else w + axis * 0.3 + perp * -0.35 * s
        idx = [1, 2, 3, 4] if f == 0 else [5 + 4 * (f - 1) + k for k in range(4)]
        for k, j in enumerate(idx):
            lm[j] = base + axis / max(np.hypot(*axis), 1e-9) * (0.3 * s * k)
    lm[9] = m
    return lm


def test_seeds_outside_the_image():
    """Landmarks partly or wholly outside the frame are clipped by drawing: no error, the mask is frame-sized."""
    gt = np.zeros((H, W), bool)
    gt[:, :30] = True  # a hand entering from the left, its wrist outside
    rgb, depth = scene([gt])
    lm = fake_landmarks(wrist=(60, -40), mcp=(60, 5))
    seg = FusedSegmenter(landmark_fn=lambda img: (lm[None], np.array([0.9])))
    m = seg.segment(rgb, depth)
    assert m.shape == (H, W) and recall(m, gt) >= 0.9
    far = fake_landmarks(wrist=(-500, -500), mcp=(-450, -450))  # entirely outside
    seg2 = FusedSegmenter(landmark_fn=lambda img: (far[None], np.array([0.9])), landmarks="off")
    empty_rgb, empty_d = scene([])
    assert not seg2.segment(empty_rgb, empty_d).any()
    bad = FusedSegmenter(landmark_fn=lambda img: (np.full((1, 21, 2), np.nan), np.array([0.9])))
    with pytest.raises(SegmentationError, match="landmark_fn"):
        bad.segment(rgb)


def test_hand_touching_every_border():
    gt = np.zeros((H, W), bool)
    gt[50:70, :] = True  # across, touching left and right
    gt[:, 70:90] = True  # down, touching top and bottom
    rgb, depth = scene([gt])
    for d in (depth, None):
        m = fallback().segment(rgb, d)
        assert recall(m, gt) >= 0.97
        assert border_components(m).sum() == m.sum()
    full = np.ones((H, W), bool)  # a hand covering the whole frame (documented limit with depth)
    rgb, depth = scene([full])
    assert fallback().segment(rgb, None).mean() >= 0.97  # colour alone marks it all
    r = fallback().segment_result(rgb, depth)  # with depth the hand IS the dominant plane: nothing stands above it
    assert r.info["depth"] == "plane" and not r.mask.any()


def test_two_hands():
    left = np.zeros((H, W), bool)
    left[60:80, :45] = True
    right = np.zeros((H, W), bool)
    right[30:55, 115:] = True
    rgb, depth = scene([left, right])
    for d in (depth, None):
        m = fallback().segment(rgb, d)
        assert recall(m, left) >= 0.95 and recall(m, right) >= 0.95
    lm = np.stack([fake_landmarks((70, -20), (70, 20)), fake_landmarks((42, W + 20), (42, W - 25))])
    seg = FusedSegmenter(landmark_fn=lambda img: (lm, np.array([0.9, 0.8])))
    r = seg.segment_result(rgb, depth)
    assert r.info["hands_detected"] == 2
    assert recall(r.mask, left) >= 0.9 and recall(r.mask, right) >= 0.9
    assert r.info["c_detector"] == pytest.approx(0.85)


def test_missing_depth():
    gt = arm_from_bottom()
    rgb, depth = scene([gt])
    none = np.zeros_like(depth)  # a camera that returned no depth at all
    r = fallback().segment_result(rgb, none)
    assert r.info["depth"] == "too_few_valid" and recall(r.mask, gt) >= 0.97
    nan = depth.copy()
    nan[gt] = np.nan  # holes exactly on the hand: a hole is never proof of "no hand"
    r = fallback().segment_result(rgb, nan)
    assert r.info["depth"] == "plane" and recall(r.mask, gt) >= 0.97
    with pytest.raises(SegmentationError, match="depth"):
        fallback().segment(rgb, depth[:-1])


def test_tracking_holds_a_vanishing_hand_then_lets_go():
    gt = arm_from_bottom()
    rgb, depth = scene([gt])
    empty_rgb, empty_d = scene([], seed=1)
    seg = fallback(hold_frames=2)
    first = seg.segment_result(rgb, depth)
    held = [seg.segment_result(empty_rgb, empty_d) for _ in range(3)]
    assert np.array_equal(held[0].mask, first.mask) and np.array_equal(held[1].mask, first.mask)
    assert held[0].info["held"] == 1 and held[1].confidence < held[0].confidence < first.confidence
    assert not held[2].mask.any()
    seg.segment(rgb, depth)
    seg.reset()
    assert not seg.segment(empty_rgb, empty_d).any()  # reset forgets the hand
    untracked = fallback(tracking=False)
    untracked.segment(rgb, depth)
    assert not untracked.segment(empty_rgb, empty_d).any()


# ------------------------------------------------------------------------------------------- pipeline
class _Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.config = ModelConfig(name="tiny", input_size=32, width_scale_train=16.0, in_channels=4)
        self.w = nn.Parameter(torch.tensor(0.0))

    def forward(self, x):
        n = x.shape[0]
        rr, cc = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
        pos = torch.exp(-((rr - 16) ** 2 + (cc - 16) ** 2) / 32.0).expand(n, 1, 32, 32).clone()
        ones = torch.ones_like(pos)
        return pos + self.w * 0, ones, 0 * ones, 0.2 * ones


class _FixedConfidence(HandSegmenter):
    name = "fixed"

    def __init__(self, conf: float) -> None:
        super().__init__()
        self.conf = conf

    def _predict(self, rgb, depth, key):
        return np.zeros(rgb.shape[:2], bool)

    def _predict_with_confidence(self, rgb, depth, key):
        return self._predict(rgb, depth, key), self.conf, {}


def test_pipeline_fails_closed_on_low_mask_confidence():
    rgb = np.full((48, 48, 3), 128, np.uint8)
    depth = np.full((48, 48), 0.5, np.float32)
    low = SafeGraspPipeline(_Net(), _FixedConfidence(0.1), config=SafeGraspConfig(protection="zero"))
    r = low(rgb, depth)
    assert r.status == "low_mask_confidence" and r.grasp is None
    assert r.flags["mask_confidence"] == pytest.approx(0.1)
    ok = SafeGraspPipeline(_Net(), _FixedConfidence(0.9), config=SafeGraspConfig(protection="zero"))
    assert ok(rgb, depth).status == "ok"
    off = SafeGraspPipeline(_Net(), _FixedConfidence(0.1),
                            config=SafeGraspConfig(protection="zero", min_mask_confidence=0.0))
    assert off(rgb, depth).status == "ok"
    bad = SafeGraspPipeline(_Net(), _FixedConfidence(1.5), config=SafeGraspConfig(protection="zero"))
    assert bad(rgb, depth).status.startswith("segmentation_failed")


@pytest.mark.slow
def test_synthetic_scenes_recall():
    """Two held-out synthetic hand scenes (exact hand + arm masks, sensor depth with holes): recall >= 0.95."""
    from maqp.data.synth.scene import SyntheticConfig, render_scene, scene_seed

    cfg = SyntheticConfig(objects=(1, 1), hands="always", seed=99)
    seg = create_segmenter("default")
    for i in range(2):
        sc = render_scene(scene_seed(99, i), cfg)
        seg.reset()
        m = seg.segment(sc.rgb, sc.depth)
        assert recall(m, sc.hand_mask.astype(bool)) >= 0.95
