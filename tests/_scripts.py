"""Load a script of benchmarks/ or scripts/ as a module for its smoke test (it is not part of the package)."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parents[1]


@contextmanager
def script_module(relpath: str) -> Iterator[ModuleType]:
    """``benchmarks/x.py`` → the module, registered in ``sys.modules`` while in use (dataclasses resolve their
    annotations through it) and removed afterwards."""
    path = REPO / relpath
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None and spec.loader is not None, path
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)
