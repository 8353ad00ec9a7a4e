"""``read_checkpoint``: a foreign torch checkpoint (any format, state dict or whole module) → a plain state dict.

No code named by the checkpoint is imported or run (see ``maqp.weights.unpickle``); tensors are rebuilt from the
raw storage bytes with ``torch.as_strided`` on CPU (the recorded location, e.g. 'cuda:0', is ignored).

Reading is bounded (``maqp.weights.limits.ImportLimits``, passed as ``limits=``): the storages are counted while
unpickling, and every tensor record is checked (dtype, bounds, the total it would materialise) before the first
tensor is allocated. Every failure is one ``WeightsError`` / ``UnsafePickleError`` line naming the file.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from maqp.errors import WeightsError
from maqp.weights.limits import ImportLimits, LoadBudget, format_size, one_line
from maqp.weights.unpickle import (
    InertRecord,
    ModuleStub,
    StorageBytes,
    StorageRef,
    StorageView,
    TensorRecord,
    check_record,
    materialize_tensor,
    module_state_dict,
    storage_nbytes,
    storage_tensors,
    stub_class_name,
)

__all__ = ["CheckpointContents", "CONTAINER_KEYS", "inspect_checkpoint", "read_checkpoint"]

#: keys of a checkpoint dict under which the weights are looked for, in this order
CONTAINER_KEYS: tuple[str, ...] = ("state_dict", "model_state_dict", "model", "net", "network")

_ZIP_MAGIC = b"PK\x03\x04"


@dataclass
class CheckpointContents:
    """What ``inspect_checkpoint`` found.

    Attributes:
        path: the file.
        format: 'legacy' (pre-1.6 torch) or 'zip' (torch ≥ 1.6).
        state_dict: key → contiguous CPU tensor, in the order the file (or ``nn.Module.state_dict``) gives.
        container: where the weights were: '' (the top object), or the checkpoint-dict key ('state_dict', …).
        module_class: the pickled class path of a whole-module checkpoint (e.g.
            'inference.models.grconvnet3.GenerativeResnet'), else None.
        module_attributes: plain (bool/int/float/str) attributes of that module, e.g. {'dropout': 1}.
        dropout_p: the ``p`` of its Dropout children when they all agree, else None.
        extra_keys: the other top-level keys of a checkpoint dict (e.g. 'epoch', 'optimizer').
        trailing_bytes: bytes after the last storage of a legacy file (0 for a clean file).
    """

    path: Path
    format: str
    state_dict: dict[str, torch.Tensor]
    container: str = ""
    module_class: str | None = None
    module_attributes: dict[str, Any] = field(default_factory=dict)
    dropout_p: float | None = None
    extra_keys: list[str] = field(default_factory=list)
    trailing_bytes: int = 0


def _is_tensor_dict(obj: Any) -> bool:
    return (
        isinstance(obj, dict)
        and len(obj) > 0
        and all(isinstance(k, str) and isinstance(v, TensorRecord) for k, v in dict.items(obj))
    )


def _key_text(k: Any) -> str:
    if isinstance(k, str):
        return one_line(k, 80)
    if k is None or isinstance(k, (bool, float)) or (isinstance(k, int) and abs(k) < 1 << 64):
        return str(k)
    return f"<{type(k).__name__}>"


def _find_weights(obj: Any, source: str) -> tuple[dict[str, TensorRecord], str, ModuleStub | None, list[str]]:
    """(records, container key, module stub or None, other top-level keys) for the unpickled top object."""
    if isinstance(obj, ModuleStub) and not _is_inert(obj):
        return module_state_dict(obj, source), "", obj, []
    if _is_tensor_dict(obj):
        return dict(dict.items(obj)), "", None, []
    if isinstance(obj, dict):
        keys = [_key_text(k) for k in dict.keys(obj)]
        for ck in CONTAINER_KEYS:
            if ck not in obj:
                continue
            inner = obj[ck]
            others = [k for k in keys if k != ck]
            if isinstance(inner, ModuleStub) and not _is_inert(inner):
                return module_state_dict(inner, source), ck, inner, others
            if _is_tensor_dict(inner):
                return dict(dict.items(inner)), ck, None, others
        shown = one_line(", ".join(k[:60] for k in keys[:12]) + (" …" if len(keys) > 12 else ""), 400)
        raise WeightsError(
            f"{source}: no weights found: the checkpoint is a dict with keys [{shown}] and none of "
            f"{', '.join(CONTAINER_KEYS)} holds a state dict or a module"
        )
    what = stub_class_name(obj) or type(obj).__name__
    raise WeightsError(f"{source}: the checkpoint holds a {what}, not a state dict or a module")


def _is_inert(obj: ModuleStub) -> bool:
    return isinstance(obj, InertRecord)


def _module_info(mod: ModuleStub | None) -> tuple[dict[str, Any], float | None]:
    if mod is None:
        return {}, None
    state: dict[str, Any] = object.__getattribute__(mod, "_maqp_state")
    attrs = {
        k: v
        for k, v in state.items()
        if not k.startswith("_") and k != "training" and isinstance(v, (bool, int, float, str))
    }
    ps: set[float] = set()
    stack = [mod]
    seen: set[int] = set()
    while stack:
        m = stack.pop()
        if id(m) in seen:
            continue
        seen.add(id(m))
        st: dict[str, Any] = object.__getattribute__(m, "_maqp_state")
        if (stub_class_name(m) or "").endswith(".Dropout") and isinstance(st.get("p"), (int, float)):
            ps.add(float(st["p"]))
        children = st.get("_modules")
        if isinstance(children, dict):
            stack.extend(c for c in dict.values(children) if isinstance(c, ModuleStub))
    return attrs, (ps.pop() if len(ps) == 1 else None)


def _materialize(records: dict[str, TensorRecord], refs: dict[str, StorageRef], raw: StorageBytes,
                 budget: LoadBudget) -> dict[str, torch.Tensor]:
    """Check every record and the total they would materialise (``budget``), then build the tensors."""
    source = budget.source
    used: dict[str, StorageRef] = {}
    total, largest, largest_name = 0, -1, ""
    for name, rec in records.items():
        root = rec.storage.root if isinstance(rec.storage, StorageView) else rec.storage
        used[root.key] = root
        nbytes = check_record(rec, source, name)
        total += nbytes
        if nbytes > largest:
            largest, largest_name = nbytes, name
    storage_total = sum(storage_nbytes(r) for r in used.values())
    if records:
        rec = records[largest_name]
        budget.check_tensors(total, storage_total,
                             f"{one_line(largest_name, 60)} {list(rec.size)[:8]} {str(rec.dtype).replace('torch.', '')}"
                             f" = {format_size(largest)}")
    bases = storage_tensors({k: v for k, v in refs.items() if k in used}, raw, source)
    return {name: materialize_tensor(rec, bases, source, name) for name, rec in records.items()}


def inspect_checkpoint(path: str | os.PathLike[str], *, limits: ImportLimits | None = None) -> CheckpointContents:
    """Read a torch checkpoint safely and describe it (see ``CheckpointContents``).

    Accepts the legacy (pre-1.6) and zip (≥ 1.6) formats, holding a plain state dict, a dict with one of
    ``CONTAINER_KEYS``, or a whole pickled module (whose state dict is reassembled as ``nn.Module.state_dict``
    names it). ``limits`` bounds what the file may cost (default ``ImportLimits()``: 4 GiB of storages and of
    tensors, 64 MiB pickles, compression ratio 100, 1 M opcodes / 30 s of unpickling). Errors, all one line naming
    the path: WeightsError (missing, truncated, corrupt, unsupported or over-limit file); UnsafePickleError when the
    pickle names a callable outside the allow-list or tries to alter one (nothing was executed).
    """
    p = Path(path)
    source = str(p)
    try:
        return _inspect(p, source, LoadBudget(limits, source))
    except WeightsError as e:
        raise type(e)(one_line(e, 1000)) from None
    except MemoryError:
        raise WeightsError(f"{source}: out of memory while reading the checkpoint; refused") from None
    except RecursionError:
        raise WeightsError(f"{source}: malformed checkpoint (nested too deeply)") from None
    except (RuntimeError, ValueError, TypeError, OverflowError, IndexError, KeyError, AttributeError,
            NotImplementedError, UnicodeError, struct.error, zlib.error) as e:  # defensive: one line, never a trace
        raise WeightsError(
            f"{source}: corrupt or unsupported checkpoint ({type(e).__name__}: {one_line(e, 200)})"
        ) from None


def _inspect(p: Path, source: str, budget: LoadBudget) -> CheckpointContents:
    try:
        if not p.is_file():
            raise WeightsError(f"checkpoint not found: {source}" + (" (a directory)" if p.is_dir() else ""))
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(512)
    except OSError as e:
        raise WeightsError(f"cannot read {source}: {one_line(e.strerror or e, 200)}") from None
    if head[:4] == _ZIP_MAGIC:
        from maqp.weights.zipformat import read_zip

        z = read_zip(p, source, budget)
        obj, refs, raw, fmt, trailing = z.obj, z.storages, z.raw, "zip", 0
    elif len(head) >= 262 and head[257:262] == b"ustar":
        raise WeightsError(f"{source}: a tar checkpoint (torch < 0.4); re-save it with a newer torch first")
    elif not head:
        raise WeightsError(f"{source}: empty file, not a torch checkpoint")
    else:
        from maqp.weights.legacy import read_legacy

        lim = budget.limits
        if size > lim.max_bytes + lim.max_pickle_bytes:
            raise WeightsError(
                f"{source}: a {format_size(size)} legacy checkpoint is more than its storages and pickles may hold "
                f"(ImportLimits.max_bytes {format_size(lim.max_bytes)} + max_pickle_bytes "
                f"{format_size(lim.max_pickle_bytes)}); refused"
            )
        try:
            data = p.read_bytes()
        except OSError as e:
            raise WeightsError(f"cannot read {source}: {one_line(e.strerror or e, 200)}") from None
        lg = read_legacy(data, source, budget)
        obj, refs, raw, fmt, trailing = lg.obj, lg.storages, lg.raw, "legacy", lg.trailing_bytes
    records, container, module, extra = _find_weights(obj, source)
    attrs, p_drop = _module_info(module)
    return CheckpointContents(
        path=p,
        format=fmt,
        state_dict=_materialize(records, refs, raw, budget),
        container=container,
        module_class=stub_class_name(module) if module is not None else None,
        module_attributes=attrs,
        dropout_p=p_drop,
        extra_keys=extra,
        trailing_bytes=trailing,
    )


def read_checkpoint(path: str | os.PathLike[str], *, limits: ImportLimits | None = None) -> dict[str, torch.Tensor]:
    """The state dict (key → contiguous CPU tensor) of a torch checkpoint, read without executing any code.

    See ``inspect_checkpoint`` for the accepted layouts, ``limits`` and the errors.
    """
    return inspect_checkpoint(path, limits=limits).state_dict
