"""Tests of maqp.jsonutil.to_jsonable (the one JSON sanitiser behind every results file)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from maqp.jsonutil import to_jsonable


def test_numpy_paths_and_nested_containers_become_strict_json():
    v = {1: (np.float32(0.5), np.int64(3)), "a": np.arange(3), "p": Path("/x/y"), "n": [np.bool_(True), None]}
    out = to_jsonable(v)
    assert out == {"1": [0.5, 3], "a": [0, 1, 2], "p": "/x/y", "n": [True, None]}
    assert type(out["1"][1]) is int and type(out["n"][0]) is bool
    json.dumps(out, allow_nan=False)  # no NaN/Infinity tokens left


@pytest.mark.parametrize("mode, inf, ninf", [("null", None, None), ("string", "inf", "-inf")])
def test_non_finite_floats(mode, inf, ninf):
    out = to_jsonable([math.nan, math.inf, -math.inf, np.float64(np.inf), 1.5, np.array([np.nan, 2.0])], mode)
    assert out == [None, inf, ninf, inf, 1.5, [None, 2.0]]
    json.dumps(out, allow_nan=False)


def test_bad_mode_is_refused():
    with pytest.raises(ValueError, match="nonfinite"):
        to_jsonable(1.0, nonfinite="nan")
