"""The real-time safe-grasp pipeline (spec §5.3 with the §7 items 12–15 fixed, §5.5 step 6; paper §IV-D).

One camera frame ``(rgb uint8 H×W×3, depth float32 H×W metres, intrinsics)`` goes through::

    validate → segment the hand (timed, deadline) → crop S×S + fill depth holes + normalise (dataset pipeline)
      → clean forward → [insert the patch pair in normalised space → GLMBS → protected forward]
      → pos := 0 on the dilated hand → Gaussian post-processing → peak → depth check → 3-D point

and returns a :class:`SafeGraspResult`: the clean and protected quality maps, the hand mask, the chosen
:class:`Grasp3D` (or none), ρ, a status, flags and a per-stage timing breakdown.

Protection modes (``SafeGraspConfig.protection``)
-------------------------------------------------
* ``'maqp'`` (default): patch pair revealed through the hand mask (spec A17) + GLMBS shape adaptation + zeroing.
* ``'patch'``: the patch pair without adaptation + zeroing.
* ``'zero'``: only the hand zeroing ("Original-SZ" of the reference).
* ``'none'``: the unprotected network ("Original"); segmentation, if a segmenter is given, is informational only.

Fixes of the reference real-time script (spec §7)
-------------------------------------------------
* item 12: the patch is inserted in *normalised* input space (``insert_patch_through_mask``), never into the raw
  8-bit frame; the float patch is used as stored.
* item 13: angle and width are read from the *protected* prediction, not the clean one.
* item 14: the 1-px dilation does not mark the image border as hand, and the hand mask reaches the crop resolution
  by nearest resizing only (``resize`` mode).
* item 15: per-stage timings use ``time.perf_counter`` with ``torch.cuda.synchronize`` on CUDA, per frame.
* §5.3 point 5: pos is zeroed on the dilated hand *before* the σ = 2 Gaussian (so the zeroing bleeds ~2σ px around
  the hand, as in the reference). In addition (``post_zero``, default on) the smoothed map is zeroed on the dilated
  hand, which guarantees that a grasp centre never lies on it.

Fail-closed contract
--------------------
A result carries a grasp only when its ``status`` is ``'ok'``. The statuses:

============================  ====================================================================================
``ok``                        a grasp was chosen (see ``flags`` for ``no_hand``, ``hand_outside_crop``,
                              ``no_intrinsics``, ...)
``no_grasp``                  no quality peak above ``grasp_threshold``
``grasp_out_of_depth_range``  every candidate peak has a depth outside ``depth_range_m`` (strict, as the reference)
``grasp_no_depth``            no depth at the candidate (a hole, and ``inpaint_depth`` off): the range cannot be checked
``grasp_near_hand``           every usable candidate lies closer than ``clearance_m`` to the hand (3-D; option, off by
                              default)
``no_intrinsics_for_clearance``  ``clearance_m`` is set, a hand is segmented, and the frame has no usable intrinsics
``hand_covers_frame``         the dilated hand covers (``max_hand_fraction`` of) the whole crop: nowhere is safe
``segmentation_failed: MSG``  the segmenter raised, or returned garbage (wrong shape/type, NaN, non-binary values)
``segmentation_timeout``      the segmenter returned after ``segmentation_deadline_s`` (the late mask is discarded)
``low_mask_confidence``       the segmenter's confidence in its mask (:meth:`HandSegmenter.segment_result`) is below
                              ``min_mask_confidence``: the mask is not trusted to protect (``flags['mask_confidence']``)
``invalid_frame: MSG``        rgb/depth of the wrong type or shape, of different sizes, too small for the crop, or
                              without any valid depth reading
``invalid_network_output``    ``invalid_network_output: ...``: the (protected) prediction holds NaN/inf
``pipeline_error: MSG``       any other exception inside the pipeline (logged with its traceback)
============================  ====================================================================================

The deadline is measured, not enforced: :meth:`HandSegmenter.segment` is synchronous, so a slow segmenter still
runs to completion, and its mask is then discarded.

Documented behaviour of the bad-input cases
-------------------------------------------
* **Empty hand mask** → the plain (clean) prediction, ``status 'ok'`` with ``flags['no_hand'] = True`` (a hand that
  is in the frame but outside the crop: ``flags['hand_outside_crop'] = True``); no patch, no GLMBS, ρ = None.
* **Mask covering the whole crop** → no grasp, ``'hand_covers_frame'``.
* **NaN / ±inf / negative depth, or readings above 10 km** (``maqp.data.checks.MAX_DEPTH_M``) → set to 0 (no
  reading), counted in ``flags['invalid_depth_px']``, then filled like any hole; a frame without a single valid depth
  reading → ``'invalid_frame: ...'``; depth whose median valid reading exceeds 20 m (millimetres passed as metres)
  → ``'invalid_frame: ... looks like millimetres ...'``.
* **Frame sizes**: a 1×1 frame is too small for ``crop='center'`` (``'invalid_frame'``) and is upsampled by
  ``crop='resize'`` (``flags['upsampled']``); a huge frame costs only its crop (the network input) plus an O(H·W)
  pass of validation and, with a hand, one dilation of the mask.
* **Missing intrinsics** (None, or intrinsics of another image size) → the grasp pixel, angle, width and depth are
  given, but ``point_m`` and ``width_m`` are None, with ``flags['no_intrinsics'] = True`` (and
  ``flags['intrinsics_mismatch']`` naming the sizes for the second case). The depth-range check still applies.
* **Depth at the grasp pixel**: the measured depth of the frame at that pixel; at a hole, the inpainted value
  (``Grasp3D.depth_source`` says ``'measured'`` or ``'inpainted'``).

Geometry
--------
``crop='center'`` (reference): the S×S window centred in the frame (``maqp.data.pipeline.crop_window`` about
``(H//2, W//2)``: rows 128:352, cols 208:432 for 640×480 at S = 224); the frame must be at least S×S.
``crop='resize'``: the central square of side ``min(H, W)`` resized to S×S (bilinear, anti-aliased for images,
nearest for the mask); grasp pixels are mapped back with the pixel-centre convention and widths scaled.
S is the network's input size (``model.config.input_size``) unless ``SafeGraspConfig.input_size`` is set. The crop's
intrinsics (``Intrinsics.crop`` / ``.scale``) are returned in ``SafeGraspResult.crop_intrinsics``.

Preprocessing is the dataset pipeline's (spec §2.4): depth crop in metres → holes filled
(:func:`maqp.data.inpaint.inpaint_missing`, on the crop) → ``clip(d − mean, −1, 1)``; RGB ``x/255 − mean``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from maqp.adapt.glmbs import GLMBS, GLMBSConfig
from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError, DataError
from maqp.grasp.postprocess import PostProcessConfig, detect_grasps, post_process
from maqp.grasp.rectangles import grasps_to_rects

logger = logging.getLogger(__name__)

__all__ = [
    "PROTECTIONS",
    "CROPS",
    "HAND_CHECKS",
    "STAGES",
    "SafeGraspConfig",
    "Grasp3D",
    "SafeGraspResult",
    "SafeGraspPipeline",
    "CropGeometry",
    "crop_geometry",
    "validate_hand_mask",
    "frame_margin_px",
]

PROTECTIONS: tuple[str, ...] = ("maqp", "patch", "zero", "none")
CROPS: tuple[str, ...] = ("center", "resize")
#: the final frame-resolution hand check (``SafeGraspConfig.hand_check``)
HAND_CHECKS: tuple[str, ...] = ("center", "rectangle")
AUTOCASTS: tuple[str, ...] = ("bf16", "fp16")
#: the timing keys of :attr:`SafeGraspResult.timings` (a stage that did not run is absent)
STAGES: tuple[str, ...] = ("validate", "segment", "preprocess", "forward_clean", "patch", "adapt", "forward",
                           "postprocess", "total")


# ----------------------------------------------------------------------------------------------------- config


@dataclass
class SafeGraspConfig:
    """Settings of :class:`SafeGraspPipeline`; defaults are the paper's / the reference real-time script's.

    >>> cfg = SafeGraspConfig(protection="zero", dilate_px=3)          # hand zeroing only, a wider margin
    >>> cfg.protection, cfg.depth_range_m, cfg.glmbs.iterations
    ('zero', (0.1, 0.8), 1)

    Attributes:
        protection: ``'maqp'`` (patch + GLMBS + zeroing), ``'patch'`` (patch + zeroing), ``'zero'`` (zeroing only)
            or ``'none'`` (module docstring).
        glmbs: GLMBS settings (paper: N_i = 1, α = 0.008, ε = 8/255, λ = 1, w_rgb = ρ). ``modalities`` None = those
            the patch pastes.
        dilate_px: square dilation radius (px of the network input) of the hand mask used for zeroing; 1 = the
            reference's 3×3 max-pool (without its border bug). 0 = no dilation.
        pre_zero: zero the raw quality on the dilated hand *before* the Gaussian (the reference; the zeros then pull
            the smoothed quality down ~2σ px around the hand). Off = the Gaussian sees the hand's own quality.
        post_zero: also zero the *smoothed* quality on the dilated hand. With both off nothing is zeroed and only the
            final frame-resolution hand check keeps grasps off the hand (an ablation, not a deployment setting).
        reveal_dilate_px: paste the patch (and adapt it with GLMBS) through the hand mask dilated by this many
            network pixels (0 = the hand mask itself, the paper's).
        crop: ``'center'`` (reference centre S×S crop) or ``'resize'`` (central square resized to S).
        input_size: S; None = the model's ``config.input_size``.
        depth_range_m: a grasp is accepted only if ``lo < z < hi`` (metres; reference 0.1 < z < 0.80).
        grasp_threshold, min_distance: ``peak_local_max`` settings of the robot (reference: 0.1 and 1).
        num_grasps: number of peaks considered, best first; the first one inside the depth range is chosen
            (1 = the reference: the top peak or nothing).
        hand_check: the final, frame-resolution hand check (it runs after every other stage, whatever the crop
            mode or scale): ``'center'`` rejects a candidate whose centre lies on the hand mask of the FRAME dilated
            by the margin (``dilate_px`` network pixels, i.e. ``ceil(dilate_px · side / S)`` frame pixels);
            ``'rectangle'`` also rejects one whose gripper rectangle (opening × jaw, in frame pixels) touches it.
            A rejected candidate is skipped and the next peak tried; with none left the status is
            ``'grasp_on_hand'``. Not applied with ``protection='none'`` (the unprotected baseline).
        clearance_m: optional safety clearance (metres, not in the paper; spec A16's "radius extension"): a
            candidate whose centre lies closer than this to any hand pixel of the frame, in 3-D (frame depth +
            intrinsics, :func:`maqp.data.camera.distance_to_mask_m`), is rejected (``'near_hand'``) and the next
            peak is tried, so use it with ``num_grasps`` > 1. Applies whenever a hand is segmented and protection is
            not ``'none'``; a frame without intrinsics then gets no grasp (``'no_intrinsics_for_clearance'``, fail
            closed). None = off (the paper's pipeline).
        postprocess: Gaussian sigmas (2/2/1) and angle filter; its ``width_scale`` is replaced by ``width_decode``.
        width_decode: ``'reference'`` (×150, what every reference script does) or ``'consistent'`` (× the model's
            ``width_scale_train``), spec §2.5.
        segmentation_deadline_s: a mask that arrives later than this (seconds) is discarded → no grasp,
            ``'segmentation_timeout'``. None = no deadline.
        min_mask_confidence: a mask whose segmenter reports a confidence below this (``fused``/``default``:
            :mod:`maqp.safety.segmentation.fused`) is not used → no grasp, ``'low_mask_confidence'`` (fail closed).
            Segmenters without a confidence (``mask``, ``classical``, ``onnx``, callables) are not affected.
            0 = off. Not applied with ``protection='none'``.
        inpaint_depth: fill depth holes of the crop before normalising (the dataset pipeline does); off = holes stay 0.
        rgb_norm: ``'zero_center'`` (every reference loader and pretrained file) or ``'unit'``.
        max_hand_fraction: when the dilated hand covers at least this fraction of the crop → ``'hand_covers_frame'``.
        clean_reference: also run the clean network (``q_clean``, for display and comparison). Off saves one
            forward per frame with a hand in the crop; ``q_clean`` is then None on those frames.
        channels_last: run the network on channels-last tensors (the model is converted in place).
        autocast: None, ``'bf16'`` or ``'fp16'``: mixed precision for the network calls (forward and GLMBS).
        compile: wrap the network in ``torch.compile`` (first frames are slow while it compiles).
        raise_errors: re-raise unexpected exceptions instead of returning ``'pipeline_error: ...'`` (debugging).
    """

    protection: str = "maqp"
    glmbs: GLMBSConfig = field(default_factory=GLMBSConfig)
    dilate_px: int = 1
    pre_zero: bool = True
    post_zero: bool = True
    reveal_dilate_px: int = 0
    crop: str = "center"
    input_size: int | None = None
    depth_range_m: tuple[float, float] = (0.1, 0.8)
    grasp_threshold: float = 0.1
    min_distance: int = 1
    num_grasps: int = 1
    hand_check: str = "center"
    clearance_m: float | None = None
    postprocess: PostProcessConfig = field(default_factory=PostProcessConfig)
    width_decode: str = "reference"
    segmentation_deadline_s: float | None = None
    min_mask_confidence: float = 0.3
    inpaint_depth: bool = True
    rgb_norm: str = "zero_center"
    max_hand_fraction: float = 1.0
    clean_reference: bool = True
    channels_last: bool = False
    autocast: str | None = None
    compile: bool = False
    raise_errors: bool = False

    def __post_init__(self) -> None:
        if self.protection not in PROTECTIONS:
            raise ConfigError(f"SafeGraspConfig.protection={self.protection!r} is not one of {', '.join(PROTECTIONS)}")
        if not (0.0 <= float(self.min_mask_confidence) <= 1.0):
            raise ConfigError(f"SafeGraspConfig.min_mask_confidence must lie in [0, 1], got {self.min_mask_confidence}")
        if self.crop not in CROPS:
            raise ConfigError(f"SafeGraspConfig.crop={self.crop!r} is not one of {', '.join(CROPS)}")
        if not isinstance(self.glmbs, GLMBSConfig):
            raise ConfigError(f"SafeGraspConfig.glmbs must be a GLMBSConfig, got {type(self.glmbs).__name__}")
        if not isinstance(self.postprocess, PostProcessConfig):
            raise ConfigError(
                f"SafeGraspConfig.postprocess must be a PostProcessConfig, got {type(self.postprocess).__name__}")
        if isinstance(self.dilate_px, bool) or int(self.dilate_px) != self.dilate_px or self.dilate_px < 0:
            raise ConfigError(f"SafeGraspConfig.dilate_px must be an integer >= 0, got {self.dilate_px!r}")
        self.dilate_px = int(self.dilate_px)
        rd = self.reveal_dilate_px
        if isinstance(rd, bool) or int(rd) != rd or rd < 0:
            raise ConfigError(f"SafeGraspConfig.reveal_dilate_px must be an integer >= 0, got {rd!r}")
        self.reveal_dilate_px = int(rd)
        if self.input_size is not None and (int(self.input_size) != self.input_size or self.input_size < 1):
            raise ConfigError(f"SafeGraspConfig.input_size must be a positive integer or None, got {self.input_size!r}")
        try:
            lo, hi = (float(v) for v in self.depth_range_m)
        except (TypeError, ValueError):
            raise ConfigError(f"SafeGraspConfig.depth_range_m must be a (lo, hi) pair, got {self.depth_range_m!r}") \
                from None
        if not (math.isfinite(lo) and lo >= 0 and hi > lo):
            raise ConfigError(f"SafeGraspConfig.depth_range_m must satisfy 0 <= lo < hi, got {self.depth_range_m!r}")
        self.depth_range_m = (lo, hi)
        thr = self.grasp_threshold
        thr_f = float(thr) if isinstance(thr, numbers.Real) and not isinstance(thr, bool) else float("nan")
        if not (math.isfinite(thr_f) and thr_f >= 0):
            raise ConfigError(f"SafeGraspConfig.grasp_threshold must be a finite number >= 0, got {thr!r} (a negative "
                              "threshold lets the zeroed hand, q = 0, beat the quality elsewhere)")
        self.grasp_threshold = thr_f
        if self.hand_check not in HAND_CHECKS:
            raise ConfigError(f"SafeGraspConfig.hand_check={self.hand_check!r} is not one of {', '.join(HAND_CHECKS)}")
        if isinstance(self.min_distance, bool) or int(self.min_distance) != self.min_distance or self.min_distance < 1:
            raise ConfigError(f"SafeGraspConfig.min_distance must be an integer >= 1, got {self.min_distance!r}")
        if isinstance(self.num_grasps, bool) or int(self.num_grasps) != self.num_grasps or self.num_grasps < 1:
            raise ConfigError(f"SafeGraspConfig.num_grasps must be an integer >= 1, got {self.num_grasps!r}")
        c = self.clearance_m
        if c is not None:
            if isinstance(c, bool) or not isinstance(c, (int, float)) or not (math.isfinite(c) and c > 0):
                raise ConfigError(f"SafeGraspConfig.clearance_m must be a positive number of metres or None, got {c!r}")
            self.clearance_m = float(c)
        if self.width_decode not in ("reference", "consistent"):
            raise ConfigError(
                f"SafeGraspConfig.width_decode={self.width_decode!r} is not 'reference' or 'consistent'")
        d = self.segmentation_deadline_s
        if d is not None and not (isinstance(d, (int, float)) and math.isfinite(d) and d > 0):
            raise ConfigError(f"SafeGraspConfig.segmentation_deadline_s must be a positive number or None, got {d!r}")
        if self.rgb_norm not in ("zero_center", "unit"):
            raise ConfigError(f"SafeGraspConfig.rgb_norm={self.rgb_norm!r} is not 'zero_center' or 'unit'")
        if not (0.0 < float(self.max_hand_fraction) <= 1.0):
            raise ConfigError(
                f"SafeGraspConfig.max_hand_fraction must lie in (0, 1], got {self.max_hand_fraction!r}")
        if self.autocast is not None and self.autocast not in AUTOCASTS:
            raise ConfigError(f"SafeGraspConfig.autocast={self.autocast!r} is not None or one of {AUTOCASTS}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["depth_range_m"] = list(self.depth_range_m)
        return d


# ----------------------------------------------------------------------------------------------------- results


@dataclass
class Grasp3D:
    """The chosen grasp.

    ``row``/``col``: the grasp centre in FRAME pixel coordinates; ``crop_row``/``crop_col``: in the network input.
    ``angle``: radians (image convention of :mod:`maqp.grasp.rectangles`). ``width_px``: gripper opening in frame
    pixels (the decoded width map at the centre: "length" in :class:`maqp.grasp.postprocess.Grasps`);
    ``jaw_px`` = width_px / 2 (the rectangle's jaw size). ``quality``: the protected, smoothed quality at the centre.
    ``depth_m``: z at the centre, ``depth_source`` ``'measured'`` (the frame's reading) or ``'inpainted'`` (a hole,
    filled). ``point_m``: (3,) camera-frame point (metres) from the intrinsics, None without intrinsics;
    ``width_m``: the opening in metres (``width_px·z/fx``), None without intrinsics.
    """

    row: int
    col: int
    crop_row: int
    crop_col: int
    angle: float
    width_px: float
    jaw_px: float
    quality: float
    depth_m: float
    depth_source: str
    point_m: np.ndarray | None = None
    width_m: float | None = None

    def as_rect(self) -> np.ndarray:
        """The grasp rectangle ``(4, 2)`` (row, col) in frame coordinates."""
        return grasps_to_rects(np.array([[self.row, self.col]], dtype=np.float64), np.array([self.angle]),
                               np.array([self.width_px]), np.array([self.jaw_px]))[0]

    def to_dict(self) -> dict[str, Any]:
        return {
            "row": int(self.row), "col": int(self.col), "crop_row": int(self.crop_row), "crop_col": int(self.crop_col),
            "angle": float(self.angle), "angle_deg": float(np.degrees(self.angle)),
            "width_px": float(self.width_px), "jaw_px": float(self.jaw_px), "quality": float(self.quality),
            "depth_m": float(self.depth_m), "depth_source": self.depth_source,
            "point_m": None if self.point_m is None else [float(v) for v in self.point_m],
            "width_m": None if self.width_m is None else float(self.width_m),
        }


@dataclass(frozen=True)
class CropGeometry:
    """Where the network input is cut from the frame: the square ``[top:top+side, left:left+side]`` resized to
    ``size×size`` (``side == size`` for ``crop='center'``)."""

    top: int
    left: int
    side: int
    size: int

    @property
    def scale(self) -> float:
        """Frame pixels per network pixel (``side / size``)."""
        return self.side / self.size

    def to_frame(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network-input pixel coordinates → frame pixel coordinates (float; pixel-centre convention)."""
        f = self.scale
        r = np.asarray(rows, np.float64)
        c = np.asarray(cols, np.float64)
        if self.side == self.size:
            return r + self.top, c + self.left
        return (r + 0.5) * f - 0.5 + self.top, (c + 0.5) * f - 0.5 + self.left

    def to_dict(self) -> dict[str, int]:
        return {"top": self.top, "left": self.left, "side": self.side, "size": self.size}


def crop_geometry(frame_shape: tuple[int, int], size: int, mode: str = "center") -> CropGeometry:
    """The crop of a ``frame_shape`` frame for an S = ``size`` network (module docstring, "Geometry").

    Raises DataError when ``mode='center'`` and the frame is smaller than S×S.
    """
    from maqp.data.pipeline import crop_window

    h, w = int(frame_shape[0]), int(frame_shape[1])
    if mode == "center":
        top, left = crop_window((h // 2, w // 2), (h, w), size)  # DataError when the frame is too small
        return CropGeometry(top, left, int(size), int(size))
    if mode == "resize":
        side = min(h, w)
        return CropGeometry((h - side) // 2, (w - side) // 2, side, int(size))
    raise ConfigError(f"crop={mode!r} is not one of {', '.join(CROPS)}")


@dataclass
class SafeGraspResult:
    """What :class:`SafeGraspPipeline` returns for one frame (module docstring for the statuses and flags).

    Maps are numpy: ``q_clean`` / ``q_protected`` S×S float32 (smoothed quality of the clean prediction and of the
    protected one, after zeroing), ``hand_mask`` H×W bool (frame resolution, as segmented), ``hand_mask_crop`` S×S
    bool (the mask on the network input, used for the patch and GLMBS; any-pixel downsampled), ``suppress_mask_crop``
    S×S bool (dilated, used for zeroing), ``suppress_mask`` H×W bool (the frame's hand mask dilated by the margin in
    frame pixels: the final hand check). Each is None when the pipeline stopped before computing it. ``timings`` in seconds per stage
    (:data:`STAGES`; absent = did not run).
    """

    status: str
    protection: str
    grasp: Grasp3D | None = None
    q_clean: np.ndarray | None = None
    q_protected: np.ndarray | None = None
    hand_mask: np.ndarray | None = None
    hand_mask_crop: np.ndarray | None = None
    suppress_mask_crop: np.ndarray | None = None
    suppress_mask: np.ndarray | None = None
    rho: float | None = None
    geometry: CropGeometry | None = None
    crop_intrinsics: Intrinsics | None = None
    frame_shape: tuple[int, int] | None = None
    candidates: list[dict[str, Any]] = field(default_factory=list)
    flags: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when a grasp was chosen (``status == 'ok'``)."""
        return self.status == "ok" and self.grasp is not None

    def fail(self, status: str) -> "SafeGraspResult":
        """Set a failure status and drop any grasp (fail closed)."""
        self.status = status
        self.grasp = None
        return self

    def to_json(self) -> dict[str, Any]:
        """A JSON-serialisable summary (no big arrays): status, grasp, ρ, flags, timings, mask sizes, geometry."""

        def _clean(v: Any) -> Any:
            if isinstance(v, dict):
                return {str(k): _clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [_clean(x) for x in v]
            if isinstance(v, np.ndarray):
                return _clean(v.tolist())
            if isinstance(v, np.generic):
                v = v.item()
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v

        out: dict[str, Any] = {
            "status": self.status,
            "ok": self.ok,
            "protection": self.protection,
            "grasp": None if self.grasp is None else self.grasp.to_dict(),
            "rho": self.rho,
            "frame_shape": None if self.frame_shape is None else list(self.frame_shape),
            "crop": None if self.geometry is None else self.geometry.to_dict(),
            "hand_px": None if self.hand_mask is None else int(np.count_nonzero(self.hand_mask)),
            "hand_px_crop": None if self.hand_mask_crop is None else int(np.count_nonzero(self.hand_mask_crop)),
            "q_clean_max": None if self.q_clean is None else float(np.max(self.q_clean)),
            "q_protected_max": None if self.q_protected is None else float(np.max(self.q_protected)),
            "candidates": self.candidates,
            "flags": self.flags,
            "timings": self.timings,
        }
        return _clean(out)


# ----------------------------------------------------------------------------------------------------- helpers


def validate_hand_mask(mask: Any, frame_shape: tuple[int, int]) -> np.ndarray:
    """A segmenter's output as a bool H×W mask, or ``DataError`` saying why it is garbage.

    Accepted: a numpy array of ``frame_shape`` that is bool, or numeric with only the values 0 and 1 (finite).
    Anything else (None, a list, wrong shape, NaN/inf, probabilities, labels other than 0/1) is rejected; the
    pipeline turns the error into ``'segmentation_failed: ...'`` (fail closed, never coerced).
    """
    if not isinstance(mask, np.ndarray):
        raise DataError(f"the segmenter returned {type(mask).__name__}, not a numpy H×W mask")
    if isinstance(mask, (np.ma.MaskedArray, np.matrix)):
        # a masked pixel is "unknown", not "no hand": never let it through as background
        raise DataError(f"the segmenter returned a {type(mask).__name__}; return a plain bool array (for a masked "
                        "array, decide what its masked pixels are, e.g. mask.filled(True))")
    if mask.shape != tuple(frame_shape):
        raise DataError(f"the segmenter returned a mask of shape {mask.shape}, the frame is {tuple(frame_shape)}")
    if mask.dtype == np.bool_:
        return np.ascontiguousarray(mask)
    if mask.dtype.kind not in "iuf":
        raise DataError(f"the segmenter returned a mask of dtype {mask.dtype}, expected bool")
    if mask.dtype.kind == "f" and not np.isfinite(mask).all():
        raise DataError(f"the segmenter returned a mask with {int(np.count_nonzero(~np.isfinite(mask)))} "
                        "NaN/inf values")
    binary = (mask == 0) | (mask == 1)
    if not binary.all():
        raise DataError("the segmenter returned a mask with values other than 0/1 (probabilities or labels?); "
                        "threshold it in the segmenter")
    return np.ascontiguousarray(mask == 1)


def _check_frame(rgb: Any, depth: Any) -> str | None:
    """None when rgb (uint8 H×W×3) and depth (real H×W) are usable together, else what is wrong."""
    if not isinstance(rgb, np.ndarray):
        return f"rgb is {type(rgb).__name__}, expected a uint8 H×W×3 numpy array"
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        return f"rgb has shape {rgb.shape}, expected H×W×3"
    if rgb.dtype != np.uint8:
        return f"rgb has dtype {rgb.dtype}, expected uint8"
    if not isinstance(depth, np.ndarray):
        return f"depth is {type(depth).__name__}, expected a float H×W numpy array in metres"
    if depth.ndim != 2:
        return f"depth has shape {depth.shape}, expected H×W"
    if depth.dtype.kind != "f":
        hint = " (raw z16? multiply by the depth scale)" if depth.dtype.kind in "iu" else ""
        return f"depth has dtype {depth.dtype}, expected floating-point metres{hint}"
    if depth.shape != rgb.shape[:2]:
        return (f"size mismatch: rgb {rgb.shape[1]}x{rgb.shape[0]} vs depth {depth.shape[1]}x{depth.shape[0]} "
                "(align the depth to the colour frame)")
    return None


def frame_margin_px(dilate_px: int, geo: "CropGeometry") -> int:
    """The suppression margin in FRAME pixels: ``dilate_px`` network pixels times the crop's scale, rounded up."""
    return int(math.ceil(dilate_px * geo.scale - 1e-9)) if dilate_px > 0 else 0


def _dilate_np(mask: np.ndarray, r: int) -> np.ndarray:
    """Square ``(2r+1)²`` dilation of a bool H×W mask (outside the image is not hand)."""
    if r <= 0 or not mask.any():
        return mask
    t = torch.from_numpy(np.ascontiguousarray(mask)).to(torch.float32)[None, None]
    return (F.max_pool2d(t, kernel_size=2 * r + 1, stride=1, padding=r)[0, 0] > 0.5).numpy()


def _dilate(mask: torch.Tensor, r: int) -> torch.Tensor:
    """Square dilation (``(2r+1)²`` max-pool, stride 1) of an N×1×H×W bool mask; outside the image is NOT hand
    (max-pool pads with −inf), unlike the reference's True-padding (spec §7 item 14)."""
    if r <= 0:
        return mask
    return F.max_pool2d(mask.to(torch.float32), kernel_size=2 * r + 1, stride=1, padding=r) > 0.5


def _model_info(model: nn.Module) -> tuple[str, int, int, float, Callable[[int], str | None] | None]:
    """(name, in_channels, input_size, width_scale_train, check_size) from ``model.config``."""
    cfg = getattr(model, "config", None)
    if cfg is None:
        raise ConfigError(
            f"SafeGraspPipeline: the model ({type(model).__name__}) has no .config; use a maqp.models network "
            "(maqp.weights.load_model / maqp.models.create_model)")
    try:
        return (str(cfg.name), int(cfg.in_channels), int(cfg.input_size), float(cfg.width_scale_train),
                getattr(cfg, "check_size", None))
    except AttributeError as e:
        raise ConfigError(f"SafeGraspPipeline: model.config lacks {e}") from None


# ----------------------------------------------------------------------------------------------------- pipeline


class SafeGraspPipeline:
    """Per-frame safe grasp detection: ``pipeline(rgb, depth, intrinsics) -> SafeGraspResult``.

    Args:
        model: a maqp grasp network (``model.config`` gives the input size and channels). It is frozen in place
            (``eval()``, ``requires_grad_(False)``) and moved to ``device``.
        segmenter: a :class:`maqp.safety.segmentation.HandSegmenter`, any object with ``segment(rgb, depth)``, or a
            callable ``(rgb, depth) -> bool H×W``. May be None only with ``protection='none'``.
        patch: the :class:`maqp.patch.PatchPair` (required for ``'maqp'`` and ``'patch'``), of side S.
        config: :class:`SafeGraspConfig`.
        device: where the network runs (default: the model's device).
        temporal: a :class:`maqp.safety.temporal.TemporalReuse` for a stream of consecutive frames (``'maqp'``
            only): GLMBS runs only when the hand mask changed past its thresholds, else the last adapted patch is
            revealed through the new mask (``flags['adapt']`` says ``'refresh: REASON'`` or ``'reused'``). None =
            adapt on every frame.
    """

    def __init__(self, model: nn.Module, segmenter: Any = None, patch: Any = None,
                 config: SafeGraspConfig | None = None, device: torch.device | str | None = None,
                 temporal: Any = None) -> None:
        from maqp.patch import PatchPair, check_patch_for_network, freeze

        self.config = cfg = config if config is not None else SafeGraspConfig()
        if not isinstance(cfg, SafeGraspConfig):
            raise ConfigError(f"SafeGraspPipeline: config must be a SafeGraspConfig, got {type(cfg).__name__}")
        self.arch, self.in_channels, model_size, wst, check_size = _model_info(model)
        if self.in_channels not in (1, 3, 4):
            raise ConfigError(f"SafeGraspPipeline: a {self.in_channels}-channel network has no defined input layout")
        self.size = int(cfg.input_size or model_size)
        if check_size is not None:
            err = check_size(self.size)
            if err is not None:
                raise ConfigError(f"SafeGraspPipeline: input size {self.size} is unusable for {self.arch}: {err}")
        if device is None:
            p = next(iter(model.parameters()), None)
            device = p.device if p is not None else torch.device("cpu")
        self.device = torch.device(device)
        self.model = freeze(model).to(self.device)
        if cfg.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.net: nn.Module = torch.compile(self.model) if cfg.compile else self.model  # type: ignore[assignment]
        self.uses_depth = self.in_channels in (1, 4)

        if segmenter is None and cfg.protection != "none":
            raise ConfigError(f"SafeGraspPipeline: protection={cfg.protection!r} needs a hand segmenter "
                              "(use protection='none' for the unprotected baseline)")
        if segmenter is not None and not (hasattr(segmenter, "segment") or callable(segmenter)):
            raise ConfigError(f"SafeGraspPipeline: segmenter must have segment(rgb, depth) or be callable, got "
                              f"{type(segmenter).__name__}")
        self.segmenter = segmenter

        self.patch = None
        self.modalities: str | None = None
        if cfg.protection in ("maqp", "patch"):
            if patch is None:
                raise ConfigError(f"SafeGraspPipeline: protection={cfg.protection!r} needs a patch pair (maqp.patch."
                                  "load_patch); use protection='zero' for hand zeroing alone")
            if not isinstance(patch, PatchPair):
                raise ConfigError(f"SafeGraspPipeline: patch must be a PatchPair, got {type(patch).__name__}")
            check_patch_for_network(patch, self.size, self.in_channels, source="patch")
            self.patch = patch.detach().to(self.device)
            self.modalities = cfg.glmbs.modalities or patch.modalities
        self.glmbs = GLMBS(self.net, dataclasses.replace(cfg.glmbs, modalities=self.modalities)) \
            if cfg.protection == "maqp" else None
        self.temporal = temporal if cfg.protection == "maqp" else None
        from maqp.grasp.metrics import width_decode_scale

        self.postprocess = dataclasses.replace(cfg.postprocess,
                                               width_scale=width_decode_scale(cfg.width_decode, wst))

    def __repr__(self) -> str:
        return (f"SafeGraspPipeline({self.arch}, S={self.size}, protection={self.config.protection!r}, "
                f"segmenter={type(self.segmenter).__name__}, device={self.device})")

    # ------------------------------------------------------------------------------------------------ plumbing
    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        ac = self.config.autocast
        if ac is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16 if ac == "bf16" else torch.float16)

    def _forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        with torch.inference_mode(), self._autocast():
            out = self.net(x)
        if isinstance(out, dict):
            out = (out["pos"], out["cos"], out["sin"], out["width"])
        return tuple(o.float() for o in out)

    def _segment(self, rgb: np.ndarray, depth: np.ndarray, key: str | int | None) -> tuple[Any, float | None]:
        """``(raw mask, the segmenter's confidence or None)``."""
        from maqp.safety.segmentation import HandSegmenter

        seg = self.segmenter
        if isinstance(seg, HandSegmenter) or hasattr(seg, "segment_result"):  # (a mask segmented ahead: stream)
            r = seg.segment_result(rgb, depth, key=key)
            return r.mask, r.confidence
        if hasattr(seg, "segment"):
            return seg.segment(rgb, depth), None
        return seg(rgb, depth), None

    # ------------------------------------------------------------------------------------------------ call
    def __call__(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics | None = None, *,
                 key: str | int | None = None) -> SafeGraspResult:
        """Process one frame (module docstring). ``key`` identifies the frame for look-up segmenters (``mask``
        folder backend: the file stem). Never raises for a bad frame or a failing segmenter: see ``status``."""
        t0 = time.perf_counter()
        res = SafeGraspResult(status="ok", protection=self.config.protection)
        try:
            self._run(res, rgb, depth, intrinsics, key)
        except Exception as e:  # fail closed on anything unexpected
            if self.config.raise_errors:
                raise
            logger.exception("safe-grasp pipeline failed on a frame")
            res.fail(f"pipeline_error: {type(e).__name__}: {e}")
        if res.status != "ok":
            res.grasp = None
        if self.temporal is not None and ("adapt" not in res.flags or res.status.startswith(
                ("invalid_network_output", "pipeline_error"))):
            self.temporal.reset()  # no protection on this frame: never carry an adaptation across the gap
        self._sync()
        res.timings["total"] = time.perf_counter() - t0
        return res

    def _run(self, res: SafeGraspResult, rgb: Any, depth: Any, intrinsics: Any, key: str | int | None) -> None:
        cfg = self.config
        T = res.timings
        flags = res.flags

        # -------------------------------------------------------------- validate
        t = time.perf_counter()
        err = _check_frame(rgb, depth)
        if err is not None:
            res.fail(f"invalid_frame: {err}")
            return
        h, w = depth.shape
        res.frame_shape = (int(h), int(w))
        from maqp.data.checks import MAX_DEPTH_M, MM_MEDIAN_M

        with np.errstate(over="ignore", invalid="ignore"):
            d = np.array(depth, dtype=np.float32, copy=True)
            bad = ~np.isfinite(d) | (d < 0) | (d > MAX_DEPTH_M)  # 1e30 is no reading, not a far one
        n_bad = int(np.count_nonzero(bad))
        if n_bad:
            d[bad] = 0.0
        flags["invalid_depth_px"] = n_bad
        valid = d > 0
        if self.uses_depth and not valid.any():
            res.fail("invalid_frame: no valid depth reading in the frame (all 0 / NaN / inf)")
            return
        if valid.any():
            v = d[valid]
            med = float(np.median(v[:: max(v.size // 20_000, 1)]))
            if med > MM_MEDIAN_M:
                res.fail(f"invalid_frame: median valid depth {med:.4g} m looks like millimetres; the pipeline takes "
                         "metres (multiply a z16 frame by its depth scale, e.g. 0.001)")
                return
        intr: Intrinsics | None = None
        if intrinsics is None:
            flags["no_intrinsics"] = True
        elif not isinstance(intrinsics, Intrinsics):
            flags["no_intrinsics"] = True
            flags["intrinsics_invalid"] = f"{type(intrinsics).__name__} is not an Intrinsics"
        elif (intrinsics.height, intrinsics.width) != (h, w):
            flags["no_intrinsics"] = True
            flags["intrinsics_mismatch"] = (f"intrinsics describe {intrinsics.width}x{intrinsics.height}, the frame "
                                            f"is {w}x{h}")
        else:
            intr = intrinsics
        try:
            geo = crop_geometry((h, w), self.size, cfg.crop)
        except DataError as e:
            res.fail(f"invalid_frame: {e} (or use crop='resize')")
            return
        res.geometry = geo
        if geo.side < geo.size:
            flags["upsampled"] = True
        if intr is not None:
            ci = intr.crop(geo.top, geo.left, geo.side, geo.side)
            res.crop_intrinsics = ci if geo.side == geo.size else ci.scale(geo.size / geo.side)
        T["validate"] = time.perf_counter() - t

        # -------------------------------------------------------------- segment
        hand = np.zeros((h, w), dtype=bool)
        if self.segmenter is not None:
            t = time.perf_counter()
            seg_error: str | None = None
            raw: Any = None
            conf: float | None = None
            try:
                raw, conf = self._segment(rgb, d, key)
            except Exception as e:  # SegmentationError, or anything a foreign segmenter raises
                seg_error = f"{type(e).__name__}: {e}" if not str(e).startswith(type(e).__name__) else str(e)
            dt = time.perf_counter() - t
            # a mask segmented ahead (maqp.safety.stream overlap) reports the segmentation's own duration
            dt = float(getattr(self.segmenter, "measured_s", None) or dt)
            T["segment"] = dt
            deadline = cfg.segmentation_deadline_s
            if seg_error is None and deadline is not None and dt > deadline:
                seg_error = "timeout"
                flags["segmentation_late_s"] = dt - deadline
            if seg_error is None:
                try:
                    hand = validate_hand_mask(raw, (h, w))
                except DataError as e:
                    seg_error = str(e)
            if conf is not None:
                flags["mask_confidence"] = float(conf)
            if (seg_error is None and conf is not None and cfg.protection != "none"
                    and float(conf) < cfg.min_mask_confidence):
                res.hand_mask = hand
                res.fail("low_mask_confidence")
                return
            if seg_error is not None:
                if cfg.protection != "none":
                    res.fail("segmentation_timeout" if seg_error == "timeout" else f"segmentation_failed: {seg_error}")
                    return
                flags["segmentation_error"] = seg_error  # the unprotected baseline does not depend on the mask
                hand = np.zeros((h, w), dtype=bool)
        res.hand_mask = hand

        # -------------------------------------------------------------- preprocess
        t = time.perf_counter()
        x, depth_crop_filled, dref, m_crop, m_sup = self._preprocess(rgb, d, hand, geo, res)
        if x is None:
            return
        self._sync()
        T["preprocess"] = time.perf_counter() - t
        hand_px = int(np.count_nonzero(hand))
        has_hand = bool(m_crop.any())  # the hand itself reaches the crop: patch + GLMBS
        near_crop = bool(m_sup.any())  # the hand or its margin reaches the crop: zeroing
        if self.segmenter is None:
            flags["no_segmenter"] = True
        elif hand_px == 0:
            flags["no_hand"] = True
        elif not has_hand:
            flags["hand_outside_crop"] = True
            if near_crop:
                flags["hand_margin_in_crop"] = True
        if cfg.protection != "none" and near_crop:
            frac = float(m_sup.float().mean())
            flags["hand_fraction_crop"] = frac
            if frac >= cfg.max_hand_fraction:
                res.fail("hand_covers_frame")
                return

        # -------------------------------------------------------------- clean forward
        protect = cfg.protection in ("maqp", "patch") and has_hand
        clean: tuple[torch.Tensor, ...] | None = None
        if cfg.clean_reference or not protect:
            t = time.perf_counter()
            clean = self._forward(x)
            self._sync()
            T["forward_clean"] = time.perf_counter() - t

        # -------------------------------------------------------------- protection
        prot = clean
        if protect:
            t = time.perf_counter()
            m_rev = _dilate(m_crop, cfg.reveal_dilate_px)
            tr = self.temporal
            why = None if tr is None else tr.refresh_reason(m_rev)
            reuse = tr is not None and why is None  # the hand barely moved: the last adaptation, one forward
            x_p = tr.reveal(x, m_rev) if reuse else self._insert(x, m_rev)
            self._sync()
            T["patch"] = time.perf_counter() - t
            if reuse:
                flags["adapt"] = "reused"
            elif cfg.protection == "maqp":
                assert self.glmbs is not None
                t = time.perf_counter()
                with self._autocast():
                    g = self.glmbs(x_p, m_rev, None, depth_ref=dref)
                self._sync()
                T["adapt"] = time.perf_counter() - t
                x_p = g.x_adv
                res.rho = float(g.rho[0]) if bool(g.rho_valid[0]) else None
                flags["rho_valid"] = bool(g.rho_valid[0])
                flags["glmbs_iterations"] = int(g.iterations)
                if tr is not None:
                    assert self.patch is not None
                    tr.store(g.x_adv, m_rev, *self.patch.as_input(self.in_channels, self.modalities))
                    flags["adapt"] = f"refresh: {why}"
            t = time.perf_counter()
            prot = self._forward(x_p)
            self._sync()
            T["forward"] = time.perf_counter() - t
        assert prot is not None
        if not all(bool(torch.isfinite(o).all()) for o in prot):
            res.fail("invalid_network_output: NaN/inf in the network's output maps")
            return

        # -------------------------------------------------------------- zeroing + post-processing
        t = time.perf_counter()
        zero = cfg.protection != "none" and near_crop
        pos_p = prot[0].masked_fill(m_sup, 0.0) if (zero and cfg.pre_zero) else prot[0]
        heads = [pos_p, prot[1], prot[2], prot[3]]
        if clean is not None:  # one batched post-processing call: [clean, protected]
            heads = [torch.cat([c, p]) for c, p in zip(clean, heads)]
        q, ang, wid = post_process(*heads, self.postprocess)  # each K×S×S, the protected maps last
        sup_np = m_sup[0, 0].cpu().numpy()
        q_prot = q[-1]
        if zero and cfg.post_zero:
            q_prot = np.where(sup_np, np.float32(0.0), q_prot)
        res.q_clean, res.q_protected = (q[0] if clean is not None else None), q_prot
        res.hand_mask_crop = m_crop[0, 0].cpu().numpy()
        res.suppress_mask_crop = sup_np
        # angle and width from the PROTECTED prediction (spec §7 item 13)
        guard = cfg.protection != "none" and hand_px > 0  # the final frame-resolution hand check applies
        # with the check on, rejected candidates must not use up num_grasps: ask for every peak
        found = detect_grasps(q_prot, ang[-1], wid[-1], min_distance=cfg.min_distance,
                              threshold=float(cfg.grasp_threshold), num_peaks=np.inf if guard else cfg.num_grasps)
        near = hand if (cfg.clearance_m is not None and guard) else None
        self._choose(res, found, d, depth_crop_filled, geo, intr, res.suppress_mask if hand_px else None,
                     near, guard)
        T["postprocess"] = time.perf_counter() - t

    # ------------------------------------------------------------------------------------------------ stages
    def _preprocess(self, rgb: np.ndarray, d: np.ndarray, hand: np.ndarray, geo: CropGeometry,
                    res: SafeGraspResult) -> tuple[Any, Any, Any, Any, Any]:
        """Crop, fill and normalise: ``(x 1×C×S×S, filled depth crop side×side metres | None, depth_ref 1×1×S×S,
        hand mask 1×1×S×S bool, dilated mask 1×1×S×S bool)``; x None after ``res.fail``."""
        from maqp.data.inpaint import inpaint_missing
        from maqp.data.pipeline import normalise_depth, normalise_rgb, resize_image
        from maqp.safety.segmentation import resize_mask_any, resize_nearest

        cfg = self.config
        s, side, top, left = geo.size, geo.side, geo.top, geo.left
        r = cfg.dilate_px
        rgb_c = rgb[top:top + side, left:left + side]
        d_c = d[top:top + side, left:left + side]
        holes = d_c <= 0
        n_holes = int(np.count_nonzero(holes))
        res.flags["depth_holes_crop"] = n_holes
        filled: np.ndarray | None = None
        if self.uses_depth and n_holes == holes.size:
            res.fail("invalid_frame: no valid depth reading inside the network's crop")
            return None, None, None, None, None
        if cfg.inpaint_depth and n_holes and n_holes < holes.size:
            filled = inpaint_missing(d_c, holes).astype(np.float32)
            res.flags["depth_inpainted"] = True
        depth_use = filled if filled is not None else d_c
        if side != s:
            rgb_s = resize_image(np.ascontiguousarray(rgb_c), s)
            depth_s = resize_image(np.ascontiguousarray(depth_use), s)
            holes_s = resize_nearest(holes, (s, s)) if filled is None else None
        else:
            rgb_s, depth_s = rgb_c, depth_use
            holes_s = holes if filled is None else None
        chans: list[np.ndarray] = []
        if self.uses_depth:
            chans.append(normalise_depth(depth_s)[None])
        if self.in_channels in (3, 4):
            chans.append(normalise_rgb(np.ascontiguousarray(rgb_s), cfg.rgb_norm))
        x = torch.from_numpy(np.concatenate(chans, 0)[None]).to(self.device)
        if cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        dref_np = depth_s.astype(np.float32, copy=True)
        if holes_s is not None:  # no fill: the holes carry no measured depth for ε'(d)
            dref_np[holes_s] = np.nan
        dref = torch.from_numpy(dref_np)[None, None].to(self.device)

        # hand masks: the frame's, dilated by the margin in frame pixels (the final check), and on the network
        # input undilated (patch, GLMBS) and dilated (zeroing). Downsampling is any-pixel (conservative), and the
        # dilation runs on the frame, so hand pixels just outside the crop count too.
        sup_frame = _dilate_np(hand, frame_margin_px(r, geo))
        hand_win = hand[top:top + side, left:left + side]
        sup_win = sup_frame[top:top + side, left:left + side]
        if side == s:
            m_np, sup_np = hand_win, sup_win
        else:
            m_np = resize_mask_any(hand_win, (s, s))
            sup_np = resize_mask_any(sup_win, (s, s)) | _dilate_np(m_np, r)
        res.suppress_mask = sup_frame
        m = torch.from_numpy(np.ascontiguousarray(m_np))[None, None]
        sup = torch.from_numpy(np.ascontiguousarray(sup_np))[None, None]
        return x, filled, dref, m.to(self.device), sup.to(self.device)

    def _insert(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        from maqp.patch import insert_patch_through_mask

        assert self.patch is not None
        return insert_patch_through_mask(x, self.patch, m, modalities=self.modalities).detach()

    def _choose(self, res: SafeGraspResult, found: Any, d: np.ndarray, filled: np.ndarray | None,
                geo: CropGeometry, intr: Intrinsics | None, sup_frame: np.ndarray | None,
                near: np.ndarray | None = None, guard: bool = False) -> None:
        """Pick the first candidate peak (best first) that passes, in order: the frame-resolution hand check
        (``guard``: centre — or rectangle — off ``sup_frame``, the frame's hand mask dilated by the margin), the
        depth range and (with ``near`` = the frame's hand mask and ``clearance_m``) the 3-D clearance. At most
        ``num_grasps`` candidates that pass the hand check are considered. Sets ``res.grasp`` or a failure status.
        Without ``guard`` (``protection='none'``) ``flags['grasp_on_hand']`` records whether the grasp touches the
        dilated hand."""
        cfg = self.config
        lo, hi = cfg.depth_range_m
        h, w = d.shape
        k = len(found)
        if k == 0:
            res.fail("no_grasp")
            return
        fr, fc = geo.to_frame(found.centers[:, 0], found.centers[:, 1])
        fr = np.clip(np.rint(fr).astype(np.int64), 0, h - 1)
        fc = np.clip(np.rint(fc).astype(np.int64), 0, w - 1)
        widths = np.asarray(found.lengths, np.float64) * geo.scale
        on_hand = np.zeros(k, dtype=bool) if sup_frame is None else sup_frame[fr, fc]
        hand_dist: np.ndarray | None = None
        if near is not None:
            if intr is None:
                res.fail("no_intrinsics_for_clearance: clearance_m needs the camera intrinsics of the frame")
                return
            from maqp.data.camera import distance_to_mask_m

            hand_dist = distance_to_mask_m(np.stack([fr, fc], 1), near, d, intr)
        reasons: list[str] = []
        n_on_hand = considered = 0
        for i in range(k):
            cr, cc = int(found.centers[i, 0]), int(found.centers[i, 1])
            if guard:
                why = None
                if on_hand[i]:
                    why = "on_hand"
                elif cfg.hand_check == "rectangle" and sup_frame is not None and _rect_touches(
                        sup_frame, fr[i], fc[i], float(found.angles[i]), widths[i]):
                    why = "rectangle_on_hand"
                if why is not None:
                    n_on_hand += 1
                    reasons.append(why)
                    if n_on_hand <= _MAX_RECORDED_REJECTIONS:
                        res.candidates.append({"crop_row": cr, "crop_col": cc, "quality": float(found.quality[i]),
                                               "rejected": why})
                    continue
                if considered >= cfg.num_grasps:
                    break
            considered += 1
            z = float(d[fr[i], fc[i]])
            src = "measured"
            if not z > 0:
                z, src = float("nan"), "none"
                if filled is not None:
                    z = float(filled[min(max(fr[i] - geo.top, 0), geo.side - 1),
                                     min(max(fc[i] - geo.left, 0), geo.side - 1)])
                    src = "inpainted"
            cand = {"crop_row": cr, "crop_col": cc, "quality": float(found.quality[i]),
                    "depth_m": z if math.isfinite(z) else None, "depth_source": src}
            if hand_dist is not None:
                cand["hand_distance_m"] = float(hand_dist[i])
            if not math.isfinite(z) or src == "none":
                cand["rejected"] = "no_depth"
            elif not (lo < z < hi):
                cand["rejected"] = "out_of_depth_range"
            elif hand_dist is not None and hand_dist[i] < float(cfg.clearance_m):  # type: ignore[arg-type]
                cand["rejected"] = "near_hand"
            res.candidates.append(cand)
            if "rejected" in cand:
                reasons.append(cand["rejected"])
                continue
            width_px = float(widths[i])
            point = width_m = None
            if intr is not None:
                point = intr.deproject(np.array([fr[i]]), np.array([fc[i]]), np.array([z]))[0]
                width_m = width_px * z / float(intr.fx)
            if not guard:
                res.flags["grasp_on_hand"] = bool(on_hand[i])
            res.grasp = Grasp3D(row=int(fr[i]), col=int(fc[i]), crop_row=cr, crop_col=cc,
                                angle=float(found.angles[i]), width_px=width_px, jaw_px=width_px / 2.0,
                                quality=float(found.quality[i]), depth_m=z, depth_source=src, point_m=point,
                                width_m=width_m)
            res.status = "ok"
            if n_on_hand:
                res.flags["rejected_on_hand"] = n_on_hand
            return
        if n_on_hand:
            res.flags["rejected_on_hand"] = n_on_hand
        if "near_hand" in reasons:
            res.fail("grasp_near_hand")
        elif "out_of_depth_range" in reasons:
            res.fail("grasp_out_of_depth_range")
        elif "no_depth" in reasons:
            res.fail("grasp_no_depth")
        else:
            res.fail("grasp_on_hand")


#: candidate records kept for grasps rejected by the hand check (their count is ``flags['rejected_on_hand']``)
_MAX_RECORDED_REJECTIONS = 16


def _rect_touches(mask: np.ndarray, row: int, col: int, angle: float, width_px: float) -> bool:
    """Whether the gripper rectangle (opening ``width_px`` along ``angle``, jaw ``width_px / 2``) centred at
    (row, col) covers any True pixel of the H×W ``mask`` (frame coordinates; the polygon is rasterised)."""
    from skimage.draw import polygon

    rect = grasps_to_rects(np.array([[row, col]], dtype=np.float64), np.array([angle]), np.array([width_px]),
                           np.array([width_px / 2.0]))[0]
    rr, cc = polygon(rect[:, 0], rect[:, 1], shape=mask.shape)
    if mask[int(row), int(col)]:
        return True
    return bool(rr.size and mask[rr, cc].any())
