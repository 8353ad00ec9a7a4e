"""Tests of the synthetic RGBD scene generator (maqp.data.synthetic, maqp.data.synth) and ``maqp data synth``."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from maqp.data.synth.primitives import Primitive, intersect
from maqp.data.synthetic import (SyntheticConfig, SyntheticGraspDataset, fill_depth, render_scene, scene_seed)
from maqp.errors import ConfigError, DataError

SINGLE = SyntheticConfig()
HANDS = SyntheticConfig(hands="always")
CLUTTER = SyntheticConfig.clutter(hands="random")


@pytest.fixture(scope="module")
def single_scenes():
    return [render_scene(s, SINGLE) for s in (0, 1, 2)]


@pytest.fixture(scope="module")
def hand_scenes():
    return [render_scene(s, HANDS) for s in (0, 1, 2, 3, 4, 5)]


@pytest.fixture(scope="module")
def clutter_scenes():
    return [render_scene(s, CLUTTER) for s in (10, 11, 12)]


def _same(a, b):
    for k in ("rgb", "depth", "depth_clean", "rects", "hand_mask", "labels"):
        if not np.array_equal(getattr(a, k), getattr(b, k)):
            return False
    return True


# ---------------------------------------------------------------------------------------------------- geometry
def test_round_cone_and_capsule_hits_lie_on_the_surface():
    rng = np.random.default_rng(0)
    d = np.c_[rng.uniform(-0.2, 0.2, (4000, 2)), np.ones(4000)]
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    h, rb = 1.3, 1.2
    cone = Primitive("rcone", [0.01, -0.02, 0.5], R, [0.03, 0.03, 0.02], h=h, rb=rb)
    t, n = intersect(cone, d)
    hit = np.isfinite(t)
    assert 100 < hit.sum() < 4000
    q = cone.to_canonical(d[hit] * t[hit, None])
    # signed distance of the canonical round cone (hull of the unit sphere at -h and the rb-sphere at +h)
    x, r = q[:, 0] + h, np.hypot(q[:, 1], q[:, 2])
    b = (1.0 - rb) / (2 * h)
    a = np.sqrt(1 - b * b)
    k = -b * r + a * x
    sdf = np.where(k < 0, np.hypot(r, x) - 1.0, np.where(k > a * 2 * h, np.hypot(r, x - 2 * h) - rb,
                                                         r * a + x * b - 1.0))
    np.testing.assert_allclose(sdf, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n[hit], axis=1), 1.0)
    # a round cone with rb = 1 is a capsule
    cap = Primitive("capsule", cone.c, R, cone.s, h=h)
    cone1 = Primitive("rcone", cone.c, R, cone.s, h=h, rb=1.0)
    t1, _ = intersect(cone1, d)
    t2, _ = intersect(cap, d)
    np.testing.assert_array_equal(np.isfinite(t1), np.isfinite(t2))
    both = np.isfinite(t1)
    np.testing.assert_allclose(t1[both], t2[both], atol=1e-12)


def test_flat_table_heights_and_rectangle_sizes_are_metric():
    """No tilt: the table is at the drawn distance, a box top at distance - H, rectangle lengths = opening."""
    cfg = SyntheticConfig(max_tilt_deg=0.0, shapes=("box",), noise=False)
    for seed in (3, 4):
        sc = render_scene(seed, cfg)
        z0 = sc.table_depth
        obj = sc.metadata["objects"][0]
        H = obj["params"]["H"]
        table_px = sc.labels == 0
        np.testing.assert_allclose(sc.depth_clean[table_px], z0, atol=1e-6)
        top = sc.depth_clean[sc.labels == 1].min()
        assert top == pytest.approx(z0 - H, abs=1e-6)
        # openings across the box: the width plus a 0.8-2 cm margin, seen at the top face
        from maqp.grasp.rectangles import rect_lengths

        opening_m = rect_lengths(sc.rects) * (z0 - H) / sc.intrinsics.fx
        W, L = obj["params"]["W"], obj["params"]["L"]
        ok = ((opening_m > W + 0.007) & (opening_m < W + 0.021)) | ((opening_m > L + 0.007) & (opening_m < L + 0.021))
        assert ok.all(), (opening_m, W, L)


# ---------------------------------------------------------------------------------------------------- scenes
def test_determinism_and_seed_sensitivity(single_scenes):
    again = render_scene(1, SINGLE)
    assert _same(again, single_scenes[1])
    assert again.metadata == single_scenes[1].metadata
    assert not np.array_equal(single_scenes[0].rgb, single_scenes[1].rgb)
    assert not np.array_equal(single_scenes[0].depth, single_scenes[2].depth)


def test_hand_is_added_to_the_same_scene(single_scenes, hand_scenes):
    for a, b in zip(single_scenes, hand_scenes):
        assert a.metadata["objects"][0]["kind"] == b.metadata["objects"][0]["kind"]
        assert a.metadata["objects"][0]["u"] == b.metadata["objects"][0]["u"]
        assert a.table_depth == b.table_depth
        assert not a.hand_mask.any() and b.hand_mask.any()


def test_ranges_types_and_holes(single_scenes, hand_scenes):
    for sc in single_scenes + hand_scenes:
        h, w = sc.depth.shape
        assert (h, w) == (480, 640) and sc.rgb.shape == (480, 640, 3) and sc.rgb.dtype == np.uint8
        assert sc.depth.dtype == np.float32 and sc.labels.shape == (h, w) and sc.hand_mask.dtype == bool
        valid = sc.depth > 0
        assert 0.0 < (~valid).mean() < 0.2  # holes present, but not most of the image
        assert sc.depth[valid].min() >= 0.3 and sc.depth[valid].max() <= 1.0
        assert 0.5 <= sc.table_depth <= 0.8
        assert np.all(np.abs(sc.depth[valid] - sc.depth_clean[valid]) < 0.02)  # noise of a few mm
        q = sc.depth[valid] * 1000.0
        np.testing.assert_allclose(q, np.round(q), atol=1e-2)  # 1 mm quantisation
        assert sc.rgb.std() > 5  # not a flat image


def test_noise_off_gives_clean_depth():
    sc = render_scene(7, SyntheticConfig(noise=False, hands="always"))
    assert (sc.depth > 0).all()
    np.testing.assert_array_equal(sc.depth, sc.depth_clean)


def test_rectangles_inside_and_on_their_object(single_scenes, hand_scenes, clutter_scenes):
    from maqp.grasp.rectangles import rect_centers, rect_lengths, rect_widths

    for sc in single_scenes + hand_scenes + clutter_scenes:
        r = sc.rects
        assert r.ndim == 3 and r.shape[1:] == (4, 2) and r.shape[0] >= 1
        assert r.shape[0] == sc.rect_labels.shape[0]
        h, w = sc.labels.shape
        assert (r[..., 0] >= 0).all() and (r[..., 0] <= h - 1).all()
        assert (r[..., 1] >= 0).all() and (r[..., 1] <= w - 1).all()
        c = rect_centers(r).astype(int)
        assert np.array_equal(sc.labels[c[:, 0], c[:, 1]], sc.rect_labels)
        assert (sc.rect_labels >= 1).all()
        assert not sc.hand_mask[c[:, 0], c[:, 1]].any()
        # plausible gripper sizes (pixels at 0.3-0.8 m): opening <= 10 cm, jaw 1.2-3.5 cm
        assert (rect_lengths(r) > 5).all() and (rect_lengths(r) < 0.105 * sc.intrinsics.fx / 0.3).all()
        assert (rect_widths(r) > 0.011 * sc.intrinsics.fx / 1.0).all()


def test_hand_always_present_never_grasped(hand_scenes):
    from skimage.draw import polygon

    placements = set()
    for sc in hand_scenes:
        assert sc.hand_mask.sum() > 500
        np.testing.assert_array_equal(sc.hand_mask, sc.labels < 0)
        assert sc.metadata["hand"]["present"]
        placements.add(sc.metadata["hand"]["placement"])
        # the hand occludes: its surface is above the table
        assert (sc.depth_clean[sc.hand_mask] < sc.table_depth + 0.2).all()
        for rect in sc.rects:  # no rectangle covers hand pixels (checked on a 9x3 grid when generated)
            rr, cc = polygon(rect[:, 0], rect[:, 1], sc.hand_mask.shape)
            assert sc.hand_mask[rr, cc].mean() < 0.2
    assert len(placements) >= 2


def test_hands_come_close_to_objects():
    """The dangerous case exists: in a fair share of scenes the hand is within 3 cm (3-D) of the object."""
    from maqp.data.camera import distance_to_mask_m

    near = 0
    n = 12
    for s in range(100, 100 + n):
        sc = render_scene(s, HANDS)
        obj = np.argwhere(sc.labels == 1)
        d = distance_to_mask_m(obj[:: max(1, len(obj) // 400)].astype(float), sc.hand_mask, sc.depth_clean,
                               sc.intrinsics)
        near += bool(d.min() < 0.02)
    assert near >= n // 4


def test_clutter_counts_and_labels(clutter_scenes):
    for sc in clutter_scenes:
        k = sc.metadata["num_objects"]
        assert 3 <= k <= 10
        labels = set(np.unique(sc.labels)) - {0, -1}
        assert labels <= set(range(1, k + 1)) and len(labels) >= k - 1  # one may be hidden under a hand
        assert sc.object_masks.shape == (k, 480, 640)
        assert len(set(sc.rect_labels.tolist())) >= 2


def test_small_image_config_scales_intrinsics():
    sc = render_scene(0, SyntheticConfig(width=320, height=240))
    assert sc.rgb.shape == (240, 320, 3)
    assert sc.intrinsics.width == 320 and sc.intrinsics.fx == pytest.approx(615.0 / 2)


@pytest.mark.parametrize("kw", [dict(width=100, height=100), dict(objects=(0, 3)), dict(hands="sometimes"),
                                dict(distance_range=(0.9, 0.5)), dict(shapes=("blob",)), dict(seed=-1)])
def test_bad_config_raises(kw):
    with pytest.raises(ConfigError):
        SyntheticConfig(**kw)


def test_render_speed_is_reported():
    cfg = SyntheticConfig(hands="random")
    render_scene(0, cfg)
    t0 = time.process_time()
    n = 3
    for s in range(n):
        sc = render_scene(s, cfg)
    dt = (time.process_time() - t0) / n
    print(f"\nrender_scene 640x480 (single object, random hands): {dt * 1000:.0f} ms CPU per scene")
    assert sc.rgb.shape == (480, 640, 3)


# ---------------------------------------------------------------------------------------------------- dataset
def test_dataset_samples_and_split():
    from maqp.data import DataConfig, collate_samples, create_dataset

    ds = create_dataset("synthetic", num_scenes=10, seed=3, hands="always", config=DataConfig(input_size=224))
    assert isinstance(ds, SyntheticGraspDataset) and len(ds) == 10
    s = ds[2]
    assert tuple(s["x"].shape) == (4, 224, 224) and tuple(s["hand_mask"].shape) == (1, 224, 224)
    assert s["hand_mask"].any()
    assert s["pos"].sum() > 0 and s["rects"].shape[1:] == (4, 2)
    batch = collate_samples([ds[0], ds[1]])
    assert tuple(batch["x"].shape) == (2, 4, 224, 224)
    # scene i of a dataset is render_scene(scene_seed(seed, i))
    assert ds.scene_seed(4) == scene_seed(3, 4)
    sc = render_scene(scene_seed(3, 4), ds.synth)
    np.testing.assert_array_equal(ds.load_rgb(4), sc.rgb)
    np.testing.assert_array_equal(ds.load_raw_depth(4), sc.depth)
    filled = ds.load_depth(4)
    assert (filled > 0).all() and (sc.depth == 0).any()
    np.testing.assert_array_equal(filled[sc.depth > 0], sc.depth[sc.depth > 0])
    assert ds.intrinsics(4) == sc.intrinsics
    # a different seed is a different (held-out) set; splits are seeded
    other = create_dataset("synthetic", num_scenes=10, seed=4)
    assert not set(other.records) & set(ds.records)
    test = create_dataset("synthetic", num_scenes=10, seed=3, split="test")
    train = create_dataset("synthetic", num_scenes=10, seed=3, split="train")
    assert len(test) == 1 and len(train) == 9 and not set(test.records) & set(train.records)
    # hand distances in crop coordinates
    m = s["hand_mask"][0].numpy()
    on = np.argwhere(m)[:1].astype(float)
    assert ds.hand_distance_m(2, on)[0] == 0.0
    top, left, size = ds.crop_window(2)
    kc = ds.crop_intrinsics(2)
    assert (kc.width, kc.cx) == (size, ds.intrinsics(2).cx - left)


def test_dataset_without_hands_and_options():
    from maqp.data import create_dataset

    ds = create_dataset("synthetic", num_scenes=3, hands="none", clutter=True, depth_fill="none")
    assert ds.load_hand_mask(0) is None and "hand_mask" not in ds[0]
    assert (ds.load_depth(0) == 0).any()
    assert ds.metadata(0)["num_objects"] >= 3
    with pytest.raises(ConfigError, match="root"):
        SyntheticGraspDataset("some/folder")
    with pytest.raises(ConfigError, match="num_scenes"):
        SyntheticGraspDataset(num_scenes=0)
    with pytest.raises(ConfigError, match="depth_fill"):
        SyntheticGraspDataset(depth_fill="magic")
    with pytest.raises(ConfigError, match="hands"):
        SyntheticGraspDataset(hands="maybe")


def test_fill_depth():
    d = np.array([[0.5, 0.5, 0.0, 0.0, 0.9, 0.9]], np.float32)
    f = fill_depth(d, "nearest")
    np.testing.assert_array_equal(f, np.array([[0.5, 0.5, 0.5, 0.9, 0.9, 0.9]], np.float32))
    np.testing.assert_array_equal(f[d > 0], d[d > 0])
    np.testing.assert_array_equal(fill_depth(d, "none"), d)
    with pytest.raises(DataError):
        fill_depth(np.zeros((3, 3)), "nearest")


# ---------------------------------------------------------------------------------------------------- CLI
def test_cli_writes_cornell_layout_that_cornell_reads(tmp_path):
    from typer.testing import CliRunner

    from maqp.cli.main import build_app
    from maqp.data import DataConfig, create_dataset

    out = tmp_path / "synth"
    runner = CliRunner()
    app = build_app()
    res = runner.invoke(app, ["data", "synth", "--out", str(out), "--num", "3", "--seed", "5", "--hands", "always",
                              "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["num"] == 3 and summary["hands"] == 3
    for stem in ("pcd0100", "pcd0101", "pcd0102"):
        for suffix in ("r.png", "d.tiff", "d_raw.tiff", "cpos.txt", "cneg.txt", "mask.png"):
            assert (out / "01" / f"{stem}{suffix}").is_file()
    doc = json.loads((out / "scenes.json").read_text())
    assert doc["intrinsics"]["fx"] == 615.0 and [s["seed"] for s in doc["scenes"]] == [scene_seed(5, k)
                                                                                      for k in range(3)]
    cornell = create_dataset("cornell", root=out, config=DataConfig(input_size=224))
    synth = create_dataset("synthetic", num_scenes=3, seed=5, hands="always")
    assert len(cornell) == 3
    for i in range(3):
        np.testing.assert_array_equal(cornell.load_rects(i), np.round(synth.load_rects(i)))
        np.testing.assert_array_equal(cornell.load_rgb(i), synth.load_rgb(i))
        np.testing.assert_allclose(cornell.load_depth(i), synth.load_depth(i))
    from PIL import Image

    mask = np.asarray(Image.open(out / "01" / "pcd0101mask.png").convert("L")) > 0
    np.testing.assert_array_equal(mask, synth.load_hand_mask(1))
    assert cornell[0]["x"].shape[0] == 4
    # refuses a non-empty folder, replaces it with --overwrite
    res = runner.invoke(app, ["data", "synth", "--out", str(out), "--num", "1"])
    assert res.exit_code == 2 and "error:" in res.output and "--overwrite" in res.output
    res = runner.invoke(app, ["data", "synth", "--out", str(out), "--num", "1", "--overwrite"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (out / "01").iterdir()) == sorted(
        f"pcd0100{s}" for s in ("r.png", "d.tiff", "d_raw.tiff", "cpos.txt", "cneg.txt"))
    res = runner.invoke(app, ["data", "synth", "--out", str(tmp_path / "x"), "--hands", "sometimes"])
    assert res.exit_code == 2 and "--hands" in res.output


def test_tool_heads_are_labelled_whenever_they_fit_the_gripper():
    """A graspable tool head (box or rounded; across-width + margin <= the gripper opening) always gets one grasp
    across it; one that is too wide never does (until 0.1 only half the box heads and no rounded head were)."""
    from maqp.data.synth.shapes import sample_shape

    seen = {"sphere": 0, "box": 0, "too_wide": 0}
    for seed in range(300):
        shape = sample_shape("tool", np.random.default_rng(seed), max_open=0.10)
        head = next(p for p in shape.parts if p.part == "head")
        hw = 2.0 * float(head.s[1])
        on_head = [g for g in shape.grasps if abs(g.x - float(head.c[0])) < 1e-9]
        if hw + 0.02 <= 0.10:  # fits whatever the sampled margin (0.8-2 cm)
            assert len(on_head) == 1, f"seed {seed}: graspable {shape.params['head']} head without a grasp"
        if hw + 0.008 > 0.10:
            assert not on_head, f"seed {seed}: a {hw:.3f} m head cannot be grasped by a 0.10 m gripper"
        for g in on_head:
            assert abs(g.angle - np.pi / 2) < 1e-9 and 0.012 <= g.jaw <= 0.035 and g.opening <= 0.10
            assert abs(g.opening - hw) <= 0.02 + 1e-9
            seen[shape.params["head"]] += 1
        seen["too_wide"] += not on_head
    assert seen["sphere"] > 10 and seen["box"] > 30 and seen["too_wide"] > 10, seen


def test_graspable_segments_are_labelled_densely():
    """Along a graspable segment the labelled grasp centres are at most LINE_SPACING_JAW x jaw apart, so a grasp
    anywhere on a handle overlaps a label (3-6 sparse labels per segment were drawn until 0.1), the filling draws
    no random numbers, and parts too wide for the gripper stay unlabelled."""
    from maqp.data.synth.shapes import LINE_SPACING_JAW, _line_grasps

    for seed in range(30):
        rng = np.random.default_rng(seed)
        x0, x1 = -rng.uniform(0.02, 0.1), rng.uniform(0.02, 0.1)
        n = int(rng.integers(3, 6))
        gs = _line_grasps(np.random.default_rng(seed + 1000), x0, x1, 0.0, 0.03, np.pi / 2, 0.04, n, 0.01, 0.10)
        xs = np.array([g.x for g in gs])
        assert np.all(np.diff(xs) > 0) and xs[0] == pytest.approx(x0) and xs[-1] == pytest.approx(x1)
        gap = np.diff(xs) / np.minimum([g.jaw for g in gs[:-1]], [g.jaw for g in gs[1:]])
        assert gap.max() <= LINE_SPACING_JAW + 1e-9 and len(gs) >= n
        assert all(g.opening == pytest.approx(0.05) and abs(g.angle - np.pi / 2) < 0.2 for g in gs)
    # same draws as the n sparse grasps alone: 2 per drawn grasp (angle jitter, jaw)
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    _line_grasps(a, -0.1, 0.1, 0.0, 0.03, np.pi / 2, 0.04, 4, 0.01, 0.10)
    for _ in range(4):
        b.normal(0, 0.03), b.uniform(0.4, 0.8)
    assert a.random() == b.random()
    # an ellipse-like extent too wide in the middle: nothing labelled where the gripper cannot open enough
    ext = lambda x: 0.12 - abs(x)  # noqa: E731
    gs = _line_grasps(np.random.default_rng(0), -0.08, 0.08, 0.0, 0.03, np.pi / 2, 0.0, 5, 0.01, 0.10,
                      extent_fun=ext)
    assert gs and all(g.opening <= 0.10 + 1e-12 for g in gs) and all(abs(g.x) >= 0.03 - 1e-9 for g in gs)
