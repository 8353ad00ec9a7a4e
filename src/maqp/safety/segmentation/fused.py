"""The fused hand segmenter (registry names ``fused`` and ``default``): seeds grown to the full hand + forearm.

One frame goes through (at a working resolution of at most ``work_max_side`` px, the mask is then resized to the
frame by the shared, any-pixel post-processing):

1. **Seeds.** Hand landmarks from MediaPipe Hands when ``mediapipe`` can be imported (``landmarks='auto'``), drawn
   as the filled hand shape of :func:`~maqp.safety.segmentation.landmarks.landmarks_to_mask`, plus a thin
   "skeleton" of the same landmarks that is certainly hand. Landmarks may lie outside the image (a hand entering
   from the border): drawing clips them. Without MediaPipe (or with ``landmarks='off'``) the seeds are the
   skin-coloured blobs of a published rule (Chai & Ngan YCrCb, :func:`~maqp.safety.segmentation.classical.skin_mask`)
   — the **recall-first fallback**, see below. ``detector_passes`` (default ``full+pad``) also runs the detector on
   a zero-padded copy (a hand cut by the border then lies inside the image); duplicate hands are merged.
2. **Depth gate** (when a depth map is given and at least ``min_valid_depth`` of it is valid): the support plane is
   fitted by RANSAC (:func:`~maqp.safety.segmentation.classical.fit_table_plane`); a pixel can be hand only when it
   is more than ``depth_margin_m`` above the plane **and** its above-plane component enters from the image border
   (a hand reaches in from outside; an object stands on the table) **or** holds a seed (a landmark skeleton or a
   skin blob: recall first, so a hand whose arm is hidden is kept; a skin-coloured object standing on the table is
   then kept too). Pixels without a depth reading count as "above" (a hole is never proof of "no hand"). With
   depth, every above-plane component entering from the border is also a seed (whatever its colour: gloves,
   sleeves), and the one attached to a detected hand is added whole (the arm). The drawn landmark shapes are kept
   even where the depth says "table" (a flat hand is thinner than a finger's margin above the table).
3. **Growing.** OpenCV's GrabCut fits a per-frame colour model (two Gaussian mixtures) from the seeds and labels
   the pixels within ``grow_radius`` hand scales of a seed; sure-hand = the skeleton (and, in the fallback, the
   cores of the skin blobs), probably-hand = the drawn hand shape / skin blob / previous mask, probably-background =
   the rest of the search band, background = outside the band and everything the depth gate excludes. Without
   depth, the drawn shape and the band stop ``forearm_length`` (0.3) hand scales beyond the wrist (colour alone
   cannot follow a forearm reliably under sleeves and next to skin-coloured tables).
4. **Temporal tracking** (``tracking=True``): the previous mask (dilated) is a probably-hand prior of the next
   frame; when the seeds vanish for up to ``hold_frames`` frames the previous mask is kept as it was (held).
   :meth:`reset` forgets it (between unrelated images).
5. **The recall/precision knob** ``recall_bias`` in ``[0, 1]`` (default 0.75, recall first): the grown mask is
   united with the seed shapes when ``recall_bias >= 0.5`` and dilated by ``recall_bias × max_dilate_fraction`` of
   the hand scale; 0 gives GrabCut's own cut, 1 the widest mask.

**Confidence** (:meth:`HandSegmenter.segment_result`), in ``[0, 1]``: the product of

* the detector's score: MediaPipe's mean handedness score over the hands it found; without landmarks
  ``depth_confidence`` (0.9) when the depth gate ran (a geometric test), else ``fallback_confidence`` (0.5: a
  colour rule cannot tell a hand from a face or a wooden table); 1 for an empty mask (nothing seeded);
* with depth, doubt about what was left out: ``1 - min(1, doubtful_area / doubt_area_fraction)``, the doubtful
  area being the above-plane components entering from the border that lie away from the mask;
* the colour separation of the mask from a ring around it: ``min_separation_confidence + (1 - that) · (1 - BC)``
  (BC = Bhattacharyya coefficient of the two colour histograms).

A held mask decays by ``hold_decay`` per held frame. Known limit (``results/segmentation``): on RGB-only frames
nothing reveals a hand the detector did not find, so a miss does not lower the confidence.

Fallback without MediaPipe (documented, recall first): skin blobs (after a small opening) that are at least
``min_blob_fraction`` of the image, each grown by GrabCut and kept whole; with depth, the above-plane border
components are added whatever their colour. It cannot see a hand in a grayscale image without depth, and a face or a
skin-coloured surface is marked as hand (false positives are the price of recall).

Dependencies: ``opencv-python-headless`` (the ``segmentation`` extra; GrabCut). Without OpenCV the growing step is
replaced by the seed shapes themselves (``grow='auto'`` → ``'none'``) and a warning is logged once per instance.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from maqp.safety.segmentation.base import (
    HandSegmenter,
    SegmentationConfigError,
    SegmentationDependencyError,
    SegmentationError,
    SegmentationPostprocess,
    dilate_disk,
    fill_holes,
    open_disk,
    resize_nearest,
)
from maqp.safety.segmentation.classical import SKIN_RULES, depth_foreground, fit_table_plane, skin_mask
from maqp.safety.segmentation.landmarks import HandShapeConfig, landmarks_to_mask

__all__ = ["FusedConfig", "FusedSegmenter", "border_components", "LANDMARK_MODES", "GROW_MODES"]

logger = logging.getLogger(__name__)

LANDMARK_MODES = ("auto", "mediapipe", "off")
GROW_MODES = ("auto", "grabcut", "none")
UNSEEDED = ("none", "border", "all")
DETECTOR_PASSES = ("full", "flip", "pad")

#: thin landmark "skeleton": certainly hand when the landmarks are right.
SKELETON = HandShapeConfig(finger_radius=0.04, thumb_radius=0.05, palm_edge_radius=0.03, wrist_length=0.0,
                           wrist_radius=0.0)


@dataclass(frozen=True)
class FusedConfig:
    """Options of the fused segmenter (module doc).

    Attributes:
        recall_bias: THE recall/precision knob in ``[0, 1]``; higher = more recall (default 0.75).
        landmarks: ``'auto'`` (MediaPipe if importable, else the fallback), ``'mediapipe'`` (required; raises
            SegmentationDependencyError without it) or ``'off'`` (always the fallback).
        max_num_hands, min_detection_confidence, model_complexity: MediaPipe Hands options.
        shape: the drawn hand shape of the landmarks (probably-hand region).
        skin_rule: colour rule of the fallback seeds and of the doubt measure (``classical.SKIN_RULES``).
        unseeded_skin: with landmarks, which skin blobs that no landmark explains are seeds too: ``'none'``,
            ``'border'`` (those entering from the image border, e.g. a hand the detector missed) or ``'all'``.
        grow: ``'grabcut'`` (needs OpenCV), ``'none'`` (the seed shapes), ``'auto'`` (GrabCut if importable).
        grabcut_iterations: GrabCut iterations.
        grow_radius: the search band around the seeds, in hand scales (wrist -> middle-MCP distance; in the
            fallback, ``sqrt(blob area) / 2``).
        max_dilate_fraction: the final dilation at ``recall_bias = 1``, in hand scales.
        work_max_side: longer side of the working image (px).
        open_fraction: opening radius of the skin map, fraction of the working image's longer side.
        min_blob_fraction: skin / above-plane blobs smaller than this fraction of the working image are ignored.
        use_depth, depth_margin_m, min_valid_depth, ransac_*: the depth gate (module doc).
        tracking, hold_frames, hold_decay, prior_dilate_fraction: temporal tracking (module doc).
        fallback_confidence, depth_confidence, doubt_area_fraction, min_separation_confidence: the confidence.
    """

    recall_bias: float = 0.75
    landmarks: str = "auto"
    max_num_hands: int = 4
    min_detection_confidence: float = 0.3
    model_complexity: int = 0
    detector_passes: tuple[str, ...] = ("full", "pad")
    shape: HandShapeConfig = HandShapeConfig()
    skin_rule: str = "ycrcb"
    unseeded_skin: str = "none"
    max_unseeded_fraction: float = 0.1
    grow: str = "auto"
    grabcut_iterations: int = 3
    grow_radius: float = 0.6
    forearm_length: float = 0.3
    max_dilate_fraction: float = 0.12
    work_max_side: int = 320
    open_fraction: float = 0.006
    min_blob_fraction: float = 0.002
    use_depth: bool = True
    depth_margin_m: float = 0.015
    min_valid_depth: float = 0.05
    ransac_iterations: int = 64
    ransac_samples: int = 4000
    ransac_inlier_m: float = 0.008
    seed: int = 0
    tracking: bool = True
    hold_frames: int = 3
    hold_decay: float = 0.8
    prior_dilate_fraction: float = 0.02
    fallback_confidence: float = 0.5
    depth_confidence: float = 0.9
    doubt_area_fraction: float = 0.05
    min_separation_confidence: float = 0.5

    def __post_init__(self) -> None:
        if not (0.0 <= float(self.recall_bias) <= 1.0):
            raise SegmentationConfigError(f"fused: recall_bias must lie in [0, 1], got {self.recall_bias}")
        if self.landmarks not in LANDMARK_MODES:
            raise SegmentationConfigError(f"fused: landmarks must be one of {LANDMARK_MODES}, got {self.landmarks!r}")
        if self.grow not in GROW_MODES:
            raise SegmentationConfigError(f"fused: grow must be one of {GROW_MODES}, got {self.grow!r}")
        if self.unseeded_skin not in UNSEEDED:
            raise SegmentationConfigError(f"fused: unseeded_skin must be one of {UNSEEDED}, got {self.unseeded_skin!r}")
        passes = tuple(self.detector_passes.split("+")) if isinstance(self.detector_passes, str) \
            else tuple(self.detector_passes)  # "full+flip" or ("full", "flip")
        if not passes or any(p not in DETECTOR_PASSES for p in passes):
            raise SegmentationConfigError(f"fused: detector_passes must be a non-empty tuple of {DETECTOR_PASSES}, "
                                          f"got {self.detector_passes!r}")
        object.__setattr__(self, "detector_passes", passes)
        if self.skin_rule not in SKIN_RULES:
            raise SegmentationConfigError(f"fused: skin_rule must be one of {SKIN_RULES}, got {self.skin_rule!r}")
        if self.work_max_side < 32:
            raise SegmentationConfigError(f"fused: work_max_side must be >= 32, got {self.work_max_side}")
        if self.hold_frames < 0 or self.grabcut_iterations < 1 or self.max_num_hands < 1:
            raise SegmentationConfigError("fused: hold_frames >= 0, grabcut_iterations >= 1, max_num_hands >= 1")
        for name in ("fallback_confidence", "depth_confidence", "min_separation_confidence", "hold_decay",
                     "min_detection_confidence", "min_valid_depth"):
            v = float(getattr(self, name))
            if not (0.0 <= v <= 1.0):
                raise SegmentationConfigError(f"fused: {name} must lie in [0, 1], got {v}")
        if not float(self.forearm_length) >= 0:  # inf allowed: no limit
            raise SegmentationConfigError(f"fused: forearm_length must be >= 0, got {self.forearm_length}")
        for name in ("grow_radius", "max_dilate_fraction", "open_fraction", "min_blob_fraction", "depth_margin_m",
                     "doubt_area_fraction", "prior_dilate_fraction", "max_unseeded_fraction"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0:
                raise SegmentationConfigError(f"fused: {name} must be finite and >= 0, got {v}")
        if self.doubt_area_fraction <= 0:
            raise SegmentationConfigError("fused: doubt_area_fraction must be > 0")


def border_components(mask: np.ndarray) -> np.ndarray:
    """The 8-connected components of a ``bool`` H×W mask that touch the image border (a hand enters from outside)."""
    if not mask.any():
        return mask
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
    keep = np.zeros(n + 1, dtype=bool)
    keep[edge] = True
    keep[0] = False
    return keep[labels]


def _components_touching(mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Components of ``mask`` (8-connected) that contain at least one ``seeds`` pixel."""
    if not mask.any() or not seeds.any():
        return np.zeros_like(mask)
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    keep = np.zeros(n + 1, dtype=bool)
    keep[np.unique(labels[seeds & mask])] = True
    keep[0] = False
    return keep[labels]


def _blobs(mask: np.ndarray, min_area: int) -> tuple[np.ndarray, int]:
    labels, n = ndimage.label(mask, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return labels, 0
    areas = np.bincount(labels.ravel(), minlength=n + 1)
    small = areas < max(min_area, 1)
    small[0] = True
    labels[small[labels]] = 0
    return labels, n


def _hist_separation(rgb: np.ndarray, inside: np.ndarray, ring: np.ndarray, bins: int = 8) -> float | None:
    """``1 - Bhattacharyya coefficient`` of the colour histograms of two regions (None if either is tiny)."""
    if int(inside.sum()) < 20 or int(ring.sum()) < 20:
        return None
    q = (rgb.astype(np.int32) * bins) // 256
    code = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
    h1 = np.bincount(code[inside], minlength=bins ** 3).astype(np.float64)
    h2 = np.bincount(code[ring], minlength=bins ** 3).astype(np.float64)
    bc = float(np.sum(np.sqrt(h1 / h1.sum() * h2 / h2.sum())))
    return float(np.clip(1.0 - bc, 0.0, 1.0))


class FusedSegmenter(HandSegmenter):
    """Landmark seeds + per-frame colour model + depth gate + temporal prior (module doc). Registry ``fused`` /
    ``default``.

    Args:
        config: :class:`FusedConfig`; keyword overrides (``recall_bias=0.5``, ...) replace its fields.
        postprocess: shared post-processing (default: hole filling).
        landmark_fn: optional ``rgb -> (landmarks (K, 21, 2) (row, col) px, scores (K,))`` used instead of
            MediaPipe (another hand-landmark detector, or tests).
    Not thread-safe (one MediaPipe graph and one tracking state per instance).
    """

    name = "fused"
    uses_depth = True

    def __init__(self, config: FusedConfig | None = None, postprocess: SegmentationPostprocess | None = None,
                 landmark_fn: Any = None, **overrides: Any) -> None:
        super().__init__(postprocess)
        if landmark_fn is not None and not callable(landmark_fn):
            raise SegmentationConfigError(f"fused: landmark_fn must be callable, got {type(landmark_fn).__name__}")
        base = config if config is not None else FusedConfig()
        if overrides:
            unknown = set(overrides) - {f.name for f in dataclasses.fields(FusedConfig)}
            if unknown:
                raise SegmentationConfigError(f"fused: unknown option(s) {sorted(unknown)}")
            if isinstance(overrides.get("shape"), dict):
                overrides["shape"] = HandShapeConfig(**overrides["shape"])
            base = dataclasses.replace(base, **overrides)
        self.config = cfg = base
        self._mp: Any = None
        self._landmark_fn = landmark_fn
        self.landmark_source = "none"
        if landmark_fn is not None:
            self.landmark_source = "landmark_fn"
        elif cfg.landmarks != "off":
            try:
                from maqp.safety.segmentation.mediapipe_backend import MediapipeSegmenter

                self._mp = MediapipeSegmenter(max_num_hands=cfg.max_num_hands,
                                              min_detection_confidence=cfg.min_detection_confidence,
                                              model_complexity=cfg.model_complexity, static_image_mode=True)
                self.landmark_source = "mediapipe"
            except SegmentationDependencyError:
                if cfg.landmarks == "mediapipe":
                    raise
                logger.info("fused: mediapipe is not importable; using the recall-first colour/depth fallback")
        self._cv2: Any = None
        if cfg.grow in ("auto", "grabcut"):
            try:
                import cv2  # noqa: PLC0415  (optional dependency)

                self._cv2 = cv2
            except Exception as e:
                if cfg.grow == "grabcut":
                    raise SegmentationDependencyError(
                        f"fused: grow='grabcut' needs OpenCV ({type(e).__name__}: {e}); pip install "
                        "'maqp[segmentation]' (opencv-python-headless)") from e
                logger.warning("fused: OpenCV is not importable; masks are the seed shapes, not grown (pip install "
                               "'maqp[segmentation]')")
        self._prev: np.ndarray | None = None  # previous working-resolution mask
        self._prev_conf = 1.0
        self._missed = 0

    # ------------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        self._prev, self._prev_conf, self._missed = None, 1.0, 0

    def close(self) -> None:
        mp, self._mp = self._mp, None
        if mp is not None:
            mp.close()

    # ------------------------------------------------------------------------------------------------ steps
    def _landmarks(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Landmarks ``(K, 21, 2)`` (row, col) in frame pixels and scores ``(K,)`` over all ``detector_passes``;
        a hand found by several passes (palm centres closer than half a hand scale) is kept once (first pass)."""
        if self._landmark_fn is not None:
            lm, sc = self._landmark_fn(rgb)
            lm = np.asarray(lm, dtype=np.float64).reshape(-1, 21, 2)
            sc = np.asarray(sc, dtype=np.float64).reshape(-1)
            if len(sc) != len(lm) or not np.isfinite(lm).all() or not np.isfinite(sc).all():
                raise SegmentationError(f"fused: landmark_fn returned {len(lm)} hands, {len(sc)} scores, or NaN")
            return lm, np.clip(sc, 0.0, 1.0)
        if self._mp is None:
            return np.zeros((0, 21, 2)), np.zeros(0)
        H, W = rgb.shape[:2]
        found: list[np.ndarray] = []
        scores: list[float] = []
        for p in self.config.detector_passes:
            if p == "full":
                lm, sc = self._mp.detect(rgb)
            elif p == "flip":
                lm, sc = self._mp.detect(np.ascontiguousarray(rgb[:, ::-1]))
                lm = lm.copy()
                lm[..., 1] = (W - 1) - lm[..., 1]
            else:  # "pad": a hand cut by the border sits inside the padded image
                pad = int(round(0.25 * max(H, W)))
                big = np.pad(rgb, ((pad, pad), (pad, pad), (0, 0)), mode="constant")
                lm, sc = self._mp.detect(big)
                lm = lm - pad
            for k in range(len(lm)):
                c = lm[k][[0, 5, 9, 13, 17]].mean(axis=0)
                s = max(float(np.hypot(*(lm[k][0] - lm[k][9]))), 1.0)
                if any(float(np.hypot(*(c - f[[0, 5, 9, 13, 17]].mean(axis=0)))) < 0.5 * s for f in found):
                    continue
                found.append(lm[k])
                scores.append(float(sc[k]))
        if not found:
            return np.zeros((0, 21, 2)), np.zeros(0)
        return np.stack(found), np.asarray(scores)

    def _depth_gate(self, depth: np.ndarray | None, shape: tuple[int, int]
                    ) -> tuple[np.ndarray | None, np.ndarray | None, dict[str, Any]]:
        """``(labels, border_ok, info)``: the 8-connected components of the above-plane map (int32 h×w, 0 = on or
        below the plane) and which labels enter from the image border with at least one measured reading; Nones
        when the depth gate does not run (no depth, too little valid depth, no plane)."""
        cfg = self.config
        if depth is None or not cfg.use_depth:
            return None, None, {"depth": "none"}
        d = resize_nearest(depth, shape)
        valid = np.isfinite(d) & (d > 0)
        frac = float(valid.mean())
        if frac < cfg.min_valid_depth:
            return None, None, {"depth": "too_few_valid", "valid_depth_fraction": frac}
        d0 = np.where(valid, d, 0.0).astype(np.float32)
        plane = fit_table_plane(d0, cfg.ransac_iterations, cfg.ransac_samples, cfg.ransac_inlier_m, cfg.seed)
        if plane is None:
            return None, None, {"depth": "no_plane", "valid_depth_fraction": frac}
        above = depth_foreground(d0, plane, cfg.depth_margin_m, unknown_is_foreground=True)
        labels, n = ndimage.label(above, structure=np.ones((3, 3), dtype=bool))
        edge = np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])
        border = np.zeros(n + 1, dtype=bool)
        border[edge] = True
        measured = np.zeros(n + 1, dtype=bool)  # a component made only of holes is no evidence of a hand
        measured[np.unique(labels[valid & above])] = True
        border &= measured
        border[0] = False
        return labels, border, {"depth": "plane", "valid_depth_fraction": frac}

    def _grow(self, small: np.ndarray, sure: np.ndarray, probable: np.ndarray, band: np.ndarray) -> np.ndarray:
        """GrabCut from the seeds inside ``band``; falls back to ``probable`` when it cannot run."""
        cv2 = self._cv2
        if cv2 is None or not probable.any():
            return probable | sure
        gc = np.full(small.shape[:2], cv2.GC_BGD, dtype=np.uint8)
        gc[band] = cv2.GC_PR_BGD
        gc[probable] = cv2.GC_PR_FGD
        gc[sure] = cv2.GC_FGD
        fg_like = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
        if int(fg_like.sum()) < 10 or int((~fg_like).sum()) < 10:
            return probable | sure
        rows = np.flatnonzero(band.any(axis=1))
        cols = np.flatnonzero(band.any(axis=0))
        r0, r1 = max(int(rows[0]) - 2, 0), min(int(rows[-1]) + 3, gc.shape[0])
        c0, c1 = max(int(cols[0]) - 2, 0), min(int(cols[-1]) + 3, gc.shape[1])
        sub = np.ascontiguousarray(gc[r0:r1, c0:c1])
        img = np.ascontiguousarray(small[r0:r1, c0:c1, ::-1])  # BGR
        if int(((sub == cv2.GC_BGD) | (sub == cv2.GC_PR_BGD)).sum()) < 10:
            return probable | sure
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        cv2.setRNGSeed(int(self.config.seed))
        try:
            cv2.grabCut(img, sub, None, bgd, fgd, int(self.config.grabcut_iterations), cv2.GC_INIT_WITH_MASK)
        except cv2.error:  # degenerate colour statistics (e.g. a flat image): keep the seed shapes
            return probable | sure
        out = np.zeros(small.shape[:2], dtype=bool)
        out[r0:r1, c0:c1] = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
        return out | sure

    @staticmethod
    def _beyond_wrist(lm: np.ndarray, shape: tuple[int, int], length: float) -> np.ndarray:
        """Pixels more than ``length`` px beyond the wrist along the hand's axis (middle MCP -> wrist)."""
        axis = lm[0] - lm[9]
        n = float(np.hypot(axis[0], axis[1]))
        if n < 1e-9:
            return np.zeros(shape, dtype=bool)
        a = axis / n
        rr = np.arange(shape[0], dtype=np.float64)[:, None] - lm[0][0]
        cc = np.arange(shape[1], dtype=np.float64)[None, :] - lm[0][1]
        return rr * a[0] + cc * a[1] > length

    # ------------------------------------------------------------------------------------------------ predict
    def _predict(self, rgb: np.ndarray, depth: np.ndarray | None, key: str | int | None) -> np.ndarray:
        return self._predict_with_confidence(rgb, depth, key)[0]

    def _predict_with_confidence(self, rgb: np.ndarray, depth: np.ndarray | None, key: str | int | None
                                 ) -> tuple[np.ndarray, float, dict[str, Any]]:
        cfg = self.config
        H, W = rgb.shape[:2]
        scale = min(1.0, cfg.work_max_side / max(H, W))
        shape = (max(1, int(round(H * scale))), max(1, int(round(W * scale))))
        small = resize_nearest(rgb, shape)
        side = max(shape)
        info: dict[str, Any] = {"landmarks": self.landmark_source}
        eight = np.ones((3, 3), dtype=bool)

        labels, border_ok, dinfo = self._depth_gate(depth, shape)
        info.update(dinfo)
        gated = labels is not None
        skin = skin_mask(small, cfg.skin_rule)
        r_open = cfg.open_fraction * side
        if r_open >= 1.0:
            skin = open_disk(skin, r_open)
        if gated:
            skin &= labels > 0
        min_blob = int(np.ceil(cfg.min_blob_fraction * shape[0] * shape[1]))

        # ---- seeds: landmarks (drawing clips landmarks outside the image)
        lms, scores = self._landmarks(rgb)
        if len(lms):
            lms = lms * np.array([shape[0] / H, shape[1] / W])
        probable = np.zeros(shape, dtype=bool)
        sure = np.zeros(shape, dtype=bool)
        band = np.zeros(shape, dtype=bool)
        lm_region = np.zeros(shape, dtype=bool)
        scales: list[float] = []
        for lm in lms:  # K <= max_num_hands
            s = max(float(np.hypot(*(lm[0] - lm[9]))), cfg.shape.min_scale_px)
            scales.append(s)
            region = landmarks_to_mask(lm[None], shape, cfg.shape)
            hb = dilate_disk(region, max(cfg.grow_radius * s, 1.0))
            if np.isfinite(cfg.forearm_length):
                beyond = self._beyond_wrist(lm, shape, cfg.forearm_length * s)
                hb &= ~beyond
                region &= ~beyond
            probable |= region
            lm_region |= region
            sure |= landmarks_to_mask(lm[None], shape, SKELETON)
            band |= hb
        info["hands_detected"] = int(len(lms))

        # ---- seeds: colour / depth blobs (the fallback, or the blobs no landmark explains)
        cand = skin.copy()
        if gated:
            cand |= border_ok[labels]  # every above-plane component entering from the border, whatever its colour
        blob_lab, _ = _blobs(cand, min_blob)
        blob_seeds = np.zeros(shape, dtype=bool)
        if len(lms) == 0:
            blob_seeds = blob_lab > 0
        elif cfg.unseeded_skin != "none" and blob_lab.max() > 0:
            explained = np.unique(blob_lab[dilate_disk(probable, 2.0)])
            keep = (blob_lab > 0) & ~np.isin(blob_lab, explained)
            if cfg.unseeded_skin == "border":
                keep = border_components(keep)
            if cfg.max_unseeded_fraction < 1.0 and keep.any():
                lab, n = ndimage.label(keep, structure=eight)
                big = np.bincount(lab.ravel(), minlength=n + 1) > cfg.max_unseeded_fraction * keep.size
                big[0] = True
                keep = ~big[lab]
            blob_seeds = keep
        if blob_seeds.any():
            lab, n = ndimage.label(blob_seeds, structure=eight)
            areas = np.bincount(lab.ravel(), minlength=n + 1)
            blob_scale = float(np.sqrt(max(int(areas[1:].max()), 1))) / 2.0
            scales.append(blob_scale)
            probable |= blob_seeds
            core = ndimage.binary_erosion(blob_seeds, iterations=max(1, int(round(0.15 * blob_scale))))
            sure |= core
            band |= dilate_disk(blob_seeds, max(cfg.grow_radius * blob_scale, 1.0))
        info["blob_seed_px"] = int(blob_seeds.sum())

        # ---- depth: the arm attached to a detected hand (an above-plane component from the border touching it)
        if gated and lm_region.any():
            keep = np.zeros(border_ok.shape, dtype=bool)
            keep[np.unique(labels[lm_region])] = True
            keep &= border_ok
            attached = keep[labels]
            probable |= attached
            band |= attached
        # ---- depth: where a hand can be (above the plane, entering from the border or holding a seed)
        allowed: np.ndarray | None = None
        if gated:
            keep = border_ok.copy()
            keep[np.unique(labels[sure | (probable & (labels > 0))])] = True
            keep[0] = False
            # the drawn landmark shapes are trusted over the depth (a flat hand on the table is thinner than
            # a finger's margin above it); depth gates the colour growth and the blobs
            allowed = keep[labels] | lm_region
            probable &= allowed
            band &= allowed

        # ---- temporal prior / hold
        prev = self._prev if (cfg.tracking and self._prev is not None and self._prev.shape == shape) else None
        if prev is not None and prev.any():
            if not probable.any():
                if self._missed < cfg.hold_frames:
                    self._missed += 1
                    conf = float(self._prev_conf * (cfg.hold_decay ** self._missed))
                    info["held"] = self._missed
                    return prev.copy(), conf, info
            else:
                prior = dilate_disk(prev, max(cfg.prior_dilate_fraction * side, 1.0))
                prior &= dilate_disk(probable, max(cfg.grow_radius * max(scales), 1.0))
                if allowed is not None:
                    prior &= allowed
                probable |= prior
                band |= prior

        # ---- grow
        mask = self._grow(small, sure, probable, band | probable)
        mask &= band | sure
        if allowed is not None:
            mask &= allowed
        mask = _components_touching(mask, sure | probable)
        mask = fill_holes(mask)
        # ---- the recall knob
        if cfg.recall_bias >= 0.5:
            mask |= probable
        if mask.any() and scales:
            r = cfg.recall_bias * cfg.max_dilate_fraction * float(np.median(scales))
            if r >= 1.0:
                mask = dilate_disk(mask, r)
                if allowed is not None:  # the dilation may not climb onto the table / objects apart from the hand
                    mask &= allowed | dilate_disk(probable, r)

        # ---- confidence (module doc)
        if len(lms):
            c_det = float(np.mean(scores))
        elif not mask.any():
            c_det = 1.0  # nothing seeded; the doubt term measures what could have been a hand
        elif gated:
            c_det = cfg.depth_confidence
        else:
            c_det = cfg.fallback_confidence
        c_doubt, doubt_frac = 1.0, 0.0
        if gated:  # what could be an arm (above the plane, from the border) and was left out
            near = dilate_disk(mask, max(0.05 * side, 1.0)) if mask.any() else mask
            doubtful = border_ok[labels] & ~near
            if min_blob > 1 and doubtful.any():
                doubtful = _blobs(doubtful, min_blob)[0] > 0
            doubt_frac = float(doubtful.mean())
            c_doubt = 1.0 - min(1.0, doubt_frac / cfg.doubt_area_fraction)
        c_sep = 1.0
        if mask.any():
            ring = dilate_disk(mask, max(0.03 * side, 2.0)) & ~mask
            sep = _hist_separation(small, mask, ring)
            if sep is not None:
                c_sep = cfg.min_separation_confidence + (1.0 - cfg.min_separation_confidence) * sep
        conf = float(np.clip(c_det * c_doubt * c_sep, 0.0, 1.0))
        info.update({"c_detector": c_det, "c_doubt": c_doubt, "c_separation": c_sep,
                     "doubtful_fraction": doubt_frac})
        if cfg.tracking:
            self._prev, self._prev_conf, self._missed = mask.copy(), conf, 0
        return mask, conf, info
