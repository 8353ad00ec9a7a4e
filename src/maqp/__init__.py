"""maqp: Multimodal Adversarial Quality Policy for safe RGBD grasp detection.

Pipeline (one sub-package per stage):
    data -> models -> patch (HDPOS) -> adapt (GLMBS) -> safety (pipeline) -> experiments -> cli

The names a user needs are importable from here (loaded on first use, so ``import maqp`` stays cheap):

* :class:`SafeGrasper` / :class:`SafeGraspConfig`: RGBD frame → safe grasp (:mod:`maqp.api`).
* :func:`load_network` / :func:`load_patch`: weights (``zoo:NAME`` or a file) and a patch checked against them
  (:mod:`maqp.loading`).
* :func:`create_model`, :func:`create_dataset`, :func:`create_segmenter`: the registries of networks, datasets and
  hand segmenters.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.6.0"

#: public name -> the module that defines it
_EXPORTS = {
    "SafeGrasper": "maqp.api",
    "create_segmenter": "maqp.api",
    "SafeGraspConfig": "maqp.safety.pipeline",
    "load_network": "maqp.loading",
    "load_patch": "maqp.loading",
    "create_model": "maqp.models",
    "create_dataset": "maqp.data",
}

__all__ = ["__version__", "SafeGrasper", "SafeGraspConfig", "load_network", "load_patch", "create_model",
           "create_dataset", "create_segmenter"]

if TYPE_CHECKING:  # pragma: no cover
    from maqp.api import SafeGrasper, create_segmenter
    from maqp.data import create_dataset
    from maqp.loading import load_network, load_patch
    from maqp.models import create_model
    from maqp.safety.pipeline import SafeGraspConfig


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'maqp' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
