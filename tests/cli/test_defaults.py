"""One set of defaults for the concepts several commands share (issue 19): defined once in maqp.cli.defaults,
equal to the library's dataclass defaults, and the same option means the same thing in every command."""

from __future__ import annotations

import typer

from maqp.cli import defaults as D
from maqp.cli.main import build_app


def _params():
    root = typer.main.get_command(build_app())
    out = {}

    def walk(cmd, path):
        for p in cmd.params:
            out.setdefault(p.name, {})[" ".join(path)] = p
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            walk(sub, path + (name,))

    walk(root, ())
    return out


def test_the_library_keeps_the_same_values():
    from maqp.experiments.safety_eval import SafetyEvalConfig
    from maqp.safety.pipeline import SafeGraspConfig
    from maqp.zoo import HELDOUT_SEEDS, TRAIN_DATA

    pair = lambda text: tuple(float(v) for v in text.split(","))  # noqa: E731
    assert tuple(SafeGraspConfig().depth_range_m) == pair(D.ROBOT_DEPTH_RANGE)
    assert SafeGraspConfig().crop == D.PIPELINE_CROP and SafetyEvalConfig().crop == D.BENCHMARK_CROP
    assert tuple(SafetyEvalConfig().depth_range_m) == pair(D.BENCHMARK_DEPTH_RANGE)
    assert SafetyEvalConfig().radius_m == D.UNSAFE_RADIUS_M
    assert D.HELDOUT_SEED_HANDS == HELDOUT_SEEDS["hands"] and D.ZOO_TRAIN_SEED == TRAIN_DATA["seed"]
    assert D.HELDOUT_SEED_HANDS != D.ZOO_TRAIN_SEED


def test_threads_mean_the_same_in_every_command():
    threads = _params()["threads"]
    assert {"demo", "run", "patch train", "patch evaluate", "safety-eval", "drd", "reproduce"} <= set(threads)
    for cmd, p in threads.items():
        assert p.default == D.THREADS and p.help == D.THREADS_HELP, cmd


def test_depth_range_radius_and_seed_defaults_come_from_one_place():
    ps = _params()
    dr = ps["depth_range"]
    assert dr["run"].default == D.ROBOT_DEPTH_RANGE
    assert dr["safety-eval"].default == D.BENCHMARK_DEPTH_RANGE and "0.1,0.8" in dr["safety-eval"].help  # says why
    assert ps["radius_m"]["safety-eval"].default == D.UNSAFE_RADIUS_M
    assert ps["radius"]["zoo evaluate"].default == D.UNSAFE_RADIUS_M and "--radius-m" in ps["radius"]["zoo evaluate"].opts
    # never the zoo's training seed by default: safety-eval's synthetic frames default to the held-out hand seed
    assert ps["seed"]["safety-eval"].default is None
    assert D.hand_seed("synthetic", None) == D.HELDOUT_SEED_HANDS
    assert D.hand_seed("cornell", None) == D.CORNELL_COMPOSITE_SEED and D.hand_seed("synthetic", 7) == 7


def test_apply_threads_zero_follows_the_load(monkeypatch):
    import torch

    before = torch.get_num_threads()
    try:
        monkeypatch.setattr("os.getloadavg", lambda: (99.0, 0.0, 0.0))
        assert D.apply_threads(0) == 1 and torch.get_num_threads() == 1
        assert D.apply_threads(2) == 2
    finally:
        torch.set_num_threads(before)
