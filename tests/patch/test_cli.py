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


def _small_grconvnet(tmp_path):
    from maqp.models import create_model
    from maqp.weights import save_weights

    net = create_model("grconvnet", in_channels=4, channel_size=4)
    w = tmp_path / "net.safetensors"
    save_weights(w, net.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4, "input_size": 224})
    return w


def _photo_masks(root, n: int = 4):
    import numpy as np
    from PIL import Image

    (root / "masks").mkdir(parents=True)
    for i in range(n):
        m = np.zeros((90, 120), np.uint8)
        m[10:80, 20 + 4 * i:90] = 255
        Image.fromarray(m).save(root / "masks" / f"p{i}.png")
    return root


def test_mask_aware_flags_round_trip_into_the_sidecar(tmp_path) -> None:
    """--mask-source / --train-hands / --vicinity-weight ... reach patch.json; evaluate reports the rings and, with
    --mask-source hands, warns about photos the patch was trained on."""
    w = _small_grconvnet(tmp_path)
    photos = _photo_masks(tmp_path / "hands")
    out = tmp_path / "run"
    common = ["--arch", "grconvnet", "--weights", str(w), "--dataset", "synthetic", "--data-opt", "num_scenes=3"]
    r = _invoke(["patch", "train", *common, "--out", str(out), "--epochs", "1", "--steps-per-epoch", "1",
                 "--batch-size", "2", "--eval-every", "0", "--final-positions", "0", "--threads", "1",
                 "--no-tensorboard", "--no-progress", "--json", "--mask-source", "hands", "--train-hands",
                 str(photos), "--synthetic-hands", "2", "--hands-split-seed", "3", "--hands-train-fraction", "0.5",
                 "--hand-length", "0.5,0.8", "--over-prob", "0.7", "--reveal-dilate-px", "1",
                 "--vicinity-weight", "0.5", "--band-px", "12", "--band-inner-px", "1", "--far-px", "20",
                 "--vicinity-margin", "0.05", "--vicinity-topk", "8"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["mask_source"] == "hands" and summary["vicinity_weight"] == 0.5
    meta = json.loads((out / "patch.json").read_text())
    st = meta["settings"]
    assert st["mask_source"] == "hands" and st["train_hands"] == str(photos) and st["synthetic_hands"] == 2
    assert st["hands_split_seed"] == 3 and st["hand_masks"] == {"length_frac": [0.5, 0.8], "flip_prob": 0.5,
                                                               "over_prob": 0.7, "object_height": 0.01,
                                                               "dilate_px": 1}
    assert {k: st["loss"][k] for k in ("vicinity_weight", "band_px", "band_inner_px", "far_px", "vicinity_margin",
                                       "vicinity_topk")} == {"vicinity_weight": 0.5, "band_px": 12,
                                                             "band_inner_px": 1, "far_px": 20,
                                                             "vicinity_margin": 0.05, "vicinity_topk": 8}
    photos_rec = meta["data"]["hand_masks"]["photos"]
    train_stems = photos_rec["split"]["train"]
    assert len(train_stems) == 2 and photos_rec["files"] == [f"masks/{s}.png" for s in train_stems]

    ev = ["patch", "evaluate", "--patch", str(out), *common, "--split", "all", "--scales", "1", "--positions", "1",
          "--no-timing", "--threads", "1", "--adapt", "none", "--json"]
    r = _invoke(ev)
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["mask_source"] == "square" and res["patch_mask_source"] == "hands"
    assert res["vicinity"]["geometry"] == "px" and res["vicinity"]["radii_px"] == [20.0, 50.0]
    assert set(res["vicinity"]["aqp"]["rings"]) <= {"2cm", "5cm"}
    # hands: the evaluation part of the same split, disjoint from the training photos
    r = _invoke([*ev, "--mask-source", "hands", "--eval-hands", str(photos), "--hands-split-seed", "3",
                 "--synthetic-hands", "2"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    files = res["hand_masks"]["photos"]["files"]
    assert res["mask_source"] == "hands" and not {f.split("/")[1][:-4] for f in files} & set(train_stems)
    assert res["hand_photo_overlap_with_training"] == []
    # another split seed overlaps the training photos: said on stderr and recorded
    r = _invoke([*ev, "--mask-source", "hands", "--eval-hands", str(photos), "--hands-split-seed", "4",
                 "--hands-train-fraction", "0.01", "--synthetic-hands", "0"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["hand_photo_overlap_with_training"] and "warning" in r.output


def test_mask_aware_bad_cli_inputs(tmp_path) -> None:
    w = _small_grconvnet(tmp_path)
    (tmp_path / "empty" / "images").mkdir(parents=True)
    common = ["patch", "train", "--arch", "grconvnet", "--weights", str(w), "--dataset", "synthetic",
              "--data-opt", "num_scenes=2", "--epochs", "1", "--steps-per-epoch", "1", "--threads", "1",
              "--no-progress", "--no-tensorboard"]
    r = _invoke([*common, "--out", str(tmp_path / "a"), "--mask-source", "hands", "--train-hands",
                 str(tmp_path / "empty")])
    assert r.exit_code == 2 and "no masks/*.png" in r.output and str(tmp_path / "empty") in r.output
    r = _invoke([*common, "--out", str(tmp_path / "b"), "--vicinity-weight", "1", "--band-px", "224"])
    assert r.exit_code == 2 and "as wide as the 224-px crop" in r.output
    r = _invoke([*common, "--out", str(tmp_path / "c"), "--mask-source", "disc"])
    assert r.exit_code == 2 and "mask_source" in r.output
    r = _invoke([*common, "--out", str(tmp_path / "d"), "--hand-length", "0.9,0.2", "--mask-source", "hands"])
    assert r.exit_code == 2 and "--hand-length" in r.output
