"""``maqp weights import`` / ``maqp weights info`` through typer's CliRunner."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.weights import load_weights, save_weights
from tests.weights._helpers import call, legacy_file, pkl, s


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def _ggcnn_checkpoint(tmp_path: Path) -> tuple[Path, dict[str, torch.Tensor]]:
    models = pytest.importorskip("maqp.models")
    torch.manual_seed(0)
    sd = models.create_model("ggcnn", in_channels=1, channel_size=16).state_dict()
    src = tmp_path / "ggcnn_epoch_01.pt"
    torch.save({"epoch": 1, "state_dict": sd}, src, _use_new_zipfile_serialization=False)
    return src, sd


def test_import_then_info(tmp_path: Path, runner: CliRunner) -> None:
    src, sd = _ggcnn_checkpoint(tmp_path)
    out = tmp_path / "g.safetensors"
    app = build_app()
    r = runner.invoke(app, ["weights", "import", str(src), "--arch", "ggcnn", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output and "in_channels=1" in r.output and "channel_size=16" in r.output
    got, meta = load_weights(out)
    assert all(torch.equal(got[k], v) for k, v in sd.items())
    assert meta["provenance"]["command"].startswith("maqp weights import ")
    assert "--arch ggcnn" in meta["provenance"]["command"]

    r = runner.invoke(app, ["weights", "info", str(out), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["kind"] == "safetensors" and info["tensors"] == len(sd)
    assert info["parameters"] == sum(v.numel() for v in sd.values())
    assert info["sidecar"]["arch"] == "ggcnn" and info["inferred"]["arch"] == "ggcnn"

    r = runner.invoke(app, ["weights", "info", str(out)])
    assert r.exit_code == 0 and "recognised as: ggcnn (in_channels=1, channel_size=16)" in r.output
    assert '"arch": "ggcnn"' in r.output


def test_info_on_a_torch_checkpoint_and_plain_safetensors(tmp_path: Path, runner: CliRunner) -> None:
    src, sd = _ggcnn_checkpoint(tmp_path)
    app = build_app()
    r = runner.invoke(app, ["weights", "info", str(src), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["kind"] == "torch checkpoint (legacy format)" and info["container"] == "state_dict"
    assert info["extra_keys"] == ["epoch"] and info["tensors"] == len(sd)
    bare = tmp_path / "bare.safetensors"
    save_weights(bare, {"fc.weight": torch.zeros(2, 3)}, {})
    bare.with_suffix(".json").unlink()
    r = runner.invoke(app, ["weights", "info", str(bare)])
    assert r.exit_code == 0 and "unknown architecture" in r.output and "sidecar: none" in r.output
    assert "parameters: 6" in r.output


def test_cli_errors_exit_2(tmp_path: Path, runner: CliRunner) -> None:
    src, _ = _ggcnn_checkpoint(tmp_path)
    app = build_app()
    out = tmp_path / "x.safetensors"
    r = runner.invoke(app, ["weights", "import", str(src), "--arch", "ggcnn2", "--out", str(out)])
    assert r.exit_code == 2 and "error:" in r.output and "do not fit ggcnn2" in r.output
    assert not out.exists()
    r = runner.invoke(app, ["weights", "import", str(src), "--arch", "ggcnn", "--out", str(out), "--in-channels", "4"])
    assert r.exit_code == 2 and "conv1.weight" in r.output
    r = runner.invoke(app, ["weights", "info", str(tmp_path / "nope.safetensors")])
    assert r.exit_code == 2 and "error: no such file" in r.output
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    evil.write_bytes(legacy_file(pkl(call("os", "system", s(f"touch {marker}")))))
    for args in (["weights", "info", str(evil)], ["weights", "import", str(evil), "--arch", "ggcnn", "--out", str(out)]):
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and "refused to load" in r.output and "os.system" in r.output
        assert "Traceback" not in r.output
    assert not marker.exists() and not out.exists()


def _error_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), output
    assert "Traceback" not in output
    return lines[0]


def test_import_refuses_an_existing_out_unless_overwrite(tmp_path: Path, runner: CliRunner) -> None:
    src, sd = _ggcnn_checkpoint(tmp_path)
    out = tmp_path / "g.safetensors"
    app = build_app()
    args = ["weights", "import", str(src), "--arch", "ggcnn", "--out", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    before = (out.read_bytes(), out.with_suffix(".json").read_text())
    r = runner.invoke(app, args)
    assert r.exit_code == 2
    assert "g.safetensors and" in _error_line(r.output) and "already exist; pass --overwrite" in r.output
    assert (out.read_bytes(), out.with_suffix(".json").read_text()) == before
    out.unlink()  # a sidecar alone is protected too
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "g.json already exists" in _error_line(r.output) and not out.exists()
    r = runner.invoke(app, [*args, "--overwrite"])
    assert r.exit_code == 0, r.output
    got, meta = load_weights(out)
    assert all(torch.equal(got[k], v) for k, v in sd.items()) and meta["arch"] == "ggcnn"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.json", "g.safetensors", src.name]


def test_unwritable_out_is_one_line(tmp_path: Path, runner: CliRunner) -> None:
    import os

    src, _ = _ggcnn_checkpoint(tmp_path)
    app = build_app()
    outs = {
        tmp_path / ("x" * 300) / "g.safetensors": "cannot write",  # ENAMETOOLONG (was a traceback)
        tmp_path / "nofolder" / "g.safetensors": "does not exist",
        tmp_path / src.name / "g.safetensors": "does not exist",  # the 'folder' is a file
    }
    (tmp_path / "side.json").mkdir()
    outs[tmp_path / "side.safetensors"] = "side.json is a directory"
    if os.path.isdir("/sys") and not os.access("/sys", os.W_OK):
        outs[Path("/sys/maqp-test.safetensors")] = "cannot write"
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        outs[ro / "g.safetensors"] = "cannot write"
    for out, needle in outs.items():
        r = runner.invoke(app, ["weights", "import", str(src), "--arch", "ggcnn", "--out", str(out)])
        assert r.exit_code == 2, (out, r.output, r.exception)
        assert needle in _error_line(r.output), (out, r.output)
        assert not os.path.lexists(out)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "ro") == ["ggcnn_epoch_01.pt", "side.json"]


def test_max_size_option(tmp_path: Path, runner: CliRunner) -> None:
    src, sd = _ggcnn_checkpoint(tmp_path)  # ~66 KB of float32 weights
    app = build_app()
    out = tmp_path / "g.safetensors"
    base = ["weights", "import", str(src), "--arch", "ggcnn", "--out", str(out)]
    r = runner.invoke(app, [*base, "--max-size", "20KB"])
    assert r.exit_code == 2 and "storages declare" in _error_line(r.output) and "max_bytes=19.5 KiB" in r.output
    assert not out.exists()
    r = runner.invoke(app, ["weights", "info", str(src), "--max-size", "20KB"])
    assert r.exit_code == 2 and "refused (limit ImportLimits.max_bytes" in _error_line(r.output)
    r = runner.invoke(app, [*base, "--max-size", "lots"])
    assert r.exit_code == 2 and "--max-size 'lots'" in _error_line(r.output)
    r = runner.invoke(app, [*base, "--max-size", "1MiB"])
    assert r.exit_code == 0, r.output
    assert "--max-size 1MiB" in load_weights(out)[1]["provenance"]["command"]
