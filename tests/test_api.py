"""The public API: ``maqp``'s re-exports (their docstring examples run as doctests), :class:`maqp.SafeGrasper`
on the bundled zoo, the one loader's patch check, and the README's "Python API" example run unchanged."""

from __future__ import annotations

import doctest
import importlib
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import maqp

ROOT = Path(__file__).resolve().parents[1]
PUBLIC = ["load_network", "load_patch", "SafeGrasper", "SafeGraspConfig", "create_segmenter", "create_model",
          "create_dataset"]


def _run_doctests(obj: object, name: str) -> doctest.TestResults:
    mod = obj if isinstance(obj, type(sys)) else sys.modules[obj.__module__]
    finder = doctest.DocTestFinder(recurse=False)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = finder.find(obj, name, module=mod, globs=dict(vars(mod)))
    assert tests and any(t.examples for t in tests), f"maqp.{name} has no docstring example"
    for t in tests:
        runner.run(t)
    return runner.summarize(verbose=False)


def test_import_maqp_is_cheap_and_lists_the_public_names() -> None:
    code = "import sys, maqp; print('torch' in sys.modules, sorted(set(maqp.__all__) - {'__version__'}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split(" ", 1)[0] == "False"  # the re-exports load on first use
    assert sorted(PUBLIC) == sorted(maqp.__all__[1:])
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        maqp.nope  # noqa: B018


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "SafeGrasper" else n
                                  for n in PUBLIC])
def test_every_public_name_has_a_docstring_example_that_runs(name: str) -> None:
    res = _run_doctests(getattr(maqp, name), name)
    assert res.failed == 0 and res.attempted > 0


@pytest.mark.parametrize("module", ["maqp.loading", "maqp.safety.ground_truth", "maqp.weights.identity", "maqp.resolvers",
                                    "maqp.adapt.pqgd"])
def test_module_doctests(module: str) -> None:
    res = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert res.failed == 0 and res.attempted > 0


@pytest.mark.slow
def test_api_module_docstring_example() -> None:
    """``maqp.api``'s own example (its objects' examples run above)."""
    import maqp.api

    res = _run_doctests(maqp.api, "maqp.api")
    assert res.failed == 0 and res.attempted > 0


def test_the_loader_refuses_a_patch_trained_on_other_weights() -> None:
    from maqp.errors import ConfigError

    gg = maqp.load_network("zoo:ggcnn_synth_rgbd")
    other = maqp.load_network("zoo:ggcnn2_synth_rgbd").zoo_patch()
    with pytest.raises(ConfigError, match="300×300 but the network's input size|trained on"):
        maqp.load_patch(other, gg)
    assert maqp.load_patch(other, gg, input_size=300, allow_other_network=True).size == 300
    with pytest.raises(Exception, match="no such file"):
        maqp.load_network(ROOT / "no_such.safetensors")
    with pytest.raises(ConfigError, match="unknown zoo model"):
        maqp.load_network("zoo:nope")


def test_safe_grasper_on_a_synthetic_frame_with_its_hand() -> None:
    from maqp.safety.sources import create_source

    g = maqp.SafeGrasper.from_zoo("ggcnn2_synth_rgbd", segmenter=None)
    with create_source("synthetic:3") as src:
        frame = next(iter(src))
    hand = frame.meta["hand_mask"]
    r = g(frame.rgb, frame.depth, frame.intrinsics, hand_mask=hand)
    assert r.hand_mask is not None and np.array_equal(r.hand_mask, hand)  # the given mask, not a segmenter's
    assert r.q_clean is not None and r.q_protected is not None
    if r.ok:
        assert not hand[r.grasp.row, r.grasp.col] and r.grasp.point_m is not None
    # without a segmenter and without hand_mask= the frame fails closed
    r2 = g(frame.rgb, frame.depth, frame.intrinsics)
    assert not r2.ok and r2.grasp is None and "segment" in r2.status
    # a patch is required for protection 'maqp' when the weights are not a zoo model
    from maqp.errors import ConfigError

    with pytest.raises(ConfigError, match="needs patch="):
        maqp.SafeGrasper(g.network.path, segmenter=None)
    z = maqp.SafeGrasper(g.network.path, segmenter=None, config=maqp.SafeGraspConfig(protection="zero"))
    rz = z(frame.rgb, frame.depth, frame.intrinsics, hand_mask=hand)
    assert z.patch is None and rz.protection == "zero" and (not rz.ok or not hand[rz.grasp.row, rz.grasp.col])


def _readme_python_api_block() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    sec = text.split("## Python API", 1)
    assert len(sec) == 2, "README.md has no '## Python API' section"
    m = re.search(r"```python\n(.*?)```", sec[1], re.S)
    assert m, "the README's Python API section has no python code block"
    return m.group(1)


@pytest.mark.slow
def test_readme_python_api_example_runs_unchanged(tmp_path: Path) -> None:
    code = _readme_python_api_block()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "status" in out.stdout, out.stdout


def test_safe_grasper_with_explicit_weights_patch_and_segmenter() -> None:
    from maqp.errors import ConfigError
    from maqp.zoo import zoo_patch_path, zoo_path

    g = maqp.SafeGrasper(weights=zoo_path("ggcnn2_synth_rgbd"), patch=zoo_patch_path("ggcnn2_synth_rgbd"),
                         segmenter="classical")
    assert g.patch_path == zoo_patch_path("ggcnn2_synth_rgbd") and type(g.segmenter).__name__ == "ClassicalSegmenter"
    with pytest.raises(ConfigError, match="patch"):  # a patch trained for another network is refused
        maqp.SafeGrasper(weights="zoo:ggcnn_synth_rgbd", patch=zoo_patch_path("ggcnn2_synth_rgbd"), segmenter=None)
    with pytest.raises(ConfigError, match="SafeGraspConfig"):
        maqp.SafeGrasper("zoo:ggcnn2_synth_rgbd", segmenter=None, config={"protection": "zero"})  # type: ignore[arg-type]
