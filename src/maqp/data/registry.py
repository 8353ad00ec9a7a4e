"""Dataset registry: :func:`register_dataset` and :func:`create_dataset`.

There is no registry dict: ``register_dataset(name)`` tags the class (``cls.name = name``) and
:func:`create_dataset` finds the tagged :class:`GraspDataset` subclasses. The built-in datasets live in modules that
are imported on first use (``BUILTIN_DATASETS``), so ``create_dataset('synthetic')`` works without importing
:mod:`maqp.data.synthetic` first.
"""

from __future__ import annotations

import importlib
import inspect
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from maqp.data.base import SPLITS, GraspDataset
from maqp.data.config import DataConfig
from maqp.errors import ConfigError, DataError

__all__ = ["register_dataset", "create_dataset", "list_datasets", "BUILTIN_DATASETS"]

#: name -> module defining it (imported lazily by create_dataset).
BUILTIN_DATASETS: tuple[tuple[str, str], ...] = (
    ("cornell", "maqp.data.cornell"),
    ("jacquard", "maqp.data.jacquard"),
    ("ocid", "maqp.data.ocid"),
    ("synthetic", "maqp.data.synthetic"),
)

_TAG = "_maqp_registered_name"
T = TypeVar("T", bound=type)


def register_dataset(name: str) -> Callable[[T], T]:
    """Class decorator: make a :class:`GraspDataset` subclass available as ``create_dataset(name, ...)``.

    The constructor is called as ``cls(root, config=config, **kwargs)`` (``root`` omitted when ``None``).
    """
    if not isinstance(name, str) or not name.strip():
        raise ConfigError(f"register_dataset: expected a non-empty name, got {name!r}")
    key = name.strip().lower()

    def deco(cls: T) -> T:
        if not (isinstance(cls, type) and issubclass(cls, GraspDataset)):
            raise TypeError(f"register_dataset({key!r}) must decorate a GraspDataset subclass, got {cls!r}")
        cls.name = key  # type: ignore[attr-defined]
        setattr(cls, _TAG, key)
        return cls

    return deco


def _registered() -> dict[str, type[GraspDataset]]:
    found: dict[str, type[GraspDataset]] = {}
    stack = list(GraspDataset.__subclasses__())
    seen = set()
    while stack:
        c = stack.pop(0)
        if c in seen:
            continue
        seen.add(c)
        stack.extend(c.__subclasses__())
        key = c.__dict__.get(_TAG)
        if key is None:
            continue
        prev = found.get(key)
        if prev is not None and (prev.__module__, prev.__qualname__) != (c.__module__, c.__qualname__):
            raise ConfigError(f"dataset name {key!r} is registered twice: {prev.__module__}.{prev.__qualname__} "
                              f"and {c.__module__}.{c.__qualname__}")
        found[key] = c  # a reloaded module's newer class replaces the older one
    return found


def _import_builtin(key: str) -> None:
    for name, module in BUILTIN_DATASETS:
        if name == key:
            try:
                importlib.import_module(module)
            except ModuleNotFoundError as e:
                if e.name != module:
                    raise
                raise ConfigError(f"dataset {key!r} is not available in this installation (module {module} "
                                  f"is missing)") from None


def list_datasets() -> list[str]:
    """Names accepted by :func:`create_dataset` (built-in and registered)."""
    names = {n for n, _ in BUILTIN_DATASETS} | set(_registered())
    return sorted(names)


def create_dataset(name: str, root: str | os.PathLike | None = None, split: str = "all",
                   config: DataConfig | None = None, **kwargs: Any) -> GraspDataset:
    """Build dataset ``name`` and restrict it to ``split``.

    Args:
        name: ``'cornell'``, ``'jacquard'``, ``'ocid'``, ``'synthetic'`` or any registered name.
        root: dataset folder (not needed by datasets with ``requires_root = False``).
        split: ``'all'``, ``'train'`` or ``'test'``: :func:`maqp.data.seeded_split` (0.9, seed 123) over the sorted
            index.
        config: pipeline settings (default :class:`DataConfig()`).
        **kwargs: dataset-specific options (e.g. ``depth='stereo'`` for Jacquard).

    Raises:
        ConfigError: unknown name (the message lists the known ones), split or option.
        DataError: missing root folder or a broken dataset layout.

    >>> ds = create_dataset("synthetic", num_scenes=4, seed=0)     # rendered here: no files needed
    >>> len(ds), tuple(ds[0]["x"].shape), tuple(ds[0]["pos"].shape)  # RGBD network input, quality target
    (4, (4, 224, 224), (1, 224, 224))
    """
    if not isinstance(name, str):
        raise ConfigError(f"dataset name: expected a string, got {name!r}")
    key = name.strip().lower()
    if split not in SPLITS:
        raise ConfigError(f"split: expected one of {list(SPLITS)}, got {split!r}")
    _import_builtin(key)
    reg = _registered()
    cls = reg.get(key)
    if cls is None:
        raise ConfigError(f"unknown dataset {name!r}; known datasets: {', '.join(list_datasets())}")
    if root is not None:
        if not Path(root).exists():
            raise DataError(f"{key}: dataset folder not found: {root}")
    elif cls.requires_root:
        raise DataError(f"dataset {key!r} needs a root folder (--root / root=...)")
    args = (root,) if root is not None else ()
    call_kwargs = dict(kwargs, config=config if config is not None else DataConfig())
    try:
        inspect.signature(cls).bind(*args, **call_kwargs)
    except TypeError as e:
        params = [p for p in inspect.signature(cls).parameters if p not in ("self", "root", "config")]
        raise ConfigError(f"dataset {key!r}: invalid options {sorted(kwargs)} ({e}); accepted options: "
                          f"{params}") from None
    ds = cls(*args, **call_kwargs)
    ds.apply_split(split)
    return ds
