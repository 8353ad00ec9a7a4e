"""Choose how a grasp network runs on *this* machine, by measuring, never by assuming.

The same network can run as fp32 NCHW, channels-last, bf16 autocast or ``torch.compile``-d, and which one is fastest
depends on the CPU: bf16 autocast is several times *faster* on CPUs with native bf16 (AVX-512 BF16, AMX) and 11-28×
*slower* on AVX2-only CPUs, where it is emulated. :func:`probe_execution` times a few forwards of every candidate on
the network's real input shape, interleaved round by round (so a load change hits all candidates alike), checks
every candidate's outputs against fp32 NCHW, and picks the fastest one that is within tolerance and faster than
fp32 NCHW by at least ``min_gain``; fp32 NCHW wins otherwise, so the choice is never slower than it *as measured*.

:func:`choose_execution` adds a cache, one JSON file in the user cache folder (``$MAQP_CACHE_DIR``, else
``$XDG_CACHE_HOME/maqp``, else ``~/.cache/maqp``), keyed by the network (architecture, config, parameter shapes),
the input shape, the CPU model, the torch version and the thread count: the probe runs once per machine and network.

Variants (:data:`VARIANTS`):

=========================  ============================================================================
``fp32``                   fp32, NCHW (the reference)
``channels_last``          fp32, channels-last memory format
``bf16``                   ``torch.autocast(bfloat16)``, NCHW
``bf16_channels_last``     bf16 autocast + channels-last
``compile``                ``torch.compile`` (probed only with ``compile=True``: its first call takes minutes)
``compile_channels_last``  ``torch.compile`` + channels-last (ditto)
=========================  ============================================================================

Tolerance: a candidate passes when every output head (pos, cos, sin, width) is within ``atol`` (default 5e-3)
of fp32 NCHW everywhere, on one seeded random input in the network's normalised range. The pipeline also runs the
GLMBS gradient in the chosen variant, so a variant's effect on grasps is worth checking on a replay (README).

ONNX Runtime / OpenVINO are not candidates: the pipeline's adaptation needs the input gradient, which they do not
give, and neither is installed here.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from maqp.errors import ConfigError

__all__ = ["VARIANTS", "PRECISIONS", "VariantSpec", "ExecutionChoice", "probe_execution", "choose_execution",
           "cpu_model", "cache_dir", "variant_spec"]


@dataclass(frozen=True)
class VariantSpec:
    """How one variant runs: memory format, autocast dtype, compile."""

    channels_last: bool = False
    autocast: str | None = None
    compile: bool = False


_SPECS: dict[str, VariantSpec] = {
    "fp32": VariantSpec(),
    "channels_last": VariantSpec(channels_last=True),
    "bf16": VariantSpec(autocast="bf16"),
    "bf16_channels_last": VariantSpec(channels_last=True, autocast="bf16"),
    "compile": VariantSpec(compile=True),
    "compile_channels_last": VariantSpec(channels_last=True, compile=True),
}
VARIANTS: tuple[str, ...] = tuple(_SPECS)
#: what ``--precision`` accepts
PRECISIONS: tuple[str, ...] = ("auto", *VARIANTS)
CACHE_FILE = "execution.json"


def variant_spec(name: str) -> VariantSpec:
    """The :class:`VariantSpec` of a variant name (error naming the choices otherwise)."""
    if name not in _SPECS:
        raise ConfigError(f"unknown execution variant {name!r}; choose one of {', '.join(PRECISIONS)}")
    return _SPECS[name]


@dataclass
class ExecutionChoice:
    """The chosen variant and the figures it was chosen from.

    ``variant``: a :data:`VARIANTS` name; ``how``: ``'probe'`` (measured now), ``'cache'`` (measured earlier on this
    machine) or ``'forced'`` (``--precision NAME``, nothing measured); ``probe``: per variant ``median_ms``,
    ``ratio`` (median / fp32 NCHW's, < 1 = faster), ``max_abs_err`` against fp32 NCHW, ``ok`` (within tolerance)
    and ``error`` (a variant that failed to run); ``key``: what the cache entry is keyed on.
    """

    variant: str
    how: str
    probe: dict[str, dict[str, Any]] = field(default_factory=dict)
    key: dict[str, Any] = field(default_factory=dict)
    atol: float | None = None
    min_gain: float | None = None

    @property
    def spec(self) -> VariantSpec:
        return variant_spec(self.variant)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["spec"] = asdict(self.spec)
        return d

    def summary(self) -> str:
        """One line for the console: the choice and each variant's ratio to fp32 NCHW."""
        parts = []
        for name, r in self.probe.items():
            if r.get("error"):
                parts.append(f"{name} failed")
            elif r.get("dropped"):
                parts.append(f"{name} {r['median_ms']:.1f} ms ({r['ratio']:.2f}x, dropped)")
            else:
                parts.append(f"{name} {r['median_ms']:.1f} ms ({r['ratio']:.2f}x{'' if r['ok'] else ', off tolerance'})")
        how = {"probe": "measured", "cache": "measured earlier (cache)", "forced": "forced"}.get(self.how, self.how)
        return f"execution: {self.variant} ({how})" + (": " + "; ".join(parts) if parts else "")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else ``platform.processor()``), plus its vector extensions that
    matter for the choice (avx2, avx512f, avx512_bf16, amx_bf16) where the kernel lists them."""
    name, flags = "", set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not name and line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
            elif not flags and line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
            if name and flags:
                break
    name = name or platform.processor() or platform.machine() or "unknown CPU"
    ext = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return name + (f" [{' '.join(ext)}]" if ext else "")


def cache_dir() -> Path:
    """``$MAQP_CACHE_DIR``, else ``$XDG_CACHE_HOME/maqp``, else ``~/.cache/maqp``."""
    env = os.environ.get("MAQP_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "maqp"


def _network_key(model: nn.Module) -> str:
    cfg = getattr(model, "config", None)
    h = hashlib.sha256()
    h.update(type(model).__name__.encode())
    if cfg is not None:
        h.update(repr(cfg).encode())
    for k, v in model.state_dict().items():
        h.update(f"{k}:{tuple(v.shape)}:{v.dtype}".encode())
    return h.hexdigest()[:16]


def _outputs(out: Any) -> tuple[torch.Tensor, ...]:
    if isinstance(out, dict):
        out = (out["pos"], out["cos"], out["sin"], out["width"])
    if isinstance(out, torch.Tensor):
        out = (out,)
    return tuple(o.float() for o in out)


def _runner(model: nn.Module, spec: VariantSpec, x: torch.Tensor) -> Callable[[], tuple[torch.Tensor, ...]]:
    import copy

    m = copy.deepcopy(model).eval()
    xi = x
    if spec.channels_last:
        m = m.to(memory_format=torch.channels_last)
        xi = x.contiguous(memory_format=torch.channels_last)
    net: Any = torch.compile(m) if spec.compile else m
    dtype = torch.bfloat16 if spec.autocast == "bf16" else torch.float16

    def run() -> tuple[torch.Tensor, ...]:
        ctx = torch.autocast(device_type=x.device.type, dtype=dtype) if spec.autocast else contextlib.nullcontext()
        with torch.inference_mode(), ctx:
            return _outputs(net(xi))

    return run


def _timed(fn: Callable[[], Any]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def probe_execution(model: nn.Module, input_shape: Sequence[int], *, candidates: Sequence[str] | None = None,
                    compile: bool = False, repeats: int = 5, warmup: int = 1, atol: float = 5e-3,
                    min_gain: float = 0.05, slow_cutoff: float = 3.0,
                    measure: Callable[[str, Callable[[], Any]], float] | None = None,
                    progress: Callable[[str], Any] | None = None) -> ExecutionChoice:
    """Time and check every candidate; return the choice (module docstring).

    ``input_shape`` ``(1, C, S, S)``. ``candidates`` default: every variant except the compiled ones unless
    ``compile``. ``measure(name, fn) -> seconds`` replaces the wall-clock timing of one call (tests); the outputs
    are always computed for real. A candidate is chosen only when its median is below ``(1 - min_gain)`` × fp32
    NCHW's median and it is within ``atol`` of fp32 NCHW. A candidate whose first timed call is over
    ``slow_cutoff`` × fp32 NCHW's is not timed further (``dropped``; its one time is reported).
    """
    if repeats < 1 or warmup < 0:
        raise ConfigError(f"probe_execution: repeats must be >= 1 and warmup >= 0, got {repeats}, {warmup}")
    if not (0.0 <= min_gain < 1.0):
        raise ConfigError(f"probe_execution: min_gain must lie in [0, 1), got {min_gain}")
    names = list(candidates) if candidates is not None else [v for v in VARIANTS if compile or not _SPECS[v].compile]
    for n in names:
        variant_spec(n)
    names = ["fp32"] + [n for n in dict.fromkeys(names) if n != "fp32"]  # the reference first, each once
    p = next(iter(model.parameters()), None)
    device = p.device if p is not None else torch.device("cpu")
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(tuple(input_shape), generator=g) - 0.5).to(device)  # the normalised range, ~[-0.5, 0.5]
    real_time = measure is None
    measure = measure or (lambda name, fn: _timed(fn))
    first_s: dict[str, float] = {}
    say = progress or (lambda msg: None)

    runs: dict[str, Callable[[], tuple[torch.Tensor, ...]]] = {}
    res: dict[str, dict[str, Any]] = {}
    ref: tuple[torch.Tensor, ...] | None = None
    first_ms: dict[str, float] = {}
    for n in names:
        try:
            say(f"probe: preparing {n}")
            fn = _runner(model, _SPECS[n], x)
            t = time.perf_counter()
            outs = fn()  # first call: compiles, allocates; also the outputs checked below
            untimed = time.perf_counter() - t
            if real_time and n != "fp32" and not _SPECS[n].compile and untimed > slow_cutoff * 3 * first_s["fp32"]:
                # hopeless already on the first call (bf16 emulated on AVX2): one call is all it costs
                first_ms[n] = 1000.0 * untimed
            else:
                for _ in range(max(warmup - 1, 0)):
                    fn()
                first_ms[n] = 1000.0 * float(measure(n, fn))  # one timed call before the rounds
            first_s.setdefault(n, untimed)
        except Exception as e:  # noqa: BLE001 - a variant that cannot run here is reported, never chosen
            if n == "fp32":
                raise
            res[n] = {"error": f"{type(e).__name__}: {e}"[:300], "ok": False}
            continue
        if n != "fp32" and first_ms[n] > slow_cutoff * first_ms["fp32"]:
            # far slower than fp32 on its first timed call (bf16 emulated on an AVX2 CPU: 10-30x): it cannot win,
            # and timing it for every round would make the probe take minutes
            res[n] = {"max_abs_err": None, "ok": False, "times_ms": [first_ms[n]], "dropped":
                      f"slower than {slow_cutoff:g}x fp32 NCHW on its first call(s); not timed further, outputs not compared"}
            continue
        if n == "fp32":
            ref = outs
            err = 0.0
        else:
            assert ref is not None
            err = max(float((a - b).abs().max()) for a, b in zip(outs, ref)) if len(outs) == len(ref) else float("inf")
            if not all(bool(torch.isfinite(o).all()) for o in outs):
                err = float("inf")
        runs[n] = fn
        res[n] = {"max_abs_err": err, "ok": err <= atol, "times_ms": []}
    for r in range(repeats):  # interleaved: every round times each candidate once
        say(f"probe: round {r + 1}/{repeats}")
        for n, fn in runs.items():
            res[n]["times_ms"].append(1000.0 * float(measure(n, fn)))
    base = statistics.median(res["fp32"]["times_ms"])
    for n in res:
        if "times_ms" not in res[n]:
            continue
        med = statistics.median(res[n]["times_ms"])
        res[n]["median_ms"] = med
        res[n]["ratio"] = med / base if base > 0 else float("nan")
    best = "fp32"
    for n in runs:
        if n != "fp32" and res[n]["ok"] and res[n]["median_ms"] < (1.0 - min_gain) * base \
                and res[n]["median_ms"] < res[best]["median_ms"]:
            best = n
    return ExecutionChoice(variant=best, how="probe", probe=res, atol=atol, min_gain=min_gain)


def choose_execution(model: nn.Module, input_shape: Sequence[int], precision: str = "auto", *,
                     cache: bool = True, cache_path: Path | None = None, reprobe: bool = False,
                     candidates: Sequence[str] | None = None, compile: bool = False, repeats: int = 5, atol: float = 5e-3, min_gain: float = 0.05,
                     measure: Callable[[str, Callable[[], Any]], float] | None = None,
                     progress: Callable[[str], Any] | None = None) -> ExecutionChoice:
    """``precision='auto'``: the cached choice for this (network, input shape, CPU, torch, threads) or a fresh
    :func:`probe_execution` (stored in the cache); any variant name: that variant, unmeasured (``how='forced'``).
    ``cache_path`` default: ``cache_dir() / 'execution.json'``; ``reprobe`` measures again even when cached."""
    if precision not in PRECISIONS:
        raise ConfigError(f"--precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
    key = {"network": _network_key(model), "arch": getattr(getattr(model, "config", None), "name", type(model).__name__),
           "input_shape": [int(v) for v in input_shape], "cpu": cpu_model(), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "compile_probed": bool(compile),
           "candidates": None if candidates is None else sorted(candidates)}
    if precision != "auto":
        return ExecutionChoice(variant=precision, how="forced", key=key)
    path = cache_path or cache_dir() / CACHE_FILE
    kid = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    entries: dict[str, Any] = {}
    if cache and path.is_file():
        try:
            entries = json.loads(path.read_text())
            if not isinstance(entries, dict):
                entries = {}
        except (OSError, ValueError):
            entries = {}  # a corrupt cache is measured again and rewritten
        hit = entries.get(kid)
        if not reprobe and isinstance(hit, dict) and hit.get("variant") in VARIANTS:
            return ExecutionChoice(variant=hit["variant"], how="cache", probe=hit.get("probe", {}), key=key,
                                   atol=hit.get("atol"), min_gain=hit.get("min_gain"))
    choice = probe_execution(model, input_shape, candidates=candidates, compile=compile, repeats=repeats, atol=atol, min_gain=min_gain,
                             measure=measure, progress=progress)
    choice.key = key
    if cache:
        entries[kid] = {"variant": choice.variant, "probe": choice.probe, "key": key, "atol": atol,
                        "min_gain": min_gain, "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        try:
            from maqp.train.state import atomic_write_text

            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(path, json.dumps(entries, indent=1) + "\n")
        except OSError as e:  # an unwritable cache costs a probe next time, nothing else
            if progress is not None:
                progress(f"probe: cannot write the cache {path}: {e}")
    return choice
