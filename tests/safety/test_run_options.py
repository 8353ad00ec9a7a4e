"""``maqp run``'s execution and stream options: --precision, temporal reuse, overlap, the summary's record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from maqp.cli.main import build_app

runner = CliRunner()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    from maqp.models import create_model
    from maqp.patch import init_patches, save_patch
    from maqp.weights import save_weights

    torch.manual_seed(0)
    model = create_model("grconvnet", in_channels=4, channel_size=4)
    d = tmp_path_factory.mktemp("w")
    save_weights(d / "tiny.safetensors", model.state_dict(), {"arch": "grconvnet", "in_channels": 4, "channel_size": 4})
    save_patch(d / "patch", init_patches(224), {"network": {"arch": "grconvnet", "weights_sha256": "0" * 64}})
    return d / "tiny.safetensors", d / "patch"


def run(tiny, out, *extra):
    w, p = tiny
    return runner.invoke(build_app(), ["run", "--weights", str(w), "--patch", str(p), "--allow-other-network",
                                       "--source", "synthetic:0", "--source-opt", "num_frames=4", "--segmenter", "gt",
                                       "--no-video", "--no-progress", "--threads", "1", "--out", str(out), *extra])


@pytest.mark.slow
def test_reuse_and_forced_precision_are_recorded(tiny, tmp_path):
    r = run(tiny, tmp_path / "a", "--precision", "fp32", "--reuse-every", "3", "--no-clean-reference")
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    ex = s["settings"]["execution"]
    assert ex["variant"] == "fp32" and ex["how"] == "forced" and ex["key"]["cpu"] and ex["key"]["torch"]
    tr = s["settings"]["temporal"]
    lines = [json.loads(x) for x in (tmp_path / "a" / "results.jsonl").read_text().splitlines()]
    adapt = [x["flags"].get("adapt") for x in lines if "flags" in x]
    assert tr["refreshes"] == sum(str(a).startswith("refresh") for a in adapt) >= 1
    assert tr["reuses"] == adapt.count("reused") and tr["config"]["every_k"] == 3
    assert s["overlap"] is True and s["fps"] > 0 and s["latency_ms"]["median"] > 0
    assert s["settings"]["config"]["clean_reference"] is False
    assert "frames/s" in r.output and "execution: fp32 (forced)" in r.output


def test_bad_precision_options_are_refused(tiny, tmp_path):
    r = run(tiny, tmp_path / "b", "--precision", "int8")
    assert r.exit_code == 2 and "int8" in r.output and "channels_last" in r.output
    r = run(tiny, tmp_path / "c", "--precision", "fp32", "--channels-last")
    assert r.exit_code == 2 and "give one" in r.output
