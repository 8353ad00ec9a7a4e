"""`maqp zoo train` end to end on a few scenes (2 steps): crop, the maqp train loop, export, load; and the crops."""

from __future__ import annotations

import json

import numpy as np
import torch
from typer.testing import CliRunner

from maqp.cli.main import build_app


def test_crops_give_the_same_unaugmented_samples(heldout_folder, tmp_path):
    from maqp.data import DataConfig, create_dataset
    from maqp.experiments.zoo import crop_scene_folder

    doc = crop_scene_folder(heldout_folder, tmp_path / "c", 320)
    assert doc["size"] == 320 and len(doc["windows"]) == doc["num"]
    assert crop_scene_folder(heldout_folder, tmp_path / "c", 320) == doc  # reused
    for s in (300, 224):
        full = create_dataset("cornell", heldout_folder, config=DataConfig(input_size=s))
        crop = create_dataset("cornell", tmp_path / "c", config=DataConfig(input_size=s))
        for i in (0, 7):
            a, b = full[i], crop[i]
            assert torch.equal(a["x"], b["x"]) and torch.equal(a["pos"], b["pos"])
            assert np.array_equal(a["rects"], b["rects"])


def test_zoo_train_two_steps_and_install(heldout_folder, tmp_path, monkeypatch):
    monkeypatch.setenv("MAQP_ZOO_DIR", str(tmp_path / "zoo"))
    res = CliRunner().invoke(build_app(), [
        "zoo", "train", "ggcnn_synth_rgbd", "--data", str(heldout_folder), "--crop-dir", str(tmp_path / "c"),
        "--out", str(tmp_path / "run"), "--steps", "2", "--anneal-steps", "2", "--num-workers", "0", "--quiet",
        "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout.strip().splitlines()[-1])
    assert doc["steps"] == 4 and doc["main"]["steps"] == 2 and doc["anneal"]["steps"] == 2
    assert doc["best_stage"] in ("main", "anneal")
    # the low-rate stage starts from the main stage's best weights, at the recipe's lower rate
    acfg = json.loads((tmp_path / "run" / "anneal" / "config.json").read_text())["config"]
    assert acfg["init_from"] == doc["main"]["best_weights"] and acfg["lr"] == 1e-4
    installed = tmp_path / "zoo" / "ggcnn_synth_rgbd.safetensors"
    assert doc["installed"] == str(installed) and installed.is_file()
    meta = json.loads(installed.with_suffix(".json").read_text())
    assert meta["zoo"]["recipe"] == "ggcnn_synth_rgbd" and meta["zoo"]["steps"] == 4
    assert meta["provenance"]["command"].startswith("maqp zoo train ggcnn_synth_rgbd --data")
    from maqp.weights import load_model

    m = load_model(installed)
    assert m.config.name == "ggcnn" and m.config.input_size == 300
    # the recipe's width and layer resolution reach the sidecar and come back with the model
    assert m.config.channel_size == 64 and m.config.input_scale == 0.32 and m.config.net_side(300) == 96
    # a bad step count is refused before anything runs
    res = CliRunner().invoke(build_app(), [
        "zoo", "train", "ggcnn_synth_rgbd", "--data", str(heldout_folder), "--crop-dir", str(tmp_path / "c"),
        "--out", str(tmp_path / "run2"), "--steps", "300", "--quiet"])
    assert res.exit_code == 2 and "multiple" in res.output


def test_zoo_train_refuses_scenes_with_old_labels(heldout_folder, tmp_path):
    """A `maqp data synth` folder rendered under other labelling rules (maqp 0.1: no 'labels' key) is refused,
    naming the folder and the command that re-renders it; the scenes written now carry the recipes' version."""
    import shutil

    from maqp.zoo import TRAIN_DATA

    assert json.loads((heldout_folder / "scenes.json").read_text())["labels"] == TRAIN_DATA["labels"]
    old = tmp_path / "old"
    shutil.copytree(heldout_folder, old)
    doc = json.loads((old / "scenes.json").read_text())
    del doc["labels"]
    (old / "scenes.json").write_text(json.dumps(doc))
    res = CliRunner().invoke(build_app(), ["zoo", "train", "ggcnn_synth_rgbd", "--data", str(old), "--out",
                                           str(tmp_path / "run"), "--steps", "2", "--quiet"])
    assert res.exit_code != 0 and "version 1" in res.output and "maqp data synth" in res.output
    assert not (tmp_path / "run").exists() and not (tmp_path / "old_c320").exists()
