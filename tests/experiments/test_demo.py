"""``maqp demo``: a tiny end-to-end run writes the whole report; bad input fails fast with a clear error."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.errors import ConfigError
from maqp.experiments.demo import DemoConfig, HandExample, bundled_patch_path, demo, list_bundled_patches, prepare_demo
from maqp.experiments.report import fig_quality

SIZE = 96  # a small network input keeps the run to seconds (the scenes are still full 640×480 renders)
TINY = ["-n", "2", "--num-hand-scenes", "2", "--qacc-images", "2", "--qacc-scales", "1", "--figure-scenes", "2",
        "--threads", "1"]


def _invoke(args: list[str]):
    return CliRunner().invoke(build_app(), args)


@pytest.fixture(scope="module")
def tiny_net(tmp_path_factory) -> tuple[Path, Path]:
    """A random GG-CNN2 recorded at a 96-px input, and a (random) patch pair trained-for it per its sidecar."""
    from maqp.models import create_model
    from maqp.patch import init_patches, save_patch
    from maqp.weights import save_weights, sha256_file

    d = tmp_path_factory.mktemp("tiny")
    torch.manual_seed(0)
    w = d / "tiny_ggcnn2.safetensors"
    save_weights(w, create_model("ggcnn2").state_dict(), {"arch": "ggcnn2", "in_channels": 4, "input_size": SIZE})
    patch = init_patches(SIZE, generator=torch.Generator().manual_seed(0))
    save_patch(d / "patch", patch, {"network": {"arch": "ggcnn2", "weights_sha256": sha256_file(w),
                                                "in_channels": 4, "input_size": SIZE}})
    return w, d / "patch"


def _image(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def test_tiny_demo_writes_every_report_file(tmp_path, tiny_net) -> None:
    weights, patch = tiny_net
    out = tmp_path / "report"
    r = _invoke(["demo", "--weights", str(weights), "--patch", str(patch), "--out", str(out), "--no-progress",
                 *TINY])
    assert r.exit_code == 0, r.output
    for name in ("index.md", "index.html", "fig_patch.png", "fig_quality.png", "summary.json"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    h = s["headline"]
    # every headline number is a measured value in its range (the random network may not grasp: rates can be 0)
    for k in ("o_acc", "q_acc", "q_acc_pqgd", "unsafe_rate_none", "unsafe_rate_zero", "unsafe_rate_maqp"):
        assert h[k] is not None and 0.0 <= h[k] <= 1.0, k
    assert h["latency_ms_maqp"] > 0 and h["latency_ms_none"] > 0
    assert s["oacc"]["n"] == 2 and s["qacc"]["n_images"] == 2 and s["qacc"]["n_placements"] == 2
    rows = s["hands"]["rows"]
    assert set(rows) == {"none", "zero", "maqp"}
    for name, row in rows.items():
        assert row["n_frames"] == s["hands"]["n_frames"] == 2
        assert row["n_unsafe"] == sum(f["unsafe"] for f in row["frames"])
        assert row["unsafe_rate"] == pytest.approx(row["n_unsafe"] / row["n_frames"])
        assert "total" in row["latency_ms"]
    # GLMBS ran (a hand is in the crop of at least one frame): ρ and the adapt stage are measured
    if s["hands"]["n_hand_in_crop"]:
        assert h["rho"] is not None and h["rho"] > 0
        assert "adapt" in rows["maqp"]["latency_ms"] and "adapt" not in rows["none"]["latency_ms"]
    assert s["network"]["weights_sha256"] and s["patch"]["source"] == "user"
    md = (out / "index.md").read_text()
    assert "fig_patch.png" in md and "fig_quality.png" in md and "unsafe" in md.lower()
    assert f"{100 * h['o_acc']:.1f} %" in md
    # the vicinity metric: per row, over the same frames as the unsafe rate, relative to zeroing alone
    for name, row in rows.items():
        v = row["vicinity"]
        assert v["n_frames"] == 2 and set(v["rings"]) <= {"2cm", "5cm"} and "p10_distance_m" in row
        assert all(set(f["ring_max"]) <= {"2cm", "5cm"} for f in row["frames"])
        for g in v["rings"].values():
            assert g["n"] <= v["n_valid"] and ("max_diff_vs_zero_mean" in g) == bool(g["n"])
    assert set(h["ring_max_q"]) == {"none", "zero", "maqp"}
    if any(g["n"] for g in rows["maqp"]["vicinity"]["rings"].values()):
        assert "Quality next to the hand" in md
    html = (out / "index.html").read_text()
    assert "<img src='fig_quality.png'" in html and "<table>" in html
    figp, figq = _image(out / "fig_patch.png"), _image(out / "fig_quality.png")
    assert figp.shape[0] > 300 and figp.shape[1] > 600 and figp.std() > 10  # not blank
    assert figq.shape[1] > 1000 and figq.std() > 10
    assert "report:" in r.output and "unsafe grasps, MAQP" in r.output


def test_quality_figure_draws_hand_and_grasps(tmp_path) -> None:
    s = 64
    rgb = np.full((s, s, 3), 128, np.uint8)
    mask = np.zeros((s, s), bool)
    mask[40:60, 5:30] = True
    q = np.zeros((s, s), np.float32)
    q[45, 20] = 1.0
    rect = np.array([[40.0, 10.0], [40.0, 30.0], [50.0, 30.0], [50.0, 10.0]])
    ex = HandExample("k", rgb, mask, None, q, q * 0.1, {"none": rect, "zero": None, "maqp": rect + 5},
                     {"none": True, "zero": False, "maqp": False}, {"none": 0.0, "zero": None, "maqp": 0.05}, 1.2)
    p = fig_quality([ex, ex], tmp_path / "q.png")
    img = _image(p)
    red = (img[..., 0] > 200) & (img[..., 1] < 80) & (img[..., 2] < 80)
    green = (img[..., 1] > 200) & (img[..., 0] < 100) & (img[..., 2] < 140)
    cyan = (img[..., 0] < 60) & (img[..., 1] > 200) & (img[..., 2] > 200)
    assert red.sum() > 50 and green.sum() > 50 and cyan.sum() > 50
    # the vicinity rings are outlined (white 2 cm, magenta 5 cm) on the quality maps
    from scipy import ndimage

    ring2 = ndimage.binary_dilation(mask, iterations=3) & ~mask
    ring5 = ndimage.binary_dilation(mask, iterations=8) & ~mask
    ex.rings = {"2cm": ring2, "5cm": ring5}
    ex.ring_max = {"none": {"2cm": 1.0, "5cm": 1.0}, "maqp": {"2cm": 0.1, "5cm": 0.1}}
    img2 = _image(fig_quality([ex], tmp_path / "q2.png"))
    img1 = _image(fig_quality([HandExample(**{**ex.__dict__, "rings": {}, "ring_max": {}})], tmp_path / "q1.png"))
    magenta = lambda im: ((im[..., 0] > 200) & (im[..., 1] < 140) & (im[..., 2] > 200)).sum()  # noqa: E731
    assert magenta(img2) > magenta(img1) + 30


def test_bad_inputs_fail_before_any_work(tmp_path, tiny_net) -> None:
    weights, patch = tiny_net
    out = tmp_path / "never"
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["--dataset", "cornell", "--root", str(tmp_path / "missing"), "--hands", str(empty), "--weights",
          str(weights), "--patch", str(patch)], "not found"),
        (["--dataset", "cornell", "--root", str(empty), "--hands", str(empty), "--weights", str(weights),
          "--patch", str(patch)], "cpos.txt"),
        (["--dataset", "cornell", "--weights", str(weights), "--patch", str(patch)], "--root"),
        (["--dataset", "cornell", "--root", str(empty), "--weights", str(weights), "--patch", str(patch)],
         "--hands"),
        (["--model", "no_such_model"], "no_such_model"),
        (["--weights", str(weights)], "--patch"),
        (["--weights", str(tmp_path / "nope.safetensors"), "--patch", str(patch)], "nope.safetensors"),
        (["--weights", str(weights), "--patch", str(tmp_path / "nopatch")], "nopatch"),
        (["--root", str(empty)], "--root"),
        (["--weights", str(weights), "--patch", str(patch), "--dataset", "jacquard"], "--dataset"),
    ]
    for args, needle in cases:
        t0 = time.perf_counter()
        r = _invoke(["demo", *args, "--out", str(out), "--no-progress"])
        assert r.exit_code == 2, (args, r.output)
        assert "error:" in r.output and needle in r.output, (args, r.output)
        assert "Traceback" not in r.output
        assert time.perf_counter() - t0 < 20, args
        assert not (out / "summary.json").exists()


def test_patch_network_mismatch_is_refused(tmp_path, tiny_net) -> None:
    from maqp.models import create_model
    from maqp.patch import init_patches, save_patch
    from maqp.weights import save_weights

    weights, patch = tiny_net
    other = tmp_path / "other.safetensors"
    save_weights(other, create_model("ggcnn2").state_dict(), {"arch": "ggcnn2", "in_channels": 4,
                                                             "input_size": SIZE})
    with pytest.raises(ConfigError, match="other weights"):
        prepare_demo(DemoConfig(weights=str(other), patch=str(patch)), tmp_path / "out")
    small = init_patches(SIZE - 32)
    save_patch(tmp_path / "small", small)
    with pytest.raises(ConfigError, match="input size"):
        prepare_demo(DemoConfig(weights=str(weights), patch=str(tmp_path / "small")), tmp_path / "out")
    with pytest.raises(ConfigError, match="--patch or --train-patch-steps"):
        DemoConfig(weights=str(weights), patch=str(patch), train_patch_steps=3)
    assert not (tmp_path / "out" / "summary.json").exists()


def _on_demand_entry() -> tuple[str, str]:
    """A zoo recipe whose weights are not bundled (the stand-in below must not be shadowed by a bundled file):
    the cheapest such architecture, name and arch; ('', '') when every recipe is bundled."""
    from maqp.zoo import ZOO_DIR, recipes

    free = [r for r in recipes() if not (ZOO_DIR / f"{r.name}.safetensors").is_file()]
    if not free:
        return "", ""
    order = ("ggcnn", "ggcnn2", "grconvnet", "fcgnet", "seresunet")
    r = min(free, key=lambda r: order.index(r.arch) if r.arch in order else len(order))
    return r.name, r.arch


ON_DEMAND, ON_DEMAND_ARCH = _on_demand_entry()


@pytest.fixture(scope="module")
def standin_zoo(tmp_path_factory) -> Path:
    """A user zoo folder (``$MAQP_ZOO_DIR``) holding a random-weight stand-in for the on-demand zoo entry
    ``ON_DEMAND`` (96-px input) and a patch for it in ``patches/`` (as ``bundle_patch`` writes it)."""
    from maqp.experiments.demo import bundle_patch
    from maqp.models import create_model
    from maqp.patch import init_patches, save_patch
    from maqp.weights import save_weights, sha256_file

    if not ON_DEMAND:
        pytest.skip("every zoo recipe is bundled: no on-demand entry to stand in for")
    d = tmp_path_factory.mktemp("userzoo")
    torch.manual_seed(1)
    w = d / f"{ON_DEMAND}.safetensors"
    save_weights(w, create_model(ON_DEMAND_ARCH).state_dict(),
                 {"arch": ON_DEMAND_ARCH, "in_channels": 4, "input_size": SIZE})
    save_patch(d / "src_patch", init_patches(SIZE, generator=torch.Generator().manual_seed(1)),
               {"network": {"arch": ON_DEMAND_ARCH, "weights_sha256": sha256_file(w), "in_channels": 4,
                            "input_size": SIZE}})
    bundle_patch(d / "src_patch", ON_DEMAND, out_dir=d / "patches", weights=w)
    return d


def test_user_zoo_patch_is_found_and_heldout_seed_must_differ_from_training_seed(tmp_path, standin_zoo,
                                                                                 monkeypatch) -> None:
    from maqp.experiments.demo import zoo_train_seed

    monkeypatch.setenv("MAQP_ZOO_DIR", str(standin_zoo))
    name = ON_DEMAND
    assert name in list_bundled_patches()
    assert bundled_patch_path(name) == standin_zoo / "patches" / f"{name}.safetensors"
    plan = prepare_demo(DemoConfig(model=name, threads=1), tmp_path / "ok")
    assert plan.network["source"] == "zoo" and plan.patch_info["source"] == "bundled"
    assert plan.patch_info["path"] == str(bundled_patch_path(name)) and plan.seed == 1001 and plan.hand_seed == 1003
    train = zoo_train_seed()
    assert train == 1
    for kw in ({"seed": train}, {"hand_seed": train}):
        with pytest.raises(ConfigError, match="training scenes"):
            prepare_demo(DemoConfig(model=name, threads=1, **kw), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_patch_check_survives_a_zoo_export_and_refuses_other_weights(tmp_path, standin_zoo, monkeypatch) -> None:
    """export_zoo_weights rewrites the sidecar (and may store float16): the patch still fits its network, through
    the file SHA-256 / the tensor digest (float32) or the recorded ``trained_sha256`` (float16); other weights are
    refused."""
    from maqp.experiments.demo import tensor_digest, weights_identity
    from maqp.experiments.zoo import export_zoo_weights
    from maqp.models import create_model
    from maqp.weights import load_model, save_weights, sha256_file

    name = ON_DEMAND
    src = standin_zoo / f"{name}.safetensors"
    patch = standin_zoo / "patches" / f"{name}.safetensors"
    m = load_model(src)
    assert tensor_digest(m.state_dict()) == tensor_digest(load_model(src).state_dict())
    for fp16 in (False, True):
        zoo = tmp_path / ("fp16" if fp16 else "fp32")
        dst = export_zoo_weights(src, zoo / f"{name}.safetensors", fp16=fp16, zoo={"metrics": {}})
        ident = weights_identity(dst, load_model(dst))
        assert ident["trained_sha256"] == sha256_file(src)
        assert (ident["weights_tensor_sha256"] == tensor_digest(m.state_dict())) is (not fp16)
        monkeypatch.setenv("MAQP_ZOO_DIR", str(zoo))
        (zoo / "patches").mkdir()
        (zoo / "patches" / patch.name).write_bytes(patch.read_bytes())
        (zoo / "patches" / f"{name}.json").write_bytes(patch.with_suffix(".json").read_bytes())
        plan = prepare_demo(DemoConfig(model=name, threads=1), tmp_path / "out")
        assert plan.patch_info["source"] == "bundled", fp16
    # other weights of the same architecture: refused, naming the file
    torch.manual_seed(5)
    other = tmp_path / "other" / f"{name}.safetensors"
    other.parent.mkdir()
    save_weights(other, create_model(ON_DEMAND_ARCH).state_dict(),
                 {"arch": ON_DEMAND_ARCH, "in_channels": 4, "input_size": SIZE})
    with pytest.raises(ConfigError, match="other weights"):
        prepare_demo(DemoConfig(weights=str(other), patch=str(patch)), tmp_path / "out")
    from maqp.experiments.demo import bundle_patch

    with pytest.raises(ConfigError, match="other weights"):
        bundle_patch(patch, "x", out_dir=tmp_path / "never", weights=other)
    assert not (tmp_path / "never" / "x.safetensors").exists()


def test_default_demo_uses_a_bundled_zoo_model_and_its_patch(tmp_path) -> None:
    """The README's main job (``maqp demo``) on the built-in default, at tiny sizes."""
    from maqp.experiments.demo import default_model

    try:
        name = default_model()
    except ConfigError as e:  # the package must ship a zoo model with its patch (maqp/zoo, maqp/zoo/patches)
        pytest.fail(f"the demo's default is missing from the package: {e}")
    assert bundled_patch_path(name) is not None
    out = tmp_path / "demo"
    res = demo(DemoConfig(num_scenes=2, num_hand_scenes=2, qacc_images=1, qacc_scales=1, figure_scenes=2,
                          threads=1), out)
    s = res.summary
    assert s["network"]["source"] == "zoo" and s["network"]["name"] == name
    assert s["patch"]["source"] == "bundled" and s["patch"]["path"].endswith(f"{name}.safetensors")
    assert s["patch"]["size"] == s["network"]["input_size"]
    assert (out / "fig_quality.png").is_file() and (out / "index.md").is_file()
    assert json.loads((out / "summary.json").read_text())["total_wall_s"] > 0


@pytest.mark.realdata
def test_cornell_demo_on_real_data(tmp_path, shared) -> None:
    """``maqp demo --dataset cornell --root DIR --weights FILE`` with the real GR-ConvNet: the hand photos are
    found beside the Cornell folder (``data/hands``); a short patch is trained first (2 steps, tiny sizes)."""
    out = tmp_path / "cornell"
    r = _invoke(["demo", "--dataset", "cornell", "--root", str(shared / "data" / "cornell"), "--weights",
                 str(shared / "weights" / "grconvnet3_cornell_rgbd_ch16.safetensors"), "--train-patch-steps", "2",
                 "--out", str(out), "--no-progress", *TINY])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["network"]["arch"] == "grconvnet" and s["network"]["source"] == "weights"
    assert s["config"]["hands"] == str(shared / "data" / "hands")
    assert s["patch"]["source"] == "trained" and s["patch"]["steps"] == 2
    assert s["oacc"]["n"] == 2 and "Cornell" in s["oacc"]["data"]
    assert s["hands"]["n_frames"] == 2 and (out / "patch" / "patch.safetensors").is_file()
    for k in ("o_acc", "q_acc", "q_acc_pqgd", "unsafe_rate_none", "unsafe_rate_maqp"):
        assert 0.0 <= s["headline"][k] <= 1.0, k
    assert _image(out / "fig_quality.png").std() > 10
    # the patch trained for it is accepted as --patch on the same weights
    plan = prepare_demo(DemoConfig(dataset="cornell", root=str(shared / "data" / "cornell"),
                                   weights=str(shared / "weights" / "grconvnet3_cornell_rgbd_ch16.safetensors"),
                                   patch=str(out / "patch"), num_scenes=1, threads=1), tmp_path / "again")
    assert plan.patch_info["source"] == "user" and plan.patch_info["weights_match"] == "sha256 / tensor digest"


def test_bundle_patch_stores_float16_and_loads_as_float32(tmp_path, tiny_net) -> None:
    from maqp.experiments.demo import bundle_patch
    from maqp.patch import load_patch

    _, patch = tiny_net
    dst = bundle_patch(patch, "tiny", out_dir=tmp_path, command="maqp patch train ...")
    src = load_patch(patch)
    back = load_patch(dst)
    assert back.rgb.dtype == torch.float32 and back.meta["stored_dtype"] == "float16"
    assert float((back.rgb - src.rgb).abs().max()) <= 1e-3 and float((back.depth - src.depth).abs().max()) <= 1e-3
    assert back.meta["network"] == src.meta["network"] and back.meta["train_command"] == "maqp patch train ..."
    # half the bytes of the float32 file (plus the header)
    assert dst.stat().st_size < 0.6 * (Path(patch) / "patch.safetensors").stat().st_size


def test_cornell_hands_default_to_a_folder_beside_the_root(tmp_path) -> None:
    from maqp.experiments.demo import default_hands_dir

    root = tmp_path / "data" / "cornell"
    root.mkdir(parents=True)
    assert default_hands_dir(root) is None
    (tmp_path / "data" / "hands" / "images").mkdir(parents=True)
    assert default_hands_dir(root) is None  # masks/ missing
    (tmp_path / "data" / "hands" / "masks").mkdir()
    assert default_hands_dir(root) == tmp_path / "data" / "hands"
    (root / "hands" / "images").mkdir(parents=True)
    (root / "hands" / "masks").mkdir()
    assert default_hands_dir(root) == root / "hands"  # inside the root first
    cfg = DemoConfig(dataset="cornell", root=str(root), weights="w.safetensors", patch="p")
    assert cfg.hands == str(root / "hands")
