"""``maqp reproduce --executor ray`` on a local 2-CPU Ray cluster: the records of the serial run, nothing finished
recomputed on resume, a failed job retried once (and a dead worker replaced)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from maqp.cli.main import build_app
from maqp.errors import ConfigError
from maqp.experiments.executor import check_executor, comparable_record

ray = pytest.importorskip("ray", reason="the optional 'ray' package is not installed (pip install 'maqp[ray]')")

#: Table 3 of the micro budget: two jobs needing two different patches (hdpos, uniform) — the smallest plan with
#: parallel work; a random 96-px GG-CNN2 (--no-zoo)
MICRO3 = ["reproduce", "--budget", "micro", "--tables", "3", "--threads", "1", "--no-zoo"]


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _invoke(args: list[str]):
    return CliRunner().invoke(build_app(), args)


def _records(out: Path, names: tuple[str, ...]) -> dict[str, dict]:
    recs = {}
    for p in sorted((out / "runs").rglob("*.json")):
        text = p.read_text()
        for n in names:  # the folders are part of the paths recorded: the only expected difference
            text = text.replace(n, "DIR")
        recs[str(p.relative_to(out))] = comparable_record(json.loads(text))
    return recs


def test_executor_options_are_checked_before_any_work() -> None:
    with pytest.raises(ConfigError, match="not one of serial, ray"):
        check_executor("dask", None)
    with pytest.raises(ConfigError, match="--address"):
        check_executor("serial", "127.0.0.1:6379")
    r = _invoke([*MICRO3, "--out", "unused", "--executor", "spark"])
    assert r.exit_code == 2 and "--executor 'spark'" in r.output


@pytest.mark.slow
def test_ray_gives_the_serial_records_and_resume_recomputes_nothing(tmp_path: Path, local_ray) -> None:
    s_out, s_work = tmp_path / "serial", tmp_path / "serial_work"
    r = _invoke([*MICRO3, "--out", str(s_out), "--work", str(s_work)])
    assert r.exit_code == 0, r.output
    r_out, r_work = tmp_path / "ray", tmp_path / "ray_work"
    # the random network file carries its creation time: use the serial run's, so the weights hash is the same
    shutil.copytree(s_work / "networks", r_work / "networks")
    r = _invoke([*MICRO3, "--out", str(r_out), "--work", str(r_work), "--executor", "ray"])
    assert r.exit_code == 0, r.output
    assert "ray: 2 CPU(s)" in r.output and "2 patch(es)" in r.output
    a = _records(s_out, (str(s_work), str(s_out)))
    b = _records(r_out, (str(r_work), str(r_out)))
    assert a.keys() == b.keys()
    ok = [k for k, v in a.items() if v["status"] == "ok"]
    assert len(ok) == 2
    assert a == b
    assert json.loads((r_out / "tables.json").read_text())["n_runs"] == json.loads(
        (s_out / "tables.json").read_text())["n_runs"]
    # killed midway = a job without its record: --resume runs exactly that one, nothing finished is rewritten
    victim = r_out / "runs" / "table3" / "ggcnn2__uniform.json"
    keep = r_out / "runs" / "table3" / "ggcnn2__hdpos.json"
    before = keep.stat().st_mtime_ns
    victim.unlink()
    r = _invoke([*MICRO3, "--out", str(r_out), "--work", str(r_work), "--executor", "ray", "--resume"])
    assert r.exit_code == 0, r.output
    assert "[table3/ggcnn2__hdpos] done (resume)" in r.output and "1 job(s)" in r.output
    assert keep.stat().st_mtime_ns == before
    assert json.loads(victim.read_text())["status"] == "ok"
    assert _records(r_out, (str(r_work), str(r_out))) == b


class _Flaky:
    """A stand-in worker: 'flaky' fails once, 'crash' kills its process once, 'bad' always fails."""

    def __init__(self, marks: str) -> None:
        self.marks = Path(marks)

    def go(self, item: str) -> tuple[str, list[str]]:
        mark = self.marks / item
        first = not mark.exists()
        mark.write_text("seen")
        if item == "crash" and first:
            os._exit(1)
        if item == "bad" or (item == "flaky" and first):
            return "failed", [f"{item}: failed"]
        return "ok", [f"{item}: ok"]


@pytest.mark.slow
def test_dispatch_retries_once_and_replaces_a_dead_worker(tmp_path: Path, local_ray) -> None:
    from maqp.experiments.executor import dispatch

    W = ray.remote(num_cpus=1)(_Flaky)
    lines: list[str] = []
    lost: list[str] = []
    st = dispatch(lambda: W.remote(str(tmp_path)), 2, ["good", "flaky", "crash", "bad"], "go", lines.append,
                  retries=1, on_lost=lambda it, why: lost.append(it))
    assert st == {"good": "ok", "flaky": "ok", "crash": "ok", "bad": "failed"}
    assert any("crash] worker lost" in s for s in lines)
    assert sum("retrying once" in s for s in lines) == 3 and lost == []
