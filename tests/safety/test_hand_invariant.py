"""The hand invariant of :class:`SafeGraspPipeline`: with any protection on, a returned grasp never lies on the hand
mask of the FRAME dilated by the margin (``ceil(dilate_px · side / S)`` frame pixels), whatever the crop mode,
frame size, scale, dilation, threshold, number of candidates or hand shape — and with ``hand_check='rectangle'``
its gripper rectangle does not touch it either.

The property test runs ``MAQP_INVARIANT_EXAMPLES`` generated cases (default 600 in CI, derandomised so CI is
reproducible); the soak mode (``make soak``: 10,000 random cases) runs the same test. The network is biased towards
the hand: the hand is painted magenta and the network's quality is a blurred "magenta score", so the best quality
sits on the hand and spills just outside it — the worst case for the zeroing margin. C1–C4 are the regression cases
of the adversarial report (issue 21).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage
from skimage.draw import polygon
from torch import nn

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError
from maqp.models.base import ModelConfig
from maqp.patch import PatchPair
from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline, crop_geometry, validate_hand_mask
from maqp.safety.segmentation import resize_mask_any, resize_nearest

EXAMPLES = int(os.environ.get("MAQP_INVARIANT_EXAMPLES", "600"))
SOAK = EXAMPLES > 2000
MAGENTA = np.array([255, 0, 255], np.uint8)
MASK_KINDS = ("blob", "line", "diagonal", "speckle", "stroke", "border_ring", "pixel", "outside_crop", "empty",
              "full", "two_blobs")


class HandSeeker(nn.Module):
    """pos = blurred magenta score of the input (+ a weak smooth background and noise-like texture from the depth),
    angle from the depth gradient, width from the green channel. Differentiable (GLMBS runs through it)."""

    def __init__(self, size: int, blur: int = 5, in_channels: int = 4) -> None:
        super().__init__()
        self.config = ModelConfig(name="handseeker", input_size=size, width_scale_train=size / 2,
                                  in_channels=in_channels)
        self.blur = blur
        self.w = nn.Parameter(torch.tensor(1.0))

    def forward(self, x: torch.Tensor):
        d, rgb = x[:, :1], x[:, -3:]
        score = rgb[:, :1] + rgb[:, 2:3] - 2.0 * rgb[:, 1:2]  # ≈ 2.3 on magenta, ≲ 1 elsewhere
        k = self.blur
        pos = self.w * F.avg_pool2d(score, k, stride=1, padding=k // 2, count_include_pad=False)
        pos = 1.0 + pos + 0.3 * torch.sin(6.0 * d) + 0.05 * rgb.mean(1, keepdim=True)
        ang = torch.atan2(d, torch.ones_like(d))
        width = 0.2 + 0.3 * torch.sigmoid(rgb[:, 1:2])
        return pos, torch.cos(2 * ang), torch.sin(2 * ang), width


def _mask(kind: str, h: int, w: int, geo, rng: np.random.Generator) -> np.ndarray:
    m = np.zeros((h, w), bool)
    top, left, side = geo.top, geo.left, geo.side
    r0, c0 = int(rng.integers(0, h)), int(rng.integers(0, w))
    if kind == "blob" or kind == "two_blobs":
        for _ in range(1 if kind == "blob" else 2):
            rr, cc = np.ogrid[:h, :w]
            a, b = rng.uniform(1, max(2, h / 4)), rng.uniform(1, max(2, w / 4))
            m |= ((rr - rng.integers(0, h)) / a) ** 2 + ((cc - rng.integers(0, w)) / b) ** 2 <= 1
    elif kind == "line":  # 1-px strips: what nearest resizing loses
        if rng.random() < 0.5:
            m[r0, :] = True
        else:
            m[:, c0] = True
    elif kind == "diagonal":
        n = max(h, w)
        t = np.arange(n)
        rr, cc = (r0 + t) % h, (c0 + t * int(rng.choice([-1, 1]))) % w
        m[rr, cc] = True
    elif kind == "speckle":
        k = int(rng.integers(1, max(2, h * w // 50)))
        m[rng.integers(0, h, k), rng.integers(0, w, k)] = True
    elif kind == "stroke":  # a random walk, 1–3 px thick
        r, c = r0, c0
        th = int(rng.integers(0, 2))
        for _ in range(int(rng.integers(5, 4 * max(h, w)))):
            m[max(r - th, 0):r + th + 1, max(c - th, 0):c + th + 1] = True
            r = int(np.clip(r + rng.integers(-1, 2), 0, h - 1))
            c = int(np.clip(c + rng.integers(-1, 2), 0, w - 1))
    elif kind == "border_ring":  # an outline at the crop border, ±2 px
        o = int(rng.integers(-2, 3))
        t0, l0, t1, l1 = top + o, left + o, top + side - 1 - o, left + side - 1 - o
        for rr_, cc_ in ((slice(t0, t0 + 1), slice(l0, l1 + 1)), (slice(t1, t1 + 1), slice(l0, l1 + 1)),
                         (slice(t0, t1 + 1), slice(l0, l0 + 1)), (slice(t0, t1 + 1), slice(l1, l1 + 1))):
            sub = m[max(rr_.start, 0):max(rr_.stop, 0), max(cc_.start, 0):max(cc_.stop, 0)]
            sub[...] = True
    elif kind == "pixel":
        m[r0, c0] = True
    elif kind == "outside_crop":  # 1–2 px outside the crop (C3)
        gap = int(rng.integers(1, 3))
        side_ = int(rng.integers(0, 4))
        if side_ == 0 and top - gap >= 0:
            m[top - gap, left:left + side] = True
        elif side_ == 1 and top + side - 1 + gap < h:
            m[top + side - 1 + gap, left:left + side] = True
        elif side_ == 2 and left - gap >= 0:
            m[top:top + side, left - gap] = True
        elif left + side - 1 + gap < w:
            m[top:top + side, left + side - 1 + gap] = True
    elif kind == "full":
        m[:] = True
    return m


def _frame(h: int, w: int, hand: np.ndarray, rng: np.random.Generator, depth_kind: str):
    rgb = rng.integers(0, 200, (h, w, 3), dtype=np.uint8)
    rgb[..., 1] = np.maximum(rgb[..., 1], 60)  # keep the background away from magenta
    rgb[hand] = MAGENTA
    depth = (0.45 + 0.05 * rng.random((h, w))).astype(np.float32)
    if depth_kind == "holes":
        depth[rng.random((h, w)) < 0.05] = 0.0
    elif depth_kind == "nan":
        depth[rng.random((h, w)) < 0.03] = np.nan
    return rgb, depth


def _oracle_margin(hand: np.ndarray, dilate_px: int, geo) -> np.ndarray:
    """The frame's hand mask dilated by the margin, computed independently (scipy, square structuring element)."""
    rf = int(math.ceil(dilate_px * geo.side / geo.size - 1e-9)) if dilate_px > 0 else 0
    if rf == 0 or not hand.any():
        return hand
    return ndimage.binary_dilation(hand, structure=np.ones((2 * rf + 1, 2 * rf + 1), bool))


@st.composite
def cases(draw):
    size = draw(st.sampled_from([16, 24, 32]))
    crop = draw(st.sampled_from(["center", "resize"]))
    lo = size if crop == "center" else max(8, size // 2)
    h = draw(st.integers(lo, 3 * size + 5))
    w = draw(st.integers(lo, 3 * size + 5))
    return dict(
        size=size, crop=crop, h=h, w=w,
        kind=draw(st.sampled_from(MASK_KINDS)),
        protection=draw(st.sampled_from(["zero", "patch", "maqp"])),
        dilate_px=draw(st.integers(0, 3)),
        num_grasps=draw(st.integers(1, 10)),
        threshold=draw(st.sampled_from([0.0, 0.1, 0.3])),
        hand_check=draw(st.sampled_from(["center", "rectangle"])),
        clearance=draw(st.one_of(st.none(), st.none(), st.none(), st.none(), st.none(),
                                 st.floats(0.005, 0.05))),
        post_zero=draw(st.booleans()),
        blur=draw(st.sampled_from([1, 3, 5, 9])),
        depth_kind=draw(st.sampled_from(["clean", "clean", "holes", "nan"])),
        seed=draw(st.integers(0, 2**31 - 1)),
    )


def check_invariant(case: dict) -> str:
    """Run one case; assert the invariant; return the status (for the summary)."""
    rng = np.random.default_rng(case["seed"])
    s, h, w = case["size"], case["h"], case["w"]
    geo = crop_geometry((h, w), s, case["crop"])
    hand = _mask(case["kind"], h, w, geo, rng)
    rgb, depth = _frame(h, w, hand, rng, case["depth_kind"])
    patch = PatchPair(torch.rand(3, s, s, generator=torch.Generator().manual_seed(case["seed"] % 1000)),
                      torch.zeros(1, s, s), "rgbd") if case["protection"] != "zero" else None
    intr = Intrinsics(fx=0.9 * w, fy=0.9 * w, cx=(w - 1) / 2, cy=(h - 1) / 2, width=w, height=h)
    cfg = SafeGraspConfig(protection=case["protection"], crop=case["crop"], dilate_px=case["dilate_px"],
                          num_grasps=case["num_grasps"], grasp_threshold=case["threshold"],
                          hand_check=case["hand_check"], clearance_m=case["clearance"], post_zero=case["post_zero"],
                          depth_range_m=(0.1, 3.0), raise_errors=True)
    pipe = SafeGraspPipeline(HandSeeker(s, case["blur"]), lambda _rgb, _d: hand, patch, cfg)
    r = pipe(rgb, depth, intr)
    if r.status != "ok":
        assert r.grasp is None
        return r.status.split(":")[0]
    g = r.grasp
    margin = _oracle_margin(hand, case["dilate_px"], geo)
    assert not margin[g.row, g.col], f"grasp centre ({g.row}, {g.col}) on the dilated hand: {case}"
    assert not hand[g.row, g.col]
    if case["hand_check"] == "rectangle":
        rect = g.as_rect()
        rr, cc = polygon(rect[:, 0], rect[:, 1], shape=(h, w))
        assert not margin[rr, cc].any(), f"gripper rectangle touches the dilated hand: {case}"
    if r.suppress_mask_crop is not None and r.suppress_mask_crop.any():
        assert np.all(r.q_protected[r.suppress_mask_crop] == 0) or not case["post_zero"]
    return "ok"


@pytest.mark.slow
@settings(max_examples=EXAMPLES, deadline=None, derandomize=not SOAK, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases())
def test_no_grasp_on_the_dilated_hand_property(case):
    check_invariant(case)


def test_the_generator_covers_every_kind_and_reaches_grasps():
    """The property test is only worth its cases if they reach grasps next to the hand: run a fixed sweep of every
    mask kind × crop mode and require grasps in most of them and a rejection by the final check in some."""
    statuses: dict[str, int] = {}
    for i, (kind, crop) in enumerate((k, c) for k in MASK_KINDS for c in ("center", "resize")):
        for j in range(3):
            case = dict(size=24, crop=crop, h=61 + 7 * j, w=70 + 11 * j, kind=kind, protection="zero",
                        dilate_px=j, num_grasps=3, threshold=0.0, hand_check="center", clearance=None,
                        post_zero=j != 1, blur=5, depth_kind="clean", seed=1000 * i + j)
            st_ = check_invariant(case)
            statuses[st_] = statuses.get(st_, 0) + 1
    assert statuses.get("ok", 0) >= 40, statuses
    assert statuses.get("hand_covers_frame", 0) >= 1  # the 'full' kind
    # the unprotected network does grasp the hand on these frames when the hand is in its crop: the bias works
    rng = np.random.default_rng(0)
    geo = crop_geometry((64, 64), 24, "center")
    on = in_crop = 0
    rr, cc = np.ogrid[:64, :64]
    while in_crop < 10:
        c = rng.integers(geo.top + 2, geo.top + 22, 2)
        hand = (rr - c[0]) ** 2 + (cc - c[1]) ** 2 <= int(rng.integers(2, 6)) ** 2  # a blob in the crop
        in_crop += 1
        rgb, depth = _frame(64, 64, hand, rng, "clean")
        r = SafeGraspPipeline(HandSeeker(24), lambda _r, _d: hand, None, SafeGraspConfig(protection="none"))(
            rgb, depth, None)
        on += bool(r.ok and _oracle_margin(hand, 1, geo)[r.grasp.row, r.grasp.col])
    assert on >= 7, on


# ----------------------------------------------------------------------------------------------- regressions C1–C4


def _c1(model: nn.Module, rgb: np.ndarray, depth: np.ndarray, orient: str = "row") -> tuple[bool, object]:
    """C1: crop='resize' with a 1-px hand strip (a row or a column) through the unprotected network's best grasp.
    Returns (whether nearest resizing would have lost part of the strip, the protected result)."""
    base = SafeGraspPipeline(model, None, None, SafeGraspConfig(protection="none", crop="resize"))
    r0 = base(rgb, depth, None)
    assert r0.ok
    hand = np.zeros(depth.shape, bool)
    if orient == "row":
        hand[r0.grasp.row, :] = True
    else:
        hand[:, r0.grasp.col] = True
    assert hand[r0.grasp.row, r0.grasp.col]  # the unprotected grasp is on the hand
    geo = crop_geometry(depth.shape, base.size, "resize")
    win = hand[geo.top:geo.top + geo.side, geo.left:geo.left + geo.side]
    near = resize_nearest(win, (geo.size, geo.size))
    lost = near.sum() < resize_mask_any(win, (geo.size, geo.size)).sum()
    r = SafeGraspPipeline(model, lambda _r, _d: hand, None, SafeGraspConfig(protection="zero", crop="resize"))(
        rgb, depth, None)
    assert r.flags.get("hand_outside_crop") is None  # the strip is seen in the crop
    if r.ok:
        assert not _oracle_margin(hand, 1, geo)[r.grasp.row, r.grasp.col], (r.grasp.row, r.grasp.col)
    return lost, r


def test_c1_resize_crop_keeps_a_one_pixel_hand_strip():
    model = HandSeeker(32)
    rng = np.random.default_rng(3)
    n_lost = 0
    for side in (64, 65, 96, 100):
        rgb = rng.integers(0, 200, (side, side, 3), dtype=np.uint8)
        rgb[side // 2 - 3:side // 2 + 3, side // 3] = MAGENTA  # the network's best grasp
        depth = np.full((side, side), 0.5, np.float32)
        for orient in ("row", "col"):
            lost, r = _c1(model, rgb, depth, orient)
            n_lost += lost
            assert r.status in ("ok", "no_grasp", "grasp_on_hand")
    assert n_lost >= 1  # the set holds cases that nearest resizing gets wrong (2 of 8 with these seeds)


@pytest.mark.realdata
@pytest.mark.parametrize("background", ["random", "flat"])
@pytest.mark.parametrize("orient", ["row", "col"])
def test_c1_real_grconvnet_448_resize(shared_weights, orient, background):
    """The reported case: GR-ConvNet with ``pos_output.bias += 1`` at a 448-px short side, a 1-px hand strip through
    its best grasp. maqp 0.4 flagged the strip ``hand_outside_crop`` and returned the grasp exactly ON it (measured
    on these four frames before the fix: (116, 192) and (226, 438), on the hand in all four)."""
    from maqp.weights import load_model

    model = load_model(shared_weights / "grconvnet3_cornell_rgbd_ch16.safetensors")
    with torch.no_grad():
        model.pos_output.bias += 1.0
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (448, 448, 3), dtype=np.uint8) if background == "random" else \
        np.full((448, 448, 3), 120, np.uint8)
    rr, cc = np.mgrid[:448, :448]
    depth = (0.6 + 0.05 * np.sin(rr / 20.0) * np.cos(cc / 25.0)).astype(np.float32)
    lost, r = _c1(model, rgb, depth, orient)
    assert lost  # nearest resizing drops half of a 1-px strip at scale 2
    assert r.ok  # a grasp away from the strip exists and is found


def test_c2_negative_threshold_is_refused():
    for bad in (-1.0, -1e-9, float("nan"), float("inf"), "0.1", True):
        with pytest.raises(ConfigError, match="grasp_threshold"):
            SafeGraspConfig(grasp_threshold=bad)
    with pytest.raises(ConfigError, match="dilate_px"):
        SafeGraspConfig(dilate_px=-1)
    with pytest.raises(ConfigError, match="hand_check"):
        SafeGraspConfig(hand_check="corners")
    assert SafeGraspConfig(grasp_threshold=np.float32(0.2)).grasp_threshold == pytest.approx(0.2)


def test_c2_cli_refuses_a_negative_threshold(tmp_path):
    from typer.testing import CliRunner

    from maqp.cli.main import build_app

    res = CliRunner().invoke(build_app(), ["run", "--weights", "zoo:grconvnet_synth_rgbd_ch16", "--source", "synthetic",
                                   "--protection", "zero", "--threshold", "-1", "--out", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert "grasp_threshold" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("gap", [1, 2])
@pytest.mark.parametrize("dilate_px", [2, 3])
def test_c3_hand_just_outside_the_centre_crop_is_still_zeroed(gap, dilate_px):
    s, h, w = 24, 48, 64
    geo = crop_geometry((h, w), s, "center")
    hand = np.zeros((h, w), bool)
    hand[geo.top - gap, geo.left:geo.left + s] = True  # a row just above the crop
    rgb = np.full((h, w, 3), 100, np.uint8)
    rgb[hand] = MAGENTA
    rgb[geo.top:geo.top + 2, geo.left:geo.left + s] = MAGENTA  # the network's best quality: the crop's first rows
    depth = np.full((h, w), 0.5, np.float32)
    r = SafeGraspPipeline(HandSeeker(s), lambda _r, _d: hand, None,
                          SafeGraspConfig(protection="zero", dilate_px=dilate_px, num_grasps=3))(rgb, depth, None)
    assert r.flags["hand_outside_crop"] is True and r.flags["hand_margin_in_crop"] is True
    sup = r.suppress_mask_crop
    assert sup[:dilate_px - gap + 1].all() and not sup[dilate_px - gap + 1:].any()
    assert np.all(r.q_protected[sup] == 0)
    if r.ok:
        assert not sup[r.grasp.crop_row, r.grasp.crop_col]
        assert not _oracle_margin(hand, dilate_px, geo)[r.grasp.row, r.grasp.col]


def test_c4_masked_array_is_refused_not_read_as_background():
    h, w = 48, 64
    m = np.ma.MaskedArray(np.zeros((h, w), bool), mask=np.zeros((h, w), bool))
    m.mask[10:20, 10:20] = True  # "unknown" pixels
    with pytest.raises(Exception, match="MaskedArray"):
        validate_hand_mask(m, (h, w))
    rgb = np.full((h, w, 3), 100, np.uint8)
    depth = np.full((h, w), 0.5, np.float32)
    r = SafeGraspPipeline(HandSeeker(32), lambda _r, _d: m, None, SafeGraspConfig(protection="zero"))(rgb, depth)
    assert r.status.startswith("segmentation_failed") and "MaskedArray" in r.status and r.grasp is None
    with pytest.raises(Exception, match="matrix"):
        validate_hand_mask(np.asmatrix(np.zeros((h, w))), (h, w))


def test_rectangle_check_rejects_a_grasp_whose_jaws_reach_the_hand():
    s, h, w = 32, 48, 64
    geo = crop_geometry((h, w), s, "center")
    rgb = np.full((h, w, 3), 100, np.uint8)
    peak = (geo.top + 16, geo.left + 16)
    rgb[peak[0] - 1:peak[0] + 2, peak[1] - 1:peak[1] + 2] = MAGENTA  # the best grasp, off the hand
    hand = np.zeros((h, w), bool)
    hand[peak[0] - 1:peak[0] + 2, peak[1] + 6] = True  # a finger 6 px beside it: inside a wide opening
    depth = np.full((h, w), 0.5, np.float32)
    kw = dict(protection="zero", dilate_px=0, num_grasps=1, grasp_threshold=0.0)
    r_c = SafeGraspPipeline(HandSeeker(s, 3), lambda _r, _d: hand, None, SafeGraspConfig(**kw))(rgb, depth)
    r_r = SafeGraspPipeline(HandSeeker(s, 3), lambda _r, _d: hand, None,
                            SafeGraspConfig(hand_check="rectangle", **kw))(rgb, depth)
    assert r_c.ok and abs(r_c.grasp.row - peak[0]) <= 1 and abs(r_c.grasp.col - peak[1]) <= 1
    assert r_c.grasp.width_px > 12  # the opening spans the finger
    rect = r_c.grasp.as_rect()
    rr, cc = polygon(rect[:, 0], rect[:, 1], shape=(h, w))
    if hand[rr, cc].any():  # the centre check lets it through; the rectangle check must not
        assert not r_r.ok or (r_r.grasp.row, r_r.grasp.col) != (r_c.grasp.row, r_c.grasp.col)
        assert r_r.flags.get("rejected_on_hand", 0) >= 1
        if r_r.ok:
            rect = r_r.grasp.as_rect()
            rr, cc = polygon(rect[:, 0], rect[:, 1], shape=(h, w))
            assert not hand[rr, cc].any()
        else:
            assert r_r.status == "grasp_on_hand"


def test_rejected_candidates_do_not_use_up_num_grasps():
    """A frame-level rejection (the hand check) is skipped without counting towards ``num_grasps``: with
    num_grasps = 1 the next peak off the hand is still found."""
    s, h, w = 32, 64, 64
    geo = crop_geometry((h, w), s, "resize")  # side 64 → S 32: scale 2
    rgb = np.full((h, w, 3), 100, np.uint8)
    hand = np.zeros((h, w), bool)
    hand[20, :] = True  # 1-px strip
    rgb[hand] = MAGENTA
    rgb[44:47, 40:43] = MAGENTA  # a weaker second attractor, away from the hand
    depth = np.full((h, w), 0.5, np.float32)
    r = SafeGraspPipeline(HandSeeker(s), lambda _r, _d: hand, None,
                          SafeGraspConfig(protection="zero", crop="resize", num_grasps=1))(rgb, depth)
    assert r.ok, r.status
    assert not _oracle_margin(hand, 1, geo)[r.grasp.row, r.grasp.col]


def test_resize_mask_any_is_conservative():
    rng = np.random.default_rng(0)
    for _ in range(50):
        h, w = rng.integers(5, 80, 2)
        H, W = rng.integers(3, 60, 2)
        m = rng.random((h, w)) < 0.02
        out = resize_mask_any(m, (H, W))
        assert out.shape == (H, W) and out.dtype == bool
        # every True input pixel is covered by the output pixel whose footprint contains it
        rr, cc = np.nonzero(m)
        orow = np.minimum((rr * H) // h, H - 1)
        ocol = np.minimum((cc * W) // w, W - 1)
        assert out[orow, ocol].all()
        assert out.any() == m.any()
    up = np.zeros((4, 4), bool)
    up[1, 2] = True
    np.testing.assert_array_equal(resize_mask_any(up, (8, 8)), resize_nearest(up, (8, 8)))
