"""``maqp reproduce --executor ray [--address HOST:PORT]``: the independent jobs of a budget in parallel on Ray.

What runs where
---------------
1. The driver validates the plan (:func:`~maqp.experiments.reproduce.make_plan`) and materialises the networks
   (random inits of a smoke run, ``--train-missing`` trainings) so that no two workers write the same file.
2. Every distinct patch the jobs need — ``(dataset, network, init)``: the ``hdpos`` patch of Tables 1, 2, 4, 5 and
   3-Adaptive, the ``uniform`` patch of 3-Fixed — is trained by one worker, in parallel (each into its own folder,
   resumable by :func:`maqp.patch.train_patch`'s checkpoints).
3. Every job is then one task; it writes the same ``OUT/runs/table<T>/<network>__<variant>.json`` record as the
   serial executor (:func:`~maqp.experiments.reproduce.execute_job`, the same code). The tables are rendered from
   those files by the driver, as always.

Workers are Ray actors (one per CPU, ``--threads`` CPUs each when given; one GPU each with ``--device cuda`` on a
cluster that has GPUs — Ray sets ``CUDA_VISIBLE_DEVICES``), each keeping its own caches (network, inputs, patches)
across the jobs it runs.

Resuming and failures
---------------------
A job whose record says ``ok`` is never recomputed (``--resume``, as the serial executor); a job killed midway left
no record (records are written atomically at the end of a job) and runs again; a patch killed midway resumes from
its last checkpoint. A failed job (an exception, or a worker process that died) is reported and retried once, on
a fresh worker when the old one died; the second failure is recorded as ``status: failed`` with its traceback.

Records of the two executors are identical except the fields that describe one execution rather than the result
(timings, timestamps, the environment, whether the patch was trained in that call): :func:`comparable_record`
removes exactly those, and the tests compare the rest.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from typing import Any, Callable

from maqp.errors import ConfigError

__all__ = ["EXECUTORS", "check_executor", "run_jobs_ray", "comparable_record", "VOLATILE_KEYS", "dispatch"]

EXECUTORS = ("serial", "ray")

#: record fields that describe an execution, not its result (removed by :func:`comparable_record`)
VOLATILE_KEYS = frozenset({"started", "finished", "created", "env", "argv", "wall_s", "wall_s_this_call",
                           "train_wall_s", "eval_wall_s", "resumed_from", "steps_per_s"})


def comparable_record(doc: Any) -> Any:
    """``doc`` without :data:`VOLATILE_KEYS` and timing measurements (keys starting with ``runtime`` or ``time_``,
    at any depth): what must be equal between a serial and a Ray run of the same budget."""
    if isinstance(doc, dict):
        return {k: comparable_record(v) for k, v in doc.items()
                if k not in VOLATILE_KEYS and not k.startswith(("runtime", "time_", "timing_s"))}
    if isinstance(doc, list):
        return [comparable_record(v) for v in doc]
    return doc


def require_ray() -> Any:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ConfigError("--executor ray needs the optional 'ray' package: pip install 'maqp[ray]' "
                          f"(or pip install ray) — {e}") from e
    return ray


def check_executor(executor: str, address: str | None) -> None:
    """ConfigError for an unknown executor, ``--address`` without Ray, or Ray not installed (before any work)."""
    if executor not in EXECUTORS:
        raise ConfigError(f"--executor {executor!r} is not one of {', '.join(EXECUTORS)}")
    if address and executor != "ray":
        raise ConfigError("--address is the Ray cluster of --executor ray; it means nothing with --executor serial")
    if executor == "ray":
        require_ray()


def patch_key(job: Any) -> tuple[str, str, str] | None:
    """The ``(data tag, network, init)`` of the patch a job needs (all jobs need one)."""
    if job.data is None:
        return None
    init = job.variant if job.table == 3 else "hdpos"
    return (job.data.tag, job.network, init)


class ReproduceWorker:
    """One Ray actor: a :class:`~maqp.experiments.reproduce._Runner` over the same plan as the driver's."""

    def __init__(self, config: dict[str, Any], threads: int) -> None:
        import torch

        from maqp.experiments.reproduce import ReproduceConfig, _Runner, make_plan

        if threads > 0:
            torch.set_num_threads(threads)
        cfg = ReproduceConfig(**config)
        cfg.resume, cfg.overwrite, cfg.executor, cfg.address = True, False, "serial", None
        self.plan = make_plan(cfg)
        self.logs: list[str] = []
        self.runner = _Runner(self.plan, self.logs.append)
        self.jobs = {j.key: j for j in self.plan.jobs}

    def _drain(self) -> list[str]:
        out, self.logs[:] = list(self.logs), []
        return out

    def pid(self) -> int:
        return os.getpid()

    def patch(self, key: tuple[str, str, str]) -> tuple[str, list[str]]:
        tag, network, init = key
        d = next(d for d in self.plan.data.values() if d is not None and d.tag == tag)
        try:
            self.runner.patch(d, network, init)
        except Exception as e:  # noqa: BLE001 - reported; the jobs that need it run on the driver
            self.logs.append(f"  patch {key}: FAILED: {type(e).__name__}: {e}")
            return "failed", self._drain()
        return "ok", self._drain()

    def run(self, key: str) -> tuple[str, list[str]]:
        from maqp.experiments.reproduce import execute_job

        status = execute_job(self.plan, self.runner, self.jobs[key], self.logs.append)
        return status, self._drain()


def dispatch(make_actor: Callable[[], Any], n_actors: int, items: list[Any], method: str,
             say: Callable[[str], None], retries: int = 1, on_lost: Callable[[Any, str], None] | None = None,
             pool: list[Any] | None = None) -> dict[Any, str]:
    """Run ``actor.<method>(item)`` for every item on a pool of ``n_actors`` actors; returns item -> status.

    A call returning ``('failed', logs)`` or raising (the actor died: a fresh one replaces it) is retried up to
    ``retries`` times; ``on_lost(item, reason)`` records an item whose actor died on its last try. ``pool``: actors
    to use (and keep: the list holds the live ones afterwards, replacements included); without it the actors are
    made here and killed at the end.
    """
    ray = require_ray()
    own = pool is None
    if pool is None:
        pool = [make_actor() for _ in range(max(1, min(n_actors, len(items))))]
    idle = list(pool)
    queue = [(it, 0) for it in items]
    pending: dict[Any, tuple[Any, Any, int]] = {}
    status: dict[Any, str] = {}
    while queue or pending:
        while queue and idle:
            it, attempt = queue.pop(0)
            a = idle.pop(0)
            pending[getattr(a, method).remote(it)] = (a, it, attempt)
        done, _ = ray.wait(list(pending), num_returns=1)
        ref = done[0]
        a, it, attempt = pending.pop(ref)
        try:
            st, logs = ray.get(ref)
        except Exception as e:  # noqa: BLE001 - RayActorError, WorkerCrashedError, a task error
            st, logs = "failed", [f"[{it}] worker lost: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"]
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001
                pass
            if a in pool:
                pool.remove(a)
            a = make_actor()
            pool.append(a)
            if attempt >= retries and on_lost is not None:
                on_lost(it, logs[0])
        for line in logs:
            say(line)
        idle.append(a)
        if st != "ok" and attempt < retries:
            say(f"[{it}] failed; retrying once")
            queue.append((it, attempt + 1))
            continue
        status[it] = st
    if own:
        for a in pool:
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001
                pass
    return status


def run_jobs_ray(plan: Any, runner: Any, jobs: list[Any], say: Callable[[str], None]) -> dict[str, str]:
    """Run ``jobs`` (not finished yet) of ``plan`` on Ray (module docstring). Returns job key -> status."""
    ray = require_ray()
    from maqp.experiments.reproduce import _not_run_doc, _write_json, execute_job

    cfg = plan.config
    if not jobs:
        return {}
    started_here = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if cfg.address:
            kw["address"] = cfg.address
        ray.init(**kw)
        started_here = True
    try:
        res = ray.cluster_resources()
        cpus = int(res.get("CPU", 1))
        gpus = int(res.get("GPU", 0))
        threads = cfg.threads if cfg.threads > 0 else 1
        opts: dict[str, Any] = {"num_cpus": threads}
        n = max(1, cpus // threads)
        if cfg.device.startswith("cuda") and gpus > 0:
            opts["num_gpus"] = 1
            n = min(n, gpus)
        say(f"ray: {cpus} CPU(s), {gpus} GPU(s); {n} worker(s) of {threads} CPU(s)"
            + (" and 1 GPU" if "num_gpus" in opts else "") + f"; {len(jobs)} job(s)")
        for net in plan.networks.values():  # random inits / --train-missing: once, here
            runner._materialise(net)
        config = asdict(cfg)
        Worker = ray.remote(**opts)(ReproduceWorker)

        def make() -> Any:
            return Worker.remote(config, threads)

        keys = sorted({k for j in jobs if (k := patch_key(j)) is not None})
        pool = [make() for _ in range(max(1, min(n, len(jobs))))]  # one pool for both phases: warm caches
        t0 = time.perf_counter()
        pstat = dispatch(make, n, keys, "patch", say, retries=0, pool=pool)
        say(f"ray: {len(keys)} patch(es) in {time.perf_counter() - t0:.1f} s")
        ready = [j for j in jobs if pstat.get(patch_key(j), "ok") == "ok"]
        later = [j for j in jobs if j not in ready]
        by_key = {j.key: j for j in jobs}

        def lost(key: str, reason: str) -> None:
            doc = _not_run_doc(plan, by_key[key], f"failed: {reason}")
            doc["status"] = "failed"
            _write_json(by_key[key].path(plan.out), doc)

        status = dispatch(make, n, [j.key for j in ready], "run", say, retries=1, on_lost=lost, pool=pool)
        for a in pool:
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001
                pass
        for j in later:  # their patch failed on a worker: once more here, where the failure is recorded
            status[j.key] = execute_job(plan, runner, j, say)
        failed = [k for k, s in status.items() if s != "ok"]
        if failed:
            say(f"ray: {len(failed)} job(s) failed after a retry: {', '.join(failed)}")
        return status
    finally:
        if started_here:
            ray.shutdown()
