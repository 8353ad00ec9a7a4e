"""Resource bounds of checkpoint import: what a hostile file may make the reader allocate or spend.

Every bound is checked *before* the allocation or work it guards, and a file that exceeds one is refused with a
one-line ``WeightsError`` naming the file and the bound (``ImportLimits`` field and value), so a 2 KB file cannot
make ``maqp weights import`` / ``weights info`` allocate gigabytes or run for minutes.

``ImportLimits`` (defaults in brackets):

* ``max_bytes`` [4 GiB]: the storages a checkpoint declares, and the tensors it would materialise, may each total
  at most this many bytes (summed over the whole checkpoint, not per tensor);
* ``max_expansion`` [16] and ``expansion_slack`` [64 MiB]: the tensors may materialise at most
  ``max_expansion × (storage bytes) + expansion_slack`` bytes, which bounds stride-0 / overlapping views of a small
  storage (tied weights, a shared flat buffer and the usual small ``expand`` buffers stay far below it);
* ``max_pickle_bytes`` [64 MiB]: the size of one pickle (a zip ``data.pkl``; a legacy file may hold at most
  ``max_bytes + max_pickle_bytes`` bytes in all);
* ``max_compression_ratio`` [100] (with 1 MiB of slack): decompressed / compressed size of any zip entry read
  (torch writes every entry uncompressed, so a real checkpoint has ratio 1);
* ``max_pickle_ops`` [1,000,000] and ``max_unpickle_seconds`` [30]: opcodes executed and wall-clock time spent
  unpickling one checkpoint (all its pickles together); the published checkpoints need a few thousand opcodes and
  milliseconds.

Change them with ``maqp weights import|info --max-size 8GiB`` or, from Python,
``read_checkpoint(path, limits=ImportLimits(max_bytes=8 << 30))`` (``inspect_checkpoint`` and
``import_checkpoint`` take the same ``limits=`` argument).
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from dataclasses import dataclass
from typing import Any

from maqp.errors import ConfigError, WeightsError

__all__ = ["ImportLimits", "DEFAULT_LIMITS", "LoadBudget", "parse_size", "format_size", "one_line"]

GiB = 1 << 30
MiB = 1 << 20


@dataclass(frozen=True)
class ImportLimits:
    """Bounds on what reading one checkpoint may cost (see the module docstring)."""

    max_bytes: int = 4 * GiB
    max_expansion: float = 16.0
    expansion_slack: int = 64 * MiB
    max_pickle_bytes: int = 64 * MiB
    max_compression_ratio: float = 100.0
    compression_slack: int = 1 * MiB
    max_pickle_ops: int = 1_000_000
    max_unpickle_seconds: float = 30.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            ok = (not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
                  and (v > 0 or (v == 0 and f.name in ("expansion_slack", "compression_slack"))))
            if not ok:
                raise ConfigError(f"ImportLimits.{f.name} must be a positive finite number, got {v!r}")

    def replace(self, **changes: Any) -> ImportLimits:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


DEFAULT_LIMITS = ImportLimits()

_UNITS = {"": 1, "b": 1, "k": 1000, "kb": 1000, "m": 1000**2, "mb": 1000**2, "g": 1000**3, "gb": 1000**3,
          "t": 1000**4, "tb": 1000**4, "kib": 1 << 10, "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40}


def parse_size(text: str | int, what: str = "--max-size") -> int:
    """Bytes from ``'4GiB'``, ``'512MB'``, ``'1e9'`` or an int; ConfigError for anything else or ≤ 0."""
    if isinstance(text, int) and not isinstance(text, bool):
        n = text
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", str(text))
        unit = m.group(2).lower() if m else ""
        if m is None or unit not in _UNITS:
            raise ConfigError(f"{what} {text!r}: expected a size such as 4GiB, 512MB or 1000000 (bytes)")
        n = int(float(m.group(1)) * _UNITS[unit])
    if n <= 0:
        raise ConfigError(f"{what} {text!r}: must be a positive number of bytes")
    return n


def format_size(n: int) -> str:
    """``4 GiB``, ``1.5 MiB``, ``812 B``."""
    for unit, size in (("EiB", 1 << 60), ("PiB", 1 << 50), ("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20),
                       ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n} B"


def one_line(text: Any, limit: int = 400) -> str:
    """``text`` as one printable line of at most ``limit`` characters (control characters escaped), for error
    messages that quote what a file contains."""
    s = str(text)
    if len(s) > 4 * limit:
        s = s[: 4 * limit]
    out = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return out if len(out) <= limit else out[: limit - 1] + "…"


class LoadBudget:
    """The running totals of one checkpoint read, checked against ``ImportLimits``; errors name ``source``."""

    def __init__(self, limits: ImportLimits | None, source: str) -> None:
        self.limits = limits or DEFAULT_LIMITS
        self.source = source
        self.ops = 0
        self.start = time.monotonic()
        self.storage_bytes = 0

    def _over(self, what: str, field: str, value: Any) -> WeightsError:
        return WeightsError(f"{self.source}: {what}; refused (limit ImportLimits.{field}={value}, raise it "
                            "only for a file you trust to be that large)")

    def count_ops(self, n: int) -> None:
        """Add ``n`` executed opcodes; WeightsError past ``max_pickle_ops`` or ``max_unpickle_seconds``."""
        self.ops += n
        lim = self.limits
        if self.ops > lim.max_pickle_ops:
            raise self._over(f"unpickling needs more than {lim.max_pickle_ops:,} opcodes", "max_pickle_ops",
                             f"{lim.max_pickle_ops:,}")
        elapsed = time.monotonic() - self.start
        if elapsed > lim.max_unpickle_seconds:
            raise self._over(f"unpickling took more than {lim.max_unpickle_seconds:g} s ({self.ops:,} opcodes)",
                             "max_unpickle_seconds", f"{lim.max_unpickle_seconds:g}")

    def ops_left(self) -> int:
        return self.limits.max_pickle_ops - self.ops

    def add_storage(self, key: str, nbytes: int) -> None:
        """A storage the pickle declares (before any of its bytes are read)."""
        self.storage_bytes += nbytes
        if self.storage_bytes > self.limits.max_bytes:
            raise self._over(
                f"its storages declare {format_size(self.storage_bytes)} (storage {one_line(key, 40)}: "
                f"{format_size(nbytes)})", "max_bytes", format_size(self.limits.max_bytes))

    def check_compression(self, name: str, file_size: int, compress_size: int) -> None:
        lim = self.limits
        if file_size > max(lim.max_compression_ratio * compress_size, lim.compression_slack):
            ratio = file_size / max(compress_size, 1)
            raise self._over(
                f"zip entry {one_line(name, 80)} is compressed {ratio:,.0f}:1 ({format_size(compress_size)} → "
                f"{format_size(file_size)}; torch writes entries uncompressed)",
                "max_compression_ratio", f"{lim.max_compression_ratio:g}")

    def check_tensors(self, total: int, storage_total: int, largest: str) -> None:
        """The bytes all tensors would materialise, against ``max_bytes`` and the expansion bound."""
        lim = self.limits
        if total > lim.max_bytes:
            raise self._over(f"its tensors would materialise {format_size(total)} (largest: {largest})",
                             "max_bytes", format_size(lim.max_bytes))
        allowed = lim.max_expansion * storage_total + lim.expansion_slack
        if total > allowed:
            raise self._over(
                f"its tensors would expand {format_size(storage_total)} of storage to {format_size(total)} "
                f"(stride-0 / overlapping views; largest: {largest})", "max_expansion",
                f"{lim.max_expansion:g} (+ {format_size(lim.expansion_slack)})")
