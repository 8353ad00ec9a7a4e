"""Hand segmentation behind one interface: ``HandSegmenter.segment(rgb, depth=None) -> bool H×W``.

Backends (``create_segmenter(name, **kw)``):

* ``classical`` — published skin-colour rule + optional depth foreground (table-plane RANSAC); no extra dependency.
* ``mediapipe`` — MediaPipe Hands landmarks drawn as a filled hand-and-wrist region (``pip install
  'maqp[mediapipe]'``; mediapipe 0.10.21 needs numpy<2, so it usually lives in its own environment).
* ``onnx`` — any ONNX segmentation model through onnxruntime (``pip install 'maqp[onnx]'``), e.g. the paper's
  DeepLabv3+ upper-limb model converted to ONNX.
* ``mask`` — a fixed array, a callable, or a folder of mask files looked up by frame name / index.
* ``none`` — always empty (the no-protection baseline).

Nearest resizing to frame resolution, hole filling, min-area filtering and dilation are shared
(:class:`SegmentationPostprocess`); garbage output raises :class:`SegmentationError` (fail closed). Importing this
package imports neither torch nor any optional dependency.
"""

from maqp.safety.segmentation.base import (
    HandSegmenter,
    SegmentationConfigError,
    SegmentationDependencyError,
    SegmentationError,
    SegmentationPostprocess,
    dilate_disk,
    disk,
    fill_holes,
    mask_iou,
    remove_small_components,
    resize_mask_any,
    resize_nearest,
    validate_frame,
)
from maqp.safety.segmentation.classical import ClassicalConfig, ClassicalSegmenter, skin_mask
from maqp.safety.segmentation.landmarks import HandShapeConfig, landmarks_to_mask
from maqp.safety.segmentation.mask import EmptySegmenter, MaskSegmenter, read_mask_file
from maqp.safety.segmentation.registry import create_segmenter, list_segmenters

__all__ = [
    "HandSegmenter",
    "SegmentationError",
    "SegmentationConfigError",
    "SegmentationDependencyError",
    "SegmentationPostprocess",
    "validate_frame",
    "resize_mask_any",
    "resize_nearest",
    "fill_holes",
    "remove_small_components",
    "dilate_disk",
    "disk",
    "mask_iou",
    "ClassicalConfig",
    "ClassicalSegmenter",
    "skin_mask",
    "HandShapeConfig",
    "landmarks_to_mask",
    "MaskSegmenter",
    "EmptySegmenter",
    "read_mask_file",
    "create_segmenter",
    "list_segmenters",
]
