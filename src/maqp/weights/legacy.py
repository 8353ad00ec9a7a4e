"""Reader of the legacy (pre-1.6, non-zip) torch serialisation, without running any pickled code.

Layout (torch/serialization.py ``_legacy_save``): pickle(magic 0x1950a86a20f9469cfc6c) · pickle(protocol 1001) ·
pickle(sys-info dict) · the object pickle, whose persistent ids are ``('storage', storage_type, key, location,
numel[, view_metadata])`` and ``('module', cls, source_file, source)`` · pickle(list of storage keys) · for each key
an int64 little-endian element count followed by ``count × element_size`` bytes of little-endian data.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

from maqp.errors import WeightsError
from maqp.weights.limits import LoadBudget, one_line
from maqp.weights.unpickle import (
    ModuleStub,
    StorageBytes,
    StorageRef,
    StorageType,
    StorageView,
    _r,
    element_size,
    safe_load,
)

__all__ = ["MAGIC_NUMBER", "PROTOCOL_VERSION", "LegacyContents", "read_legacy"]

MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
PROTOCOL_VERSION = 1001


@dataclass
class LegacyContents:
    """The unpickled object (records and stubs), the storages it names and their bytes."""

    obj: Any
    storages: dict[str, StorageRef]
    raw: StorageBytes
    sys_info: dict[str, Any]
    trailing_bytes: int


def _str(v: Any, what: str, source: str) -> str:
    if isinstance(v, bytes):
        v = v.decode("ascii", "replace")
    if not isinstance(v, str):
        raise WeightsError(f"{source}: malformed storage record ({what} is {type(v).__name__})")
    if len(v) > 256:
        raise WeightsError(f"{source}: malformed storage record ({what} is {len(v)} characters long)")
    return v


def _int(v: Any, what: str, source: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise WeightsError(f"{source}: malformed storage record ({what} is {_r(v)})")
    return int(v)


class _LegacyPersistent:
    """``persistent_load`` of the legacy format: storage records (with views) and module-class records."""

    def __init__(self, source: str, budget: LoadBudget) -> None:
        self.source = source
        self.budget = budget
        self.roots: dict[str, StorageRef] = {}
        self.views: dict[str, StorageView] = {}

    def __call__(self, pid: Any) -> Any:
        src = self.source
        if not isinstance(pid, tuple) or not pid:
            raise WeightsError(f"{src}: malformed persistent id {_r(pid)}")
        typename = _str(pid[0], "record type", src)
        if typename == "module":
            cls = pid[1] if len(pid) > 1 else None
            if not (isinstance(cls, type) and issubclass(cls, ModuleStub)):
                raise WeightsError(f"{src}: malformed module record {_r(pid)}")
            return cls  # the source text it carries is never looked at, let alone run
        if typename != "storage" or len(pid) not in (5, 6):
            raise WeightsError(f"{src}: unknown persistent record {_r(typename)}")
        storage_type, key, location, numel = pid[1:5]
        view_metadata = pid[5] if len(pid) == 6 else None
        if not isinstance(storage_type, StorageType) or storage_type.dtype is None:
            raise WeightsError(f"{src}: storage record names {_r(storage_type)}, not a torch storage type")
        key = _str(key, "key", src)
        ref = self.roots.get(key)
        if ref is None:
            ref = StorageRef(key, storage_type.dtype, _str(location, "location", src), _int(numel, "numel", src))
            self.budget.add_storage(key, ref.numel * element_size(ref.dtype))
            self.roots[key] = ref
        elif ref.dtype != storage_type.dtype:
            raise WeightsError(f"{src}: storage {one_line(key, 40)} is used with two dtypes ({ref.dtype}, "
                               f"{storage_type.dtype})")
        if view_metadata is None:
            return ref
        if not isinstance(view_metadata, tuple) or len(view_metadata) != 3:
            raise WeightsError(f"{src}: malformed storage view record {_r(view_metadata)}")
        view_key = _str(view_metadata[0], "view key", src)
        view = self.views.get(view_key)
        if view is None:
            view = StorageView(ref, _int(view_metadata[1], "view offset", src), _int(view_metadata[2], "view size", src))
            self.views[view_key] = view
        return view


def read_legacy(data: bytes, source: str, budget: LoadBudget | None = None) -> LegacyContents:
    """Parse a legacy torch file held in ``data``; ``source`` names it in errors (WeightsError / UnsafePickleError).

    ``budget`` (``ImportLimits``, default ones when None) is shared by the five pickles of the file.
    """
    budget = budget if budget is not None else LoadBudget(None, source)
    f = io.BytesIO(data)
    magic = safe_load(f, source, budget=budget)
    if type(magic) is not int or magic != MAGIC_NUMBER:
        raise WeightsError(f"{source}: not a torch checkpoint (no legacy magic number, no zip archive)")
    protocol = safe_load(f, source, budget=budget)
    if type(protocol) is not int or protocol != PROTOCOL_VERSION:
        raise WeightsError(f"{source}: unsupported legacy torch protocol version {_r(protocol)}")
    sys_info = safe_load(f, source, budget=budget)
    if not isinstance(sys_info, dict):
        raise WeightsError(f"{source}: malformed legacy header (sys-info is a {type(sys_info).__name__})")
    persistent = _LegacyPersistent(source, budget)
    obj = safe_load(f, source, persistent, budget)
    keys = safe_load(f, source, budget=budget)
    if not isinstance(keys, list) or not all(isinstance(k, (str, bytes)) for k in keys):
        raise WeightsError(f"{source}: malformed legacy file (the storage key list is a {type(keys).__name__})")
    raw = StorageBytes(byteorder="little")  # the legacy writer always stores little-endian data
    mv = memoryview(data)
    pos = f.tell()
    for k in keys:
        key = k.decode("ascii", "replace") if isinstance(k, bytes) else k
        ref = persistent.roots.get(key)
        if ref is None:
            raise WeightsError(f"{source}: storage {one_line(key, 40)} has data but is not referenced by the pickle; "
                               "corrupt file?")
        if pos + 8 > len(data):
            raise WeightsError(f"{source}: truncated checkpoint (storage {one_line(key, 40)} is missing; file ends "
                               f"at {len(data)})")
        count = int.from_bytes(mv[pos: pos + 8], "little", signed=True)
        pos += 8
        if count != ref.numel:
            raise WeightsError(f"{source}: storage {one_line(key, 40)} has {count} elements, the pickle says "
                               f"{ref.numel}; corrupt?")
        nbytes = count * element_size(ref.dtype)
        if pos + nbytes > len(data):
            raise WeightsError(
                f"{source}: truncated checkpoint (storage {one_line(key, 40)} needs {nbytes} bytes at offset {pos}, "
                f"the file has {len(data)})"
            )
        raw.data[key] = mv[pos: pos + nbytes]
        pos += nbytes
    missing = [k for k in persistent.roots if k not in raw.data]
    if missing:
        raise WeightsError(f"{source}: truncated checkpoint (no data for storage(s) "
                           f"{one_line(', '.join(missing[:5]), 200)})")
    return LegacyContents(obj, dict(persistent.roots), raw, sys_info, len(data) - pos)
