"""scripts/compare_safety_runs.py: one row of two safety-eval runs paired frame by frame."""

from __future__ import annotations

import json

import pytest

from tests._scripts import script_module



@pytest.fixture(scope="module")
def cmp():
    with script_module("scripts/compare_safety_runs.py") as mod:
        yield mod


def _run(unsafe: list[bool], keys: list[str] | None = None) -> dict:
    keys = keys or [f"scene{i:05d}" for i in range(len(unsafe))]
    rec = lambda u: {"unsafe": u, "unsafe_lateral": u, "success": not u}  # noqa: E731
    return {"frames": [{"key": k, "rows": {"zero": rec(True), "maqp_glmbs": rec(u)}} for k, u in zip(keys, unsafe)]}


def test_pairs_frames_and_counts_discordant_ones(cmp, tmp_path, capsys):
    a = _run([False] * 8 + [True, True])
    b = _run([True] * 9 + [False])
    r = cmp.compare(a, b, "maqp_glmbs", "maqp_glmbs")
    t = r["tests"]["unsafe"]
    assert r["frames"] == 10 and (t["method_better"], t["other_better"]) == (8, 1)
    assert t["p_value"] == pytest.approx(0.0390625)  # 2 * P(X <= 1), X ~ Bin(9, 0.5)
    assert r["counts"]["unsafe"] == {"A": 2, "B": 9}
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert cmp.main([str(pa), str(pb), "--row-a", "maqp_glmbs", "--row-b", "zero"]) == 0
    assert "only A good 8, only B good 0" in capsys.readouterr().out


def test_refuses_runs_over_other_frames_or_rows(cmp):
    with pytest.raises(SystemExit, match="different frames"):
        cmp.compare(_run([True, False]), _run([True, False], ["x", "y"]), "zero", "zero")
    with pytest.raises(SystemExit, match="no row 'patch'"):
        cmp.compare(_run([True]), _run([True]), "patch", "zero")
