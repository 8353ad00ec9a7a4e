"""The standing hostile corpus (tests/weights/hostile_corpus.py): every case is refused with its one-line error,
quickly and in bounded memory; the controls still load; a few go through ``maqp weights import|info``.

The reads run in one subprocess (``python -m tests.weights.hostile_corpus``) so that the peak RSS measured is
the reader's: per case from ``VmHWM`` (reset before each case, Linux), and for the whole worker from its VmHWM since
exec plus the per-case peaks (``ru_maxrss`` is not used on Linux: exec copies the parent's high-water mark into it,
so late in a large pytest run every child would "peak" at the pytest process's size). Bounds: < 5 s and < 1 GiB per case (the torch import alone is ~0.3 GiB of it).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.weights.hostile_corpus import BY_NAME, CASE_NAMES, CASES, Case

REPO = Path(__file__).resolve().parents[2]
MAX_SECONDS = 5.0
MAX_RSS_MIB = 1024.0
#: a CLI run includes starting Python and importing torch (seconds on a busy 2-core machine): bounded apart
MAX_CLI_SECONDS = 60.0


def _maxrss_mib(ru: Any) -> float:
    return ru.ru_maxrss / (1 << 20) if sys.platform == "darwin" else ru.ru_maxrss / 1024


#: runs ``python -m MODULE ARGS`` and writes the child's VmHWM (kB) to a file at exit. The kernel's rusage
#: ``ru_maxrss`` of a child is useless here: on Linux, exec copies the parent's high-water mark into it, so late in a
#: large test run every child "peaks" at the pytest process's size. VmHWM belongs to the child's own memory map.
_LAUNCH = """
import atexit, runpy, sys
_out = sys.argv.pop(1)
def _hwm():
    try:
        with open("/proc/self/status") as fh:
            kb = next((ln.split()[1] for ln in fh if ln.startswith("VmHWM:")), "")
        with open(_out, "w") as f:
            f.write(kb)
    except OSError:
        pass
atexit.register(_hwm)
_mod = sys.argv.pop(1)
sys.argv[0] = _mod
runpy.run_module(_mod, run_name="__main__", alter_sys=True)
"""


def _run(args: list[str], cwd: Path, timeout: float) -> tuple[int, str, str, float, float]:
    """Run ``[python, '-m', MODULE, ...]``; (exit code, stdout, stderr, seconds, peak RSS MiB of that child alone:
    its VmHWM at exit on Linux, else wait4's ru_maxrss)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "src"), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    out_f, err_f = cwd / f".out{time.monotonic_ns()}", cwd / f".err{time.monotonic_ns()}"
    hwm_f = cwd / f".hwm{time.monotonic_ns()}"
    assert args[1] == "-m", args
    cmd = [args[0], "-c", _LAUNCH, str(hwm_f), *args[2:]]
    t0 = time.perf_counter()
    with open(out_f, "wb") as out, open(err_f, "wb") as err:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err, env=env)
        deadline = time.monotonic() + timeout
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.send_signal(signal.SIGKILL)
                pid, status, ru = os.wait4(proc.pid, 0)
                break
            time.sleep(0.02)
    proc.returncode = os.waitstatus_to_exitcode(status)
    seconds = time.perf_counter() - t0
    stdout, stderr = out_f.read_text(errors="replace"), err_f.read_text(errors="replace")
    out_f.unlink()
    err_f.unlink()
    rss = _maxrss_mib(ru)
    if hwm_f.is_file():
        kb = hwm_f.read_text().strip()
        hwm_f.unlink()
        if kb:
            rss = int(kb) / 1024
    return proc.returncode, stdout, stderr, seconds, rss


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Build and read every case in one worker process; its results.json plus the worker's own peak RSS."""
    out = tmp_path_factory.mktemp("corpus")
    rc, stdout, stderr, seconds, rss = _run([sys.executable, "-m", "tests.weights.hostile_corpus", str(out)], out,
                                            timeout=600)
    assert rc == 0, f"corpus worker failed (rc {rc}):\n{stdout}\n{stderr}"
    results = json.loads((out / "results.json").read_text())
    # the worker's own peak (VmHWM since exec and per case) where Linux gives it; else what the kernel reported
    results["worker_rss_mib"] = results.get("worker_peak_mib") or rss
    results["worker_seconds"] = seconds
    results["by_name"] = {r["name"]: r for r in results["cases"]}
    return results


def test_corpus_covers_every_kind() -> None:
    kinds = {c.kind for c in CASES}
    assert {"code", "A1", "A2", "A3", "A4", "A5", "A6", "cost", "broken", "control"} <= kinds
    assert sum(c.error is None for c in CASES) >= 5  # controls: the bounds must not refuse ordinary files
    assert sum(bool(c.cli) for c in CASES) >= 8


@pytest.mark.parametrize("name", CASE_NAMES)
def test_corpus_case(corpus: dict[str, Any], name: str) -> None:
    case: Case = BY_NAME[name]
    r = corpus["by_name"][name]
    assert r["unexpected"] is None, f"{name}: not a maqp error:\n{r['unexpected']}"
    if case.error is None:
        assert r["error"] is None, f"{name}: a control was refused: {r['message']}"
    else:
        assert r["error"] == case.error.__name__, (name, r["error"], r["message"])
        msg = r["message"]
        assert case.needle in msg, f"{name}: {case.needle!r} not in {msg!r}"
        assert "\n" not in msg and "\r" not in msg and len(msg) < 1500, f"{name}: not one bounded line: {msg!r}"
        named = str(Path(r["path"]).with_suffix(".json")) if case.target.startswith("load_") else r["path"]
        assert named in msg, f"{name}: the message does not name {named}: {msg!r}"
    assert r["seconds"] < MAX_SECONDS, f"{name}: {r['seconds']:.2f} s"
    if r["peak_rss_mib"] is not None:
        assert r["peak_rss_mib"] < MAX_RSS_MIB, f"{name}: peak RSS {r['peak_rss_mib']:.0f} MiB"
    assert not r["marker_created"], f"{name}: the payload ran"
    assert not r["out_created"], f"{name}: an output file was written"


def test_corpus_worker_peak_memory(corpus: dict[str, Any]) -> None:
    """The worker's own peak RSS bounds every case's (this holds where VmHWM cannot be reset per case)."""
    assert corpus["worker_rss_mib"] < MAX_RSS_MIB, f"worker peak RSS {corpus['worker_rss_mib']:.0f} MiB"


CLI_CASES = [c.name for c in CASES if c.cli]


@pytest.mark.parametrize("name", CLI_CASES)
def test_corpus_case_through_the_cli(tmp_path: Path, name: str) -> None:
    case = BY_NAME[name]
    path = case.build(tmp_path)
    args = [a.format(path=path, folder=tmp_path) for a in case.cli]
    rc, stdout, stderr, seconds, rss = _run([sys.executable, "-m", "maqp.cli.main", *args], tmp_path, MAX_CLI_SECONDS)
    both = stdout + stderr
    assert rc == 2, f"{name}: exit {rc}\n{both}"
    assert "Traceback" not in both and "╭" not in both, f"{name}: a traceback was printed:\n{both}"
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), f"{name}: not one error line:\n{stderr}"
    assert case.needle in lines[0], f"{name}: {case.needle!r} not in {lines[0]!r}"
    assert seconds < MAX_CLI_SECONDS and rss < MAX_RSS_MIB, (name, seconds, rss)
    assert not (tmp_path / "pwned").exists()
    assert not (tmp_path / "out.safetensors").exists() and not (tmp_path / "out.json").exists()
