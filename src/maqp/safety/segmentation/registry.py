"""Name -> backend registry. Backends with optional dependencies are imported only when created."""

from __future__ import annotations

import importlib
from types import MappingProxyType
from typing import Any

from maqp.safety.segmentation.base import HandSegmenter, SegmentationConfigError

__all__ = ["create_segmenter", "list_segmenters", "SEGMENTERS", "DEFAULT_SEGMENTER"]

#: what ``create_segmenter('default')`` (and ``--segmenter default``) builds.
DEFAULT_SEGMENTER = "fused"

#: registry name -> (module, class, optional extra or None). Read-only.
SEGMENTERS: MappingProxyType[str, tuple[str, str, str | None]] = MappingProxyType({
    "fused": ("maqp.safety.segmentation.fused", "FusedSegmenter", None),
    "classical": ("maqp.safety.segmentation.classical", "ClassicalSegmenter", None),
    "mediapipe": ("maqp.safety.segmentation.mediapipe_backend", "MediapipeSegmenter", "mediapipe"),
    "onnx": ("maqp.safety.segmentation.onnx_backend", "OnnxSegmenter", "onnx"),
    "mask": ("maqp.safety.segmentation.mask", "MaskSegmenter", None),
    "none": ("maqp.safety.segmentation.mask", "EmptySegmenter", None),
})


def list_segmenters() -> list[str]:
    """Registered backend names: ``fused``, ``classical``, ``mediapipe``, ``onnx``, ``mask``, ``none`` (plus the
    alias ``default`` = :data:`DEFAULT_SEGMENTER`)."""
    return list(SEGMENTERS)


def create_segmenter(name: str, **kwargs: Any) -> HandSegmenter:
    """Create a hand segmenter by registry name.

    Args:
        name: one of :func:`list_segmenters` (case-insensitive).
        **kwargs: the backend's constructor arguments (all accept ``postprocess=SegmentationPostprocess(...)``).
    Raises:
        SegmentationConfigError: unknown name or bad option.
        SegmentationDependencyError: the backend's optional dependency is missing (the message says what to
            install, e.g. ``pip install 'maqp[mediapipe]'``).
    """
    key = str(name).strip().lower()
    if key == "default":
        key = DEFAULT_SEGMENTER
    if key not in SEGMENTERS:
        raise SegmentationConfigError(
            f"unknown hand segmenter {name!r}; choose default or one of {', '.join(SEGMENTERS)}")
    module, cls_name, _extra = SEGMENTERS[key]
    cls = getattr(importlib.import_module(module), cls_name)
    try:
        return cls(**kwargs)
    except TypeError as e:  # wrong keyword for this backend
        raise SegmentationConfigError(f"hand segmenter {key!r}: {e}") from e
