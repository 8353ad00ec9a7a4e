"""Reader of the zip torch serialisation (torch ≥ 1.6), without running any pickled code.

Layout: ``<archive>/data.pkl`` (persistent ids ``('storage', storage_type, key, location, numel)``),
``<archive>/data/<key>`` (raw storage bytes), ``<archive>/byteorder`` ('little' | 'big'; absent = little),
``<archive>/version`` … TorchScript archives (``code/``, ``constants.pkl``) are refused.

Every entry read is bounded first (``maqp.weights.limits``): its declared size (``max_pickle_bytes`` for
``data.pkl``, 16 bytes for ``byteorder``, the pickle's declared storage size for ``data/<key>``), its compression
ratio (``max_compression_ratio``), and the storages together (``max_bytes``, counted while unpickling, before any
storage byte is read); each read asks for at most the bound, so a lying header cannot make it read more.
"""

from __future__ import annotations

import io
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from maqp.errors import WeightsError
from maqp.weights.limits import LoadBudget, format_size, one_line
from maqp.weights.unpickle import StorageBytes, StorageRef, StorageType, _r, element_size, safe_load

__all__ = ["ZipContents", "read_zip"]

_MAX_BYTEORDER = 16


@dataclass
class ZipContents:
    """The unpickled object (records and stubs), the storages it names and their bytes."""

    obj: Any
    storages: dict[str, StorageRef]
    raw: StorageBytes
    archive: str


class _ZipPersistent:
    def __init__(self, source: str, budget: LoadBudget) -> None:
        self.source = source
        self.budget = budget
        self.refs: dict[str, StorageRef] = {}

    def __call__(self, pid: Any) -> StorageRef:
        src = self.source
        if not isinstance(pid, tuple) or len(pid) != 5:
            raise WeightsError(f"{src}: malformed persistent id {_r(pid)}")
        typename, storage_type, key, location, numel = pid
        if isinstance(typename, bytes):
            typename = typename.decode("ascii", "replace")
        if typename != "storage":
            raise WeightsError(f"{src}: unknown persistent record {_r(typename)}")
        if not isinstance(storage_type, StorageType) or storage_type.dtype is None:
            raise WeightsError(f"{src}: storage record names {_r(storage_type)}, not a torch storage type")
        if not isinstance(key, str) or not key or "/" in key or key.startswith(".") or len(key) > 256:
            raise WeightsError(f"{src}: malformed storage key {_r(key)}")
        if not isinstance(location, str):
            raise WeightsError(f"{src}: malformed storage location {_r(location)}")
        if not isinstance(numel, int) or isinstance(numel, bool) or numel < 0:
            raise WeightsError(f"{src}: malformed storage size {_r(numel)}")
        ref = self.refs.get(key)
        if ref is None:
            ref = StorageRef(key, storage_type.dtype, one_line(location, 80), int(numel))
            self.budget.add_storage(key, numel * element_size(ref.dtype))
            self.refs[key] = ref
        return ref


def _archive_prefix(names: list[str], source: str) -> str:
    pkls = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
    if not pkls:
        raise WeightsError(f"{source}: a zip file without <archive>/data.pkl: not a torch checkpoint")
    if len(pkls) > 1:
        raise WeightsError(f"{source}: a zip file with several data.pkl records "
                           f"({one_line(', '.join(pkls[:4]), 200)})")
    return pkls[0][: -len("data.pkl")]


def _read_entry(zf: zipfile.ZipFile, info: zipfile.ZipInfo, bound: int, budget: LoadBudget, source: str,
                what: str) -> bytes:
    """At most ``bound`` bytes of ``info`` (WeightsError when it declares more or is compressed too much)."""
    name = one_line(info.filename, 120)
    if info.compress_type != zipfile.ZIP_STORED:
        budget.check_compression(info.filename, info.file_size, info.compress_size)
    if info.file_size > bound:
        raise WeightsError(f"{source}: zip entry {name} declares {format_size(info.file_size)}, more than {what} "
                           f"({format_size(bound)}); refused")
    with zf.open(info) as fh:
        data = fh.read(bound + 1)
    if len(data) > bound:  # pragma: no cover - zipfile stops at the declared size
        raise WeightsError(f"{source}: zip entry {name} holds more than {format_size(bound)}; refused")
    return data


def read_zip(path: Path, source: str, budget: LoadBudget | None = None) -> ZipContents:
    """Parse a zip torch checkpoint at ``path``; errors are WeightsError / UnsafePickleError naming ``source``.

    ``budget`` carries the ``ImportLimits`` (default ones when None).
    """
    budget = budget if budget is not None else LoadBudget(None, source)
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            prefix = _archive_prefix(names, source)
            if prefix + "constants.pkl" in names or any(n.startswith(prefix + "code/") for n in names):
                raise WeightsError(
                    f"{source}: a TorchScript archive (torch.jit.save); maqp imports torch.save checkpoints only"
                )
            byteorder = "little"
            if prefix + "byteorder" in names:
                raw_bo = _read_entry(zf, zf.getinfo(prefix + "byteorder"), _MAX_BYTEORDER, budget, source,
                                     "a byteorder record needs")
                bo = raw_bo.decode("ascii", "replace").strip()
                if bo not in ("little", "big"):
                    raise WeightsError(f"{source}: unknown byteorder record {_r(bo)}")
                byteorder = bo
            data_pkl = _read_entry(zf, zf.getinfo(prefix + "data.pkl"), budget.limits.max_pickle_bytes, budget,
                                   source, "ImportLimits.max_pickle_bytes")
            persistent = _ZipPersistent(source, budget)
            obj = safe_load(io.BytesIO(data_pkl), source, persistent, budget)
            del data_pkl
            raw = StorageBytes(byteorder=byteorder)
            for key, ref in persistent.refs.items():
                name = f"{prefix}data/{key}"
                try:
                    info = zf.getinfo(name)
                except KeyError:
                    raise WeightsError(f"{source}: storage record {one_line(name, 120)} is missing; "
                                       "corrupt file?") from None
                nbytes = ref.numel * element_size(ref.dtype)
                if info.file_size < nbytes:
                    raise WeightsError(
                        f"{source}: storage record {one_line(name, 120)} holds {info.file_size} bytes, the pickle "
                        f"needs {nbytes}"
                    )
                if info.compress_type != zipfile.ZIP_STORED:
                    budget.check_compression(name, nbytes, info.compress_size)
                with zf.open(info) as fh:
                    raw.data[key] = fh.read(nbytes)
                if len(raw.data[key]) != nbytes:
                    raise WeightsError(f"{source}: storage record {one_line(name, 120)} is truncated")
    except WeightsError:
        raise
    except zipfile.BadZipFile as e:
        raise WeightsError(f"{source}: corrupt zip checkpoint ({one_line(e, 200)})") from None
    except (EOFError, zipfile.LargeZipFile, NotImplementedError, zlib.error, OSError, ValueError) as e:
        raise WeightsError(f"{source}: unreadable zip checkpoint ({type(e).__name__}: {one_line(e, 200)})") from None
    return ZipContents(obj, dict(persistent.refs), raw, prefix.rstrip("/"))
