"""``maqp train`` through the CLI on a tiny on-disk Cornell-layout dataset (and ``torchrun -m maqp.train``)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.train import state_dict_sha256

sys.path.insert(0, str(Path(__file__).parent))
from _fakes import write_cornell  # noqa: E402

TINY = ["--input-size", "32", "--batch-size", "2", "--steps-per-epoch", "2", "--quiet"]


@pytest.fixture(scope="module")
def tiny_cornell(tmp_path_factory):
    return write_cornell(tmp_path_factory.mktemp("cornell"), 12)


def _run(args):
    r = CliRunner().invoke(build_app(), ["train", *args])
    return r


def _ok(args):
    r = _run(args)
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout.strip().splitlines()[-1])


def _err(args, *needles):
    r = _run(args)
    assert r.exit_code == 2, r.output
    assert "error:" in r.output and "Traceback" not in r.output
    for n in needles:
        assert n in r.output, r.output
    return r.output


def test_train_then_resume_through_the_cli(tiny_cornell, tmp_path):
    out = tmp_path / "run"
    # GR-ConvNet (BN + head dropout) at cs 4 / 32 px: every random source of a real network is exercised
    base = ["--arch", "grconvnet", "--dataset", "cornell", "--root", str(tiny_cornell), "--channel-size", "4", *TINY]
    s = _ok([*base, "--out", str(out), "--epochs", "1"])
    assert s["steps"] == 2 and s["epochs_done"] == 1 and s["last_weights"].endswith("last.safetensors")
    for f in ("config.json", "metrics.csv", "last.safetensors", "last.json", "best.safetensors", "best.json"):
        assert (out / f).is_file(), f
    meta = json.loads((out / "last.json").read_text())
    assert meta["arch"] == "grconvnet" and meta["channel_size"] == 4 and meta["input_size"] == 32
    assert meta["dropout"] is True and meta["prob"] == 0.1
    assert meta["width_scale_train"] == 16.0  # S/2 away from the model's default size
    assert "train" in meta["provenance"]["command"] and "--epochs" in meta["provenance"]["command"]
    # resume needs only --out; --epochs may grow
    s2 = _ok(["--out", str(out), "--resume", "--epochs", "2", "--quiet"])
    assert s2["start_step"] == 2 and s2["steps"] == 4
    # the same as one 2-epoch run
    s3 = _ok([*base, "--out", str(tmp_path / "straight"), "--epochs", "2"])
    assert s3["weights_sha256"] == s2["weights_sha256"]
    a, b = load_file(str(out / "last.safetensors")), load_file(str(tmp_path / "straight" / "last.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_mse_option_and_init_from(tiny_cornell, tmp_path):
    base = ["--arch", "ggcnn2", "--dataset", "cornell", "--root", str(tiny_cornell), "--channel-size", "8", *TINY,
            "--epochs", "1"]
    _ok([*base, "--out", str(tmp_path / "a")])
    init = str(tmp_path / "a" / "last.safetensors")
    s = _ok([*base, "--out", str(tmp_path / "b"), "--loss", "mse", "--init-from", init])
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())["config"]
    assert cfg["loss"] == "mse" and cfg["init_from"].endswith("last.safetensors")
    meta = json.loads((tmp_path / "b" / "last.json").read_text())
    assert meta["provenance"]["sha256"] is not None and meta["training"]["loss"] == "mse"
    assert s["steps"] == 2


def test_bad_names_and_small_datasets(tiny_cornell, tmp_path):
    out = str(tmp_path / "o")
    _err(["--arch", "nope", "--dataset", "cornell", "--root", str(tiny_cornell), "--out", out],
         "unknown architecture 'nope'", "grconvnet")
    _err(["--arch", "ggcnn2", "--dataset", "nope", "--out", out], "unknown dataset 'nope'", "cornell")
    _err(["--dataset", "cornell", "--out", out], "--arch is required")
    _err(["--arch", "ggcnn2", "--dataset", "cornell", "--root", str(tiny_cornell), "--out", out, "--loss", "l2"],
         "smooth_l1")
    _err(["--arch", "ggcnn", "--dataset", "cornell", "--root", str(tiny_cornell), "--out", out, "--input-size",
          "224"], "--input-size 224")
    one = write_cornell(tmp_path / "one", 1)
    _err(["--arch", "ggcnn2", "--dataset", "cornell", "--root", str(one), "--out", out, *TINY], "1 image(s)",
         "too few")
    _err(["--out", out, "--resume"], "holds no training run")
    assert not Path(out).exists()  # nothing was created by the failed runs


def test_wrong_architecture_checkpoints(tiny_cornell, tmp_path):
    g2 = tmp_path / "g2"
    common = ["--dataset", "cornell", "--root", str(tiny_cornell), *TINY, "--epochs", "1"]
    _ok(["--arch", "ggcnn2", "--channel-size", "8", "--out", str(g2), *common])
    gr = ["--arch", "grconvnet", "--channel-size", "4", *common]
    # with its sidecar: named by architecture
    _err([*gr, "--out", str(tmp_path / "x"), "--init-from", str(g2 / "last.safetensors")],
         "holds 'ggcnn2' weights, not 'grconvnet'")
    # without a sidecar: the strict load lists the keys
    bare = tmp_path / "bare.safetensors"
    shutil.copy(g2 / "last.safetensors", bare)
    msg = _err([*gr, "--out", str(tmp_path / "y"), "--init-from", str(bare)], "missing", "unexpected")
    assert "conv1.weight" in msg and "features.0.weight" in msg
    # --resume of another run's state: the saved settings differ (arch), or the state itself is foreign
    gc = tmp_path / "gc"
    _ok([*gr, "--out", str(gc)])
    _err([*gr, "--out", str(g2), "--resume"], "different settings", "arch: 'ggcnn2' (saved run) != 'grconvnet'")
    shutil.rmtree(gc / "resume")
    shutil.copytree(g2 / "resume", gc / "resume")
    before = (gc / "last.safetensors").read_bytes()
    _err(["--out", str(gc), "--resume", "--epochs", "2"], "holds 'ggcnn2' weights, not 'grconvnet'")
    assert (gc / "last.safetensors").read_bytes() == before


def test_existing_run_is_not_overwritten(tiny_cornell, tmp_path):
    out = tmp_path / "run"
    args = ["--arch", "ggcnn2", "--channel-size", "8", "--dataset", "cornell", "--root", str(tiny_cornell), *TINY,
            "--epochs", "1", "--out", str(out)]
    _ok(args)
    snapshot = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    _err([*args, "--seed", "3"], "already holds a training run", "--resume", "--overwrite")
    _err([*args, "--seed", "3", "--resume"], "seed: 0 (saved run) != 3 (now)")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == snapshot
    s = _ok([*args, "--seed", "3", "--overwrite"])
    assert s["start_step"] == 0 and (out / "last.safetensors").read_bytes() != snapshot["last.safetensors"]


@pytest.mark.slow
def test_torchrun_module_entry_two_processes(tiny_cornell, tmp_path):
    """``torchrun -m maqp.train`` with a BN + dropout network (GR-ConvNet, cs 4): identical replicas."""
    out, digests = tmp_path / "out", tmp_path / "digests"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "maqp.train",
           "--arch", "grconvnet", "--channel-size", "4", "--dataset", "cornell", "--root", str(tiny_cornell),
           "--out", str(out), "--input-size", "32", "--batch-size", "2", "--steps-per-epoch", "3", "--epochs", "1",
           "--quiet", "--replica-digest-dir", str(digests)]
    r = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    d = [json.loads((digests / f"rank{k}.json").read_text()) for k in (0, 1)]
    assert d[0]["world_size"] == 2 and d[0]["step"] == d[1]["step"] == 3
    assert d[0]["sha256"] == d[1]["sha256"] == state_dict_sha256(load_file(str(out / "last.safetensors")))
    summary = json.loads(r.stdout.strip().splitlines()[-1])  # printed once, by rank 0
    assert summary["world_size"] == 2 and len(r.stdout.strip().splitlines()) == 1


def test_progress_bar_on_a_terminal_only(tiny_cornell, tmp_path):
    import pty

    from maqp.train.logs import ProgressBar

    assert not ProgressBar(10, 0, enabled=True).active  # pytest's stderr is not a terminal
    master, slave = pty.openpty()
    cmd = [sys.executable, "-m", "maqp.train", "--arch", "ggcnn2", "--channel-size", "8", "--dataset", "cornell",
           "--root", str(tiny_cornell), "--out", str(tmp_path / "o"), "--input-size", "32", "--epochs", "1",
           "--steps-per-epoch", "3", "--batch-size", "2"]
    p = subprocess.Popen(cmd, stderr=slave, stdout=subprocess.PIPE, env=dict(os.environ, OMP_NUM_THREADS="1"))
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    p.wait(timeout=120)
    os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    assert p.returncode == 0 and "3/3" in text and "epoch 1/1" in text and "val O-ACC" in text
    assert json.loads(p.stdout.read().decode().strip())["steps"] == 3


def test_synthetic_dataset_with_num_scenes(tmp_path):
    """The built-in synthetic scenes need no --root; --num-scenes reaches the dataset."""
    s = _ok(["--arch", "ggcnn2", "--channel-size", "8", "--dataset", "synthetic", "--num-scenes", "10",
             "--out", str(tmp_path / "s"), *TINY, "--epochs", "1"])
    conf = json.loads((tmp_path / "s" / "config.json").read_text())
    assert conf["config"]["dataset_kwargs"] == {"num_scenes": 10}
    assert conf["data"]["n_train"] == 9 and conf["data"]["n_val"] == 1 and s["steps"] == 2
    _err(["--arch", "ggcnn2", "--dataset", "synthetic", "--num-scenes", "1", "--out", str(tmp_path / "t"), *TINY],
         "1 image(s)", "too few")


def test_unwritable_out_is_one_line(tiny_cornell, tmp_path):
    """An --out that cannot be created (here: under a regular file, which fails even for root) is one line naming the
    path, exit 1, no traceback."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = _run(["--arch", "grconvnet", "--channel-size", "4", "--dataset", "cornell", "--root", str(tiny_cornell),
              "--epochs", "1", *TINY, "--out", str(blocker / "run")])
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(blocker) in lines[0], r.output
