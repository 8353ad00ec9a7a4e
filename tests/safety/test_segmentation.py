"""maqp.safety.segmentation: shared post-processing, fail-closed validation, classical / mask / none backends,
landmark rasterisation, registry, and the classical backend on the real hand photos."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from maqp.errors import ConfigError, MaqpError
from maqp.safety.segmentation import (
    ClassicalSegmenter,
    EmptySegmenter,
    HandSegmenter,
    HandShapeConfig,
    MaskSegmenter,
    SegmentationConfigError,
    SegmentationDependencyError,
    SegmentationError,
    SegmentationPostprocess,
    create_segmenter,
    dilate_disk,
    disk,
    fill_holes,
    landmarks_to_mask,
    list_segmenters,
    mask_iou,
    remove_small_components,
    resize_nearest,
    skin_mask,
)
from maqp.safety.segmentation.base import erode_disk
from maqp.safety.segmentation.classical import SKIN_RULES, depth_foreground, fit_table_plane

SKIN = (224, 172, 140)  # Cr 156.6, Cb 103.2; H 22.9 deg, S 0.375; passes every rule in SKIN_RULES


class _Raw(HandSegmenter):
    """Test backend returning whatever it was given (or raising it)."""

    name = "raw"

    def __init__(self, out, postprocess=None):
        super().__init__(postprocess)
        self.out = out

    def _predict(self, rgb, depth, key):
        if isinstance(self.out, Exception):
            raise self.out
        return self.out


def _frame(h=48, w=64):
    return np.full((h, w, 3), 128, dtype=np.uint8)


def _table_with_blob(h=120, w=160, seed=0):
    """Grey table with mild noise and a skin-coloured ellipse; returns (rgb, gt)."""
    rng = np.random.default_rng(seed)
    rgb = np.clip(rng.normal(128, 6, size=(h, w, 3)), 0, 255).astype(np.uint8)
    yy, xx = np.mgrid[:h, :w]
    gt = ((yy - h * 0.55) / (h * 0.22)) ** 2 + ((xx - w * 0.45) / (w * 0.15)) ** 2 <= 1
    skin = np.clip(np.array(SKIN)[None, None] + rng.normal(0, 4, size=(h, w, 3)), 0, 255).astype(np.uint8)
    rgb[gt] = skin[gt]
    return rgb, gt


def _plane_depth(h=120, w=160, coef=(2e-4, 8e-4, 1.6)):
    """Inverse-depth plane 1/z = a*u + b*v + c (a tilted table seen obliquely), float32 metres."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    return (1.0 / (coef[0] * xx + coef[1] * yy + coef[2])).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------------
# shared post-processing


def test_resize_nearest_keeps_labels_and_dtype():
    rng = np.random.default_rng(1)
    lab = rng.integers(0, 3, size=(37, 23)).astype(np.int64)
    out = resize_nearest(lab, (100, 61))
    assert out.shape == (100, 61) and out.dtype == lab.dtype
    assert set(np.unique(out)) <= set(np.unique(lab))
    m = rng.random((13, 17)) > 0.5
    up = resize_nearest(m, (39, 51))  # integer factor 3: nearest = block repetition
    assert up.dtype == np.bool_
    np.testing.assert_array_equal(up, np.kron(m, np.ones((3, 3), dtype=bool)))
    down = resize_nearest(up, (13, 17))
    np.testing.assert_array_equal(down, m)


def test_postprocess_nearest_resize_keeps_mask_binary():
    probs = np.zeros((30, 30), dtype=np.float32)
    probs[10:20, 5:15] = 0.9
    out = SegmentationPostprocess().apply(probs, (91, 47))
    assert out.dtype == np.bool_ and out.shape == (91, 47) and out.flags.c_contiguous
    assert 0 < out.sum() < out.size


def test_fill_holes_matches_scipy_and_fills_ring():
    rng = np.random.default_rng(2)
    for i in range(12):
        m = rng.random((50, 70)) < (0.05 if i % 2 else 0.45)
        if i % 3 == 0:
            m = ndimage.binary_dilation(m)
        np.testing.assert_array_equal(fill_holes(m), ndimage.binary_fill_holes(m))
    yy, xx = np.mgrid[:41, :41]
    r2 = (yy - 20) ** 2 + (xx - 20) ** 2
    ring = (r2 <= 15 ** 2) & (r2 >= 8 ** 2)
    filled = SegmentationPostprocess().apply(ring, ring.shape)
    np.testing.assert_array_equal(filled, r2 <= 15 ** 2)
    assert not SegmentationPostprocess(fill_holes=False).apply(ring, ring.shape)[20, 20]


@pytest.mark.parametrize("radius", [1, 2.5, 3, 5, 9.7])
def test_dilation_radius_is_a_disk(radius):
    m = np.zeros((41, 41), dtype=bool)
    m[20, 20] = True
    out = SegmentationPostprocess(dilate_px=radius, fill_holes=False).apply(m, m.shape)
    r = int(np.floor(radius))
    expected = np.zeros_like(m)
    expected[20 - r:21 + r, 20 - r:21 + r] = disk(radius)
    np.testing.assert_array_equal(out, expected)
    # the farthest marked pixel lies within the radius, and every pixel within it is marked
    yy, xx = np.nonzero(out)
    dist = np.hypot(yy - 20, xx - 20)
    assert dist.max() <= radius and np.count_nonzero(out) == np.count_nonzero(disk(radius))


def test_dilation_matches_scipy_and_leaves_border_alone():
    rng = np.random.default_rng(3)
    for radius in (1.5, 4, 6.2):
        m = rng.random((40, 60)) < 0.02
        np.testing.assert_array_equal(dilate_disk(m, radius), ndimage.binary_dilation(m, structure=disk(radius)))
    m = np.zeros((30, 30), dtype=bool)
    m[15, 15] = True
    out = dilate_disk(m, 3)
    assert not out[0].any() and not out[-1].any() and not out[:, 0].any() and not out[:, -1].any()


def test_erosion_matches_scipy_with_foreground_border():
    rng = np.random.default_rng(4)
    for radius in (1, 2.5, 5):
        m = ndimage.binary_dilation(rng.random((40, 50)) < 0.2, iterations=2)
        np.testing.assert_array_equal(erode_disk(m, radius),
                                      ndimage.binary_erosion(m, structure=disk(radius), border_value=1))


def test_min_area_filter():
    m = np.zeros((60, 60), dtype=bool)
    m[2:4, 2:5] = True  # 6 px
    m[20:30, 20:30] = True  # 100 px
    m[50, 50] = True  # 1 px
    out = SegmentationPostprocess(min_area_px=10).apply(m, m.shape)
    np.testing.assert_array_equal(out, m & (np.arange(60)[:, None] >= 20) & (np.arange(60)[:, None] < 30))
    assert remove_small_components(m, 7).sum() == 100
    assert remove_small_components(m, 6).sum() == 106
    # fraction of the frame: 100 / 3600 = 2.8 % survives a 2 % limit, not a 3 % one
    assert SegmentationPostprocess(min_area_fraction=0.02).apply(m, m.shape).sum() == 100
    assert SegmentationPostprocess(min_area_fraction=0.03).apply(m, m.shape).sum() == 0


def test_threshold_and_label_selection():
    p = np.array([[0.49, 0.5], [0.51, 1.0]], dtype=np.float32)
    np.testing.assert_array_equal(SegmentationPostprocess(fill_holes=False).apply(p, (2, 2)),
                                  [[False, True], [True, True]])
    np.testing.assert_array_equal(SegmentationPostprocess(threshold=0.8, fill_holes=False).apply(p, (2, 2)),
                                  [[False, False], [False, True]])
    lab = np.array([[0, 1], [2, 3]], dtype=np.uint8)
    np.testing.assert_array_equal(SegmentationPostprocess(fill_holes=False).apply(lab, (2, 2)),
                                  [[False, True], [False, False]])
    np.testing.assert_array_equal(SegmentationPostprocess(hand_labels=(1, 2), fill_holes=False).apply(lab, (2, 2)),
                                  [[False, True], [True, False]])


def test_postprocess_config_errors():
    for bad in ({"threshold": 0.0}, {"threshold": 1.5}, {"hand_labels": ()}, {"min_area_px": -1},
                {"dilate_px": -2}, {"min_area_fraction": 1.0}):
        with pytest.raises(SegmentationConfigError):
            SegmentationPostprocess(**bad)


# ---------------------------------------------------------------------------------------------------------------
# fail closed: garbage is detected, never returned


@pytest.mark.parametrize("garbage, words", [
    (np.full((48, 64), np.nan, dtype=np.float32), "non-finite"),
    (np.where(np.eye(48, 64) > 0, np.inf, 0.2).astype(np.float32), "non-finite"),
    (np.full((48, 64), 3.0, dtype=np.float32), "outside [0, 1]"),
    (np.full((48, 64), -0.5), "outside [0, 1]"),
    (np.zeros((48, 64, 3), dtype=bool), "2-D"),
    (np.zeros((1, 48, 64), dtype=np.float32), "2-D"),
    (np.zeros((64, 48), dtype=bool), "transpose"),
    (np.zeros((0, 64), dtype=bool), "empty"),
    (np.zeros((48, 64), dtype=object), "dtype"),
    (np.zeros((48, 64), dtype=np.complex64), "dtype"),
    (None, "None"),
    ([[0, 1], [1, 0]], "numpy array"),
])
def test_garbage_output_raises(garbage, words):
    seg = _Raw(garbage)
    with pytest.raises(SegmentationError, match=None) as ei:
        seg.segment(_frame())
    assert words in str(ei.value)
    assert isinstance(ei.value, MaqpError)


def test_backend_exception_becomes_segmentation_error():
    seg = _Raw(RuntimeError("model exploded"))
    with pytest.raises(SegmentationError, match="model exploded") as ei:
        seg.segment(_frame())
    assert isinstance(ei.value.__cause__, RuntimeError)


@pytest.mark.parametrize("rgb, depth, words", [
    (np.zeros((48, 64), dtype=np.uint8), None, "H×W×3"),
    (np.zeros((48, 64, 4), dtype=np.uint8), None, "H×W×3"),
    (np.zeros((48, 64, 3), dtype=np.float32), None, "uint8"),
    ("not an image", None, "numpy array"),
    (np.zeros((48, 64, 3), dtype=np.uint8), np.zeros((48, 63), dtype=np.float32), "depth has shape"),
    (np.zeros((48, 64, 3), dtype=np.uint8), np.zeros((48, 64), dtype=np.uint16), "depth_scale"),
    (np.zeros((48, 64, 3), dtype=np.uint8), [[0.5]], "depth must be a numpy array"),
])
def test_bad_frame_raises(rgb, depth, words):
    with pytest.raises(SegmentationError) as ei:
        EmptySegmenter().segment(rgb, depth)
    assert words in str(ei.value)


def test_output_is_bool_frame_sized_for_any_raw_resolution():
    for raw in (np.ones((7, 9), dtype=bool), np.full((200, 300), 0.7), np.ones((5, 5), dtype=np.int32)):
        out = _Raw(raw).segment(_frame(48, 64))
        assert out.shape == (48, 64) and out.dtype == np.bool_ and out.all()


# ---------------------------------------------------------------------------------------------------------------
# classical backend


@pytest.mark.parametrize("rule", SKIN_RULES)
def test_classical_skin_blob_on_grey_table(rule):
    rgb, gt = _table_with_blob()
    mask = ClassicalSegmenter(rule=rule).segment(rgb)
    assert mask_iou(mask, gt) > 0.8


def test_skin_rules_reject_grey_and_blue():
    grey = np.full((4, 4, 3), 128, dtype=np.uint8)
    blue = np.zeros((4, 4, 3), dtype=np.uint8)
    blue[..., 2] = 200
    skin = np.broadcast_to(np.array(SKIN, dtype=np.uint8), (4, 4, 3)).copy()
    for rule in SKIN_RULES:
        assert not skin_mask(grey, rule).any() and not skin_mask(blue, rule).any()
        assert skin_mask(skin, rule).all()
    with pytest.raises(SegmentationConfigError):
        skin_mask(grey, "lab")


def test_fit_table_plane_recovers_inverse_depth_plane():
    coef = (2e-4, 8e-4, 1.6)
    depth = _plane_depth(coef=coef)
    rng = np.random.default_rng(5)
    depth = depth + rng.normal(0, 0.001, size=depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0  # missing readings
    depth[40:70, 60:100] -= 0.06  # a box 6 cm above the table: outliers for the fit
    plane = fit_table_plane(depth, seed=0)
    assert plane is not None
    yy, xx = np.mgrid[:120, :160]
    z_fit = 1.0 / (plane[0] * xx + plane[1] * yy + plane[2])
    z_true = 1.0 / (coef[0] * xx + coef[1] * yy + coef[2])
    assert np.abs(z_fit - z_true).max() < 0.003
    fg = depth_foreground(depth, plane, margin_m=0.015, unknown_is_foreground=False)
    box = np.zeros(depth.shape, dtype=bool)
    box[40:70, 60:100] = True
    assert mask_iou(fg, box & (depth > 0)) > 0.95
    assert fit_table_plane(np.zeros((10, 10), dtype=np.float32)) is None


def test_classical_depth_cue_removes_skin_coloured_table():
    """A skin-toned (wooden) table: colour alone marks everything; the depth gate keeps the raised 'hand'."""
    h, w = 120, 160
    rng = np.random.default_rng(6)
    rgb = np.clip(np.array(SKIN)[None, None] + rng.normal(0, 4, size=(h, w, 3)), 0, 255).astype(np.uint8)
    depth = _plane_depth(h, w) + rng.normal(0, 0.001, size=(h, w)).astype(np.float32)
    hand = np.zeros((h, w), dtype=bool)
    hand[30:80, 50:110] = True
    depth[hand] -= 0.04
    depth[rng.random((h, w)) < 0.05] = np.nan
    colour_only = ClassicalSegmenter().segment(rgb)
    assert colour_only.mean() > 0.9
    gated = ClassicalSegmenter().segment(rgb, depth)
    assert mask_iou(gated, hand) > 0.9
    depth_only = ClassicalSegmenter(use_colour=False, unknown_depth_is_foreground=False).segment(rgb, depth)
    assert mask_iou(depth_only, hand) > 0.9
    ignored = ClassicalSegmenter(use_depth=False).segment(rgb, depth)
    np.testing.assert_array_equal(ignored, colour_only)


def test_classical_config_errors_and_depth_only_without_depth():
    with pytest.raises(SegmentationConfigError):
        ClassicalSegmenter(rule="nope")
    with pytest.raises(SegmentationConfigError):
        ClassicalSegmenter(use_colour=False, use_depth=False)
    with pytest.raises(SegmentationConfigError, match="unknown option"):
        ClassicalSegmenter(colour_space="lab")
    with pytest.raises(SegmentationError, match="needs a depth map"):
        ClassicalSegmenter(use_colour=False).segment(_frame())


def test_classical_is_deterministic_and_downscales_large_frames():
    rgb, gt = _table_with_blob(720, 1280, seed=7)
    seg = ClassicalSegmenter()
    a, b = seg.segment(rgb), seg.segment(rgb)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (720, 1280) and mask_iou(a, gt) > 0.8


# ---------------------------------------------------------------------------------------------------------------
# mask / none backends


def test_mask_backend_array_and_callable():
    small = np.zeros((12, 16), dtype=np.uint8)
    small[3:9, 4:12] = 1
    seg = MaskSegmenter(array=small)
    out = seg.segment(_frame(48, 64))
    expected = np.zeros((48, 64), dtype=bool)
    expected[12:36, 16:48] = True
    np.testing.assert_array_equal(out, expected)
    calls = []

    def fn(rgb, depth):
        calls.append(depth is None)
        return rgb[..., 0] > 200

    frame = _frame()
    frame[5:10, 5:10, 0] = 255
    out = MaskSegmenter(fn=fn).segment(frame)
    assert out.sum() == 25 and calls == [True]
    with pytest.raises(SegmentationError, match="non-finite"):
        MaskSegmenter(array=np.full((4, 4), np.nan))
    with pytest.raises(SegmentationConfigError, match="exactly one"):
        MaskSegmenter(array=small, fn=fn)
    with pytest.raises(SegmentationConfigError, match="exactly one"):
        MaskSegmenter()
    with pytest.raises(SegmentationError, match="transpose"):
        MaskSegmenter(fn=lambda rgb, depth: np.zeros((64, 48), dtype=bool)).segment(_frame(48, 64))


def test_mask_backend_folder(tmp_path: Path):
    rng = np.random.default_rng(8)
    masks = {}
    for stem in ("01", "02", "10"):
        m = np.zeros((24, 32), dtype=bool)
        r, c = rng.integers(2, 12), rng.integers(2, 18)
        m[r:r + 8, c:c + 10] = True
        masks[stem] = m
        Image.fromarray(m).save(tmp_path / f"{stem}.png")  # 1-bit PNG, as the shared hand masks
    np.save(tmp_path / "03.npy", masks["01"].astype(np.float32) * 0.9)
    (tmp_path / "notes.txt").write_text("ignored")
    seg = MaskSegmenter(folder=tmp_path)
    assert seg.keys == ["01", "02", "03", "10"]
    frame = _frame(24, 32)
    np.testing.assert_array_equal(seg.segment(frame, key="02"), masks["02"])
    np.testing.assert_array_equal(seg.segment(frame, key="10.jpg"), masks["10"])
    np.testing.assert_array_equal(seg.segment(frame, key=0), masks["01"])
    np.testing.assert_array_equal(seg.segment(frame, key=2), masks["01"])  # the .npy probabilities
    np.testing.assert_array_equal(seg.segment(frame, key=-1), masks["10"])
    big = seg.segment(_frame(48, 64), key="01")  # resized to the frame
    np.testing.assert_array_equal(big, resize_nearest(masks["01"], (48, 64)))
    with pytest.raises(SegmentationError, match="key="):
        seg.segment(frame)
    with pytest.raises(SegmentationError, match="no mask named '99'"):
        seg.segment(frame, key="99")
    with pytest.raises(SegmentationError, match="out of range"):
        seg.segment(frame, key=4)
    with pytest.raises(SegmentationConfigError, match="does not exist"):
        MaskSegmenter(folder=tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SegmentationConfigError, match="no mask files"):
        MaskSegmenter(folder=empty)
    (tmp_path / "04.png").write_bytes(b"not a png")
    with pytest.raises(SegmentationError, match="04.png"):
        MaskSegmenter(folder=tmp_path).segment(frame, key="04")


def test_none_backend_is_empty():
    seg = create_segmenter("none")
    out = seg.segment(_frame(30, 40), np.ones((30, 40), dtype=np.float32))
    assert out.shape == (30, 40) and out.dtype == np.bool_ and not out.any()


# ---------------------------------------------------------------------------------------------------------------
# landmarks -> region (the geometry of the mediapipe backend, testable without mediapipe)


def _open_hand(wrist=(150.0, 100.0), scale=50.0, angle=0.0):
    """21 landmarks (row, col) of an open right hand pointing 'up' (toward row 0), rotated by angle (rad)."""
    # positions in units of the wrist -> middle-MCP distance, x = lateral (col), y = toward fingers (-row)
    xy = np.array([
        [0, 0], [-0.35, 0.25], [-0.6, 0.5], [-0.8, 0.75], [-0.95, 1.0],          # thumb
        [-0.3, 1.0], [-0.33, 1.4], [-0.35, 1.65], [-0.37, 1.85],                  # index
        [0, 1.0], [0, 1.45], [0, 1.75], [0, 1.95],                                 # middle
        [0.25, 0.95], [0.28, 1.35], [0.3, 1.6], [0.32, 1.8],                      # ring
        [0.45, 0.85], [0.52, 1.15], [0.56, 1.35], [0.6, 1.5],                     # little
    ], dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    x = xy[:, 0] * c - xy[:, 1] * s
    y = xy[:, 0] * s + xy[:, 1] * c
    return np.stack([wrist[0] - y * scale, wrist[1] + x * scale], axis=1)


def test_landmarks_to_mask_covers_the_hand_and_a_wrist_stub():
    lm = _open_hand()
    mask = landmarks_to_mask(lm[None], (200, 200))
    r, c = np.round(lm).astype(int).T
    assert mask[r, c].all()  # every joint is inside
    _, n = ndimage.label(mask)
    assert n == 1  # one connected region
    # the wrist stub extends beyond the wrist, away from the fingers (rows > 150), by about 0.25 * scale
    below = mask[151:, 100]
    assert below[:10].all() and not mask[150 + 30:, :].any()
    no_stub = landmarks_to_mask(lm[None], (200, 200), HandShapeConfig(wrist_length=0.0))
    assert mask.sum() > no_stub.sum() and not (no_stub & ~mask).any()
    # the area grows with the square of the hand's scale
    small = landmarks_to_mask(_open_hand(wrist=(150, 100), scale=25)[None], (200, 200)).sum()
    assert 3.0 < mask.sum() / small < 5.0
    # two hands, one rotated; zero hands
    two = landmarks_to_mask(np.stack([lm, _open_hand((80, 60), 30, np.pi / 2)]), (200, 200))
    assert two.sum() > mask.sum()
    assert not landmarks_to_mask(np.zeros((0, 21, 2)), (50, 50)).any()


def test_landmarks_to_mask_rejects_bad_landmarks():
    with pytest.raises(SegmentationError, match=r"\(K, 21, 2\)"):
        landmarks_to_mask(np.zeros((1, 20, 2)), (10, 10))
    bad = _open_hand()
    bad[3, 0] = np.nan
    with pytest.raises(SegmentationError, match="NaN"):
        landmarks_to_mask(bad, (200, 200))
    with pytest.raises(SegmentationConfigError):
        HandShapeConfig(finger_radius=-1)


def test_landmarks_partly_outside_frame_are_clipped():
    lm = _open_hand(wrist=(230.0, 100.0))  # wrist below the bottom edge of a 200-row frame
    mask = landmarks_to_mask(lm, (200, 200))
    assert mask.shape == (200, 200) and mask[199].any()


# ---------------------------------------------------------------------------------------------------------------
# registry


def test_registry_names_and_errors():
    assert list_segmenters() == ["fused", "classical", "mediapipe", "onnx", "mask", "none"]
    assert isinstance(create_segmenter("Classical"), ClassicalSegmenter)
    assert isinstance(create_segmenter("none"), EmptySegmenter)
    with pytest.raises(SegmentationConfigError, match="classical, mediapipe, onnx, mask, none") as ei:
        create_segmenter("deeplab")
    assert isinstance(ei.value, ConfigError)
    with pytest.raises(SegmentationConfigError, match="unexpected keyword"):
        create_segmenter("none", colour=True)
    with pytest.raises(SegmentationConfigError):
        create_segmenter("none", postprocess={"dilate_px": 2})


def test_missing_mediapipe_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # import mediapipe -> ImportError
    with pytest.raises(SegmentationDependencyError, match=r"pip install 'maqp\[mediapipe\]'"):
        create_segmenter("mediapipe")


def test_missing_onnxruntime_says_what_to_install(monkeypatch, tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(SegmentationDependencyError, match=r"pip install 'maqp\[onnx\]'"):
        create_segmenter("onnx", model_path=model)


def test_import_does_not_pull_torch_or_optional_dependencies():
    code = ("import sys, maqp.safety.segmentation as s; s.create_segmenter('classical'); "
            "bad = [m for m in ('torch', 'mediapipe', 'onnxruntime', 'onnx') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# ---------------------------------------------------------------------------------------------------------------
# real data: the 20 hand photos of shared/data/hands


def _hand_pairs(shared: Path):
    root = shared / "data" / "hands"
    pairs = []
    for img in sorted((root / "images").glob("*.jpg")):
        with Image.open(img) as im:
            rgb = np.asarray(im.convert("RGB"))
        with Image.open(root / "masks" / f"{img.stem}.png") as mm:
            gt = np.asarray(mm) > 0
        pairs.append((img.stem, rgb, gt))
    return pairs


@pytest.mark.realdata
def test_classical_on_real_hand_photos(shared):
    pairs = _hand_pairs(shared)
    assert len(pairs) == 20
    seg = create_segmenter("classical")
    ious, recalls = [], []
    for _stem, rgb, gt in pairs:
        pred = seg.segment(rgb)
        assert pred.shape == gt.shape
        ious.append(mask_iou(pred, gt))
        recalls.append((pred & gt).sum() / gt.sum())
    # Measured (results/segmentation/results.json): mean IoU 0.215, mean recall 0.909 with the default
    # Chai-Ngan rule. Skin colour also fires on faces, arms and wood, so IoU is low; recall is what matters for
    # a safety mask. Floors = measured minus a margin.
    assert np.mean(ious) > 0.18
    assert np.mean(recalls) > 0.85


@pytest.mark.realdata
def test_mask_backend_reads_the_shared_masks(shared):
    pairs = _hand_pairs(shared)
    seg = create_segmenter("mask", folder=shared / "data" / "hands" / "masks",
                           postprocess=SegmentationPostprocess(fill_holes=False))
    for stem, rgb, gt in pairs:
        np.testing.assert_array_equal(seg.segment(rgb, key=f"{stem}.jpg"), gt)
