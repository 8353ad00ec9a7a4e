"""Weight specs with a prefix (``'zoo:NAME'``): a resolver hook, so that :mod:`maqp.weights` (below) loads a
``zoo:`` spec without importing :mod:`maqp.zoo` (above it, which loads its files through :mod:`maqp.weights`).

A resolver maps the spec to a file path. It is registered by prefix, as a callable or as ``'module:function'``
(imported on first use; the built-in ``zoo:`` entry is one, so nothing is imported until a zoo spec is loaded).

>>> resolve_spec("nets/a.safetensors")            # no registered prefix: unchanged
'nets/a.safetensors'
>>> resolve_spec("zoo:ggcnn2_synth_rgbd").name
'ggcnn2_synth_rgbd.safetensors'
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Union

__all__ = ["register_resolver", "resolve_spec", "has_resolver"]

Resolver = Union[str, Callable[[str], Path]]

#: prefix -> resolver (``'module:function'`` or a callable ``spec -> Path``)
_RESOLVERS: dict[str, Resolver] = {"zoo:": "maqp.zoo:resolve_zoo_spec"}


def register_resolver(prefix: str, resolver: Resolver) -> None:
    """Make ``load_model(prefix + NAME)`` load ``resolver(prefix + NAME)`` (e.g. a plug-in model zoo)."""
    if not prefix.endswith(":") or len(prefix) < 2:
        raise ValueError(f"a resolver prefix ends with ':' (e.g. 'zoo:'), got {prefix!r}")
    _RESOLVERS[prefix] = resolver


def has_resolver(spec: str | os.PathLike[str]) -> bool:
    """Whether ``spec`` starts with a registered prefix."""
    s = os.fspath(spec)
    return isinstance(s, str) and any(s.startswith(p) for p in _RESOLVERS)


def resolve_spec(spec: str | os.PathLike[str]) -> str | os.PathLike[str] | Path:
    """The file a prefixed spec names (its resolver's errors propagate); any other ``spec`` is returned as is."""
    s = os.fspath(spec)
    for prefix, r in _RESOLVERS.items():
        if isinstance(s, str) and s.startswith(prefix):
            if isinstance(r, str):
                mod, _, fn = r.partition(":")
                r = getattr(importlib.import_module(mod), fn)
            return Path(r(s))
    return spec
