"""The zoo registry, 'zoo:NAME' resolution in load_model, float16 storage, and every bundled file + card."""

from __future__ import annotations

import re

import pytest
import torch

from maqp.errors import ConfigError, WeightsError
from maqp.weights import load_model, load_weights, save_weights
from maqp.zoo import ZOO_DIR, get_recipe, list_zoo, recipes, resolve_zoo_spec, zoo_path

BUNDLED = [r.name for r in recipes() if r.bundled]


def test_recipes_are_unique_and_known_architectures():
    from maqp.models import list_models

    names = [r.name for r in recipes()]
    assert len(names) == len(set(names)) and names
    assert all(r.arch in list_models() for r in recipes())
    assert all(r.steps % min(r.steps_per_epoch, r.steps) == 0 for r in recipes())
    with pytest.raises(ConfigError, match="unknown zoo model"):
        get_recipe("nope")


def test_zoo_spec_resolution_and_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("MAQP_ZOO_DIR", str(tmp_path))
    assert str(resolve_zoo_spec("some/file.safetensors")) == "some/file.safetensors"
    with pytest.raises(ConfigError, match="unknown zoo model"):
        load_model("zoo:not_a_model")
    with pytest.raises(ConfigError, match="after 'zoo:'"):
        resolve_zoo_spec("zoo:")
    on_demand = [r for r in recipes() if not r.bundled]
    for r in on_demand:  # not produced yet: the error says how
        with pytest.raises(WeightsError, match=f"maqp zoo train {r.name}"):
            zoo_path(r.name)
        (tmp_path / f"{r.name}.safetensors").write_bytes(b"x")  # found in the user zoo once produced
        assert zoo_path(r.name) == tmp_path / f"{r.name}.safetensors"


def test_float16_files_load_as_float32(tmp_path):
    from maqp.models import create_model

    torch.manual_seed(0)
    m = create_model("ggcnn")
    sd16 = {k: v.half() for k, v in m.state_dict().items()}
    p = tmp_path / "m.safetensors"
    save_weights(p, sd16, {"arch": "ggcnn", "in_channels": 4, "channel_size": 32})
    loaded = load_model(p)
    for k, v in loaded.state_dict().items():
        assert v.dtype == torch.float32
        assert torch.equal(v, sd16[k].float())


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_file_loads_strictly_and_has_a_card(name):
    path = ZOO_DIR / f"{name}.safetensors"
    assert path.is_file(), f"bundled zoo file {path} is missing"
    r = get_recipe(name)
    model = load_model(f"zoo:{name}")  # strict: every key, every shape
    assert model.config.name == r.arch
    if r.channel_size is not None:
        assert model.config.channel_size == r.channel_size
    assert all(p.dtype == torch.float32 for p in model.parameters())
    sd, meta = load_weights(path)
    assert meta["storage_dtype"] == ("float16" if r.fp16 else "float32")
    assert all(t.dtype == (torch.float16 if r.fp16 else torch.float32) for t in sd.values() if t.is_floating_point())
    assert meta["zoo"]["recipe"] == name
    oacc = meta["zoo"]["metrics"]["o_acc_single"]
    assert 0.0 <= oacc <= 1.0
    card = (ZOO_DIR / f"{name}.md").read_text()
    # the card states the measured held-out figure and, truthfully, whether it meets the 85 % floor
    assert f"**{100 * oacc:.1f} %**" in card
    assert ("does not meet the 85 % acceptance floor" in card) == (oacc < 0.85)
    size = path.stat().st_size
    assert re.search(rf"\b{size:,}\b|\b{size}\b", card), "the card must state the file size in bytes"
    assert f"maqp zoo train {name}" in card and "O-ACC" in card
    # the file was trained on the recipe's scenes, and the card says which
    assert meta["zoo"]["train_data"]["num_scenes"] == r.num_scenes == r.train_data()["num_scenes"]
    assert r.data_command() in card


def test_list_zoo_reports_sizes():
    rows = {r.name: r for r in list_zoo()}
    assert set(rows) == {r.name for r in recipes()}
    for name in BUNDLED:
        row = rows[name]
        assert row.path is not None and row.size_bytes == (ZOO_DIR / f"{name}.safetensors").stat().st_size
        assert "o_acc_single" in row.metrics


def test_cli_list_json():
    import json

    from typer.testing import CliRunner

    from maqp.cli.main import build_app

    res = CliRunner().invoke(build_app(), ["zoo", "list", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert {m["name"] for m in doc["models"]} == {r.name for r in recipes()}
    res = CliRunner().invoke(build_app(), ["zoo", "evaluate", "nope", "--json"])
    assert res.exit_code == 2 and "unknown zoo model" in res.output


def test_recipe_scene_counts_and_the_warning_for_other_scenes(tmp_path):
    """A recipe names its own training-scene count; `maqp zoo train` warns (stderr) when --data holds other scenes."""
    import json

    from typer.testing import CliRunner

    from maqp.cli.main import build_app
    from maqp.zoo import ZooRecipe

    assert get_recipe("ggcnn2_synth_rgbd").num_scenes == 3000
    assert get_recipe("grconvnet_synth_rgbd_ch16").train_data()["num_scenes"] == 1500
    assert get_recipe("ggcnn2_synth_rgbd").data_command() == "maqp data synth --out DIR --num 3000 --seed 1"
    with pytest.raises(ConfigError, match="num_scenes"):
        ZooRecipe("x", "ggcnn", None, steps=10, num_scenes=5)
    data = tmp_path / "scenes"
    data.mkdir()
    (data / "scenes.json").write_text(json.dumps({"num": 10, "seed": 3, "labels": 2}))
    res = CliRunner().invoke(build_app(), ["zoo", "train", "ggcnn2_synth_rgbd", "--data", str(data), "--out",
                                           str(tmp_path / "run"), "--steps", "1"])
    assert res.exit_code != 0  # no images in the folder: it fails after the warning, writing no run
    assert "holds 10 scenes of seed 3" in res.output and "--num 3000 --seed 1" in res.output
