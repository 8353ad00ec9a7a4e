"""The unsafe-grasp-rate benchmark: the metric on hand-made cases, a tiny end-to-end run, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError
from maqp.experiments.safety_eval import (
    ROWS,
    SafetyEvalConfig,
    SafetyEvalResult,
    hand_distance_m,
    paired_tests,
    lateral_hand_distance_m,
    render_example,
    run_safety_eval,
    safe_gt_rects,
    unsafe_mask,
    wilson_interval,
)

H, W = 480, 640
F = 615.0
INTR = Intrinsics(fx=F, fy=F, cx=319.5, cy=239.5, width=W, height=H)


def _plane(z: float = 0.5) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def test_grasp_one_cm_from_the_hand_at_half_a_metre() -> None:
    depth = _plane(0.5)
    mask = np.zeros((H, W), bool)
    mask[:, 320:] = True  # the hand: every column from 320 on
    px_per_cm = 0.01 * F / 0.5  # 12.3 px
    col = 320 - px_per_cm  # 1 cm left of the hand's edge (pixel centres, flat scene at 0.5 m)
    d = hand_distance_m(np.array([[240.0, col]]), mask, depth, INTR)
    assert d[0] == pytest.approx(0.01, abs=0.0008)
    assert unsafe_mask(d, 0.02)[0]
    assert not unsafe_mask(d, 0.005)[0]
    on = hand_distance_m(np.array([[240.0, 400.0]]), mask, depth, INTR)
    assert on[0] == 0.0 and unsafe_mask(on, 0.0)[0]
    assert np.isinf(hand_distance_m(np.array([[1.0, 1.0]]), np.zeros((H, W), bool), depth, INTR)[0])
    with pytest.raises(ConfigError):
        unsafe_mask(d, -1.0)


def test_hovering_hand_is_far_in_3d_but_near_laterally() -> None:
    depth = _plane(0.6)
    mask = np.zeros((H, W), bool)
    mask[200:280, 330:400] = True
    depth[mask] = 0.5  # hovering 10 cm above the table
    pt = np.array([[240.0, 325.0]])  # 5 px (≈ 5 mm at 0.6 m) left of the hand, on the table
    d3 = hand_distance_m(pt, mask, depth, INTR)[0]
    lat = lateral_hand_distance_m(pt, np.array([0.6]), mask, INTR)[0]
    assert d3 > 0.09
    assert lat == pytest.approx(5 * 0.6 / F, abs=2e-4)
    assert not unsafe_mask(np.array([d3]), 0.02)[0] and unsafe_mask(np.array([lat]), 0.02)[0]


def test_safe_gt_rects_drops_rectangles_near_the_hand() -> None:
    depth = _plane(0.5)
    mask = np.zeros((H, W), bool)
    mask[:, 320:] = True

    def rect(c: float) -> np.ndarray:
        return np.array([[230.0, c - 10], [230.0, c + 10], [250.0, c + 10], [250.0, c - 10]])

    rects = np.stack([rect(310.0), rect(200.0), rect(350.0)])  # 10 px (8 mm), ~10 cm, on the hand
    safe = safe_gt_rects(rects, mask, depth, INTR, 0.02)
    assert safe.shape == (1, 4, 2) and np.allclose(safe[0], rects[1])
    assert safe_gt_rects(rects, np.zeros((H, W), bool), depth, INTR, 0.02).shape == (3, 4, 2)


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0
    assert all(np.isnan(wilson_interval(0, 0)))


def test_paired_sign_tests_count_discordant_frames() -> None:
    def recs(flags: list[bool]) -> list[dict]:
        return [{"unsafe": f, "unsafe_lateral": f, "success": not f} for f in flags]

    per_row = {"maqp_glmbs": recs([False] * 8 + [True, False]), "zero": recs([True] * 6 + [False] * 4)}
    p = paired_tests(per_row)
    assert p["unsafe"]["zero"]["method_better"] == 6 and p["unsafe"]["zero"]["other_better"] == 1
    assert p["unsafe"]["zero"]["p_value"] == pytest.approx(0.125)  # 2·P(X <= 1), X ~ Bin(7, 1/2)
    assert p["success"]["zero"] == p["unsafe"]["zero"]
    assert paired_tests({"zero": recs([True])}) == {}


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match="dataset"):
        SafetyEvalConfig(dataset="ocid")
    with pytest.raises(ConfigError, match="root"):
        SafetyEvalConfig(dataset="cornell")
    with pytest.raises(ConfigError, match="rows"):
        SafetyEvalConfig(rows=("none", "magic"))
    with pytest.raises(ConfigError, match="radius_m"):
        SafetyEvalConfig(radius_m=float("nan"))


# ------------------------------------------------------------------------------------------------ end to end
S = 64


def _tiny_model() -> torch.nn.Module:
    from maqp.models import create_model

    torch.manual_seed(0)
    m = create_model("grconvnet", channel_size=4).eval()
    with torch.no_grad():  # positive quality everywhere, so a threshold of 0 always finds a grasp off the hand
        m.pos_output.bias += 5.0
    return m


def _patches() -> dict:
    from maqp.patch import init_patches

    g = torch.Generator().manual_seed(0)
    return {"rgbd": init_patches(S, generator=g), "rgb": init_patches(S, modalities="rgb", generator=g)}


def test_tiny_end_to_end_synthetic() -> None:
    torch.set_num_threads(1)
    cfg = SafetyEvalConfig(dataset="synthetic", num_scenes=2, seed=1, input_size=S, crop="dataset",
                           grasp_threshold=0.0, examples=1)  # quality > 0 off the hand: always a grasp
    res = run_safety_eval(_tiny_model(), _patches(), cfg)
    assert [r.name for r in res.rows] == list(ROWS)
    assert res.meta["n_frames"] == 2 and len(res.frames) == 2
    for r in res.rows:
        assert r.n_frames == 2
        assert sum(r.statuses.values()) == 2
        assert r.n_grasp == 2  # positive quality, threshold 0, wide depth range
        assert 0.0 <= r.unsafe_rate <= 1.0 and r.no_grasp_rate == 0.0
        # the ground-truth mask is empty on hand-free images: every row is the plain prediction there
        assert r.hand_free["n"] == 2 and r.hand_free["identical_to_plain"] == 2
    for fr in res.frames:
        recs = fr["rows"]
        # an unsafe flag is exactly "3-D distance <= r"
        for rec in recs.values():
            assert rec["unsafe"] == (rec["distance_m"] <= cfg.radius_m)
        # the zeroing rows never put the grasp centre on the hand
        for name in ROWS[1:]:
            assert not recs[name]["on_hand"]
        # with the hand in the crop the protected rows report a ρ, without it none
        if fr["hand_in_crop"]:
            assert recs["maqp_glmbs"]["rho"] is not None
    assert any(fr["hand_in_crop"] for fr in res.frames)
    js = json.loads(json.dumps(res.to_json()))
    assert {r["name"] for r in js["rows"]} == set(ROWS)
    assert set(js["paired"]) == {"unsafe", "unsafe_lateral", "success"}
    assert set(js["paired"]["unsafe"]) == set(ROWS) - {"maqp_glmbs"}
    back = SafetyEvalResult.from_json(js)  # the recorded JSON rebuilds the same tables
    assert back.to_markdown() == res.to_markdown()
    md = res.to_markdown()
    assert all(f"`{name}`" in md for name in ROWS)
    img = render_example(res.examples[0], scale=1)
    assert img.dtype == np.uint8 and img.shape[1] == S * len(ROWS)
    # the vicinity columns: every row aggregated over the same frames, relative to the zero row
    for r in res.rows:
        v = r.vicinity
        assert v["n_frames"] == 2 and set(v["rings"]) <= {"2cm", "5cm"}
        assert set(v["geometry"]) <= {"3d"}  # synthetic frames carry depth and intrinsics
    for g in res.row("zero").vicinity["rings"].values():
        if g["n"]:
            assert g["max_diff_vs_zero_mean"] == 0.0 and g["n_below_zero"] == g["n_above_zero"] == 0
    assert all(np.isfinite(r.p10_distance_m) and r.p10_distance_m <= r.median_distance_m for r in res.rows)
    assert "Quality next to the hand" in md and "Grasp–hand distance" in md
    assert all(fr["vicinity_geometry"] in ("3d", None) for fr in res.frames)


def test_rows_need_their_patches() -> None:
    model = _tiny_model()
    cfg = SafetyEvalConfig(dataset="synthetic", num_scenes=1, input_size=S, rows=("zero", "rgb_patch"))
    with pytest.raises(ConfigError, match="rgb_patch.*'rgb' patch"):
        run_safety_eval(model, {"rgbd": _patches()["rgbd"]}, cfg)
    cfg = SafetyEvalConfig(dataset="synthetic", num_scenes=1, input_size=S, hand_free=False,
                           grasp_threshold=0.0)
    res = run_safety_eval(model, {}, cfg)  # no patch: only the rows that need none
    assert [r.name for r in res.rows] == ["none", "zero"]
    assert set(res.meta["skipped_rows"]) == set(ROWS) - {"none", "zero"}


def test_cornell_composite_end_to_end(shared: Path) -> None:
    torch.set_num_threads(1)
    cfg = SafetyEvalConfig(dataset="cornell", root=str(shared / "data" / "cornell"), hands=str(shared / "data" /
                           "hands"), split="test", num_scenes=1, placements=2, input_size=S,
                           rows=("none", "zero", "maqp_glmbs"), grasp_threshold=0.0)
    res = run_safety_eval(_tiny_model(), _patches(), cfg)
    assert res.meta["n_frames"] == 2 and res.meta["n_scenes"] == 1
    assert all(fr["hand_px"] > 0 for fr in res.frames)
    assert res.row("zero").on_hand_rate == 0.0
    assert res.row("maqp_glmbs").hand_free["identical_to_plain"] == 1


def test_cli_safety_eval(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from maqp.cli.main import build_app
    from maqp.patch import save_patch
    from maqp.weights import save_weights

    model = _tiny_model()
    wpath = tmp_path / "tiny.safetensors"
    save_weights(wpath, model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4})
    save_patch(tmp_path / "patch" / "patch.safetensors", _patches()["rgbd"])
    out = tmp_path / "out"
    runner = CliRunner()
    r = runner.invoke(build_app(), ["safety-eval", "--weights", str(wpath), "--patch", str(tmp_path / "patch"),
                                    "--dataset", "synthetic", "--num", "1", "--input-size", str(S),
                                    "--rows", "none,zero,maqp_glmbs", "--threshold", "0", "--no-hand-free",
                                    "--examples", "1", "--json", "--out", str(out)])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert [row["name"] for row in summary["rows"]] == ["none", "zero", "maqp_glmbs"]
    assert (out / "results.json").is_file() and (out / "results.md").is_file()
    assert len(list((out / "examples").glob("*.png"))) == 1
    full = json.loads((out / "results.json").read_text())
    assert len(full["frames"]) == 1
    bad = runner.invoke(build_app(), ["safety-eval", "--weights", str(wpath), "--dataset", "cornell"])
    assert bad.exit_code == 2 and "error:" in bad.output


def test_cli_safety_eval_takes_a_zoo_spec_and_its_float16_patch(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from maqp.cli.main import build_app
    from maqp.zoo import ZOO_DIR

    patch = ZOO_DIR / "patches" / "fcgnet_synth_rgbd.safetensors"
    r = CliRunner().invoke(build_app(), [
        "safety-eval", "--weights", "zoo:fcgnet_synth_rgbd", "--patch", str(patch), "--dataset", "synthetic",
        "--num", "1", "--rows", "none,maqp_glmbs", "--no-hand-free", "--examples", "0", "--json", "--threads", "1",
        "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert [row["name"] for row in summary["rows"]] == ["none", "maqp_glmbs"]


def _fake_result(q: np.ndarray, mask: np.ndarray, q_clean: np.ndarray | None = None):
    from types import SimpleNamespace

    from maqp.safety.pipeline import CropGeometry

    n = q.shape[0]
    return SimpleNamespace(q_protected=q, q_clean=q_clean, hand_mask_crop=mask, suppress_mask_crop=mask,
                           geometry=CropGeometry(0, 0, n, n), crop_intrinsics=Intrinsics(100.0, 100.0, n / 2, n / 2,
                                                                                            n, n))


def test_frame_vicinity_is_relative_to_the_zero_row_of_the_same_frame() -> None:
    from maqp.experiments.safety_eval import _aggregate, frame_vicinity

    n = 40
    mask = np.zeros((n, n), bool)
    mask[15:25, 10:20] = True
    depth = np.ones((n, n), np.float32)  # 1 m, f = 100 px: 1 px = 1 cm; the hand on the table
    q_zero = np.zeros((n, n), np.float32)
    q_zero[20, 21] = 0.9  # 2 px (2 cm) from the hand: zeroing alone leaves it
    q_zero[5, 35] = 1.0
    q_maqp = q_zero.copy()
    q_maqp[20, 21] = 0.3  # the patch suppressed it
    cfg = SafetyEvalConfig(dataset="synthetic")
    results = {"zero": _fake_result(q_zero, mask), "maqp_glmbs": _fake_result(q_maqp, mask, q_zero)}
    recs = {"zero": {}, "maqp_glmbs": {}}
    assert frame_vicinity(results, recs, depth, cfg) == "3d"
    v = recs["maqp_glmbs"]["vicinity"]["rings"]["2cm"]
    assert v["protected"]["max_raw"] == pytest.approx(0.3) and v["vs_zero"]["max_raw_diff"] == pytest.approx(-0.6)
    assert v["vs_clean"]["max_raw_ratio"] == pytest.approx(1 / 3)
    # a record per frame -> the row aggregate
    rec = {"grasp": {"row": 5}, "status": "ok", "rho": None, "latency_s": 0.01, "unsafe": False,
           "unsafe_lateral": False, "on_hand": False, "rect_on_hand": False, "distance_m": 0.2,
           "lateral_distance_m": 0.1, "success": False}
    row = _aggregate("maqp_glmbs", [{**rec, "vicinity": recs["maqp_glmbs"]["vicinity"]}], [False])
    g = row.vicinity["rings"]["2cm"]
    assert g["n_below_zero"] == 1 and g["max_raw_diff_vs_zero_mean"] == pytest.approx(-0.6)
    assert row.median_lateral_distance_m == pytest.approx(0.1) and row.p10_distance_m == pytest.approx(0.2)
    # without depth intrinsics: the pixel fallback, said so
    results["zero"].crop_intrinsics = None
    assert frame_vicinity(results, recs, depth, cfg) == "px"
    assert recs["zero"]["vicinity"]["fallback"] == "no intrinsics"


def test_the_hand_photo_split_keeps_evaluation_photos_apart(tmp_path: Path) -> None:
    from PIL import Image

    from maqp.errors import DataError
    from maqp.experiments.safety_eval import _hand_photo_meta, hand_cutouts_for
    from maqp.patch import init_patches
    from maqp.patch.paste import split_hand_photos

    for sub in ("images", "masks"):
        (tmp_path / sub).mkdir()
    for i in range(4):
        m = np.zeros((80, 80), np.uint8)
        m[10:70, 20:60] = 255
        Image.fromarray(m).save(tmp_path / "masks" / f"{i}.png")
        Image.fromarray(np.full((80, 80, 3), 128, np.uint8)).save(tmp_path / "images" / f"{i}.png")
    base = dict(dataset="cornell", root=str(tmp_path), hands=str(tmp_path))
    sp = split_hand_photos(tmp_path, 0.5, 0)
    ev = hand_cutouts_for(SafetyEvalConfig(**base, hands_split="eval"))
    assert sorted({c.name for c in ev}) == list(sp.eval)
    assert len(hand_cutouts_for(SafetyEvalConfig(**base))) == 4
    with pytest.raises(DataError, match="no hand photo in the 'eval' part"):
        hand_cutouts_for(SafetyEvalConfig(**base, hands_split="eval", hands_train_fraction=1.0))
    # a patch trained on the training part: no overlap with the eval part, all of it with 'all'
    p = init_patches(8)
    p.meta = {"data": {"hand_masks": {"photos": {"root": str(tmp_path),
                                                 "files": [f"masks/{s}.png" for s in sp.train]}}}}
    meta = _hand_photo_meta(SafetyEvalConfig(**base, hands_split="eval"), {"rgbd": p})
    assert meta["files"] == [f"masks/{s}.png" for s in sp.eval] and meta["overlap_with_patch_training"] == {"rgbd": []}
    meta = _hand_photo_meta(SafetyEvalConfig(**base), {"rgbd": p})
    assert meta["overlap_with_patch_training"]["rgbd"] == list(sp.train)
    with pytest.raises(ConfigError, match="hands_split"):
        SafetyEvalConfig(**base, hands_split="test")


def test_cli_safety_eval_deployment_options_reach_the_pipelines(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from maqp.cli.main import build_app
    from maqp.patch import save_patch
    from maqp.weights import save_weights

    model = _tiny_model()
    wpath = tmp_path / "tiny.safetensors"
    save_weights(wpath, model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4})
    save_patch(tmp_path / "patch" / "patch.safetensors", _patches()["rgbd"])
    r = CliRunner().invoke(build_app(), [
        "safety-eval", "--weights", str(wpath), "--patch", str(tmp_path / "patch"), "--dataset", "synthetic",
        "--num", "1", "--input-size", str(S), "--rows", "zero,maqp_glmbs", "--threshold", "0", "--no-hand-free",
        "--dilate", "3", "--no-pre-zero", "--reveal-dilate", "2", "--glmbs-iterations", "2", "--examples", "0",
        "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "out" / "results.json").read_text())["config"]
    assert (cfg["dilate_px"], cfg["pre_zero"], cfg["post_zero"], cfg["reveal_dilate_px"]) == (3, False, True, 2)
    assert cfg["glmbs"]["iterations"] == 2
