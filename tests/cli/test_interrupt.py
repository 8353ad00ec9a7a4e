"""Ctrl-C during ``maqp train`` / ``maqp patch train`` (issue 19): the message, the saved step, the printed resume
command, and a resume that continues from that step (losing no completed step); a second Ctrl-C exits at once."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time

import pytest

from tests.cli._pty import run_on_pty


def _summary(text: str) -> dict:
    return json.loads([ln for ln in text.splitlines() if ln.startswith("{")][-1])


@pytest.mark.slow
def test_ctrl_c_in_train_saves_the_step_and_resume_continues_from_it(tmp_path):
    out = tmp_path / "run"
    args = ["train", "--arch", "ggcnn2", "--dataset", "synthetic", "--num-scenes", "10", "--input-size", "32",
            "--channel-size", "8", "--batch-size", "2", "--steps-per-epoch", "40", "--epochs", "2", "--no-augment",
            "--checkpoint-every", "1000", "--out", str(out)]
    r = run_on_pty(args, timeout_s=240, sigint_when=r"\b([3-9]|[1-3][0-9])/80\b")
    assert r.rc == 130, r.text[-2000:]
    m = re.search(r"interrupted: saved the resume state of step (\d+)/80", r.text)
    assert m, r.text[-2000:]
    step = int(m.group(1))
    assert 3 <= step < 80
    assert re.search(rf"maqp train --out {re.escape(str(out))} --resume", r.text)
    assert "finishing the current step" in r.text
    # the step saved is the last one done (not the last periodic checkpoint: --checkpoint-every 1000)
    assert json.loads((out / "resume" / "state.json").read_text())["step"] == step
    s = _summary(r.text)
    assert s["interrupted"] is True and s["steps"] == step
    r2 = run_on_pty(["train", "--out", str(out), "--resume"], timeout_s=240)
    assert r2.rc == 0, r2.text[-2000:]
    s2 = _summary(r2.text)
    assert s2["start_step"] == step and s2["steps"] == 80 and not s2["interrupted"]
    # (that such a resume ends bit-exactly where an uninterrupted run ends: tests/train/test_cli.py)


@pytest.mark.slow
def test_ctrl_c_in_patch_train_saves_the_step_and_resume_continues_from_it(tmp_path):
    from maqp.models import create_model
    from maqp.weights import save_weights

    net = create_model("ggcnn2", in_channels=4, channel_size=8)
    w = tmp_path / "net.safetensors"
    save_weights(w, net.state_dict(), {"arch": "ggcnn2", "in_channels": 4, "channel_size": 8, "input_size": 48})
    out = tmp_path / "patch"
    args = ["patch", "train", "--weights", str(w), "--dataset", "synthetic", "--data-opt", "num_scenes=6", "--epochs",
            "2", "--steps-per-epoch", "60", "--batch-size", "2", "--eval-scales", "1", "--final-positions", "0",
            "--checkpoint-every", "1000", "--threads", "1", "--no-tensorboard", "--out", str(out)]
    r = run_on_pty(args, timeout_s=240, sigint_when=r"\b([3-9]|[1-4][0-9])/120\b")
    assert r.rc == 130, r.text[-2000:]
    m = re.search(r"interrupted: saved the checkpoint of step (\d+)/120", r.text)
    assert m, r.text[-2000:]
    step = int(m.group(1))
    assert 3 <= step < 120
    assert json.loads((out / "state.json").read_text())["step"] == step
    assert "maqp patch train --weights" in r.text  # the command to resume
    r2 = run_on_pty([*args, "--json", "--no-progress"], timeout_s=240)
    assert r2.rc == 0, r2.text[-2000:]
    s2 = _summary(r2.text)
    assert s2["resumed_from"] == step and s2["steps"] == 120


def _sleeper(cli: bool) -> subprocess.Popen:
    code = ("import signal, time\nfrom maqp.interrupt import GracefulInterrupt\n"
            # the CLI's own handler, or Python's default one (a child started from a background job inherits
            # SIGINT ignored, and Python then installs no KeyboardInterrupt handler)
            + ("signal.signal(signal.SIGINT, lambda s, f: None)\n" if cli
               else "signal.signal(signal.SIGINT, signal.default_int_handler)\n")
            + "with GracefulInterrupt('the sleep') as g:\n    print('ready', flush=True)\n    time.sleep(60)\n")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.mark.parametrize("cli", [True, False], ids=["cli", "python"])
def test_a_second_ctrl_c_exits_at_once(cli):
    p = _sleeper(cli)
    assert p.stdout.readline().strip() == "ready"
    p.send_signal(signal.SIGINT)
    # Wait until the child has handled the first SIGINT: two SIGINTs still pending together would merge into one
    # (seen on a loaded machine, where the child was not scheduled within 0.5 s).
    first, deadline = "", time.monotonic() + 30
    while "finishing the sleep" not in first and time.monotonic() < deadline:
        if select.select([p.stderr], [], [], 0.5)[0]:  # unbuffered read: a readline could hide a line in a buffer
            first += os.read(p.stderr.fileno(), 4096).decode()
    assert "finishing the sleep" in first
    time.sleep(0.2)
    assert p.poll() is None  # the first one only asks
    t = time.monotonic()
    p.send_signal(signal.SIGINT)
    rc = p.wait(timeout=10)
    assert time.monotonic() - t < 5
    err = first + p.stderr.read()
    if cli:  # under maqp: exit 130 at once
        assert rc == 130 and "second Ctrl-C" in err
    else:  # from Python (a notebook kernel must survive): KeyboardInterrupt, as Ctrl-C always gives
        assert rc == -signal.SIGINT and "KeyboardInterrupt" in err  # an uncaught one ends Python by SIGINT


@pytest.mark.slow
def test_ctrl_c_in_a_command_without_checkpoints_is_one_line_and_exit_130():
    r = run_on_pty(["zoo", "evaluate", "ggcnn2_synth_rgbd", "--num", "40", "--sets", "single"], timeout_s=120,
                   sigint_when=r"O-ACC single")
    assert r.rc == 130, r.text[-1500:]
    assert "interrupted: maqp zoo evaluate stopped (Ctrl-C)" in r.text
    assert "Traceback" not in r.text and "Aborted" not in r.text
