"""``maqp reproduce``: the paper tables end to end (test-only micro budget), rebuilt from JSON, resumed, and the
bad-input errors raised before any computation."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from torch import nn
from typer.testing import CliRunner

import maqp.experiments.reproduce as rp
from maqp.cli.main import build_app
from maqp.errors import ConfigError
from maqp.experiments.paper import TABLES, paper_value
from maqp.experiments.tables import build_tables, render_markdown

#: the micro budget on a random 96-px GG-CNN2 (--no-zoo: the zoo model is a 300-px network, ~10x the compute)
MICRO = ["reproduce", "--budget", "micro", "--threads", "1", "--no-zoo"]


def _invoke(args: list[str]):
    return CliRunner().invoke(build_app(), args)


def _sha(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def micro_run(tmp_path_factory) -> Path:
    """One micro-budget run of all five tables (synthetic stand-in data, a random 96-px GG-CNN2)."""
    out = tmp_path_factory.mktemp("reproduce") / "out"
    r = _invoke([*MICRO, "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def _tables(doc: dict) -> dict[int, dict]:
    return {t["id"]: t for t in doc["tables"]}


# ------------------------------------------------------------------------------------------------ end to end
def test_micro_run_fills_every_column_of_every_table(micro_run: Path) -> None:
    doc = json.loads((micro_run / "tables.json").read_text())
    tabs = _tables(doc)
    assert sorted(tabs) == [1, 2, 3, 4, 5]
    for tid, t in tabs.items():
        assert t["rows"], f"table {tid} has no row"
        for row in t["rows"]:
            assert row["network"] == rp.SMOKE_NETWORK
            for m in TABLES[tid].metrics:
                c = row["cells"][m.key]
                assert c["ours"] is not None and c["paper"] is not None, (tid, m.key)
                assert c["paper"] == paper_value(tid, row["network"], m.key)
                assert c["delta"] == pytest.approx(c["ours"] - c["paper"])
            assert all(v is not None for v in row["extra"].values()), (tid, row["extra"])
        # the rows without weights are listed with the reason, not as empty rows
        assert {n["network"] for n in t["not_run"]} == set(TABLES[tid].networks) - {rp.SMOKE_NETWORK}
    assert len(tabs[5]["rows"]) == 2  # N_i = 1 (paper) and N_i = 5 (the bound binds)
    md = (micro_run / "tables.md").read_text()
    for tid in range(1, 6):
        assert f"## Table {tid} —" in md
    table_lines = [ln for ln in md.splitlines() if ln.startswith("| GG-CNN2")]
    assert len(table_lines) == 6 and not any("n/a" in ln for ln in table_lines)
    assert "Stand-in:" in md and "random init" in md


@pytest.mark.slow
def test_smoke_budget_fills_every_column(tmp_path: Path) -> None:
    """The acceptance check as CI runs it: `maqp reproduce --budget smoke` (no data, no weights given)."""
    r = _invoke(["reproduce", "--budget", "smoke", "--out", str(tmp_path / "smoke")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "smoke" / "tables.json").read_text())
    assert [t["id"] for t in doc["tables"]] == [1, 2, 3, 4, 5]
    # no weights given: the bundled zoo model of the smoke network, not a random init
    w = json.loads((tmp_path / "smoke" / "runs" / "table1" / f"{rp.SMOKE_NETWORK}__maqp.json").read_text())["weights"]
    from maqp.zoo import zoo_path

    assert w["source"] == "zoo" and w["path"] == "zoo:ggcnn2_synth_rgbd"
    assert w["sha256"] == _sha(zoo_path("ggcnn2_synth_rgbd"))
    for t in doc["tables"]:
        assert t["rows"]
        for row in t["rows"]:
            assert all(v is not None for c in row["cells"].values() for v in c.values()), (t["id"], row)
            assert all(v is not None for v in row["extra"].values()), (t["id"], row)


def test_run_json_records_command_seeds_weights_and_data(micro_run: Path) -> None:
    d = json.loads((micro_run / "runs" / "table1" / "ggcnn2__maqp.json").read_text())
    assert d["status"] == "ok" and d["budget"]["name"] == "micro"
    assert d["command"].startswith("maqp reproduce --budget micro") and f"--out {micro_run}" in d["command"]
    assert d["seeds"] == {"patch": 0, "placements": 0, "split": 123, "synthetic": 0}
    w = d["weights"]
    assert w["source"] == "random" and w["sha256"] == _sha(w["file"]) and w["input_size"] == 96
    assert d["patch"]["sha256"] == _sha(Path(d["patch"]["dir"]) / "patch.safetensors")
    assert d["patch"]["steps"] == 2 and d["patch"]["settings"]["init"] == "hdpos"
    ds = d["dataset"]
    assert ds["n_samples"] == 12 and ds["n_train"] == 2 and ds["n_test"] == 1
    assert not set(ds["train_source_indices"]) & set(ds["test_source_indices"])
    assert any(c.startswith("maqp patch train ") for c in d["equivalent_commands"])
    for k in ("oacc", "oacc_all", "qacc", "qacc_aqp", "runtime", "runtime_frame"):
        assert d["metrics"][k] is not None
    assert 0.0 <= d["metrics"]["qacc"] <= 100.0 and d["metrics"]["runtime"] > 0


def test_ablation_runs_are_consistent(micro_run: Path) -> None:
    def run(t: int, v: str) -> dict:
        return json.loads((micro_run / "runs" / f"table{t}" / f"ggcnn2__{v}.json").read_text())

    # Table 3's adaptive (hdpos) column is the very patch and evaluation of Table 1
    assert run(3, "hdpos")["metrics"]["qacc"] == run(1, "maqp")["metrics"]["qacc"]
    assert run(3, "hdpos")["patch"]["sha256"] == run(1, "maqp")["patch"]["sha256"]
    assert run(3, "uniform")["patch"]["sha256"] != run(3, "hdpos")["patch"]["sha256"]
    # Table 4: the same patch; ρ is measured at the patched input (same for both), 1 after balancing
    ub, b = run(4, "unbalanced")["metrics"], run(4, "balanced")["metrics"]
    assert ub["rho"] == pytest.approx(b["rho"]) and ub["rho_post"] == pytest.approx(ub["rho"])
    assert b["rho_post"] == pytest.approx(1.0)
    # Table 5, N_i = 1: the ε-projection is inactive, so static and adaptive are identical (spec A22)
    s, a = run(5, "static"), run(5, "adaptive")
    assert s["detail"]["ratios"] == a["detail"]["ratios"]
    assert a["metrics"]["depth_beyond_static_eps"] == 0.0
    assert a["metrics"]["iterations"] == 1 and run(5, "adaptive_ni5")["metrics"]["iterations"] == rp.NI_BOUND
    # the adaptive bound lets depth pixels go beyond ε only with more iterations; the static bound never does
    assert run(5, "static_ni5")["metrics"]["depth_beyond_static_eps"] == 0.0


def test_tables_rebuild_from_json_without_models_or_patches(micro_run: Path, tmp_path: Path, monkeypatch) -> None:
    copy = tmp_path / "results"
    shutil.copytree(micro_run / "runs", copy / "runs")  # no networks/, no patches/, no manifest
    import maqp.weights

    def boom(*a, **k):
        raise AssertionError("rebuilding tables must not load a model")

    monkeypatch.setattr(maqp.weights, "load_model", boom)
    monkeypatch.setattr(rp, "_Runner", boom)
    r = _invoke(["reproduce", "--from-results", str(copy)])
    assert r.exit_code == 0, r.output
    new = json.loads((copy / "tables.json").read_text())
    old = json.loads((micro_run / "tables.json").read_text())
    for t_new, t_old in zip(new["tables"], old["tables"]):
        assert t_new["rows"] == t_old["rows"] and t_new["not_run"] == t_old["not_run"]
    assert (copy / "tables.md").read_text().count("| GG-CNN2") == 6


def test_resume_keeps_finished_jobs(micro_run: Path, monkeypatch) -> None:
    def boom(self, job):
        raise AssertionError(f"--resume recomputed {job.key}")

    monkeypatch.setattr(rp._Runner, "run_job", boom)
    before = json.loads((micro_run / "tables.json").read_text())
    r = _invoke([*MICRO, "--out", str(micro_run), "--resume"])
    assert r.exit_code == 0, r.output
    after = json.loads((micro_run / "tables.json").read_text())
    assert [t["rows"] for t in after["tables"]] == [t["rows"] for t in before["tables"]]


def test_out_holding_a_run_needs_resume_or_overwrite(micro_run: Path) -> None:
    r = _invoke([*MICRO, "--out", str(micro_run)])
    assert r.exit_code == 2 and "--resume" in r.output and "--overwrite" in r.output


# ------------------------------------------------------------------------------------------------ bad input
@pytest.fixture
def no_work(monkeypatch):
    """Any computation (the job runner, patch training, model loading for a run) fails the test."""

    class Boom:
        def __init__(self, *a, **k):
            raise AssertionError("computation started before the input was validated")

    monkeypatch.setattr(rp, "_Runner", Boom)
    import maqp.patch

    monkeypatch.setattr(maqp.patch, "train_patch", Boom)


@pytest.fixture(scope="module")
def ggcnn2_file(tmp_path_factory) -> Path:
    from maqp.models import create_model
    from maqp.weights import save_weights

    p = tmp_path_factory.mktemp("w") / "gg2.safetensors"
    save_weights(p, create_model("ggcnn2").state_dict(), {"arch": "ggcnn2", "in_channels": 4})
    return p


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--tables", "1,7"], "unknown table '7'"),
        (["--tables", "table9"], "unknown table"),
        (["--budget", "huge"], "--budget 'huge'"),
        (["--networks", "alexnet"], "unknown network 'alexnet'"),
        (["--weights", "grconvnet"], "NAME=PATH"),
        (["--weights", "grconvnet=/no/such/file.safetensors"], "weight file not found"),
        (["--budget", "cpu", "--dataset", "synthetic", "--networks", "fcgnet"], "weights missing for FCG-Net"),
        (["--budget", "cpu", "--dataset", "synthetic", "--no-zoo"], "no network to run"),
        (["--budget", "cpu", "--networks", "ggcnn2", "--train-missing"], "--root"),
        (["--networks", "ggcnn", "--tables", "3"], "has a GG-CNN row"),
        (["--device", "cuda:0"] if not torch.cuda.is_available() else ["--device", "tpu"], "--device"),
    ],
)
def test_bad_input_fails_before_any_work(extra, message, tmp_path, no_work) -> None:
    r = _invoke([*MICRO, "--out", str(tmp_path / "o"), *extra])
    assert r.exit_code == 2, r.output
    assert "error:" in r.output and message in r.output
    assert not (tmp_path / "o" / "runs").exists()


def test_weights_of_the_wrong_architecture(tmp_path, ggcnn2_file, no_work) -> None:
    r = _invoke([*MICRO, "--out", str(tmp_path / "o"), "--weights", f"grconvnet={ggcnn2_file}"])
    assert r.exit_code == 2 and "holds a ggcnn2 network, not GR-ConvNet" in r.output


def test_dataset_roots_without_the_layout(tmp_path, no_work) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    r = _invoke([*MICRO, "--out", str(tmp_path / "o"), "--root", str(empty)])
    assert r.exit_code == 2 and "--root" in r.output and "cpos" in r.output
    r = _invoke([*MICRO, "--out", str(tmp_path / "o"), "--ocid-root", str(empty)])
    assert r.exit_code == 2 and "--ocid-root" in r.output and "data_split" in r.output
    r = _invoke([*MICRO, "--out", str(tmp_path / "o"), "--root", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "not found" in r.output


def test_from_results_of_an_empty_folder(tmp_path) -> None:
    r = _invoke(["reproduce", "--from-results", str(tmp_path)])
    assert r.exit_code == 2 and "no run results" in r.output


# ------------------------------------------------------------------------------------------------ units
def test_parsers() -> None:
    assert rp.parse_tables("1, table3,T5,3") == (1, 3, 5)
    assert rp.parse_tables("all") == (1, 2, 3, 4, 5)
    with pytest.raises(ConfigError, match="unknown table '0'"):
        rp.parse_tables("0")
    with pytest.raises(ConfigError):
        rp.parse_tables(" , ")
    assert rp.parse_networks("GR-ConvNet,ggcnn") == ("ggcnn", "grconvnet")  # paper order
    assert rp.parse_weights(["GG-CNN2=a.safetensors", "grconvnet=zoo:x"]) == {"ggcnn2": "a.safetensors",
                                                                             "grconvnet": "zoo:x"}
    with pytest.raises(ConfigError, match="unknown network"):
        rp.parse_weights(["resnet=a"])
    with pytest.raises(ConfigError, match="is not one of"):
        rp.get_budget("huge")


def test_zoo_entry_finds_the_real_bundled_zoo(tmp_path, monkeypatch) -> None:
    """The real ``maqp.zoo`` (no fake): every bundled row is found; SE-ResUNet (on demand) only once produced."""
    from maqp.zoo import ZOO_DIR

    monkeypatch.setenv("MAQP_ZOO_DIR", str(tmp_path / "user_zoo"))  # an empty user zoo
    assert rp.zoo_entry("ggcnn2") == "ggcnn2_synth_rgbd"
    assert rp.zoo_entry("ggcnn") == "ggcnn_synth_rgbd"  # not 'ggcnn2_synth_rgbd'
    assert rp.zoo_entry("grconvnet") == "grconvnet_synth_rgbd_ch16"
    assert rp.zoo_entry("fcgnet") == "fcgnet_synth_rgbd"
    assert rp.zoo_entry("seresunet") is None
    assert rp._zoo_path("ggcnn2_synth_rgbd") == str(ZOO_DIR / "ggcnn2_synth_rgbd.safetensors")
    (tmp_path / "user_zoo").mkdir()
    shutil.copy(ZOO_DIR / "ggcnn2_synth_rgbd.safetensors", tmp_path / "user_zoo" / "seresunet_synth_rgbd.safetensors")
    assert rp.zoo_entry("seresunet") == "seresunet_synth_rgbd"


def test_smoke_plan_uses_the_bundled_zoo_when_no_weights_are_given(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("MAQP_ZOO_DIR", str(tmp_path / "user_zoo"))
    plan = rp.make_plan(rp.ReproduceConfig(budget="smoke", out=str(tmp_path / "o")))
    assert list(plan.networks) == [rp.SMOKE_NETWORK]  # one network: CI time as with the random one
    net = plan.networks[rp.SMOKE_NETWORK]
    assert (net.source, net.path, net.arch, net.input_size) == ("zoo", "zoo:ggcnn2_synth_rgbd", "ggcnn2", 300)
    assert set(plan.unavailable) == set(rp.NETWORKS) - {rp.SMOKE_NETWORK}
    plan = rp.make_plan(rp.ReproduceConfig(budget="smoke", out=str(tmp_path / "o"), use_zoo=False))
    assert plan.networks[rp.SMOKE_NETWORK].source == "random"
    # a budget that is not smoke runs every row the zoo has
    plan = rp.make_plan(rp.ReproduceConfig(budget="cpu", dataset="synthetic", out=str(tmp_path / "o")))
    assert {n: p.source for n, p in plan.networks.items()} == {n: "zoo" for n in ("ggcnn", "ggcnn2", "grconvnet",
                                                                                   "fcgnet")}
    assert "seresunet" in plan.unavailable


class _Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.a = nn.Conv2d(4, 8, 3, padding=1)
        self.b = nn.Conv2d(8, 4, 3, padding=1)
        with torch.no_grad():
            for p in self.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.3)

    def forward(self, x):
        y = self.b(torch.tanh(self.a(x)))
        return y[:, 0:1], y[:, 1:2], y[:, 2:3], y[:, 3:4]


def test_evaluate_glmbs_bound_binds_only_with_more_iterations() -> None:
    from maqp.adapt import GLMBSConfig
    from maqp.patch import EvalConfig, init_patches

    model = _Tiny().eval().requires_grad_(False)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(3, 4, 32, 32, generator=g) - 0.5
    patch = init_patches(32, generator=torch.Generator().manual_seed(2))
    ecfg = EvalConfig(n_scales=2, n_positions=1, timing=False)
    res = {(m, ni): rp.evaluate_glmbs(model, x, patch, GLMBSConfig(eps_mode=m, iterations=ni), ecfg)
           for m in ("static", "adaptive") for ni in (1, 5)}
    assert res["static", 1]["ratios"] == res["adaptive", 1]["ratios"]
    assert res["static", 1]["depth_at_static_eps"] == 0.0
    assert res["static", 5]["depth_beyond_static_eps"] == 0.0 and res["static", 5]["depth_at_static_eps"] > 0
    assert res["adaptive", 5]["depth_beyond_static_eps"] > 0
    assert res["static", 1]["n_placements"] == 6 and res["static", 1]["rho_count"] == 6
    ub = rp.evaluate_glmbs(model, x, patch, GLMBSConfig(balance="none"), ecfg)
    assert ub["rho_mean"] == pytest.approx(res["adaptive", 1]["rho_mean"])
    assert ub["rho_post_mean"] == pytest.approx(ub["rho_mean"])
    assert res["adaptive", 1]["rho_post_mean"] == pytest.approx(1.0)


def _run_doc(table: int, network: str, variant: str, metrics: dict | None, reason: str | None = None) -> dict:
    base = {"format": rp.RUN_FORMAT, "table": table, "network": network, "variant": variant,
            "budget": {"name": "cpu", "description": "x"}, "command": "maqp reproduce --budget cpu"}
    if metrics is None:
        return base | {"status": "not_run", "reason": reason}
    return base | {"status": "ok", "metrics": metrics, "detail": {},
                   "weights": {"source": "weights-dir", "file": "w.safetensors", "arch": "grconvnet",
                               "in_channels": 4, "sha256": "ab" * 32, "note": "real checkpoint"},
                   "dataset": {"label": "cornell (x)", "name": "cornell", "n_samples": 70, "n_train": 63,
                               "n_test": 7}}


def test_tables_from_handmade_runs(tmp_path: Path) -> None:
    runs = tmp_path / "runs" / "table1"
    runs.mkdir(parents=True)
    m = {"oacc": 100.0 * 6 / 7, "qacc": 91.25, "runtime": 2.5, "oacc_all": 80.0, "qacc_aqp": 88.0,
         "runtime_frame": 0.3}
    (runs / "grconvnet__maqp.json").write_text(json.dumps(_run_doc(1, "grconvnet", "maqp", m)))
    (runs / "ggcnn__maqp.json").write_text(json.dumps(_run_doc(1, "ggcnn", "maqp", None, "no weights: pass it")))
    doc = build_tables(tmp_path)
    (t,) = doc["tables"]
    (row,) = t["rows"]
    assert row["cells"]["qacc"] == {"ours": 91.25, "paper": 85.9, "delta": pytest.approx(91.25 - 85.9)}
    assert row["cells"]["oacc"]["delta"] == pytest.approx(600 / 7 - 96.2)
    nr = {n["network"]: n["reason"] for n in t["not_run"]}
    assert nr["ggcnn"] == "no weights: pass it" and "no result" in nr["seresunet"]
    md = render_markdown(doc)
    assert "| GR-ConvNet | 85.7 | 96.2 | −10.5 | 91.2 | 85.9 | +5.3 | 2.500 | 0.016 | +2.484 |" in md
    assert "GG-CNN (O-ACC (%) 89.9, Q-ACC (%) 70.1, Runtime (s) 0.004): no weights: pass it" in md
    assert "70 samples (**a 70-image subset** of the 885-image Cornell Grasp Dataset), 63 train / 7 test" in md


# ------------------------------------------------------------------------------------------------ real data
@pytest.mark.realdata
@pytest.mark.slow
def test_micro_on_real_cornell_with_the_real_ggcnn2(tmp_path, shared_weights, cornell_root) -> None:
    out = tmp_path / "real"
    r = _invoke([*MICRO, "--tables", "1", "--weights-dir", str(shared_weights), "--networks", "ggcnn2",
                 "--root", str(cornell_root), "--out", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads((out / "runs" / "table1" / "ggcnn2__maqp.json").read_text())
    w = d["weights"]
    assert w["source"] == "weights-dir" and w["arch"] == "ggcnn2tc" and w["in_channels"] == 4
    assert w["sha256"] == _sha(shared_weights / "ggcnn2tc_cornell_rgbd.safetensors")
    assert "only RGBD GG-CNN2 checkpoint" in w["note"]
    assert d["dataset"]["n_samples"] == 70 and d["dataset"]["root"] == str(cornell_root)
    assert d["metrics"]["oacc"] is not None and d["metrics"]["qacc"] is not None
    md = (out / "tables.md").read_text()
    assert "ggcnn2tc_cornell_rgbd.safetensors" in md and "| GG-CNN2 |" in md
