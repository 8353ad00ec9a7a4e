"""The hand-segmentation interface: input checks, the shared post-processing, and output validation.

Every backend implements only :meth:`HandSegmenter._predict`, which may return, at **any** resolution,

* a ``bool`` mask (True = hand),
* an integer label map (hand = any of :attr:`SegmentationPostprocess.hand_labels`, default ``(1,)``), or
* a floating probability map in ``[0, 1]`` (hand = ``p >= threshold``).

:meth:`HandSegmenter.segment` then applies the post-processing that the spec (§5.2, §7 item 14) makes *ours*, not the
backend's, in this order: threshold / label selection -> nearest-neighbour resize to frame resolution ->
``scipy.ndimage.binary_fill_holes`` -> removal of blobs smaller than the min-area -> dilation by a disk of
``dilate_px``. The result is always a C-contiguous ``bool`` array of shape ``H×W`` (the frame's).

Fail-closed contract (for the safe-grasp pipeline): anything that is not a clean mask raises
:class:`SegmentationError` instead of being coerced: a raw output that is not 2-D, is transposed, has a non-numeric
dtype, holds NaN/inf, or holds "probabilities" outside ``[0, 1]``; an exception inside a backend is re-raised as a
``SegmentationError`` with the original as ``__cause__``. Callers catch ``SegmentationError`` (or any exception) and
emit no grasp. Deadlines are the caller's business: :meth:`segment` is synchronous, so a pipeline times the call
and discards a late mask.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from scipy import ndimage

from maqp.errors import ConfigError, MaqpError

__all__ = [
    "SegmentationError",
    "SegmentationConfigError",
    "SegmentationDependencyError",
    "SegmentationPostprocess",
    "HandSegmenter",
    "validate_frame",
    "resize_nearest",
    "resize_mask_any",
    "fill_holes",
    "remove_small_components",
    "dilate_disk",
    "erode_disk",
    "open_disk",
    "disk",
    "mask_iou",
    "SegmentationResult",
]


class SegmentationError(MaqpError, ValueError):
    """Segmentation failed or produced garbage (bad shape, dtype, NaN, out-of-range probabilities, backend crash).

    A safe-grasp pipeline must treat this as "no safe mask": fail closed, output no grasp.
    """


class SegmentationConfigError(SegmentationError, ConfigError):
    """A segmenter was asked for with an unknown name or an invalid option."""


class SegmentationDependencyError(SegmentationConfigError):
    """An optional dependency of a backend is not installed; the message says what to ``pip install``."""


@dataclass(frozen=True)
class SegmentationPostprocess:
    """Shared post-processing of every backend's raw output (spec §5.2 steps 3-5, §7 item 14).

    Attributes:
        threshold: probability maps (floating dtype) become ``p >= threshold``. 0.5 equals the argmax of a
            two-class softmax (the reference uses the class-1 argmax, no threshold).
        hand_labels: integer label maps become ``isin(labels, hand_labels)``; DeepLab upper-limb: class 1.
        fill_holes: apply ``scipy.ndimage.binary_fill_holes`` (spec step 5; on by default).
        min_area_px: connected components (8-connectivity) with fewer pixels are removed (0 = off).
        min_area_fraction: same, as a fraction of the frame's ``H*W``; the larger of the two limits applies.
        dilate_px: dilate by a Euclidean disk of this radius in frame pixels (0 = off). The realtime reference
            dilates by 1 px (3×3 max-pool) *in the pipeline*; here dilation is opt-in and border-safe (§7 item 14).
        prob_tolerance: slack allowed outside ``[0, 1]`` for float round-off before a map is rejected as garbage.
    """

    threshold: float = 0.5
    hand_labels: tuple[int, ...] = (1,)
    fill_holes: bool = True
    min_area_px: int = 0
    min_area_fraction: float = 0.0
    dilate_px: float = 0.0
    prob_tolerance: float = 1e-4

    def __post_init__(self) -> None:
        if not (0.0 < float(self.threshold) <= 1.0):
            raise SegmentationConfigError(f"SegmentationPostprocess.threshold must lie in (0, 1], got {self.threshold}")
        if len(self.hand_labels) == 0:
            raise SegmentationConfigError("SegmentationPostprocess.hand_labels must name at least one label")
        if int(self.min_area_px) < 0 or not (0.0 <= float(self.min_area_fraction) < 1.0):
            raise SegmentationConfigError(
                f"SegmentationPostprocess.min_area_px must be >= 0 and min_area_fraction in [0, 1); got "
                f"{self.min_area_px}, {self.min_area_fraction}")
        if not np.isfinite(self.dilate_px) or float(self.dilate_px) < 0:
            raise SegmentationConfigError(f"SegmentationPostprocess.dilate_px must be >= 0, got {self.dilate_px}")

    # ------------------------------------------------------------------------------------------------------------
    def to_mask(self, raw: Any, frame_shape: tuple[int, int], backend: str = "segmenter") -> np.ndarray:
        """Validate a backend's raw output and turn it into a binary mask at its *own* resolution.

        Args:
            raw: ``h×w`` bool mask, integer label map or float probabilities (any ``h, w >= 1``).
            frame_shape: the frame's ``(H, W)``, used only to detect a transposed output.
            backend: name used in error messages.
        Returns:
            ``bool`` array ``h×w``.
        Raises:
            SegmentationError: not an array, not 2-D, transposed, wrong dtype, non-finite, or out of ``[0, 1]``.
        """
        if raw is None:
            raise SegmentationError(f"{backend}: backend returned None instead of a mask")
        if not isinstance(raw, np.ndarray):
            raise SegmentationError(
                f"{backend}: backend returned {type(raw).__name__}, expected a numpy array (mask, labels or probabilities)")
        if raw.ndim != 2:
            raise SegmentationError(
                f"{backend}: backend output has shape {raw.shape}; expected a 2-D h×w map (squeeze batch/channel axes "
                f"in the backend)")
        h, w = raw.shape
        if h < 1 or w < 1:
            raise SegmentationError(f"{backend}: backend output is empty, shape {raw.shape}")
        H, W = frame_shape
        if H != W and (h, w) == (W, H):
            raise SegmentationError(
                f"{backend}: backend output has shape {raw.shape}, the transpose of the frame's {(H, W)}: "
                f"rows and columns are swapped")
        kind = raw.dtype.kind
        if kind == "b":
            return raw
        if kind in "iu":
            return np.isin(raw, np.asarray(self.hand_labels, dtype=np.int64))
        if kind == "f":
            if not np.isfinite(raw).all():
                bad = int(raw.size - np.count_nonzero(np.isfinite(raw)))
                raise SegmentationError(f"{backend}: backend output holds {bad} non-finite (NaN/inf) values")
            lo, hi = float(raw.min()), float(raw.max())
            tol = self.prob_tolerance
            if lo < -tol or hi > 1.0 + tol:
                raise SegmentationError(
                    f"{backend}: probability map spans [{lo:.4g}, {hi:.4g}], outside [0, 1] (logits? apply a "
                    f"sigmoid/softmax in the backend)")
            return raw >= self.threshold
        raise SegmentationError(
            f"{backend}: backend output has dtype {raw.dtype}; expected bool, integer labels or float probabilities")

    def apply(self, raw: Any, frame_shape: tuple[int, int], backend: str = "segmenter") -> np.ndarray:
        """Full post-processing: :meth:`to_mask`, any-pixel resize to ``frame_shape``, fill holes, min-area, dilation.

        Returns:
            C-contiguous ``bool`` array of shape ``frame_shape``.
        """
        mask = self.to_mask(raw, frame_shape, backend)
        mask = resize_mask_any(mask, frame_shape)  # conservative: no thin part is lost when downsampling
        if self.fill_holes:
            mask = fill_holes(mask)
        min_area = max(int(self.min_area_px), int(np.ceil(self.min_area_fraction * frame_shape[0] * frame_shape[1])))
        if min_area > 1:
            mask = remove_small_components(mask, min_area)
        if self.dilate_px > 0:
            mask = dilate_disk(mask, self.dilate_px)
        out = np.ascontiguousarray(mask, dtype=np.bool_)
        if out.shape != tuple(frame_shape):  # defensive: never hand back a mask of the wrong size
            raise SegmentationError(f"{backend}: post-processed mask has shape {out.shape}, frame is {frame_shape}")
        return out


# ---------------------------------------------------------------------------------------------------------------
# shared post-processing primitives (vectorised; each takes and returns a bool H×W array)


def resize_nearest(arr: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Nearest-neighbour resize of a 2-D array (any dtype) to ``shape = (H, W)``; labels stay labels.

    Pixel-centre mapping: output row ``i`` samples input row ``floor((i + 0.5) * h / H)`` (as PIL/OpenCV nearest).
    Args:
        arr: ``h×w`` array.
        shape: target ``(H, W)``.
    Returns:
        ``H×W`` array of ``arr.dtype`` (``arr`` itself when the shape already matches).
    """
    H, W = int(shape[0]), int(shape[1])
    h, w = arr.shape[:2]
    if (h, w) == (H, W):
        return arr
    rows = np.minimum(((np.arange(H) + 0.5) * (h / H)).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * (w / W)).astype(np.int64), w - 1)
    return np.take(np.take(arr, rows, axis=0), cols, axis=1)


def resize_mask_any(mask: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Conservative resize of a bool mask to ``shape = (H, W)``: an output pixel is True when ANY input pixel of its
    footprint is (adaptive max-pool; the bins ``[floor(i·h/H), ceil((i+1)·h/H))`` cover the footprint).

    Nearest (or bilinear + threshold) downsampling drops parts thinner than the step — a 1-px finger vanishes at
    scale 2 — which a safety mask must never do. For integer upsampling factors this equals nearest.

    Args:
        mask: ``h×w`` array (non-zero = True).
        shape: target ``(H, W)``.
    Returns:
        ``H×W`` bool array (a copy).
    """
    import torch
    import torch.nn.functional as F

    m = np.asarray(mask).astype(bool, copy=False)
    if m.ndim != 2:
        raise SegmentationError(f"resize_mask_any: expected an h×w mask, got shape {m.shape}")
    H, W = int(shape[0]), int(shape[1])
    if m.shape == (H, W):
        return m.copy()
    if not m.any():
        return np.zeros((H, W), dtype=bool)
    t = torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))[None, None]
    return (F.adaptive_max_pool2d(t, (H, W))[0, 0] > 0.5).numpy()


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight ``(r0, r1, c0, c1)`` (half-open) of the True pixels, or None for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill holes of a ``bool`` H×W mask: exactly ``scipy.ndimage.binary_fill_holes(mask)`` (holes = background not
    4-connected to the image border), computed by labelling the background inside the mask's bounding box, which
    is an order of magnitude faster than scipy's iterative propagation on a frame that is mostly background."""
    box = _bbox(mask)
    if box is None:
        return mask
    r0, r1, c0, c1 = box
    crop = mask[r0:r1, c0:c1]
    # background touching the crop's edge touches the (all-background) outside or the image border: not a hole
    labels, n = ndimage.label(~crop)
    if n == 0:
        return mask
    edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    is_hole = np.ones(n + 1, dtype=bool)
    is_hole[0] = False
    is_hole[edge] = False
    if not is_hole.any():
        return mask
    out = mask.copy()
    out[r0:r1, c0:c1] |= is_hole[labels]
    return out


def remove_small_components(mask: np.ndarray, min_area: int) -> np.ndarray:
    """Drop 8-connected components of ``mask`` (bool H×W) with fewer than ``min_area`` pixels."""
    box = _bbox(mask)
    if box is None or min_area <= 1:
        return mask
    r0, r1, c0, c1 = box
    labels, n = ndimage.label(mask[r0:r1, c0:c1], structure=np.ones((3, 3), dtype=bool))
    areas = np.bincount(labels.ravel(), minlength=n + 1)
    keep = areas >= min_area
    keep[0] = False
    out = np.zeros_like(mask)
    out[r0:r1, c0:c1] = keep[labels]
    return out


def disk(radius: float) -> np.ndarray:
    """Boolean disk structuring element: pixels with ``dy² + dx² <= radius²`` (as ``skimage.morphology.disk``)."""
    r = int(np.floor(radius))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (yy * yy + xx * xx) <= radius * radius


def _dilate_disk_full(mask: np.ndarray, radius: float) -> np.ndarray:
    """Dilation by :func:`disk` (outside the array = background), as a union of shifted 1-D max filters: the disk
    is a stack of horizontal runs, one per row offset ``dy``; each run is an O(N) ``maximum_filter1d``."""
    r = int(np.floor(radius))
    H, W = mask.shape
    src = mask.view(np.uint8)
    out = np.zeros_like(mask)
    runs: dict[int, np.ndarray] = {}
    for dy in range(-r, r + 1):
        half = int(np.floor(np.sqrt(max(radius * radius - dy * dy, 0.0)) + 1e-9))
        if dy * dy > radius * radius:
            continue
        if half not in runs:
            runs[half] = ndimage.maximum_filter1d(src, size=2 * half + 1, axis=1, mode="constant", cval=0).view(bool)
        h = runs[half]
        if dy >= 0:  # out[y] |= h[y - dy]
            if dy < H:
                out[dy:] |= h[:H - dy]
        elif -dy < H:
            out[:H + dy] |= h[-dy:]
    return out


def dilate_disk(mask: np.ndarray, radius: float) -> np.ndarray:
    """Dilate a ``bool`` H×W mask by a Euclidean disk of ``radius`` px (``scipy.ndimage.binary_dilation`` with
    :func:`disk`, same result). The image border is *not* marked as hand (contrast with the reference's
    True-padding, spec §7 item 14). Works on the mask's bounding box grown by the radius."""
    if radius < 1 or not mask.any():
        return mask
    box = _bbox(mask)
    assert box is not None
    r = int(np.floor(radius))
    H, W = mask.shape
    r0, r1, c0, c1 = max(box[0] - r, 0), min(box[1] + r, H), max(box[2] - r, 0), min(box[3] + r, W)
    out = np.zeros_like(mask)
    out[r0:r1, c0:c1] = _dilate_disk_full(np.ascontiguousarray(mask[r0:r1, c0:c1]), radius)
    return out


def erode_disk(mask: np.ndarray, radius: float) -> np.ndarray:
    """Erode a ``bool`` H×W mask by a disk, treating the outside of the image as *foreground* (a hand entering
    from the frame edge is not eaten away from the edge)."""
    if radius < 1:
        return mask
    return ~_dilate_disk_full(np.ascontiguousarray(~mask), radius)


def open_disk(mask: np.ndarray, radius: float) -> np.ndarray:
    """Morphological opening (:func:`erode_disk` then :func:`dilate_disk`): removes specks thinner than the disk."""
    if radius < 1 or not mask.any():
        return mask
    return dilate_disk(erode_disk(mask, radius), radius)


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """Intersection over union of two ``bool`` masks of equal shape; 1.0 when both are empty."""
    if pred.shape != gt.shape:
        raise SegmentationError(f"mask_iou: shapes differ, {pred.shape} vs {gt.shape}")
    p, g = pred.astype(bool), gt.astype(bool)
    union = int(np.count_nonzero(p | g))
    if union == 0:
        return 1.0
    return int(np.count_nonzero(p & g)) / union


# ---------------------------------------------------------------------------------------------------------------
# input checks


def validate_frame(rgb: Any, depth: Any = None, name: str = "segment") -> None:
    """Check a frame: ``rgb`` uint8 ``H×W×3``; ``depth`` None or floating ``H×W`` metres (0/NaN = no reading).

    Raises:
        SegmentationError: naming the argument and what is wrong with it.
    """
    if not isinstance(rgb, np.ndarray):
        raise SegmentationError(f"{name}: rgb must be a numpy array, got {type(rgb).__name__}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise SegmentationError(
            f"{name}: rgb must have shape H×W×3, got {rgb.shape} (convert grayscale/RGBA images to RGB first)")
    if rgb.dtype != np.uint8:
        raise SegmentationError(f"{name}: rgb must be uint8 0-255, got dtype {rgb.dtype}")
    if depth is None:
        return
    if not isinstance(depth, np.ndarray):
        raise SegmentationError(f"{name}: depth must be a numpy array or None, got {type(depth).__name__}")
    if depth.shape != rgb.shape[:2]:
        raise SegmentationError(
            f"{name}: depth has shape {depth.shape}, expected {rgb.shape[:2]} (H×W, aligned to the colour frame)")
    if depth.dtype.kind != "f":
        hint = " (raw z16? multiply by the camera's depth_scale to get metres)" if depth.dtype.kind in "iu" else ""
        raise SegmentationError(f"{name}: depth must be floating-point metres, got dtype {depth.dtype}{hint}")


# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentationResult:
    """One frame's segmentation with the backend's trust in it.

    Attributes:
        mask: ``bool`` ``H×W`` (after the shared post-processing), True = hand.
        confidence: the backend's confidence in ``mask`` as a whole, in ``[0, 1]``, or None when the backend has no
            such measure (``classical``, ``mask``, ``none``, ``onnx``). A safe-grasp pipeline fails closed
            (``low_mask_confidence``) below its ``min_mask_confidence``.
        info: backend diagnostics (JSON-serialisable scalars and short lists), e.g. which seeds were used.
    """

    mask: np.ndarray
    confidence: float | None = None
    info: dict[str, Any] | None = None


class HandSegmenter(abc.ABC):
    """A hand segmenter: ``segment(rgb, depth=None) -> bool H×W`` at frame resolution.

    Subclasses set :attr:`name`, implement :meth:`_predict`, and release resources in :meth:`close`. They never do
    their own resizing / hole-filling / dilation: the shared :class:`SegmentationPostprocess` does.
    """

    #: registry name of the backend.
    name: ClassVar[str] = "segmenter"
    #: whether the backend uses the depth map when one is given.
    uses_depth: ClassVar[bool] = False

    def __init__(self, postprocess: SegmentationPostprocess | None = None) -> None:
        if postprocess is not None and not isinstance(postprocess, SegmentationPostprocess):
            raise SegmentationConfigError(
                f"{self.name}: postprocess must be a SegmentationPostprocess, got {type(postprocess).__name__}")
        self.postprocess = postprocess if postprocess is not None else SegmentationPostprocess()

    @abc.abstractmethod
    def _predict(self, rgb: np.ndarray, depth: np.ndarray | None, key: str | int | None) -> np.ndarray:
        """Raw prediction for a validated frame.

        Args:
            rgb: uint8 ``H×W×3``.
            depth: float ``H×W`` metres or None.
            key: frame identifier (file stem or index) for look-up backends; others ignore it.
        Returns:
            ``h×w`` bool mask, integer labels, or float probabilities in ``[0, 1]``, any resolution.
        """

    def _predict_with_confidence(self, rgb: np.ndarray, depth: np.ndarray | None, key: str | int | None
                                 ) -> tuple[np.ndarray, float | None, dict[str, Any]]:
        """``(raw, confidence or None, info)``; backends with a confidence measure override this."""
        return self._predict(rgb, depth, key), None, {}

    def reset(self) -> None:
        """Forget any state carried between frames (temporal tracking); call it between unrelated images."""

    def segment(self, rgb: np.ndarray, depth: np.ndarray | None = None, *, key: str | int | None = None) -> np.ndarray:
        """Segment the hand(s) in one frame (:meth:`segment_result` without the confidence).

        Args:
            rgb: uint8 ``H×W×3`` colour frame.
            depth: optional float ``H×W`` depth in metres, aligned to ``rgb`` (0/NaN = no reading).
            key: optional frame identifier, used by the ``mask`` folder backend (file stem or index).
        Returns:
            ``bool`` ``H×W`` mask, True = hand.
        Raises:
            SegmentationError: bad input, a backend failure, or garbage output. Never returns a silently wrong mask.
        """
        return self.segment_result(rgb, depth, key=key).mask

    def segment_result(self, rgb: np.ndarray, depth: np.ndarray | None = None, *,
                       key: str | int | None = None) -> SegmentationResult:
        """Segment the hand(s) in one frame and say how far the mask can be trusted.

        Same arguments, checks and errors as :meth:`segment`. Returns:
            :class:`SegmentationResult` (mask at frame resolution, confidence in ``[0, 1]`` or None, info).
        """
        validate_frame(rgb, depth, name=self.name)
        if depth is not None and depth.dtype != np.float32:
            depth = depth.astype(np.float32)
        try:
            raw, conf, info = self._predict_with_confidence(rgb, depth, key)
        except SegmentationError:
            raise
        except Exception as e:  # a backend crash is a segmentation failure (fail closed), with the cause attached
            raise SegmentationError(f"{self.name}: backend raised {type(e).__name__}: {e}") from e
        if conf is not None:
            conf = float(conf)
            if not np.isfinite(conf) or not (0.0 <= conf <= 1.0):
                raise SegmentationError(f"{self.name}: backend confidence {conf!r} is not in [0, 1]")
        mask = self.postprocess.apply(raw, rgb.shape[:2], backend=self.name)
        return SegmentationResult(mask=mask, confidence=conf, info=dict(info or {}))

    __call__ = segment

    def close(self) -> None:
        """Release resources (models, sessions). Idempotent."""

    def __enter__(self) -> HandSegmenter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, postprocess={self.postprocess!r})"
