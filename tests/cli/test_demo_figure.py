"""``maqp demo``'s quality figure shows the patch's effect (issue 19): plain | with the patch before zeroing | after
zeroing, on one raw-quality colour scale; the first error of a Cornell demo names a missing --root."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.experiments.demo import HandExample
from maqp.experiments.report import fig_quality


def _png(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


@pytest.mark.slow
def test_quality_figure_shows_the_map_before_zeroing(tmp_path):
    s = 64
    rgb = np.full((s, s, 3), 128, np.uint8)
    mask = np.zeros((s, s), bool)
    mask[20:40, 20:40] = True
    q_clean = np.zeros((s, s), np.float32)
    q_clean[5:15, 5:15] = 1.5  # raw quality above 1
    q_zeroed = np.zeros((s, s), np.float32)
    q_before = np.where(mask, np.float32(1.5), np.float32(0.0))  # the patch pulled the quality onto the hand
    ex = HandExample("k", rgb, mask, None, q_clean, q_zeroed, {"none": None, "zero": None, "maqp": None},
                     {"none": False, "zero": False, "maqp": False}, {"none": None, "zero": None, "maqp": None}, 1.0)
    without = _png(fig_quality([ex], tmp_path / "a.png"))
    ex.q_patched = q_before
    with_before = _png(fig_quality([ex], tmp_path / "b.png"))
    yellow = lambda im: ((im[..., 0] > 200) & (im[..., 1] > 200) & (im[..., 2] < 100)).sum()  # noqa: E731
    # the before-zeroing panel adds a bright hand-shaped block (viridis top = yellow); without it: "not computed"
    assert yellow(with_before) > yellow(without) + 500


def test_cornell_demo_names_a_missing_root_first(tmp_path):
    r = CliRunner().invoke(build_app(), ["demo", "--dataset", "cornell", "--root", str(tmp_path / "MISSING"),
                                         "--out", str(tmp_path / "o"), "--no-progress"])
    assert r.exit_code == 2
    assert "--root" in r.output and "not found" in r.output and "--hands" not in r.output, r.output
