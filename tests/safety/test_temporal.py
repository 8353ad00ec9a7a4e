"""``maqp.safety.temporal``: when the adaptation is reused, what a reused frame feeds the network, and the
fail-closed resets inside the pipeline."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from maqp.errors import ConfigError
from maqp.models import create_model
from maqp.patch import PatchPair
from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
from maqp.safety.temporal import TemporalReuse, TemporalReuseConfig, mask_centroid, mask_iou

S = 32


def box(r0, c0, n=8, size=S):
    m = torch.zeros(1, 1, size, size, dtype=torch.bool)
    m[..., r0:r0 + n, c0:c0 + n] = True
    return m


def test_mask_helpers():
    assert mask_iou(box(0, 0), box(0, 0)) == 1.0
    assert mask_iou(box(0, 0, 4), box(0, 2, 4)) == pytest.approx(8 / 24)
    assert mask_iou(torch.zeros(S, S, dtype=torch.bool), torch.zeros(S, S, dtype=torch.bool)) == 1.0
    assert mask_centroid(box(2, 4, 4)) == (3.5, 5.5) and mask_centroid(torch.zeros(S, S, dtype=torch.bool)) is None


@pytest.mark.parametrize("bad", [{"every_k": 0}, {"every_k": 2.5}, {"min_iou": 0.0}, {"min_iou": 1.5},
                                 {"max_shift_px": -1}, {"max_shift_px": float("inf")}])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ConfigError):
        TemporalReuseConfig(**bad)


def test_refresh_reasons_and_the_revealed_patch():
    tr = TemporalReuse(TemporalReuseConfig(every_k=4, min_iou=0.5, max_shift_px=1.5))
    x = torch.zeros(1, 4, S, S)
    patch, cmask = torch.full((4, S, S), 0.5), torch.tensor([False, True, True, True])
    m = box(8, 8)
    assert tr.refresh_reason(m) == "first"
    x_adv = torch.where(m & cmask[None, :, None, None], torch.full_like(x, 0.7), x)
    tr.store(x_adv, m, patch, cmask)
    assert tr.refresh_reason(m) is None
    m2 = box(8, 9)  # one pixel to the right: IoU 7/9, shift 1 px
    assert tr.refresh_reason(m2) is None
    out = tr.reveal(x, m2)
    # adapted values where both masks are hand, the trained patch on the newly revealed column, x elsewhere
    assert torch.all(out[0, 1:, 8:16, 9:16] == 0.7) and torch.all(out[0, 1:, 8:16, 16] == 0.5)
    assert torch.all(out[0, 0] == 0) and torch.all(out[0, :, :8] == 0)
    assert tr.refresh_reason(box(8, 11)) == "iou 0.45"  # IoU 40/88 < 0.5
    assert tr.refresh_reason(box(8, 10)).startswith("shift")  # IoU 0.6 passes, shift 2 px does not
    assert tr.refresh_reason(box(20, 20)).startswith("iou")
    tr.reveal(x, m), tr.reveal(x, m)
    assert tr.refresh_reason(m) == "every_k"  # 3 reuses after the refresh: the 4th frame adapts again
    tr.reset()
    assert tr.refresh_reason(m) == "first" and not tr.has_reference
    assert tr.stats()["reuses"] == 3 and tr.stats()["refreshes"] == 1 and tr.stats()["resets"] == 1
    with pytest.raises(ConfigError):
        tr.reveal(x, m)


def test_every_k_1_never_reuses():
    tr = TemporalReuse(TemporalReuseConfig(every_k=1))
    m = box(4, 4)
    tr.store(torch.zeros(1, 4, S, S), m, torch.zeros(4, S, S), torch.ones(4, dtype=torch.bool))
    assert tr.refresh_reason(m) == "every_k"


# ----------------------------------------------------------------------------------------- in the pipeline

H, W = 48, 64


def _frame(seed=0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            np.full((H, W), 0.5, np.float32) + rng.normal(0, 0.002, (H, W)).astype(np.float32))


def _hand(dc=0):
    m = np.zeros((H, W), bool)
    m[14:26, 26 + dc:38 + dc] = True
    return m


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    m = create_model("ggcnn2", in_channels=4)
    return m


def _pipes(net, masks, k=5):
    it = iter(masks)
    seg = lambda rgb, depth: next(it)  # noqa: E731
    torch.manual_seed(1)
    patch = PatchPair(torch.rand(3, S, S), torch.rand(1, S, S))
    cfg = SafeGraspConfig(protection="maqp", input_size=S, grasp_threshold=0.0)
    return SafeGraspPipeline(net, seg, patch, cfg, temporal=TemporalReuse(TemporalReuseConfig(every_k=k)))


@pytest.mark.slow
def test_a_still_hand_reuses_and_gives_the_per_frame_result(net):
    rgb, depth = _frame()
    masks = [_hand()] * 4
    pipe = _pipes(net, masks, k=3)
    ref = SafeGraspPipeline(net, lambda r, d: _hand(), pipe.patch, pipe.config)  # adapts on every frame
    flags = []
    for _ in range(4):
        res, want = pipe(rgb, depth), ref(rgb, depth)
        flags.append(res.flags["adapt"])
        assert res.status == want.status
        # the same frame and mask: the reused adaptation is exactly the per-frame one
        np.testing.assert_allclose(res.q_protected, want.q_protected, atol=1e-6)
        assert "adapt" not in res.timings or flags[-1].startswith("refresh")
    assert flags == ["refresh: first", "reused", "reused", "refresh: every_k"]


@pytest.mark.slow
def test_a_moving_hand_refreshes_and_a_failed_mask_resets(net):
    rgb, depth = _frame()
    bad = np.zeros((H, W), np.float32) + np.nan  # garbage mask → segmentation_failed
    masks = [_hand(), _hand(1), _hand(10), bad, _hand(10), np.zeros((H, W), bool), _hand(10)]
    pipe = _pipes(net, masks, k=10)
    out = [pipe(rgb, depth) for _ in masks]
    assert [r.flags.get("adapt") for r in out] == ["refresh: first", "reused", "refresh: iou 0.09", None,
                                                   "refresh: first", None, "refresh: first"]
    assert out[3].status.startswith("segmentation_failed") and out[3].grasp is None
    assert pipe.temporal.resets == 2


def test_temporal_is_ignored_without_glmbs(net):
    pipe = SafeGraspPipeline(net, lambda r, d: _hand(), None, SafeGraspConfig(protection="zero", input_size=S),
                             temporal=TemporalReuse())
    assert pipe.temporal is None
