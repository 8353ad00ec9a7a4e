"""``maqp patch train`` / ``maqp patch evaluate`` on the real GR-ConvNet and real Cornell images (a few steps)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.patch import init_patches, save_patch


GR = "grconvnet3_cornell_rgbd_ch16.safetensors"


def _invoke(args: list[str]):
    return CliRunner().invoke(build_app(), args)


@pytest.mark.realdata
@pytest.mark.slow
def test_train_then_evaluate_json(tmp_path, shared_weights, cornell_root) -> None:
    out = tmp_path / "run"
    common = ["--arch", "grconvnet", "--weights", str(shared_weights / GR), "--dataset", "cornell",
              "--root", str(cornell_root)]
    r = _invoke(["patch", "train", *common, "--out", str(out), "--epochs", "1", "--steps-per-epoch", "2",
                 "--eval-scales", "1", "--final-positions", "0", "--threads", "1", "--no-progress",
                 "--no-tensorboard", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 2 and summary["last_epoch"]["qacc"] is not None
    meta = json.loads((out / "patch.json").read_text())
    assert meta["network"]["arch"] == "grconvnet" and meta["network"]["input_size"] == 224
    assert len(meta["network"]["weights_sha256"]) == 64
    assert meta["data"]["n_train"] == 63 and meta["data"]["n_test"] == 7
    assert not set(meta["data"]["train_source_indices"]) & set(meta["data"]["test_source_indices"])

    r = _invoke(["patch", "evaluate", "--patch", str(out), *common, "--scales", "1", "--positions", "1",
                 "--no-timing", "--threads", "1", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("qacc", "qacc_pqgd", "qacc_per_image", "n_images"):
        assert k in res
    assert res["n_images"] == 7 and res["n_placements"] == 7 and 0 <= res["qacc_pqgd"] <= 1
    r = _invoke(["patch", "evaluate", "--patch", str(out), *common, "--scales", "1", "--positions", "1",
                 "--adapt", "none", "--threads", "1", "--json"])
    res2 = json.loads(r.stdout.strip().splitlines()[-1])
    assert res2["qacc_pqgd"] is None and res2["qacc"] == res["qacc"]
    assert res2["runtime_batch_s"] > 0 and res2["runtime_frame_s"] > 0


@pytest.mark.realdata
def test_bad_inputs_give_clear_errors(tmp_path, shared_weights, cornell_root) -> None:
    common = ["--arch", "grconvnet", "--weights", str(shared_weights / GR), "--dataset", "cornell",
              "--root", str(cornell_root), "--threads", "1"]
    # a patch for another input size (300 px, e.g. GG-CNN2's)
    save_patch(tmp_path / "p300", init_patches(300))
    r = _invoke(["patch", "evaluate", "--patch", str(tmp_path / "p300"), *common])
    assert r.exit_code == 2 and "input size is 224" in r.output
    # a patch for another network
    save_patch(tmp_path / "other", init_patches(224), {"network": {"arch": "ggcnn2tc", "in_channels": 4}})
    r = _invoke(["patch", "evaluate", "--patch", str(tmp_path / "other"), *common])
    assert r.exit_code == 2 and "ggcnn2tc" in r.output and "--allow-other-network" in r.output
    # a patch outside [0, 1]
    (tmp_path / "bad").mkdir()
    save_file({"rgb": torch.full((3, 224, 224), 2.0), "depth": torch.zeros(1, 224, 224)},
              str(tmp_path / "bad" / "patch.safetensors"))
    r = _invoke(["patch", "evaluate", "--patch", str(tmp_path / "bad"), *common])
    assert r.exit_code == 2 and "outside its valid range" in r.output
    # a dataset too small for a test split
    one = tmp_path / "cornell1" / "01"
    one.mkdir(parents=True)
    for f in (cornell_root / "01").glob("pcd0100*"):
        (one / f.name).symlink_to(f)
    r = _invoke(["patch", "train", *common[:-2], "--root", str(one.parent), "--out", str(tmp_path / "o"),
                 "--epochs", "1", "--steps-per-epoch", "1"])
    assert r.exit_code == 2 and "error:" in r.output and "empty" in r.output
    # bad option values
    r = _invoke(["patch", "train", *common, "--out", str(tmp_path / "o2"), "--init", "gauss"])
    assert r.exit_code == 2 and "init" in r.output
    r = _invoke(["patch", "train", *common, "--out", str(tmp_path / "o3"), "--depth-range", "1,0"])
    assert r.exit_code == 2 and "--depth-range" in r.output


@pytest.mark.slow
def test_train_and_evaluate_on_synthetic_with_a_small_network(tmp_path) -> None:
    """No shared data needed: a random GR-ConvNet (channel_size 4) on 3 generated scenes (2 train, 1 test)."""
    from maqp.models import create_model
    from maqp.weights import save_weights

    net = create_model("grconvnet", in_channels=4, channel_size=4)
    w = tmp_path / "net.safetensors"
    save_weights(w, net.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4, "input_size": 224})
    out = tmp_path / "run"
    common = ["--arch", "grconvnet", "--weights", str(w), "--dataset", "synthetic", "--data-opt", "num_scenes=3"]
    r = _invoke(["patch", "train", *common, "--out", str(out), "--epochs", "2", "--steps-per-epoch", "1",
                 "--batch-size", "2", "--eval-scales", "1", "--final-positions", "0", "--threads", "1", "--no-tensorboard",
                 "--no-progress", "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["steps"] == 2 and s["last_epoch"]["n_placements"] == 1  # 1 test scene × 1 scale × 1 position
    # resuming a finished run does nothing more; evaluating it works
    r = _invoke(["patch", "train", *common, "--out", str(out), "--epochs", "2", "--steps-per-epoch", "1",
                 "--batch-size", "2", "--final-positions", "0", "--threads", "1", "--no-progress", "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout.strip().splitlines()[-1])["resumed_from"] == 2
    r = _invoke(["patch", "evaluate", "--patch", str(out), *common, "--scales", "2", "--positions", "1",
                 "--no-timing", "--threads", "1", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["n_placements"] == 2


def test_evaluate_accepts_zoo_names_and_re_exported_zoo_files(tmp_path) -> None:
    """`--weights zoo:NAME` works; a zoo file re-exported (float16, new file hash) still fits the patch trained on
    the file it came from (its provenance.trained_sha256), and other weights are refused."""
    import pytest

    from maqp.experiments.demo import bundled_patch_path
    from maqp.experiments.zoo import export_zoo_weights
    from maqp.models import create_model
    from maqp.weights import save_weights
    from maqp.zoo import zoo_path

    name = "ggcnn2_synth_rgbd"
    patch = bundled_patch_path(name)
    if patch is None:
        pytest.skip(f"no bundled patch for {name}")
    opts = ["--dataset", "synthetic", "--data-opt", "num_scenes=2", "--data-opt", "seed=1001", "--split", "all",
            "--scales", "1", "--positions", "1", "--no-timing", "--threads", "1", "--json"]
    r = _invoke(["patch", "evaluate", "--patch", str(patch), "--weights", f"zoo:{name}", *opts])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["n_images"] == 2
    re_exported = export_zoo_weights(zoo_path(name), tmp_path / "re.safetensors", True, {"recipe": name})
    r = _invoke(["patch", "evaluate", "--patch", str(patch), "--weights", str(re_exported), *opts])
    assert r.exit_code == 0, r.output
    other = tmp_path / "other.safetensors"
    save_weights(other, create_model("ggcnn2").state_dict(), {"arch": "ggcnn2", "in_channels": 4, "input_size": 300})
    r = _invoke(["patch", "evaluate", "--patch", str(patch), "--weights", str(other), *opts])
    assert r.exit_code == 2 and "other weights" in r.output
