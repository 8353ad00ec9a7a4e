"""A few held-out synthetic scenes (seed 1001, the zoo's single-object held-out seed), rendered once per session."""

from __future__ import annotations

import pytest

N_HELDOUT = 20


@pytest.fixture(scope="session")
def heldout_folder(tmp_path_factory):
    from maqp.cli.data_synth import write_synthetic
    from maqp.zoo import HELDOUT_SEEDS

    out = tmp_path_factory.mktemp("zoo_heldout")
    write_synthetic(out, N_HELDOUT, HELDOUT_SEEDS["single"], clutter=False, hands="none", hand_probability=0.5,
                    noise=True, depth_fill="nearest", labels=False, overwrite=False)
    return out
