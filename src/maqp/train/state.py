"""Resume state of a training run, without pickles: tensors in safetensors, everything else in JSON.

Layout inside the run folder::

    resume/state.json                 # the commit point: counters, scalars, optimiser structure, RNG scalars,
                                      # the name and SHA-256 of the tensor file it belongs to
    resume/step_00001234.safetensors  # model.* (weights and buffers), optim.<param>.<name> (Adam moments, step),
                                      # rng.* (torch / CUDA / numpy generator states)

A save writes the tensor file under a new step-numbered name (tmp file + fsync + ``os.replace``), then replaces
``state.json`` the same way, then deletes older tensor files. A kill at any moment leaves the previous
``state.json`` and its tensor file intact, so the newest committed state always loads.
"""

from __future__ import annotations

import json
import os
import random
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from maqp.errors import DataError

__all__ = [
    "STATE_FORMAT",
    "atomic_write_bytes",
    "atomic_write_text",
    "capture_rng",
    "restore_rng",
    "optimizer_to_flat",
    "optimizer_from_flat",
    "save_state",
    "load_state",
    "state_dir",
]

STATE_FORMAT = "maqp-train-state/1"
_STATE_JSON = "state.json"


def state_dir(out: str | Path) -> Path:
    return Path(out) / "resume"


# ---------------------------------------------------------------------------------------------- atomic files
def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (same-folder tmp file, fsync, ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------------------------------ RNG
def capture_rng() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The process's global RNG states (torch CPU, CUDA if initialised, numpy legacy, python) as (tensors, JSON)."""
    tensors: dict[str, torch.Tensor] = {"rng.torch": torch.get_rng_state().clone()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s.clone()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng.numpy.keys"] = torch.from_numpy(np.asarray(keys, dtype=np.int64).copy())
    py = random.getstate()
    scalars = {
        "numpy": {"kind": str(kind), "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": [py[0], list(py[1]), py[2]],
    }
    return tensors, scalars


def restore_rng(tensors: Mapping[str, torch.Tensor], scalars: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng` (CUDA states only where the same devices exist)."""
    torch.set_rng_state(tensors["rng.torch"].to(torch.uint8))
    cuda = sorted((k for k in tensors if k.startswith("rng.cuda.")), key=lambda k: int(k.rsplit(".", 1)[1]))
    if cuda and torch.cuda.is_available() and torch.cuda.device_count() >= len(cuda):
        torch.cuda.set_rng_state_all([tensors[k].to(torch.uint8) for k in cuda])
    npk = scalars["numpy"]
    keys = tensors["rng.numpy.keys"].numpy().astype(np.uint32)
    np.random.set_state((npk["kind"], keys, int(npk["pos"]), int(npk["has_gauss"]), float(npk["cached_gaussian"])))
    v, st, g = scalars["python"]
    random.setstate((v, tuple(st), g))


# ---------------------------------------------------------------------------------------------- optimiser
def optimizer_to_flat(opt_sd: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split ``optimizer.state_dict()`` into tensors ``optim.<param>.<name>`` and a JSON structure."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in opt_sd["state"].items():
        for name, val in st.items():
            if isinstance(val, torch.Tensor):
                tensors[f"optim.{int(pid)}.{name}"] = val.detach().cpu().clone().contiguous()
            else:
                scalars.setdefault(str(int(pid)), {})[name] = _jsonable(val, f"optimizer state {name}")
    groups = [
        {k: _jsonable(v, f"optimizer param_group {k}") for k, v in g.items()} for g in opt_sd["param_groups"]
    ]
    state_ids = sorted({int(k.split(".")[1]) for k in tensors} | {int(k) for k in scalars})
    return tensors, {"param_groups": groups, "state_scalars": scalars, "state_ids": state_ids}


def optimizer_from_flat(tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`optimizer_to_flat` → a dict for ``optimizer.load_state_dict``."""
    state: dict[int, dict[str, Any]] = {int(i): {} for i in meta["state_ids"]}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            state[int(pid)][name] = v
    for pid, d in meta["state_scalars"].items():
        state[int(pid)].update(d)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g and isinstance(g["betas"], list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


def _jsonable(v: Any, what: str) -> Any:
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, (list, tuple)):
        return [_jsonable(x, what) for x in v]
    if isinstance(v, torch.Tensor) and v.numel() == 1:
        return v.item()
    raise TypeError(f"cannot store {what} of type {type(v).__name__} in the resume state")


# ------------------------------------------------------------------------------------------- save / load
def _sha256(path: Path) -> str:
    from maqp.weights.io import sha256_file  # the one file hash

    return sha256_file(path)


def save_state(
    out: str | Path,
    step: int,
    model_state: Mapping[str, torch.Tensor],
    optimizer_state: Mapping[str, Any],
    scalars: Mapping[str, Any],
) -> Path:
    """Commit a resume state for ``step`` (see the module docstring); returns the ``state.json`` path.

    Args:
        out: run folder.
        step: number of optimiser steps done.
        model_state: the (unwrapped) model's ``state_dict()``.
        optimizer_state: ``optimizer.state_dict()``.
        scalars: counters and running sums (JSON-serialisable).
    """
    from safetensors.torch import save as st_save

    folder = state_dir(out)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model_state.items()}
    opt_t, opt_meta = optimizer_to_flat(optimizer_state)
    rng_t, rng_meta = capture_rng()
    tensors.update(opt_t)
    tensors.update(rng_t)
    name = f"step_{int(step):08d}.safetensors"
    atomic_write_bytes(folder / name, st_save(tensors, metadata={"format": STATE_FORMAT, "step": str(int(step))}))
    doc = {
        "format": STATE_FORMAT,
        "step": int(step),
        "tensors": name,
        "sha256": _sha256(folder / name),
        "optimizer": opt_meta,
        "rng": rng_meta,
        **dict(scalars),
    }
    path = folder / _STATE_JSON
    atomic_write_text(path, json.dumps(doc, indent=1))
    for old in folder.glob("step_*.safetensors"):
        if old.name != name:
            old.unlink(missing_ok=True)
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)
    return path


def load_state(out: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]] | None:
    """The committed resume state of the run in ``out`` as ``(json_doc, tensors)``, or None if there is none.

    Raises:
        DataError: ``state.json`` or its tensor file is unreadable, missing or does not match its checksum.
    """
    from safetensors.torch import load_file

    folder = state_dir(out)
    path = folder / _STATE_JSON
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: unreadable resume state ({e}); use --overwrite to start the run again") from e
    if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT:
        fmt = doc.get("format") if isinstance(doc, dict) else None
        raise DataError(f"{path}: not a maqp training state (format {fmt!r}); use --overwrite to start again")
    tfile = folder / str(doc.get("tensors", ""))
    if not tfile.is_file():
        raise DataError(f"{path}: its tensor file {tfile.name} is missing; use --overwrite to start the run again")
    if _sha256(tfile) != doc.get("sha256"):
        raise DataError(f"{tfile}: checksum does not match {path} (file damaged?); use --overwrite to start again")
    try:
        tensors = load_file(str(tfile))
    except Exception as e:  # safetensors raises its own error types
        raise DataError(f"{tfile}: unreadable tensor file ({e})") from e
    return doc, tensors


def split_model_tensors(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The ``model.*`` entries of a state's tensors, prefix removed."""
    return {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
