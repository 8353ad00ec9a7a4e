"""Quick O-ACC check of every bundled zoo model on the first held-out synthetic scenes (seed 1001).

The full measured figures (200 scenes, `maqp zoo evaluate NAME`) are in each model card and in results/zoo/README.md;
FIRST_SCENES_FLOOR is a floor well below them, for a fast regression check.
"""

from __future__ import annotations

import pytest

from maqp.zoo import ZOO_DIR, recipes

from tests.zoo.conftest import N_HELDOUT as N_SCENES

#: name -> floor on the first N_SCENES scenes (full 200-scene figure in the comment)
FIRST_SCENES_FLOOR = {
    "ggcnn2_synth_rgbd": 0.70,  # measured 0.75 (15/20) on these scenes; 0.87 on all 200 (the 0.2 file: 0.90, 0.835)
    "grconvnet_synth_rgbd_ch16": 0.70,  # measured 0.90 (18/20) on these scenes; 0.85 on all 200
    "fcgnet_synth_rgbd": 0.70,  # measured 0.95 (19/20) on these scenes; 0.855 on all 200
    "ggcnn_synth_rgbd": 0.70,  # measured 0.85 (17/20) on these scenes; 0.865 on all 200
}

BUNDLED = [r.name for r in recipes() if r.bundled and (ZOO_DIR / f"{r.name}.safetensors").is_file()]


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_model_oacc_on_heldout_scenes(name, heldout_folder):
    from maqp.evaluation import OAccConfig, evaluate_oacc
    from maqp.experiments.zoo import heldout_dataset
    from maqp.zoo import load_zoo_model

    model = load_zoo_model(name)
    ds = heldout_dataset("single", model, N_SCENES, root=heldout_folder)
    res = evaluate_oacc(model, ds, OAccConfig(width_decode="consistent"))
    assert res.n == N_SCENES
    assert res.o_acc >= FIRST_SCENES_FLOOR[name], f"{name}: O-ACC {res.o_acc:.2f} on the first {N_SCENES} scenes"
