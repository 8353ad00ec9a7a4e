"""The safe-grasp pipeline: fail-closed paths, bad input, geometry, and where angle/width come from.

Small fake networks (S = 32 on a 48×64 frame) make every expected value computable by hand.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
import torch
from torch import nn

from maqp.adapt import GLMBSConfig
from maqp.data.camera import Intrinsics
from maqp.data.inpaint import inpaint_missing
from maqp.data.pipeline import normalise_depth, normalise_rgb
from maqp.errors import ConfigError
from maqp.models.base import ModelConfig
from maqp.patch import PatchPair
from maqp.safety.pipeline import (
    CropGeometry,
    SafeGraspConfig,
    SafeGraspPipeline,
    crop_geometry,
    validate_hand_mask,
)
from maqp.safety.segmentation import MaskSegmenter, SegmentationError

H, W, S = 48, 64, 32
TOP, LEFT = (H - S) // 2, (W - S) // 2  # 8, 16
INTR = Intrinsics(fx=50.0, fy=55.0, cx=31.5, cy=23.5, width=W, height=H)
A = (10, 20)  # strong quality peak (crop coordinates)
B = (22, 8)  # weaker peak


def _bump(center: tuple[int, int], amp: float, sigma: float = 2.0) -> torch.Tensor:
    rr, cc = torch.meshgrid(torch.arange(S, dtype=torch.float32), torch.arange(S, dtype=torch.float32),
                            indexing="ij")
    return amp * torch.exp(-((rr - center[0]) ** 2 + (cc - center[1]) ** 2) / (2 * sigma**2))


class FakeNet(nn.Module):
    """pos = two bumps (A strong, B weak) + a small differentiable term of the input; angle and width are
    constant maps that switch when an input RGB value exceeds 0.9 (only a pasted all-ones patch does that):
    θ = 0, width 0.2 on a clean input; θ = π/4, width 0.5 on a patched one. Records every input."""

    def __init__(self, in_channels: int = 4, size: int = S) -> None:
        super().__init__()
        self.config = ModelConfig(name="fake", input_size=size, width_scale_train=size / 2, in_channels=in_channels)
        self.w = nn.Parameter(torch.tensor(0.01))
        self.base = _bump(A, 1.0) + _bump(B, 0.6) if size == S else torch.zeros(size, size)
        self.inputs: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor):
        self.inputs.append(x.detach().clone())
        n = x.shape[0]
        pos = self.base.to(x)[None, None].expand(n, 1, -1, -1) + self.w * x.mean(1, keepdim=True)
        rgb = x[:, -3:] if x.shape[1] >= 3 else x
        flag = (rgb > 0.9).flatten(1).any(1).to(x.dtype)[:, None, None, None]
        ones = torch.ones_like(pos)
        theta = flag * (math.pi / 4)
        return pos, torch.cos(2 * theta) * ones, torch.sin(2 * theta) * ones, (0.2 + 0.3 * flag) * ones


class Raising(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.config = ModelConfig(name="raising", input_size=S, width_scale_train=S / 2)

    def forward(self, x):
        raise RuntimeError("boom")


def frame(depth_m: float = 0.5, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), depth_m, np.float32) + rng.normal(0, 0.002, (H, W)).astype(np.float32)
    return rgb, depth


def ones_patch(modalities: str = "rgbd") -> PatchPair:
    return PatchPair(torch.ones(3, S, S), torch.full((1, S, S), 0.5), modalities)


def seg_of(mask: np.ndarray):
    return lambda rgb, depth: mask


def crop_mask(rows: slice, cols: slice) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[TOP + rows.start:TOP + rows.stop, LEFT + cols.start:LEFT + cols.stop] = True
    return m


EMPTY = np.zeros((H, W), bool)
HAND_ON_A = crop_mask(slice(6, 15), slice(16, 25))  # covers peak A (10, 20)
HAND_ELSEWHERE = crop_mask(slice(24, 30), slice(20, 30))  # covers neither peak


def make(protection: str = "maqp", seg=None, patch="default", model=None, **cfg) -> SafeGraspPipeline:
    if patch == "default":
        patch = ones_patch() if protection in ("maqp", "patch") else None
    return SafeGraspPipeline(model or FakeNet(), seg_of(EMPTY) if seg is None else seg, patch,
                             SafeGraspConfig(protection=protection, **cfg))


# --------------------------------------------------------------------------------------------- happy path


def test_empty_mask_gives_the_plain_prediction_flagged():
    pipe = make("maqp", seg_of(EMPTY))
    rgb, depth = frame()
    r = pipe(rgb, depth, INTR)
    assert r.status == "ok" and r.ok
    assert r.flags["no_hand"] is True
    assert r.rho is None and "adapt" not in r.timings and "patch" not in r.timings
    np.testing.assert_array_equal(r.q_clean, r.q_protected)
    g = r.grasp
    assert (g.crop_row, g.crop_col) == A
    assert (g.row, g.col) == (A[0] + TOP, A[1] + LEFT)  # frame coordinates
    assert g.depth_source == "measured"
    assert g.depth_m == pytest.approx(float(depth[g.row, g.col]))
    np.testing.assert_allclose(g.point_m, INTR.deproject(np.array([g.row]), np.array([g.col]),
                                                         np.array([g.depth_m]))[0])
    # the crop intrinsics give the same point from the crop pixel
    ci = r.crop_intrinsics
    np.testing.assert_allclose(ci.deproject(np.array([g.crop_row]), np.array([g.crop_col]), np.array([g.depth_m]))[0],
                               g.point_m)
    assert g.width_m == pytest.approx(g.width_px * g.depth_m / INTR.fx)
    for k in ("validate", "segment", "preprocess", "forward_clean", "postprocess", "total"):
        assert r.timings[k] >= 0
    assert r.timings["total"] >= r.timings["forward_clean"]


def test_to_json_is_strict_json_without_arrays():
    r = make("maqp", seg_of(HAND_ELSEWHERE))(*frame(), INTR)
    s = json.dumps(r.to_json(), allow_nan=False)
    d = json.loads(s)
    assert d["status"] == "ok" and d["grasp"]["row"] == r.grasp.row
    assert d["hand_px"] == int(HAND_ELSEWHERE.sum())
    assert len(s) < 5000  # no maps


def test_preprocessing_equals_the_dataset_pipeline_with_holes_filled():
    net = FakeNet()
    pipe = make("none", seg_of(EMPTY), model=net)
    rgb, depth = frame()
    depth[TOP + 3, LEFT + 4] = 0.0  # holes inside the crop
    depth[TOP + 20:TOP + 22, LEFT + 10:LEFT + 13] = 0.0
    r = pipe(rgb, depth, INTR)
    assert r.flags["depth_holes_crop"] == 7 and r.flags["depth_inpainted"] is True
    d_c = depth[TOP:TOP + S, LEFT:LEFT + S]
    exp_d = normalise_depth(inpaint_missing(d_c, d_c <= 0))
    exp_rgb = normalise_rgb(rgb[TOP:TOP + S, LEFT:LEFT + S])
    x = net.inputs[0][0].numpy()
    np.testing.assert_allclose(x[0], exp_d, atol=1e-6)
    np.testing.assert_allclose(x[1:], exp_rgb, atol=1e-6)


def test_patch_is_inserted_in_normalised_space_through_the_mask():
    net = FakeNet()
    pipe = make("patch", seg_of(HAND_ELSEWHERE), model=net)
    r = pipe(*frame(), INTR)
    assert r.status == "ok"
    clean, patched = net.inputs[0][0], net.inputs[1][0]
    m = torch.from_numpy(r.hand_mask_crop)
    assert m.sum() == HAND_ELSEWHERE.sum()
    assert torch.equal(patched[1:, m], torch.ones(3, int(m.sum())))  # the float patch value itself
    assert torch.equal(patched[0, m], torch.full((int(m.sum()),), 0.5))
    assert torch.equal(patched[:, ~m], clean[:, ~m])


@pytest.mark.parametrize("protection", ["patch", "maqp"])
def test_angle_and_width_come_from_the_protected_prediction(protection):
    r = make(protection, seg_of(HAND_ELSEWHERE))(*frame(), INTR)
    assert r.status == "ok"
    # clean prediction: θ = 0, width 0.2·150 = 30 px; patched: θ = π/4, 0.5·150 = 75 px (reference bug: the clean)
    assert r.grasp.angle == pytest.approx(math.pi / 4, abs=1e-5)
    assert r.grasp.width_px == pytest.approx(75.0, rel=1e-5)
    assert r.grasp.jaw_px == pytest.approx(37.5, rel=1e-5)


def test_without_the_clean_reference_one_forward_is_saved():
    net = FakeNet()
    r = make("patch", seg_of(HAND_ELSEWHERE), model=net, clean_reference=False)(*frame(), INTR)
    assert r.status == "ok" and r.q_clean is None and "forward_clean" not in r.timings
    assert len(net.inputs) == 1 and r.grasp.angle == pytest.approx(math.pi / 4, abs=1e-5)
    r2 = make("patch", seg_of(EMPTY), clean_reference=False)(*frame(), INTR)  # no hand: the clean run is the result
    assert r2.q_clean is not None and "forward_clean" in r2.timings


def test_clean_prediction_angle_when_unprotected():
    r = make("none", seg_of(HAND_ELSEWHERE))(*frame(), INTR)
    assert r.grasp.angle == pytest.approx(0.0, abs=1e-6)
    assert r.grasp.width_px == pytest.approx(30.0, rel=1e-5)


def test_maqp_runs_glmbs_and_reports_rho():
    net = FakeNet()
    pipe = make("maqp", seg_of(HAND_ELSEWHERE), model=net,
                glmbs=GLMBSConfig(iterations=2, alpha=0.05, value_clip=None))
    r = pipe(*frame(), INTR)
    assert r.status == "ok"
    assert r.rho is not None and math.isfinite(r.rho) and r.rho > 0
    assert r.flags["glmbs_iterations"] == 2 and r.flags["rho_valid"] is True
    assert r.timings["adapt"] > 0 and r.timings["forward"] > 0
    final = net.inputs[-1][0]
    clean = net.inputs[0][0]
    m = torch.from_numpy(r.hand_mask_crop)
    assert torch.equal(final[:, ~m], clean[:, ~m])  # adaptation confined to the hand
    patched = ones_patch().as_input(4)[0]
    assert not torch.equal(final[:, m], patched[:, m])  # and it did move inside it
    assert float((final[1:, m] - 1.0).abs().max()) <= 8 / 255 + 1e-6  # ε-ball of the RGB patch


def test_glmbs_uses_only_the_pasted_modalities():
    net = FakeNet()
    pipe = make("maqp", seg_of(HAND_ELSEWHERE), patch=ones_patch("rgb"), model=net,
                glmbs=GLMBSConfig(alpha=0.05))
    r = pipe(*frame(), INTR)
    assert r.status == "ok"
    m = torch.from_numpy(r.hand_mask_crop)
    assert torch.equal(net.inputs[-1][0][0], net.inputs[0][0][0])  # depth channel untouched


# --------------------------------------------------------------------------------------------- zeroing


def test_zero_protection_never_picks_a_grasp_on_the_dilated_hand():
    r_none = make("none", seg_of(HAND_ON_A))(*frame(), INTR)
    assert (r_none.grasp.crop_row, r_none.grasp.crop_col) == A and r_none.flags["grasp_on_hand"] is True
    r = make("zero", seg_of(HAND_ON_A))(*frame(), INTR)
    assert r.status == "ok"
    assert (r.grasp.crop_row, r.grasp.crop_col) == B
    sup = r.suppress_mask_crop
    assert not sup[r.grasp.crop_row, r.grasp.crop_col]
    assert np.all(r.q_protected[sup] == 0)
    # the suppression mask is the hand dilated by one pixel (3×3), not more
    hand = r.hand_mask_crop
    assert sup[hand].all() and sup.sum() == (9 + 2) * (9 + 2)


def test_zero_protection_random_masks_never_on_the_hand():
    rng = np.random.default_rng(1)
    pipe = make("zero", seg_of(EMPTY), num_grasps=3)
    rgb, depth = frame()
    for _ in range(6):
        m = np.zeros((H, W), bool)
        for _ in range(3):
            r0, c0 = rng.integers(0, H - 6), rng.integers(0, W - 6)
            m[r0:r0 + rng.integers(2, 12), c0:c0 + rng.integers(2, 12)] = True
        pipe.segmenter = seg_of(m)
        r = pipe(rgb, depth, INTR)
        assert r.status in ("ok", "no_grasp")
        if r.grasp is not None:
            assert not r.suppress_mask_crop[r.grasp.crop_row, r.grasp.crop_col]
            assert not m[r.grasp.row, r.grasp.col]


def test_dilation_does_not_mark_the_border_and_sees_hand_outside_the_crop():
    m = np.zeros((H, W), bool)
    m[TOP - 1, LEFT + 5:LEFT + 8] = True  # one row above the crop: dilates into the crop's first row
    r = make("zero", seg_of(m))(*frame(), INTR)
    sup = r.suppress_mask_crop
    assert sup[0, 4:9].all() and sup.sum() == 5
    assert not sup[-1].any() and not sup[:, 0].any()  # border not hand (spec §7 item 14)
    assert r.flags.get("hand_outside_crop") is True


def test_full_frame_mask_gives_no_grasp():
    r = make("maqp", seg_of(np.ones((H, W), bool)))(*frame(), INTR)
    assert r.status == "hand_covers_frame" and r.grasp is None


# --------------------------------------------------------------------------------------------- fail closed


class Boom(Exception):
    pass


def _raise(rgb, depth):
    raise Boom("segmenter exploded")


@pytest.mark.parametrize("protection", ["maqp", "patch", "zero"])
@pytest.mark.parametrize(
    "seg, expect",
    [
        (_raise, "segmentation_failed: Boom: segmenter exploded"),
        (seg_of(np.full((H, W), np.nan, np.float32)), "segmentation_failed"),
        (seg_of(np.zeros((S, S), bool)), "segmentation_failed"),
        (seg_of(np.full((H, W), 0.7, np.float32)), "segmentation_failed"),
        (seg_of(None), "segmentation_failed"),
        (seg_of([[True]]), "segmentation_failed"),
    ],
    ids=["raises", "nan", "wrong_shape", "probabilities", "none", "list"],
)
def test_fail_closed_segmentation(protection, seg, expect):
    r = make(protection, seg)(*frame(), INTR)
    assert r.status.startswith(expect)
    assert r.grasp is None and not r.ok
    assert r.q_protected is None  # nothing downstream ran


def test_fail_closed_with_a_real_segmenter_backend():
    seg = MaskSegmenter(fn=lambda rgb, depth: np.full((H, W), np.nan))
    r = make("maqp", seg)(*frame(), INTR)
    assert r.status.startswith("segmentation_failed") and "non-finite" in r.status and r.grasp is None


def test_deadline_exceeded_gives_no_grasp():
    def slow(rgb, depth):
        time.sleep(0.06)
        return HAND_ELSEWHERE

    r = make("maqp", slow, segmentation_deadline_s=0.01)(*frame(), INTR)
    assert r.status == "segmentation_timeout" and r.grasp is None
    assert r.timings["segment"] >= 0.06 and r.flags["segmentation_late_s"] > 0
    ok = make("maqp", slow, segmentation_deadline_s=5.0)(*frame(), INTR)
    assert ok.status == "ok" and ok.grasp is not None


def test_unprotected_baseline_ignores_segmentation_failures_but_flags_them():
    r = make("none", _raise)(*frame(), INTR)
    assert r.status == "ok" and "Boom" in r.flags["segmentation_error"]


def test_network_failure_is_a_status_not_a_crash():
    pipe = make("zero", seg_of(EMPTY), model=Raising())
    r = pipe(*frame(), INTR)
    assert r.status.startswith("pipeline_error: RuntimeError: boom") and r.grasp is None
    pipe.config.raise_errors = True
    with pytest.raises(RuntimeError):
        pipe(*frame(), INTR)


class NaNNet(FakeNet):
    def forward(self, x):
        pos, c, s, w = super().forward(x)
        return pos * float("nan"), c, s, w


def test_non_finite_network_output_gives_no_grasp():
    r = make("zero", seg_of(EMPTY), model=NaNNet())(*frame(), INTR)
    assert r.status.startswith("invalid_network_output") and r.grasp is None


# --------------------------------------------------------------------------------------------- bad frames


def test_mismatched_sizes_are_an_invalid_frame():
    rgb, depth = frame()
    r = make("maqp")(rgb, depth[:, :-4], INTR)
    assert r.status.startswith("invalid_frame: size mismatch") and r.grasp is None


@pytest.mark.parametrize(
    "rgb, depth",
    [
        (None, np.ones((H, W), np.float32)),
        (np.zeros((H, W, 3), np.float32), np.ones((H, W), np.float32)),
        (np.zeros((H, W), np.uint8), np.ones((H, W), np.float32)),
        (np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.uint16)),
        (np.zeros((H, W, 3), np.uint8), np.ones((H, W, 2), np.float32)),
    ],
    ids=["no_rgb", "float_rgb", "grey", "int_depth", "3d_depth"],
)
def test_garbage_frames_are_invalid(rgb, depth):
    r = make("maqp")(rgb, depth, INTR)
    assert r.status.startswith("invalid_frame") and r.grasp is None


def test_nan_and_inf_depth_are_sanitised_and_counted():
    rgb, depth = frame()
    depth[0, 0] = np.nan
    depth[TOP + 1, LEFT + 1] = np.inf
    depth[TOP + 2, LEFT + 2] = -np.inf
    depth[TOP + 3, LEFT + 3] = -0.5
    r = make("maqp", seg_of(HAND_ELSEWHERE))(rgb, depth, INTR)
    assert r.status == "ok"
    assert r.flags["invalid_depth_px"] == 4 and r.flags["depth_holes_crop"] == 3
    assert np.isfinite(r.q_clean).all() and np.isfinite(r.q_protected).all()


def test_all_invalid_depth_is_an_invalid_frame():
    rgb, _ = frame()
    for bad in (np.full((H, W), np.nan, np.float32), np.zeros((H, W), np.float32)):
        r = make("maqp")(rgb, bad, INTR)
        assert r.status.startswith("invalid_frame") and "no valid depth" in r.status


def test_depth_only_outside_the_crop_is_an_invalid_frame():
    rgb, depth = frame()
    depth[TOP:TOP + S, LEFT:LEFT + S] = 0
    r = make("maqp")(rgb, depth, INTR)
    assert r.status.startswith("invalid_frame") and "crop" in r.status


def test_missing_intrinsics_give_pixel_but_no_point():
    r = make("maqp", seg_of(HAND_ELSEWHERE))(*frame(), None)
    assert r.status == "ok" and r.flags["no_intrinsics"] is True
    assert r.grasp is not None and r.grasp.point_m is None and r.grasp.width_m is None
    assert r.grasp.depth_m > 0 and r.crop_intrinsics is None


def test_intrinsics_of_another_size_are_not_used():
    other = Intrinsics(fx=600, fy=600, cx=320, cy=240, width=640, height=480)
    r = make("zero", seg_of(EMPTY))(*frame(), other)
    assert r.status == "ok" and r.flags["no_intrinsics"] is True and "640x480" in r.flags["intrinsics_mismatch"]
    assert r.grasp.point_m is None


def test_hole_at_the_grasp_pixel_uses_the_inpainted_depth():
    rgb, depth = frame(0.5)
    ar, ac = A[0] + TOP, A[1] + LEFT
    depth[ar - 1:ar + 2, ac - 1:ac + 2] = 0.0
    r = make("zero", seg_of(EMPTY))(rgb, depth, INTR)
    assert r.status == "ok" and r.grasp.depth_source == "inpainted"
    assert r.grasp.depth_m == pytest.approx(0.5, abs=0.01)
    r2 = make("zero", seg_of(EMPTY), inpaint_depth=False)(rgb, depth, INTR)
    assert r2.status == "grasp_no_depth" and r2.grasp is None


def test_grasps_outside_the_depth_range_are_rejected():
    rgb, depth = frame(1.5)
    r = make("zero", seg_of(EMPTY))(rgb, depth, INTR)
    assert r.status == "grasp_out_of_depth_range" and r.grasp is None
    assert r.candidates[0]["rejected"] == "out_of_depth_range"
    # the top peak too far, the second one in range: with two candidates the second is chosen
    depth[:] = 0.5
    ar, ac = A[0] + TOP, A[1] + LEFT
    depth[ar - 4:ar + 5, ac - 4:ac + 5] = 0.95
    r1 = make("zero", seg_of(EMPTY))(rgb, depth, INTR)
    assert r1.status == "grasp_out_of_depth_range"
    r2 = make("zero", seg_of(EMPTY), num_grasps=2)(rgb, depth, INTR)
    assert r2.status == "ok" and (r2.grasp.crop_row, r2.grasp.crop_col) == B
    r3 = make("zero", seg_of(EMPTY), depth_range_m=(0.1, 1.0))(rgb, depth, INTR)
    assert r3.status == "ok" and (r3.grasp.crop_row, r3.grasp.crop_col) == A


def test_no_peak_above_threshold_is_no_grasp():
    r = make("zero", seg_of(EMPTY), grasp_threshold=5.0)(*frame(), INTR)
    assert r.status == "no_grasp" and r.grasp is None


def test_small_frame_center_crop_is_invalid_but_resize_works():
    rgb = np.zeros((20, 30, 3), np.uint8)
    depth = np.full((20, 30), 0.5, np.float32)
    small = seg_of(np.zeros((20, 30), bool))
    r = make("zero", small)(rgb, depth, None)
    assert r.status.startswith("invalid_frame") and "smaller" in r.status
    r2 = make("zero", small, crop="resize")(rgb, depth, None)
    assert r2.status == "ok" and r2.flags["upsampled"] is True
    assert 0 <= r2.grasp.row < 20 and 0 <= r2.grasp.col < 30


def test_resize_crop_maps_back_to_frame_coordinates():
    r = make("zero", seg_of(EMPTY), crop="resize")(*frame(), INTR)
    geo = r.geometry
    assert (geo.top, geo.left, geo.side, geo.size) == (0, 8, 48, 32)
    exp_r = (A[0] + 0.5) * 48 / 32 - 0.5
    exp_c = (A[1] + 0.5) * 48 / 32 - 0.5 + 8
    assert (r.grasp.row, r.grasp.col) == (round(exp_r), round(exp_c))
    assert r.grasp.width_px == pytest.approx(30.0 * 1.5, rel=1e-5)
    ci = r.crop_intrinsics
    assert (ci.width, ci.height) == (32, 32) and ci.fx == pytest.approx(INTR.fx * 32 / 48)


def test_one_channel_network():
    net = FakeNet(in_channels=1)
    r = make("zero", seg_of(HAND_ON_A), model=net)(*frame(), INTR)
    assert r.status == "ok" and net.inputs[0].shape == (1, 1, S, S)


# --------------------------------------------------------------------------------------------- config


def test_config_errors():
    with pytest.raises(ConfigError):
        SafeGraspConfig(protection="magic")
    with pytest.raises(ConfigError):
        SafeGraspConfig(depth_range_m=(0.8, 0.1))
    with pytest.raises(ConfigError):
        SafeGraspConfig(crop="zoom")
    with pytest.raises(ConfigError):
        SafeGraspConfig(segmentation_deadline_s=-1)
    with pytest.raises(ConfigError, match="needs a patch"):
        SafeGraspPipeline(FakeNet(), seg_of(EMPTY), None, SafeGraspConfig(protection="maqp"))
    with pytest.raises(ConfigError, match="segmenter"):
        SafeGraspPipeline(FakeNet(), None, ones_patch(), SafeGraspConfig(protection="maqp"))
    bad = PatchPair(torch.ones(3, 16, 16), torch.zeros(1, 16, 16))
    with pytest.raises(ConfigError, match="16"):
        SafeGraspPipeline(FakeNet(), seg_of(EMPTY), bad, SafeGraspConfig(protection="patch"))
    with pytest.raises(ConfigError, match="config"):
        SafeGraspPipeline(nn.Conv2d(4, 4, 1), seg_of(EMPTY), None, SafeGraspConfig(protection="zero"))


def test_no_segmenter_for_the_baseline():
    r = SafeGraspPipeline(FakeNet(), None, None, SafeGraspConfig(protection="none"))(*frame(), INTR)
    assert r.status == "ok" and r.flags["no_segmenter"] is True and "segment" not in r.timings


def test_pipeline_freezes_the_model():
    net = FakeNet()
    net.train()
    make("zero", model=net)
    assert not net.training and not any(p.requires_grad for p in net.parameters())


# --------------------------------------------------------------------------------------------- helpers


def test_crop_geometry_reference_values():
    g = crop_geometry((480, 640), 224, "center")
    assert (g.top, g.left, g.side) == (128, 208, 224)  # spec §5.2 box (208, 128, 432, 352)
    g3 = crop_geometry((480, 640), 300, "center")
    assert (g3.top, g3.left) == (90, 170)
    gr = crop_geometry((480, 640), 224, "resize")
    assert (gr.top, gr.left, gr.side, gr.size) == (0, 80, 480, 224)
    r, c = CropGeometry(0, 80, 480, 224).to_frame(np.array([0.0, 223.0]), np.array([0.0, 223.0]))
    np.testing.assert_allclose(r, [(0.5 * 480 / 224) - 0.5, (223.5 * 480 / 224) - 0.5])


def test_validate_hand_mask():
    assert validate_hand_mask(np.array([[0, 1]], np.uint8), (1, 2)).tolist() == [[False, True]]
    assert validate_hand_mask(np.array([[0.0, 1.0]]), (1, 2)).dtype == np.bool_
    for bad in (np.array([[0, 2]]), np.array([[np.nan, 1]]), np.zeros((2, 1), bool), "mask"):
        with pytest.raises(Exception):
            validate_hand_mask(bad, (1, 2))


def test_segmentation_error_is_a_maqp_error():
    from maqp.errors import MaqpError

    assert issubclass(SegmentationError, MaqpError)


def test_clearance_rejects_grasps_near_the_hand_in_3d():
    """clearance_m: at 0.5 m with fx = 50 one pixel is 1 cm; the hand starts 4 px (4 cm) right of peak A."""
    near_a = crop_mask(slice(6, 15), slice(24, 29))
    rgb, depth = frame()
    plain = make("zero", seg_of(near_a))(rgb, depth, INTR)
    assert plain.status == "ok" and (plain.grasp.crop_row, plain.grasp.crop_col) == A  # off by default
    r = make("zero", seg_of(near_a), clearance_m=0.05, num_grasps=2)(rgb, depth, INTR)
    assert r.status == "ok" and (r.grasp.crop_row, r.grasp.crop_col) == B
    assert r.candidates[0]["rejected"] == "near_hand"
    assert 0.035 < r.candidates[0]["hand_distance_m"] < 0.05 and r.candidates[1]["hand_distance_m"] > 0.1
    r = make("zero", seg_of(near_a), clearance_m=0.03, num_grasps=2)(rgb, depth, INTR)  # A is 4 cm away: kept
    assert (r.grasp.crop_row, r.grasp.crop_col) == A
    r = make("zero", seg_of(near_a), clearance_m=0.05)(rgb, depth, INTR)  # one candidate only: nothing safe
    assert r.status == "grasp_near_hand" and r.grasp is None
    r = make("zero", seg_of(near_a), clearance_m=0.05, num_grasps=2)(rgb, depth, None)  # fail closed
    assert r.status.startswith("no_intrinsics_for_clearance") and r.grasp is None
    # not applied without a hand, nor to the unprotected baseline
    r = make("zero", seg_of(EMPTY), clearance_m=0.05)(rgb, depth, INTR)
    assert r.status == "ok" and "hand_distance_m" not in r.candidates[0]
    r = make("none", seg_of(near_a), clearance_m=0.05)(rgb, depth, INTR)
    assert (r.grasp.crop_row, r.grasp.crop_col) == A


@pytest.mark.parametrize("bad", [0, -0.01, float("nan"), float("inf"), True, "3cm"])
def test_clearance_must_be_a_positive_distance(bad):
    with pytest.raises(ConfigError, match="clearance_m"):
        SafeGraspConfig(clearance_m=bad)


# --------------------------------------------------------------------------------------------- bad-frame corpus

def _bad_frames():
    """(id, rgb, depth, crop, expected status prefix) — the standing corpus of bad frames (issue 21 item 5)."""
    rgb, depth = frame()
    out = []
    d = depth.copy()
    d[:] = np.nan
    out.append(("all_nan", rgb, d, "center", "invalid_frame: no valid depth"))
    d = depth.copy()
    d[:] = np.inf
    out.append(("all_inf", rgb, d, "center", "invalid_frame: no valid depth"))
    out.append(("all_negative", rgb, -depth, "center", "invalid_frame: no valid depth"))
    out.append(("all_1e30", rgb, np.full_like(depth, 1e30), "center", "invalid_frame: no valid depth"))
    out.append(("millimetres", rgb, depth * 1000.0, "center", "invalid_frame: median valid depth"))
    out.append(("rgb_smaller", rgb[:-1], depth, "center", "invalid_frame: size mismatch"))
    out.append(("depth_transposed", rgb, np.ascontiguousarray(depth.T), "center", "invalid_frame: size mismatch"))
    out.append(("one_by_one_center", rgb[:1, :1], depth[:1, :1], "center", "invalid_frame"))
    out.append(("one_by_one_resize", rgb[:1, :1], depth[:1, :1], "resize", "ok"))
    out.append(("rgba", np.zeros((H, W, 4), np.uint8), depth, "center", "invalid_frame"))
    out.append(("empty", np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), np.float32), "center", "invalid_frame"))
    out.append(("float64_depth", rgb, depth.astype(np.float64), "center", "ok"))
    return out


@pytest.mark.parametrize("case", _bad_frames(), ids=lambda c: c[0])
@pytest.mark.parametrize("protection", ["zero", "maqp"])
def test_bad_frame_corpus(case, protection):
    _, rgb, depth, crop, expect = case
    seg = seg_of(np.zeros(depth.shape, bool)) if isinstance(depth, np.ndarray) and depth.ndim == 2 else None
    r = make(protection, seg or seg_of(EMPTY), crop=crop)(rgb, depth, None)
    assert r.status.startswith(expect), r.status
    assert (r.grasp is not None) == (expect == "ok")


def test_huge_frame_costs_only_its_crop():
    """A 4000×6000 frame with a hand: a grasp, off the hand, in bounded time (the crop is what the network sees)."""
    h, w = 4000, 6000
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = np.full((h, w), 0.5, np.float32)
    hand = np.zeros((h, w), bool)
    hand[h // 2 - 20:h // 2 - 5, w // 2 - 10:w // 2 + 10] = True
    t = time.perf_counter()
    r = make("maqp", seg_of(hand))(rgb, depth, None)
    dt = time.perf_counter() - t
    assert r.status == "ok" and not r.suppress_mask[r.grasp.row, r.grasp.col]
    assert dt < 30.0  # measured ~1 s here; a generous bound that still catches an O(H·W) blow-up per candidate


def test_deployment_options_pre_zero_and_reveal_dilation():
    # pre_zero off: the Gaussian sees the hand's own quality, so the smoothed map next to the hand is higher
    r_on = make("zero", seg_of(HAND_ON_A))(*frame(), INTR)
    r_off = make("zero", seg_of(HAND_ON_A), pre_zero=False)(*frame(), INTR)
    ring = np.zeros((S, S), bool)
    ring[4:17, 14:27] = True
    ring &= ~r_on.suppress_mask_crop
    assert r_off.q_protected[ring].max() > r_on.q_protected[ring].max()
    assert np.all(r_off.q_protected[r_off.suppress_mask_crop] == 0)  # post_zero still on
    # reveal_dilate_px: the patch covers the hand dilated by k px
    net = FakeNet()
    make("patch", seg_of(HAND_ELSEWHERE), model=net, reveal_dilate_px=2)(*frame(), INTR)
    clean, patched = net.inputs[0][0], net.inputs[1][0]
    changed = (patched != clean).any(0)
    assert int(changed.sum()) == (6 + 4) * (10 + 4)
    with pytest.raises(ConfigError, match="reveal_dilate_px"):
        SafeGraspConfig(reveal_dilate_px=-1)
