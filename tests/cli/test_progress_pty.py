"""Every long command, driven through a pseudo-terminal with a tiny budget, shows progress within 5 s of its start
and at least every 10 s until it ends (issue 19); the one-line-per-phase log off a terminal; --json keeps stdout
clean."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.cli._pty import run_on_pty

PATCH = "src/maqp/zoo/patches/ggcnn2_synth_rgbd.safetensors"


@pytest.fixture(scope="module")
def tiny_net(tmp_path_factory):
    """A random GG-CNN2 (width 8) on 48-px crops: fast enough for a loaded 2-core machine."""
    from maqp.models import create_model
    from maqp.weights import save_weights

    d = tmp_path_factory.mktemp("tiny_net")
    net = create_model("ggcnn2", in_channels=4, channel_size=8)
    save_weights(d / "net.safetensors", net.state_dict(),
                 {"arch": "ggcnn2", "in_channels": 4, "channel_size": 8, "input_size": 48})
    return d / "net.safetensors"


def _commands(tmp, net):
    syn = ["--dataset", "synthetic", "--data-opt", "num_scenes=6"]
    return {
        "train": ["train", "--arch", "ggcnn2", "--dataset", "synthetic", "--num-scenes", "10", "--input-size", "32",
                  "--channel-size", "8", "--batch-size", "2", "--steps-per-epoch", "4", "--epochs", "2",
                  "--no-augment", "--out", str(tmp / "train")],
        "patch train": ["patch", "train", "--weights", str(net), *syn, "--epochs", "2", "--steps-per-epoch", "3",
                        "--batch-size", "2", "--eval-scales", "2", "--final-positions", "1", "--threads", "1",
                        "--no-tensorboard", "--out", str(tmp / "patch")],
        "patch evaluate": ["patch", "evaluate", "--patch", str(tmp / "patch"), "--weights", str(net), *syn,
                           "--split", "all", "--scales", "2", "--positions", "1", "--no-timing", "--threads", "1"],
        "evaluate --json": ["evaluate", "--weights", str(net), "--dataset", "synthetic", "--data-opt",
                            "num_scenes=6", "--split", "all", "--json"],
        "safety-eval": ["safety-eval", "--weights", "zoo:ggcnn2_synth_rgbd", "--patch", PATCH, "--dataset",
                        "synthetic", "--num", "2", "--rows", "zero,maqp_glmbs", "--no-hand-free", "--threads", "1"],
        "zoo evaluate": ["zoo", "evaluate", "ggcnn2_synth_rgbd", "--num", "2", "--sets", "single,hands"],
        "demo": ["demo", "--model", "ggcnn2_synth_rgbd", "--num-scenes", "2", "--num-hand-scenes", "2",
                 "--qacc-images", "1", "--qacc-scales", "1", "--figure-scenes", "1", "--threads", "1",
                 "--out", str(tmp / "demo")],
    }


@pytest.mark.slow
def test_every_long_command_shows_progress_on_a_terminal(tmp_path, tiny_net, only=None):
    for name, args in _commands(tmp_path, tiny_net).items():  # in order: patch evaluate reads patch train's output
        if only is not None and name not in only:
            continue
        r = run_on_pty(args, timeout_s=240)
        first, gap = r.gaps()
        assert r.rc == 0, (name, r.text[-2000:])
        assert first <= 5.0, f"{name}: first output after {first:.1f} s"
        assert gap <= 10.0, f"{name}: {gap:.1f} s without output"
        assert "preparing" in r.text, (name, r.text[-1000:])
        if name in ("train", "patch train"):  # the evaluation phases inside training are shown too
            assert ("validation O-ACC" if name == "train" else "evaluation") in r.text, r.text[-2000:]
        if name == "patch train":
            assert "final evaluation (1 images × 2 scales × 1 positions)" in r.text, r.text[-2000:]


@pytest.mark.slow
def test_off_a_terminal_one_line_per_phase_and_json_stays_clean(tmp_path, tiny_net):
    base = [sys.executable, "-m", "maqp.cli.main", "evaluate", "--weights", str(tiny_net), "--dataset", "synthetic",
            "--data-opt", "num_scenes=3", "--split", "all"]
    env = {"OMP_NUM_THREADS": "1", "PATH": ""}
    r = subprocess.run(base, capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert any(ln.startswith("preparing: started") for ln in lines), r.stderr
    assert any(ln.startswith("O-ACC (synthetic/all): started (0/3)") for ln in lines), r.stderr
    assert any(ln.startswith("O-ACC (synthetic/all): done 3/3") for ln in lines), r.stderr
    r = subprocess.run([*base, "--json"], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0 and r.stderr == "", r.stderr  # --json off a terminal: no progress lines
    assert json.loads(r.stdout)["n"] == 3
