"""The training loop on a tiny fake dataset / network: determinism, exact resume, bookkeeping, bad output folders."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from maqp.errors import ConfigError, WeightsError
from maqp.train import TrainConfig, train

sys.path.insert(0, str(Path(__file__).parent))
from _fakes import fake_components  # noqa: E402

HERE = Path(__file__).parent


def _cfg(out, **kw):
    base = dict(arch="tiny", dataset="fake", out=str(out), epochs=2, steps_per_epoch=3, batch_size=2,
                checkpoint_every_steps=2, quiet=True)
    base.update(kw)
    return TrainConfig(**base)


def _weights(out, name="last"):
    return load_file(str(Path(out) / f"{name}.safetensors"))


def _same_weights(a, b):
    assert set(a) == set(b)
    return all(torch.equal(a[k], b[k]) for k in a)


def _rows(out):
    with open(Path(out) / "metrics.csv") as f:
        return list(csv.DictReader(f))


def _no_time(rows):
    return [{k: v for k, v in r.items() if k != "time_s"} for r in rows]


def test_seeded_runs_are_identical_and_seed_matters(tmp_path):
    s1 = train(_cfg(tmp_path / "a", seed=5), components=fake_components(seed=5))
    s2 = train(_cfg(tmp_path / "b", seed=5), components=fake_components(seed=5))
    s3 = train(_cfg(tmp_path / "c", seed=6), components=fake_components(seed=6))
    assert _same_weights(_weights(tmp_path / "a"), _weights(tmp_path / "b"))
    assert s1.weights_sha256 == s2.weights_sha256 != s3.weights_sha256
    assert _no_time(_rows(tmp_path / "a")) == _no_time(_rows(tmp_path / "b"))
    assert not _same_weights(_weights(tmp_path / "a"), _weights(tmp_path / "c"))


def test_exact_step_count_data_order_and_augmentation_keys(tmp_path):
    comps = fake_components(n=5)
    s = train(_cfg(tmp_path, epochs=2, steps_per_epoch=3, batch_size=2), components=comps)
    assert s.steps == 6 and s.epochs_done == 2  # exactly epochs × steps_per_epoch (no 999 bug)
    draws = comps.train_set.draws
    assert len(draws) == 12  # 6 steps × batch 2, no reloads
    # 12 stream positions over 5 items = passes 0,0,0,0,0,1,1,1,1,1,2,2; each pass a permutation
    assert [e for e, _, _ in draws] == [0] * 5 + [1] * 5 + [2] * 2
    assert sorted(i for e, i, _ in draws if e == 0) == list(range(5))
    assert sorted(i for e, i, _ in draws if e == 1) == list(range(5))
    rows = _rows(tmp_path)
    assert [int(r["epoch"]) for r in rows] == [1, 2] and [int(r["step"]) for r in rows] == [3, 6]
    for r in rows:
        terms = sum(float(r[f"loss_{n}"]) for n in ("pos", "cos", "sin", "width"))
        assert abs(terms - float(r["loss"])) < 1e-6
        assert float(r["lr"]) == 1e-3


def test_resume_after_crash_is_bit_exact(tmp_path):
    straight = tmp_path / "straight"
    crashed = tmp_path / "crashed"
    train(_cfg(straight, epochs=2, steps_per_epoch=3), components=fake_components())
    # 11 item loads = 5 steps + 1 item: the crash hits inside step 6, the last committed state is step 4
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_cfg(crashed, epochs=2, steps_per_epoch=3), components=fake_components(fail_after=11))
    st = json.loads((crashed / "resume" / "state.json").read_text())
    assert st["step"] == 4
    s = train(_cfg(crashed, epochs=2, steps_per_epoch=3, resume=True), components=fake_components())
    assert s.start_step == 4 and s.steps == 6
    assert _same_weights(_weights(straight), _weights(crashed))
    assert _same_weights(_weights(straight, "best"), _weights(crashed, "best"))
    assert _no_time(_rows(straight)) == _no_time(_rows(crashed))


def test_resume_extends_a_finished_run_like_a_longer_run(tmp_path):
    train(_cfg(tmp_path / "long", epochs=3), components=fake_components())
    train(_cfg(tmp_path / "short", epochs=1), components=fake_components())
    s = train(_cfg(tmp_path / "short", epochs=3, resume=True), components=fake_components())
    assert s.start_step == 3 and s.steps == 9
    assert _same_weights(_weights(tmp_path / "long"), _weights(tmp_path / "short"))
    # resuming a complete run does nothing
    s2 = train(_cfg(tmp_path / "short", epochs=3, resume=True), components=fake_components())
    assert s2.steps == 9 and s2.start_step == 9


def test_workers_do_not_change_the_result(tmp_path):
    train(_cfg(tmp_path / "w0", num_workers=0), components=fake_components())
    train(_cfg(tmp_path / "w2", num_workers=2), components=fake_components())
    assert _same_weights(_weights(tmp_path / "w0"), _weights(tmp_path / "w2"))


def test_best_and_last_checkpoints_and_sidecars(tmp_path):
    s = train(_cfg(tmp_path, epochs=3, command="maqp train --test"), components=fake_components())
    rows = _rows(tmp_path)
    vals = [float(r["val_oacc"]) for r in rows]
    best = max(vals)
    assert s.best_oacc == best and s.best_epoch == vals.index(best) + 1 and s.last_oacc == vals[-1]
    assert [float(r["best_oacc"]) for r in rows][-1] == best
    meta = json.loads((tmp_path / "best.json").read_text())
    assert meta["format"] == "maqp-weights/1" and meta["arch"] == "tiny"
    assert meta["training"]["epoch"] == s.best_epoch and meta["training"]["val_oacc"] == best
    assert meta["provenance"]["command"] == "maqp train --test"
    assert meta["training"]["data_seed"] == 0 and meta["preprocessing"] == {"depth": "fake"}
    last = json.loads((tmp_path / "last.json").read_text())
    assert last["training"]["epoch"] == 3 and last["training"]["step"] == 9
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["config"]["lr"] == 1e-3 and cfg["config"]["batch_size"] == 2


def test_validation_schedule(tmp_path):
    calls = []
    comps = fake_components()
    inner = comps.evaluate
    comps.evaluate = lambda m, d: calls.append(1) or inner(m, d)
    train(_cfg(tmp_path, epochs=5, steps_per_epoch=1, val_every=2), components=comps)
    assert len(calls) == 3  # epochs 2, 4 and the last one
    rows = _rows(tmp_path)
    assert [r["val_oacc"] != "" for r in rows] == [False, True, False, True, True]


def test_paper_defaults():
    c = TrainConfig(arch="grconvnet", dataset="cornell", out="x")
    assert (c.lr, c.batch_size, c.epochs, c.steps_per_epoch, c.loss) == (1e-3, 8, 50, 1000, "smooth_l1")
    assert (c.augment, c.dropout, c.prob, c.train_fraction, c.split_seed, c.val_every) == (True, True, 0.1, 0.9,
                                                                                           123, 1)


# ------------------------------------------------------------------------------------------- bad input
def test_output_folder_with_another_run_is_refused_and_untouched(tmp_path):
    train(_cfg(tmp_path, epochs=1), components=fake_components())
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    with pytest.raises(ConfigError, match="already holds a training run.*--resume.*--overwrite"):
        train(_cfg(tmp_path, epochs=1, lr=0.01), components=fake_components())
    with pytest.raises(ConfigError, match="different settings:\n  lr: 0.001 \\(saved run\\) != 0.01"):
        train(_cfg(tmp_path, epochs=1, lr=0.01, resume=True), components=fake_components())
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    assert before == after
    # --overwrite replaces it
    train(_cfg(tmp_path, epochs=1, lr=0.01, overwrite=True), components=fake_components())
    assert json.loads((tmp_path / "config.json").read_text())["config"]["lr"] == 0.01
    assert before["last.safetensors"] != (tmp_path / "last.safetensors").read_bytes()


def test_foreign_folder_resume_without_run_and_flag_clash(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not empty"):
        train(_cfg(tmp_path), components=fake_components())
    with pytest.raises(ConfigError, match="holds no training run"):
        train(_cfg(tmp_path / "empty", resume=True), components=fake_components())
    with pytest.raises(ConfigError, match="exclude each other"):
        train(_cfg(tmp_path, resume=True, overwrite=True), components=fake_components())
    train(_cfg(tmp_path, epochs=1, overwrite=True), components=fake_components())
    assert (tmp_path / "notes.txt").read_text() == "mine"  # --overwrite removes only run files


def test_resume_state_that_does_not_fit_the_model(tmp_path):
    train(_cfg(tmp_path, epochs=1), components=fake_components(width=6))
    with pytest.raises(WeightsError, match="conv1.weight"):
        train(_cfg(tmp_path, epochs=2, resume=True), components=fake_components(width=5))


@pytest.mark.parametrize("field,value,match", [
    ("lr", 0.0, "lr"), ("batch_size", 0, "batch-size"), ("loss", "l2", "smooth_l1"), ("epochs", 0, "epochs"),
    ("in_channels", 2, "in_channels"), ("device", "tpu", "device"), ("prob", 1.5, "prob"),
])
def test_invalid_settings(tmp_path, field, value, match):
    with pytest.raises(ConfigError, match=match):
        train(_cfg(tmp_path, **{field: value}), components=fake_components())
    assert not (tmp_path / "config.json").exists()


def test_diverging_loss_is_reported(tmp_path):
    with pytest.raises(ConfigError, match="diverged"):
        train(_cfg(tmp_path), components=fake_components(scale=float("nan")))


def test_missing_tensorboard_is_logged_not_fatal(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    lines = []
    s = train(_cfg(tmp_path, epochs=1, quiet=False), components=fake_components(), log=lines.append)
    assert not s.tensorboard and any("TensorBoard logging disabled" in ln for ln in lines)
    assert (tmp_path / "metrics.csv").is_file() and not (tmp_path / "tb").exists()


def test_tensorboard_events_written(tmp_path):
    s = train(_cfg(tmp_path, epochs=1), components=fake_components())
    assert s.tensorboard and any((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_caller_rng_is_left_alone(tmp_path):
    torch.manual_seed(42)
    expected = torch.rand(3)
    torch.manual_seed(42)
    train(_cfg(tmp_path, epochs=1), components=fake_components())
    assert torch.equal(torch.rand(3), expected)


# --------------------------------------------------------------------------------------------- kill -9
_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
sys.path.insert(0, {here!r})
from _fakes import fake_components
from maqp.train import TrainConfig, train
resume, delay = sys.argv[2] == "resume", float(sys.argv[3])
cfg = TrainConfig(arch="tiny", dataset="fake", out=sys.argv[1], epochs=3, steps_per_epoch=4, batch_size=2,
                  checkpoint_every_steps=1, resume=resume, quiet=True)
train(cfg, components=fake_components(delay=delay))
"""


def test_kill_9_then_resume_matches_an_uninterrupted_run(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(_SCRIPT.format(here=str(HERE)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    subprocess.run([sys.executable, str(script), str(straight), "new", "0"], check=True, env=env, timeout=120)
    p = subprocess.Popen([sys.executable, str(script), str(killed), "new", "0.05"], env=env)
    state = killed / "resume" / "state.json"
    deadline = time.time() + 120
    step = 0
    try:
        while time.time() < deadline and p.poll() is None:
            if state.is_file():
                try:
                    step = json.loads(state.read_text())["step"]
                except (json.JSONDecodeError, OSError):
                    step = 0
                if step >= 3:
                    break
            time.sleep(0.005)
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    killed_at = json.loads(state.read_text())["step"]
    assert 3 <= killed_at < 12, "the run must have been killed mid-way"
    subprocess.run([sys.executable, str(script), str(killed), "resume", "0"], check=True, env=env, timeout=120)
    assert _same_weights(_weights(straight), _weights(killed))
    assert _no_time(_rows(straight)) == _no_time(_rows(killed))


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_over(tmp_path):
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(_cfg(tmp_path / "k", epochs=1), components=fake_components(fail_after=1))
    assert (tmp_path / "k" / "config.json").is_file() and not (tmp_path / "k" / "resume").exists()
    s = train(_cfg(tmp_path / "k", epochs=1, resume=True), components=fake_components())
    train(_cfg(tmp_path / "ref", epochs=1), components=fake_components())
    assert s.start_step == 0 and _same_weights(_weights(tmp_path / "k"), _weights(tmp_path / "ref"))


def test_resume_removes_leftovers_of_killed_saves(tmp_path):
    """A kill during a save leaves a temporary file (0 bytes, or a partial tensor file) or a tensor file that
    state.json never named; resuming (or --overwrite) removes them, and keeps the committed state and foreign files."""
    out = tmp_path / "r"
    train(_cfg(out, epochs=1), components=fake_components())
    committed = json.loads((out / "resume" / "state.json").read_text())["tensors"]
    debris = [out / ".last.safetensors.0123456789ab.tmp", out / ".metrics.csv.x1y2.tmp",
              out / "resume" / ".step_00000009.safetensors.abcd.tmp", out / "resume" / "step_00000009.safetensors"]
    for p in debris:
        p.write_bytes(b"" if p.suffix == ".tmp" else b"x" * 1000)
    (out / ".notes.tmp").write_text("mine")  # not a run file's temporary: kept
    train(_cfg(out, epochs=2, resume=True), components=fake_components())
    assert not any(p.exists() for p in debris)
    assert (out / ".notes.tmp").read_text() == "mine"
    now = json.loads((out / "resume" / "state.json").read_text())["tensors"]
    assert sorted(p.name for p in (out / "resume").iterdir()) == sorted(["state.json", now])
    assert now != committed
    # --overwrite removes them too
    (out / ".best.json.ffff.tmp").write_bytes(b"")
    train(_cfg(out, epochs=1, overwrite=True), components=fake_components())
    assert not (out / ".best.json.ffff.tmp").exists()


def test_a_failed_save_leaves_no_temporary_file(tmp_path, monkeypatch):
    """A write that fails (a full disk) removes its temporary file; the previous committed state stays."""
    import maqp.train.state as st

    out = tmp_path / "f"
    train(_cfg(out, epochs=1), components=fake_components())
    before = sorted(p.name for p in (out / "resume").iterdir())
    real_fsync = os.fsync

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(st.os, "fsync", full_disk)
    with pytest.raises(OSError, match="No space left"):
        st.atomic_write_bytes(out / "resume" / "step_00000099.safetensors", b"x" * 10000)
    monkeypatch.setattr(st.os, "fsync", real_fsync)
    assert sorted(p.name for p in (out / "resume").iterdir()) == before
    assert not list(out.rglob("*.tmp"))
