"""A hand segmenter that returns a mask known from outside: the ground truth of a synthetic frame, a mask
composited into a real photo, or one a caller passes per frame (``maqp.SafeGrasper(..., hand_mask=M)``).

The mask goes through the ``mask`` segmenter backend, so it is validated and resized like any segmenter's output.

>>> import numpy as np
>>> gt = GroundTruthMask()
>>> gt.mask = np.zeros((4, 4), bool)
>>> gt.segmenter.segment(np.zeros((4, 4, 3), np.uint8)).shape
(4, 4)
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["GroundTruthMask"]


class GroundTruthMask:
    """Holds the current frame's hand mask (``.mask``, bool H×W) or frame (``.frame``, whose ``meta['hand_mask']``
    is used); ``.segmenter`` is the :class:`maqp.safety.segmentation.MaskSegmenter` that returns it.

    Args:
        fill_holes: fill holes of the mask (off by default: a ground truth is exact already).
        what: names the mask in the error raised when a frame has none (fail closed: the pipeline reports it).
        error: the exception class raised then (default :class:`maqp.safety.segmentation.SegmentationError`).
        strict_shape: also raise it when the mask's shape is not the frame's (else the backend resizes it).
    """

    def __init__(self, fill_holes: bool = False, what: str = "ground truth", error: type[Exception] | None = None,
                 strict_shape: bool = False) -> None:
        from maqp.safety.segmentation import MaskSegmenter, SegmentationError, SegmentationPostprocess

        self.mask: np.ndarray | None = None
        self.frame: Any = None
        self.what = what
        self.strict_shape = strict_shape
        self._error = error or SegmentationError
        self.segmenter = MaskSegmenter(fn=self, postprocess=SegmentationPostprocess(fill_holes=fill_holes))

    def __call__(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        m = self.mask
        if m is None and self.frame is not None:
            m = self.frame.meta.get("hand_mask")
        if m is None:
            raise self._error(f"{self.what}: this frame carries no hand mask (set .mask, or use a synthetic source)")
        if self.strict_shape and np.shape(m)[:2] != np.shape(rgb)[:2]:
            raise self._error(f"{self.what}: the hand mask is {np.shape(m)[:2]}, the frame {np.shape(rgb)[:2]}")
        return m
