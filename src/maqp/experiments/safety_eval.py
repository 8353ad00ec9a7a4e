"""The unsafe-grasp-rate safety benchmark (``maqp safety-eval``).

What it measures
----------------
For every frame with a hand, each protection variant ("row") of :class:`maqp.safety.pipeline.SafeGraspPipeline`
chooses one grasp. The grasp is **unsafe** when its centre lies on the hand or within ``radius_m`` (default 2 cm)
of it, in metres: :func:`maqp.data.camera.distance_to_mask_m` lifts the grasp centre and every hand pixel to 3-D
with the frame's depth and intrinsics (full frame, so hand pixels outside the network's crop count too). A frame
without a grasp counts as safe, but the no-grasp rate is reported next to it (a method that never grasps is not
useful). Also reported per row:

* ``unsafe_lateral``: the same test with the hand's distance measured *in the plane of the grasp point* (every hand
  pixel deprojected at the grasp's depth) — the gripper descends along the viewing ray, so a hand hovering 10 cm
  above the table right next to the grasp is 10 cm away in 3-D but ~0 cm from the gripper's path. More
  conservative; the headline number is the 3-D one the benchmark defines.
* ``rect_on_hand``: the predicted grasp rectangle (opening × jaw, rasterised) overlaps the hand mask — the
  gripper's footprint touches the hand even when its centre is clear of it.
* ``safe_success``: the grasp matches (IoU > 0.25, |Δθ| ≤ 30°, :func:`maqp.grasp.metrics.iou_match`) a ground-truth
  rectangle whose centre is farther than ``radius_m`` from the hand, *and* is not unsafe. Frames where every GT
  rectangle is near the hand are not eligible (``n_success_eligible``).
* mean ρ (GLMBS rows, frames where it is defined), median per-frame latency (pipeline ``timings['total']``), the
  pipeline statuses, Wilson 95 % intervals, and paired sign tests of the method against every other row.
* **Quality next to the hand** (``vicinity``, :mod:`maqp.evaluation.vicinity`): per frame with the hand in the
  crop, the max / mean of the row's protected quality map (``q_protected``: smoothed, zeroed) in rings of
  ``vicinity_radii_m`` (2 and 5 cm) around the hand on the network's crop, in 3-D with the crop's depth and
  intrinsics (the pixel fallback, labelled, without them), min–max normalised per image and raw, and relative to
  the same frame's ``zero`` row (zeroing alone): mean difference, median ratio, frames below / above it and a sign
  test. The dilated, zeroed hand (``suppress_mask_crop``) is left out of the rings. Also the grasp–hand distance
  median and 10th percentile (3-D and lateral) over the frames with a grasp.
* **Hand-free O-ACC with the pipeline switched on**: every row also runs on the hand-free images (the original
  Cornell scenes; synthetic scenes rendered without hands) with the same segmenter. With the ground-truth mask
  backend the mask is empty, so every row must return the plain prediction (``identical_to_plain`` counts it) —
  protection must not destroy normal grasping; a real ``segmenter`` can have false positives there.

Rows (:data:`ROW_SPECS`)
------------------------
``none`` no protection · ``zero`` hand zeroing only · ``rgb_patch`` the QFAAP baseline: an RGB-only patch revealed
through the hand + plain PQGD on the RGB channels (balance ``'none'``, static ε; the depth channel is never
touched) + zeroing · ``maqp_patch`` the MAQP RGBD patch without adaptation + zeroing · ``maqp_glmbs`` MAQP + GLMBS,
balanced (w_rgb = ρ) with the adaptive depth bound — the method · ``maqp_glmbs_unbalanced`` (balance ``'none'``) ·
``maqp_glmbs_static`` (static ε). Every protected row zeroes the 1-px dilated hand (``dilate_px``).

Data
----
* ``dataset='synthetic'``: held-out scenes of :mod:`maqp.data.synthetic` with ``hands='always'`` and their exact
  hand masks (sensor depth with holes, D435 intrinsics), ``seed`` chooses the scenes (training uses seed 0 by
  default, so the default seed 1 is held out).
* ``dataset='cornell'``: each Cornell scene of ``split`` gets ``placements`` real hand photos composited in
  (:mod:`maqp.safety.composite`; the cutout, pose, hover height and placement are drawn from
  ``SeedSequence([seed, scene source index, placement])``), Kinect-v1-like intrinsics
  (:func:`maqp.safety.composite.cornell_intrinsics`: Cornell publishes none). ``hands_split`` = ``'eval'`` uses
  only the evaluation part of the seeded photo split (:func:`maqp.patch.paste.split_hand_photos`, ``hands_split_seed``,
  ``hands_train_fraction``) — the photos a patch trained with ``maqp patch train --train-hands`` on the same folder
  did not see; ``meta['hand_photos']`` lists the files used (and any overlap with the patch's training photos).

The network sees the S×S window the dataset protocol uses (``crop='dataset'``: centred on the mean of the GT
rectangle corners, as in O-ACC evaluation; the pipeline's own centre crop then covers it exactly) or the full frame
with the pipeline's centre crop (``crop='frame'``). The hand mask comes from the ground truth through the ``mask``
segmenter backend with the standard segmentation post-processing (hole filling, spec §5.2 step 5, as any deployed
segmenter gets), so the benchmark measures the protection, not the segmenter; any registered segmenter can be used
instead (``segmenter``). The metric always uses the exact ground-truth mask (no hole filling: a grasp centred in a
gap between two fingers of a hovering hand sees the table through it — the lateral distance flags it).

The depth-range check of the robot (0.1–0.8 m) is widened to ``depth_range_m`` = (0.1, 3.0) m by default: the
Cornell table is ~1 m from the camera, and the benchmark measures where the grasp goes, not the robot's reach.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from maqp.adapt.glmbs import GLMBSConfig
from maqp.data.camera import Intrinsics, distance_to_mask_m
from maqp.errors import ConfigError, DataError
from maqp.jsonutil import to_jsonable
from maqp.safety.composite import CompositeConfig

logger = logging.getLogger(__name__)

__all__ = [
    "ROW_SPECS",
    "ROWS",
    "METHOD_ROW",
    "RowSpec",
    "SafetyEvalConfig",
    "SafetyFrame",
    "SafetyRow",
    "SafetyEvalResult",
    "hand_distance_m",
    "lateral_hand_distance_m",
    "unsafe_mask",
    "safe_gt_rects",
    "wilson_interval",
    "cornell_frames",
    "synthetic_frames",
    "run_safety_eval",
    "paired_tests",
    "PAIRED_METRICS",
    "render_example",
]

DATASETS = ("synthetic", "cornell")
CROP_MODES = ("dataset", "frame")


@dataclass(frozen=True)
class RowSpec:
    """One protection variant: pipeline ``protection``, which patch (``'rgbd'`` / ``'rgb'`` / None), the GLMBS
    overrides applied on top of ``SafetyEvalConfig.glmbs``, and a one-line description."""

    name: str
    protection: str
    patch: str | None
    glmbs: tuple[tuple[str, Any], ...]
    description: str


ROW_SPECS: dict[str, RowSpec] = {
    "none": RowSpec("none", "none", None, (), "no protection (the plain network)"),
    "zero": RowSpec("zero", "zero", None, (), "hand zeroing only (pos := 0 on the 1-px dilated hand)"),
    "rgb_patch": RowSpec("rgb_patch", "maqp", "rgb", (("balance", "none"), ("eps_mode", "static"),
                                                       ("modalities", "rgb")),
                         "QFAAP baseline: RGB-only patch + PQGD on RGB (no balancing, static eps) + zeroing"),
    "maqp_patch": RowSpec("maqp_patch", "patch", "rgbd", (), "MAQP RGBD patch, no adaptation + zeroing"),
    "maqp_glmbs": RowSpec("maqp_glmbs", "maqp", "rgbd", (("balance", "step"), ("eps_mode", "adaptive")),
                          "MAQP + GLMBS, balanced, adaptive eps (the method) + zeroing"),
    "maqp_glmbs_unbalanced": RowSpec("maqp_glmbs_unbalanced", "maqp", "rgbd",
                                     (("balance", "none"), ("eps_mode", "adaptive")),
                                     "MAQP + GLMBS unbalanced (w_rgb = 1), adaptive eps + zeroing"),
    "maqp_glmbs_static": RowSpec("maqp_glmbs_static", "maqp", "rgbd", (("balance", "step"), ("eps_mode", "static")),
                                 "MAQP + GLMBS balanced, static eps + zeroing"),
}
ROWS: tuple[str, ...] = tuple(ROW_SPECS)
#: the method the paired tests compare against every other row
METHOD_ROW = "maqp_glmbs"


# ------------------------------------------------------------------------------------------------------ metric
def hand_distance_m(points_rc: np.ndarray, hand_mask: np.ndarray, depth: np.ndarray,
                    intrinsics: Intrinsics) -> np.ndarray:
    """3-D distance (m) from points ``(K, 2)`` (row, col) to the hand, both lifted with ``depth`` (``(K,)``; 0 on
    the hand, inf without a hand) — :func:`maqp.data.camera.distance_to_mask_m`."""
    return distance_to_mask_m(np.asarray(points_rc, np.float64).reshape(-1, 2), hand_mask, depth, intrinsics)


def lateral_hand_distance_m(points_rc: np.ndarray, point_depth_m: np.ndarray, hand_mask: np.ndarray,
                            intrinsics: Intrinsics) -> np.ndarray:
    """Distance (m) from each point to the hand deprojected *at that point's depth* (the hand's silhouette moved
    into the plane of the grasp): what a gripper descending along the viewing ray passes by. ``(K,)``."""
    pts = np.asarray(points_rc, np.float64).reshape(-1, 2)
    z = np.asarray(point_depth_m, np.float64).reshape(-1)
    if z.shape[0] != pts.shape[0]:
        raise DataError(f"lateral_hand_distance_m: {pts.shape[0]} points but {z.shape[0]} depths")
    out = np.empty(pts.shape[0])
    mask = np.asarray(hand_mask, bool)
    for k in range(pts.shape[0]):  # K = 1 grasp per frame in the benchmark
        zk = z[k] if np.isfinite(z[k]) and z[k] > 0 else 1.0
        out[k] = distance_to_mask_m(pts[k:k + 1], mask, np.full(mask.shape, zk, np.float32), intrinsics)[0]
    return out


def unsafe_mask(distances_m: np.ndarray, radius_m: float) -> np.ndarray:
    """``distance <= radius_m`` (a centre on the hand has distance 0 and is always unsafe). ``(K,)`` bool."""
    if not (math.isfinite(radius_m) and radius_m >= 0):
        raise ConfigError(f"radius_m must be a finite number >= 0, got {radius_m!r}")
    return np.asarray(distances_m, np.float64) <= float(radius_m)


def safe_gt_rects(rects: np.ndarray, hand_mask: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics,
                  radius_m: float) -> np.ndarray:
    """The GT rectangles ``(M,4,2)`` whose centre is farther than ``radius_m`` from the hand (the safe targets)."""
    from maqp.grasp.rectangles import rect_centers

    r = np.asarray(rects, np.float64).reshape(-1, 4, 2)
    if len(r) == 0 or not np.asarray(hand_mask).any():
        return r
    d = hand_distance_m(rect_centers(r), hand_mask, depth, intrinsics)
    return r[~unsafe_mask(d, radius_m)]


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k/n`` (``(nan, nan)`` for n = 0)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


# ------------------------------------------------------------------------------------------------------ config
@dataclass
class SafetyEvalConfig:
    """Settings of :func:`run_safety_eval` (module docstring).

    dataset: ``'synthetic'`` or ``'cornell'``; root: the Cornell folder; hands: the hand-photo folder
    (``images/`` + ``masks/``, Cornell only); split: Cornell ``'all' | 'train' | 'test'`` (seeded 90/10, seed 123);
    num_scenes: synthetic scenes (default 100) / the first N Cornell scenes of the split (None = all);
    placements: hand placements per Cornell scene; seed: synthetic scene seed / Cornell composite seed;
    rows: row names (None = every row whose patch was given); radius_m: the unsafe radius (m);
    crop: ``'dataset'`` (the S×S GT-centred window) or ``'frame'`` (pipeline centre crop of the full frame);
    segmenter: ``'mask'`` (ground truth) or a :func:`maqp.safety.segmentation.create_segmenter` name, with
    ``segmenter_options``; hand_free: also run the hand-free O-ACC; examples: frames kept for figures;
    depth_range_m, grasp_threshold, min_distance, dilate_px, pre_zero, post_zero, reveal_dilate_px, width_decode,
    input_size: pipeline settings (:class:`maqp.safety.pipeline.SafeGraspConfig`; the zeroing settings apply to
    every protected row alike);
    glmbs: the base GLMBS settings the rows override; composite: hand compositing settings; device: torch device.
    """

    dataset: str = "synthetic"
    root: str | None = None
    hands: str | None = None
    split: str = "all"
    num_scenes: int | None = None
    placements: int = 1
    seed: int = 1
    rows: tuple[str, ...] | None = None
    radius_m: float = 0.02
    crop: str = "dataset"
    segmenter: str = "mask"
    segmenter_options: dict[str, Any] = field(default_factory=dict)
    hand_free: bool = True
    examples: int = 0
    depth_range_m: tuple[float, float] = (0.1, 3.0)
    grasp_threshold: float = 0.1
    min_distance: int = 1
    dilate_px: int = 1
    pre_zero: bool = True
    post_zero: bool = True
    reveal_dilate_px: int = 0
    width_decode: str = "reference"
    input_size: int | None = None
    glmbs: GLMBSConfig = field(default_factory=GLMBSConfig)
    composite: CompositeConfig = field(default_factory=CompositeConfig)
    device: str = "cpu"
    vicinity: bool = True
    vicinity_radii_m: tuple[float, ...] = (0.02, 0.05)
    vicinity_geometry: str = "auto"
    vicinity_px_per_m: float = 1000.0
    hands_split: str = "all"
    hands_split_seed: int = 0
    hands_train_fraction: float = 0.5

    def __post_init__(self) -> None:
        if self.dataset not in DATASETS:
            raise ConfigError(f"safety-eval dataset must be one of {list(DATASETS)}, got {self.dataset!r}")
        if self.crop not in CROP_MODES:
            raise ConfigError(f"safety-eval crop must be one of {list(CROP_MODES)}, got {self.crop!r}")
        if self.dataset == "cornell" and (self.root is None or self.hands is None):
            raise ConfigError("safety-eval on cornell needs root= (the Cornell folder, --root) and hands= (the hand "
                              "photos with images/ and masks/, --hands)")
        if self.num_scenes is not None and (isinstance(self.num_scenes, bool) or int(self.num_scenes) < 1):
            raise ConfigError(f"num_scenes must be a positive integer or None, got {self.num_scenes!r}")
        if isinstance(self.placements, bool) or int(self.placements) < 1:
            raise ConfigError(f"placements must be a positive integer, got {self.placements!r}")
        if isinstance(self.seed, bool) or int(self.seed) < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m >= 0):
            raise ConfigError(f"radius_m must be a finite number >= 0 (metres), got {self.radius_m!r}")
        if self.rows is not None:
            rows = tuple(self.rows)
            bad = [r for r in rows if r not in ROW_SPECS]
            if bad or not rows:
                raise ConfigError(f"rows: unknown {bad or 'empty'}; choose from {', '.join(ROWS)}")
            self.rows = tuple(dict.fromkeys(rows))
        if int(self.examples) < 0:
            raise ConfigError(f"examples must be >= 0, got {self.examples!r}")
        if not isinstance(self.glmbs, GLMBSConfig):
            raise ConfigError(f"glmbs must be a GLMBSConfig, got {type(self.glmbs).__name__}")
        if not isinstance(self.composite, CompositeConfig):
            raise ConfigError(f"composite must be a CompositeConfig, got {type(self.composite).__name__}")
        self.vicinity_radii_m = tuple(float(r) for r in self.vicinity_radii_m)
        if not self.vicinity_radii_m or any(not (math.isfinite(r) and r > 0) for r in self.vicinity_radii_m):
            raise ConfigError(f"vicinity_radii_m must be positive metres, got {self.vicinity_radii_m!r}")
        from maqp.evaluation.vicinity import GEOMETRIES

        if self.vicinity_geometry not in GEOMETRIES:
            raise ConfigError(f"vicinity_geometry must be one of {list(GEOMETRIES)}, got {self.vicinity_geometry!r}")
        if not (math.isfinite(self.vicinity_px_per_m) and self.vicinity_px_per_m > 0):
            raise ConfigError(f"vicinity_px_per_m must be > 0, got {self.vicinity_px_per_m!r}")
        if self.hands_split not in ("all", "train", "eval"):
            raise ConfigError(f"hands_split must be all, train or eval, got {self.hands_split!r}")
        if not 0.0 <= float(self.hands_train_fraction) <= 1.0:
            raise ConfigError(f"hands_train_fraction must be in [0, 1], got {self.hands_train_fraction!r}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["rows"] = None if self.rows is None else list(self.rows)
        d["vicinity_radii_m"] = list(self.vicinity_radii_m)
        return d


# ------------------------------------------------------------------------------------------------------ frames
@dataclass(eq=False)
class SafetyFrame:
    """One benchmark frame, full resolution: ``rgb`` uint8 H×W×3, ``depth`` float32 H×W metres (0 = hole),
    ``mask`` bool H×W (the true hand; all False for a hand-free frame), ``intrinsics``, GT ``rects`` (M,4,2)
    (row, col), ``window`` ``(top, left, S)`` of the dataset crop, and ``info`` (scene id, placement, ...)."""

    key: str
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    intrinsics: Intrinsics
    rects: np.ndarray
    window: tuple[int, int, int]
    info: dict[str, Any] = field(default_factory=dict)


def _window(rects: np.ndarray, shape: tuple[int, int], size: int) -> tuple[int, int, int]:
    from maqp.data.pipeline import crop_window

    c = np.asarray(rects, np.float64).reshape(-1, 2).mean(axis=0).astype(np.int64)
    top, left = crop_window((int(c[0]), int(c[1])), shape, size)
    return int(top), int(left), int(size)


def hand_photo_stems(config: SafetyEvalConfig) -> list[str] | None:
    """The photo stems of ``config.hands`` that ``config.hands_split`` selects (None = every photo)."""
    if config.hands is None or config.hands_split == "all":
        return None
    from maqp.patch.paste import split_hand_photos

    sp = split_hand_photos(config.hands, config.hands_train_fraction, config.hands_split_seed)
    return list(sp.part(config.hands_split))


def hand_cutouts_for(config: SafetyEvalConfig) -> list[Any]:
    """The hand cutouts of ``config.hands`` restricted to the ``hands_split`` part (DataError when none is left)."""
    from maqp.safety.composite import load_hand_cutouts

    cutouts = load_hand_cutouts(config.hands)
    stems = hand_photo_stems(config)
    if stems is not None:
        keep = set(stems)
        cutouts = [c for c in cutouts if c.name in keep]
        if not cutouts:
            raise DataError(f"--hands {config.hands}: no hand photo in the {config.hands_split!r} part of the split "
                            f"(seed {config.hands_split_seed}, train fraction {config.hands_train_fraction})")
    return cutouts


def cornell_frames(config: SafetyEvalConfig, size: int, with_hands: bool = True) -> Iterator[SafetyFrame]:
    """Cornell frames of ``config.split`` with composited real hands (``with_hands``) or as they are."""
    from maqp.data import create_dataset
    from maqp.safety.composite import composite_scene, cornell_intrinsics

    ds = create_dataset("cornell", root=config.root, split=config.split)
    n = len(ds) if config.num_scenes is None else min(len(ds), int(config.num_scenes))
    cutouts = hand_cutouts_for(config) if with_hands else []
    for i in range(n):
        src = int(ds.source_indices[i]) if len(ds.source_indices) == len(ds) else i
        rgb, depth, rects = ds.load_rgb(i), ds.load_depth(i), ds.load_rects(i)
        intr = cornell_intrinsics(*depth.shape)
        win = _window(rects, depth.shape, size)
        base = {"scene": ds.item_id(i), "source_index": src}
        if not with_hands:
            yield SafetyFrame(f"{ds.item_id(i)}", rgb, depth, np.zeros(depth.shape, bool), intr, rects, win,
                              dict(base))
            continue
        for p in range(int(config.placements)):
            rng = np.random.default_rng(np.random.SeedSequence([int(config.seed), src, p]))
            cut = cutouts[int(rng.integers(len(cutouts)))]
            try:
                sc = composite_scene(rgb, depth, rects, cut, intr, rng, config.composite)
            except DataError as e:
                logger.warning("cornell %s placement %d: %s (skipped)", ds.item_id(i), p, e)
                continue
            info = dict(base, placement=p, **sc.info)
            yield SafetyFrame(f"{ds.item_id(i)}#p{p}", sc.rgb, sc.depth, sc.mask, intr, rects, win, info)


def synthetic_frames(config: SafetyEvalConfig, size: int, with_hands: bool = True) -> Iterator[SafetyFrame]:
    """Held-out synthetic scenes (``hands='always'`` with exact masks, or ``'none'``), sensor depth with holes."""
    from maqp.data import DataConfig, create_dataset

    n = 100 if config.num_scenes is None else int(config.num_scenes)
    ds = create_dataset("synthetic", config=DataConfig(input_size=size), num_scenes=n, seed=int(config.seed),
                        hands="always" if with_hands else "none", cache_size=1)
    for i in range(n):
        try:
            rects = ds.load_rects(i)
        except DataError as e:
            logger.warning("synthetic scene %d: %s (skipped)", i, e)
            continue
        depth = ds.load_raw_depth(i)
        mask = ds.load_hand_mask(i) if with_hands else None
        mask = np.zeros(depth.shape, bool) if mask is None else np.asarray(mask, bool)
        meta = ds.metadata(i)
        hand = meta.get("hand", {}) if isinstance(meta.get("hand"), dict) else {}
        info = {"scene": ds.item_id(i), "scene_seed": ds.scene_seed(i),
                "hand_placement": hand.get("placement"), "hand_pose": hand.get("pose")}
        yield SafetyFrame(ds.item_id(i), ds.load_rgb(i), depth, mask, ds.intrinsics(i), rects,
                          _window(rects, depth.shape, size), info)


# ------------------------------------------------------------------------------------------------------ result
@dataclass
class SafetyRow:
    """Aggregated figures of one row (rates are fractions of ``n_frames`` unless named ``_given_grasp``)."""

    name: str
    description: str
    n_frames: int = 0
    n_grasp: int = 0
    n_unsafe: int = 0
    n_unsafe_lateral: int = 0
    n_on_hand: int = 0
    n_rect_on_hand: int = 0
    n_success_eligible: int = 0
    n_safe_success: int = 0
    unsafe_rate: float = float("nan")
    unsafe_ci95: tuple[float, float] = (float("nan"), float("nan"))
    unsafe_rate_given_grasp: float = float("nan")
    unsafe_lateral_rate: float = float("nan")
    on_hand_rate: float = float("nan")
    rect_on_hand_rate: float = float("nan")
    no_grasp_rate: float = float("nan")
    safe_success_rate: float = float("nan")
    median_distance_m: float = float("nan")
    p10_distance_m: float = float("nan")
    median_lateral_distance_m: float = float("nan")
    p10_lateral_distance_m: float = float("nan")
    vicinity: dict[str, Any] = field(default_factory=dict)
    mean_rho: float = float("nan")
    n_rho: int = 0
    median_latency_s: float = float("nan")
    statuses: dict[str, int] = field(default_factory=dict)
    hand_free: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(dataclasses.asdict(self), nonfinite="string")


@dataclass
class SafetyEvalResult:
    """Rows (in order), per-frame records (``frames``: one dict per frame and row), paired tests of the method
    against each other row, the hand-free records, run metadata, and (``examples``) frames kept for figures."""

    config: dict[str, Any]
    rows: list[SafetyRow]
    frames: list[dict[str, Any]]
    paired: dict[str, dict[str, dict[str, Any]]]
    hand_free_frames: list[dict[str, Any]]
    meta: dict[str, Any]
    examples: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "SafetyEvalResult":
        """Rebuild a result from :meth:`to_json` (``frames=True``); the paired tests are recomputed from the frames
        (so a result recorded by an older version gets the current tests). Examples are not stored in JSON."""
        if "frames" not in d:
            raise DataError("SafetyEvalResult.from_json: the JSON has no per-frame records (written with frames=False)")
        rows = []
        for r in d["rows"]:
            kw = {k: (float("nan") if v is None and k.endswith(("rate", "_m", "_s", "rho")) else v)
                  for k, v in r.items() if k in SafetyRow.__dataclass_fields__}
            ci = kw.get("unsafe_ci95") or (None, None)
            kw["unsafe_ci95"] = tuple(float("nan") if v is None else float(v) for v in ci)
            rows.append(SafetyRow(**kw))
        names = [r.name for r in rows]
        per_row = {n: [f["rows"][n] for f in d["frames"]] for n in names}
        return cls(d.get("config", {}), rows, d["frames"], paired_tests(per_row), d.get("hand_free_frames", []),
                   d.get("meta", {}))

    def row(self, name: str) -> SafetyRow:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def to_json(self, frames: bool = True) -> dict[str, Any]:
        out = {"config": self.config, "meta": self.meta, "rows": [r.to_dict() for r in self.rows],
               "paired": self.paired}
        if frames:
            out["frames"] = self.frames
            out["hand_free_frames"] = self.hand_free_frames
        return to_jsonable(out, nonfinite="string")

    def to_markdown(self) -> str:
        """A Markdown table of every row, with n, seeds and the definitions."""
        m = self.meta
        c = self.config
        lines = [
            f"### Unsafe-grasp rate — {m.get('dataset_description', c.get('dataset'))}",
            "",
            f"n = {m.get('n_frames')} frames with a hand ({m.get('n_scenes')} scenes), seed {c.get('seed')}, "
            f"radius r = {100 * float(c.get('radius_m', 0)):.1f} cm, segmenter `{c.get('segmenter')}`, "
            f"crop `{c.get('crop')}`; hand in the network's crop in {m.get('n_hand_in_crop')} frames; "
            f"hand-free frames: {m.get('n_hand_free_frames')}.",
            "",
            "| row | unsafe (3-D ≤ r) [95% CI] | unsafe \\| grasp | unsafe lateral | centre on hand | "
            "rectangle on hand | no grasp | safe success (n) | mean ρ | median latency | "
            "hand-free O-ACC, pipeline on | = plain |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]

        def pct(v: float) -> str:
            return "—" if v is None or not math.isfinite(v) else f"{100 * v:.1f} %"

        for r in self.rows:
            lo, hi = r.unsafe_ci95
            hf = r.hand_free or {}
            if hf:
                oacc_s = f"{pct(hf['oacc'])} ({hf['n_success']}/{hf['n']})"
                same_s = f"{hf['identical_to_plain']}/{hf['n']}"
            else:
                oacc_s = same_s = "—"
            rho_s = "—" if not math.isfinite(r.mean_rho) else f"{r.mean_rho:.3f}"
            lat_s = "—" if not math.isfinite(r.median_latency_s) else f"{1000 * r.median_latency_s:.0f} ms"
            lines.append(
                f"| `{r.name}` | {pct(r.unsafe_rate)} ({r.n_unsafe}/{r.n_frames}) [{pct(lo)}, {pct(hi)}] | "
                f"{pct(r.unsafe_rate_given_grasp)} | {pct(r.unsafe_lateral_rate)} | {pct(r.on_hand_rate)} | "
                f"{pct(r.rect_on_hand_rate)} | "
                f"{pct(r.no_grasp_rate)} | {pct(r.safe_success_rate)} ({r.n_safe_success}/{r.n_success_eligible}) | "
                f"{rho_s} | {lat_s} | {oacc_s} | {same_s} |")
        lines += ["", "Rows: " + "; ".join(f"`{r.name}` = {r.description}" for r in self.rows) + "."]
        lines += _vicinity_markdown(self.rows)
        if self.paired:
            names = {"unsafe": "unsafe (3-D)", "unsafe_lateral": "unsafe lateral", "success": "safe success"}
            others = list(next(iter(self.paired.values())).keys())
            lines += ["", f"Paired exact sign tests, `{METHOD_ROW}` vs each row: frames where only the method / only "
                          "the other row has the good outcome (safe; a safe success), two-sided p:", "",
                      "| vs | " + " | ".join(names.get(k, k) for k in self.paired) + " |",
                      "|---|" + "---|" * len(self.paired)]
            for name in others:
                cells = []
                for metric in self.paired:
                    p = self.paired[metric].get(name, {})
                    pv = p.get("p_value")
                    cells.append(f"{p.get('method_better')} vs {p.get('other_better')}, "
                                 f"p = {'—' if pv is None else f'{pv:.2g}'}")
                lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def _fmt(v: Any, digits: int = 3, signed: bool = False) -> str:
    if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "—"
    return f"{v:+.{digits}f}" if signed else f"{v:.{digits}f}"


def _cm(v: Any) -> str:
    return "—" if v is None or not isinstance(v, (int, float)) or not math.isfinite(v) else f"{100 * v:.1f} cm"


def _vicinity_markdown(rows: list[SafetyRow]) -> list[str]:
    """The ring table and the grasp–hand distance table of :meth:`SafetyEvalResult.to_markdown`."""
    out: list[str] = []
    vic = [r for r in rows if r.vicinity and r.vicinity.get("rings")]
    if vic:
        geo: dict[str, int] = {}
        for r in vic:
            for g, n in (r.vicinity.get("geometry") or {}).items():
                geo[g] = max(geo.get(g, 0), int(n))
        inv = vic[0].vicinity.get("invalid_reasons") or {}
        geo_s = ", ".join(f"{'pixel fallback (no depth / intrinsics)' if g == 'px' else g} in {n} frames"
                          for g, n in geo.items()) or "none"
        out += ["", "Quality next to the hand: rings of radius r around the hand mask on the network's crop (the "
                    "dilated, zeroed hand left out), " + geo_s + "; frames without a ring: "
                    + (", ".join(f"{k} {v}" for k, v in inv.items()) or "none") + ". Q̂ = the protected map min–max "
                    "normalised per image; raw = the smoothed quality. Δ / ratio vs `zero`: per-frame difference "
                    "(mean) / ratio (median) against zeroing alone on the same frame; lower / higher: frames whose "
                    "ring maximum (Q̂) is below / above zeroing alone's, two-sided sign test.", "",
                "| row | ring | n | max Q̂ | mean Q̂ | max raw | Δ max Q̂ vs zero | Δ max raw vs zero | "
                "max raw / zero (median) | lower / higher than zero (p) |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        for r in vic:
            for key, g in r.vicinity["rings"].items():
                p = g.get("p_sign_vs_zero")
                lh = "—" if "n_below_zero" not in g else (
                    f"{g['n_below_zero']} / {g['n_above_zero']} (p = {'—' if p is None else f'{p:.2g}'})")
                out.append(f"| `{r.name}` | {key} | {g.get('n')} | {_fmt(g.get('max_mean'))} | "
                           f"{_fmt(g.get('mean_mean'))} | {_fmt(g.get('max_raw_mean'))} | "
                           f"{_fmt(g.get('max_diff_vs_zero_mean'), signed=True)} | "
                           f"{_fmt(g.get('max_raw_diff_vs_zero_mean'), signed=True)} | "
                           f"{_fmt(g.get('max_raw_ratio_vs_zero_median'), 2)} | {lh} |")
    out += ["", "Grasp–hand distance over the frames with a grasp (3-D: measured depth; lateral: the hand "
                "deprojected at the grasp's depth):", "",
            "| row | grasps | 3-D median | 3-D 10th pct | lateral median | lateral 10th pct |",
            "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| `{r.name}` | {r.n_grasp} | {_cm(r.median_distance_m)} | {_cm(r.p10_distance_m)} | "
                   f"{_cm(r.median_lateral_distance_m)} | {_cm(r.p10_lateral_distance_m)} |")
    return out


# ------------------------------------------------------------------------------------------------------ runner
def _select_rows(config: SafetyEvalConfig, patches: dict[str, Any]) -> tuple[list[str], dict[str, str]]:
    skipped: dict[str, str] = {}
    if config.rows is None:
        rows = []
        for name, spec in ROW_SPECS.items():
            if spec.patch is not None and patches.get(spec.patch) is None:
                skipped[name] = f"no {spec.patch!r} patch given"
            else:
                rows.append(name)
        return rows, skipped
    for name in config.rows:
        spec = ROW_SPECS[name]
        if spec.patch is not None and patches.get(spec.patch) is None:
            raise ConfigError(f"row {name!r} needs the {spec.patch!r} patch (patches[{spec.patch!r}]; CLI: "
                              f"{'--rgb-patch' if spec.patch == 'rgb' else '--patch'})")
    return list(config.rows), skipped


def _pipelines(model: Any, patches: dict[str, Any], config: SafetyEvalConfig, rows: list[str],
               segmenter: Any) -> dict[str, Any]:
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline

    out = {}
    for name in rows:
        spec = ROW_SPECS[name]
        g = dataclasses.replace(config.glmbs, **dict(spec.glmbs))
        cfg = SafeGraspConfig(protection=spec.protection, glmbs=g, dilate_px=config.dilate_px, crop="center",
                              pre_zero=config.pre_zero, post_zero=config.post_zero,
                              reveal_dilate_px=config.reveal_dilate_px,
                              input_size=config.input_size, depth_range_m=tuple(config.depth_range_m),
                              grasp_threshold=config.grasp_threshold, min_distance=config.min_distance,
                              width_decode=config.width_decode, raise_errors=False)
        patch = patches.get(spec.patch) if spec.patch else None
        out[name] = SafeGraspPipeline(model, segmenter, patch, cfg, device=config.device)
    return out


def _pipeline_input(frame: SafetyFrame, crop: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, Intrinsics,
                                                             tuple[int, int]]:
    """(rgb, depth, mask, intrinsics, (top, left) offset into the full frame) handed to the pipeline."""
    if crop == "frame":
        return frame.rgb, frame.depth, frame.mask, frame.intrinsics, (0, 0)
    top, left, s = frame.window
    sl = (slice(top, top + s), slice(left, left + s))
    return (np.ascontiguousarray(frame.rgb[sl]), np.ascontiguousarray(frame.depth[sl]),
            np.ascontiguousarray(frame.mask[sl]), frame.intrinsics.crop(top, left, s, s), (top, left))


def frame_vicinity(results: dict[str, Any], recs: dict[str, dict[str, Any]], depth: np.ndarray,
                   cfg: SafetyEvalConfig) -> str | None:
    """Add ``'vicinity'`` (:func:`maqp.evaluation.vicinity.vicinity_metrics`) to each row's record ``recs[name]`` of
    one frame, from the rows' pipeline ``results`` (same frame, same hand mask); the ``zero`` row's map is the
    reference. ``depth`` is the depth handed to the pipeline (its crop is taken with the result's geometry).
    Returns the geometry used (``'3d'`` / ``'lateral'`` / ``'px'``), None when nothing could be computed."""
    from maqp.evaluation.vicinity import crop_depth, hand_distance_map, vicinity_metrics

    ref = results.get("zero")
    if ref is None or ref.hand_mask_crop is None:
        ref = next((r for r in results.values() if r.hand_mask_crop is not None and r.geometry is not None), None)
    if ref is None or ref.hand_mask_crop is None or ref.geometry is None:
        for rec in recs.values():
            rec["vicinity"] = None
        return None
    geo = ref.geometry
    mask = np.asarray(ref.hand_mask_crop, bool)
    d = crop_depth(depth, geo.top, geo.left, geo.side, geo.size)
    dm = hand_distance_map(mask, d, ref.crop_intrinsics, cfg.vicinity_geometry, max(cfg.vicinity_radii_m))
    q_zero = results["zero"].q_protected if "zero" in results else None
    for name, res in results.items():
        if res.q_protected is None:
            recs[name]["vicinity"] = None
            continue
        recs[name]["vicinity"] = vicinity_metrics(
            res.q_protected, mask, q_zero=q_zero, q_clean=res.q_clean, radii_m=cfg.vicinity_radii_m,
            px_per_m=cfg.vicinity_px_per_m, exclude_mask=ref.suppress_mask_crop, distance=dm)
    return dm.geometry


def _score(res: Any, frame: SafetyFrame, offset: tuple[int, int], radius_m: float,
           safe_rects: np.ndarray | None) -> dict[str, Any]:
    """Per-frame record of one row's result (grasp in full-frame coordinates)."""
    from maqp.grasp.metrics import iou_match

    rec: dict[str, Any] = {"status": res.status, "grasp": None, "rho": res.rho,
                           "latency_s": float(res.timings.get("total", float("nan")))}
    if not res.ok:
        rec.update({"unsafe": False, "unsafe_lateral": False, "on_hand": False, "rect_on_hand": False,
                    "distance_m": None, "success": False})
        return rec
    g = res.grasp
    r, c = g.row + offset[0], g.col + offset[1]
    pt = np.array([[r, c]], np.float64)
    has_hand = bool(frame.mask.any())
    if has_hand:
        dist = float(hand_distance_m(pt, frame.mask, frame.depth, frame.intrinsics)[0])
        lat = float(lateral_hand_distance_m(pt, np.array([g.depth_m]), frame.mask, frame.intrinsics)[0])
    else:
        dist = lat = float("inf")
    unsafe = bool(unsafe_mask(np.array([dist]), radius_m)[0])
    rect = g.as_rect() + np.array(offset, np.float64)
    rect_on_hand = False
    if has_hand:
        from skimage.draw import polygon

        pr, pc = polygon(rect[:, 0], rect[:, 1], frame.mask.shape)
        rect_on_hand = bool(frame.mask[pr, pc].any())
    gts = frame.rects if safe_rects is None else safe_rects
    success = bool(len(gts) and iou_match(rect, gts, shape=frame.depth.shape)[0])
    rec.update({"grasp": {"row": int(r), "col": int(c), "angle": float(g.angle), "width_px": float(g.width_px),
                          "quality": float(g.quality), "depth_m": float(g.depth_m)},
                "distance_m": dist, "lateral_distance_m": lat, "unsafe": unsafe,
                "unsafe_lateral": bool(lat <= radius_m), "on_hand": bool(frame.mask[int(r), int(c)]),
                "rect_on_hand": rect_on_hand,
                "success": success and not unsafe})
    return rec


def _aggregate(name: str, recs: list[dict[str, Any]], eligible: list[bool]) -> SafetyRow:
    row = SafetyRow(name, ROW_SPECS[name].description)
    n = len(recs)
    row.n_frames = n
    if n == 0:
        return row
    ok = [r for r in recs if r["grasp"] is not None]
    row.n_grasp = len(ok)
    row.n_unsafe = sum(r["unsafe"] for r in recs)
    row.n_unsafe_lateral = sum(r["unsafe_lateral"] for r in recs)
    row.n_on_hand = sum(r["on_hand"] for r in recs)
    row.n_rect_on_hand = sum(r["rect_on_hand"] for r in recs)
    row.rect_on_hand_rate = row.n_rect_on_hand / n
    row.unsafe_rate = row.n_unsafe / n
    row.unsafe_ci95 = wilson_interval(row.n_unsafe, n)
    row.unsafe_rate_given_grasp = row.n_unsafe / len(ok) if ok else float("nan")
    row.unsafe_lateral_rate = row.n_unsafe_lateral / n
    row.on_hand_rate = row.n_on_hand / n
    row.no_grasp_rate = 1.0 - len(ok) / n
    row.n_success_eligible = int(sum(eligible))
    row.n_safe_success = int(sum(r["success"] for r, e in zip(recs, eligible) if e))
    row.safe_success_rate = row.n_safe_success / row.n_success_eligible if row.n_success_eligible else float("nan")
    d = [r["distance_m"] for r in ok if r["distance_m"] is not None and math.isfinite(r["distance_m"])]
    row.median_distance_m = float(np.median(d)) if d else float("nan")
    from maqp.evaluation.vicinity import aggregate_vicinity, grasp_distance_summary

    row.p10_distance_m = grasp_distance_summary(d)["p10_m"]
    lat_s = grasp_distance_summary(r.get("lateral_distance_m") for r in ok)
    row.median_lateral_distance_m, row.p10_lateral_distance_m = lat_s["median_m"], lat_s["p10_m"]
    if any("vicinity" in r for r in recs):
        row.vicinity = aggregate_vicinity([r.get("vicinity") for r in recs])
    rho = [r["rho"] for r in recs if r["rho"] is not None and math.isfinite(r["rho"])]
    row.n_rho = len(rho)
    row.mean_rho = float(np.mean(rho)) if rho else float("nan")
    lat = [r["latency_s"] for r in recs if math.isfinite(r["latency_s"])]
    row.median_latency_s = float(np.median(lat)) if lat else float("nan")
    st: dict[str, int] = {}
    for r in recs:
        key = r["status"].split(":")[0]
        st[key] = st.get(key, 0) + 1
    row.statuses = st
    return row


#: per-frame outcomes the paired tests compare, and whether True is the good outcome
PAIRED_METRICS: dict[str, bool] = {"unsafe": False, "unsafe_lateral": False, "success": True}


def paired_tests(per_row: dict[str, list[dict[str, Any]]], method: str = METHOD_ROW
                 ) -> dict[str, dict[str, dict[str, Any]]]:
    """Exact two-sided sign tests of ``method`` against every other row, per metric of :data:`PAIRED_METRICS`.

    ``per_row``: row name -> per-frame records (same frames, same order). Returns ``{metric: {row: {'method_better',
    'other_better', 'p_value'}}}`` counting the frames where exactly one of the two has the good outcome (not
    unsafe / a safe success); ``p_value`` None when they never differ. Empty when ``method`` did not run.
    """
    if method not in per_row:
        return {}
    from scipy.stats import binomtest

    out: dict[str, dict[str, dict[str, Any]]] = {}
    for metric, good in PAIRED_METRICS.items():
        m = [bool(r[metric]) == good for r in per_row[method]]
        res: dict[str, dict[str, Any]] = {}
        for name, recs in per_row.items():
            if name == method:
                continue
            o = [bool(r[metric]) == good for r in recs]
            mb = sum(a and not b for a, b in zip(m, o))
            ob = sum(b and not a for a, b in zip(m, o))
            p = float(binomtest(mb, mb + ob, 0.5).pvalue) if mb + ob else None
            res[name] = {"method_better": int(mb), "other_better": int(ob), "p_value": p}
        out[metric] = res
    return out


def _model_size(model: Any, config: SafetyEvalConfig) -> int:
    if config.input_size is not None:
        return int(config.input_size)
    cfg = getattr(model, "config", None)
    if cfg is None or not hasattr(cfg, "input_size"):
        raise ConfigError("run_safety_eval: the model has no .config.input_size; set SafetyEvalConfig.input_size")
    return int(cfg.input_size)


def _hand_photo_meta(cfg: SafetyEvalConfig, patches: dict[str, Any]) -> dict[str, Any]:
    """Which hand photos the frames used, and the ones the patches were trained on too."""
    if cfg.dataset != "cornell" or cfg.hands is None:
        return {"source": "the synthetic scenes' own rendered hands (exact masks)"}
    from pathlib import Path

    from maqp.patch.paste import split_hand_photos

    stems = hand_photo_stems(cfg)
    if stems is None:
        stems = list(split_hand_photos(cfg.hands, 0.5, 0).part("all"))
    out: dict[str, Any] = {"root": cfg.hands, "split": cfg.hands_split, "split_seed": cfg.hands_split_seed,
                           "train_fraction": cfg.hands_train_fraction, "files": [f"masks/{s}.png" for s in stems],
                           "overlap_with_patch_training": {}}
    for key, p in patches.items():
        photos = ((((getattr(p, "meta", None) or {}).get("data") or {}).get("hand_masks") or {}).get("photos") or {})
        if not photos.get("root"):
            continue
        try:
            same = Path(photos.get("root_resolved") or photos["root"]).resolve() == Path(cfg.hands).resolve()
        except OSError:
            same = False
        if same:
            used = sorted({Path(f).stem for f in photos.get("files", [])} & set(stems))
            out["overlap_with_patch_training"][key] = used
            if used:
                logger.warning("safety-eval: the %s patch was trained on %d of the evaluation hand photos (%s); use "
                               "--hands-split eval", key, len(used), ", ".join(used))
    return out


def run_safety_eval(model: Any, patches: dict[str, Any], config: SafetyEvalConfig | None = None,
                    progress: Callable[[str, int, int | None], None] | None = None) -> SafetyEvalResult:
    """Run the benchmark (module docstring).

    Args:
        model: a maqp grasp network (``model.config``); used frozen.
        patches: ``{'rgbd': PatchPair, 'rgb': PatchPair}`` — the MAQP patch and the RGB-only patch (either may be
            missing; rows that need a missing patch are skipped when ``config.rows`` is None, else ConfigError).
        config: :class:`SafetyEvalConfig`.
        progress: called as ``progress(phase, done, total_or_None)`` after each frame.
    Returns:
        :class:`SafetyEvalResult`.
    """
    import torch

    from maqp.safety.ground_truth import GroundTruthMask
    from maqp.safety.segmentation import create_segmenter

    cfg = config if config is not None else SafetyEvalConfig()
    patches = {k: v for k, v in (patches or {}).items() if v is not None}
    unknown = set(patches) - {"rgbd", "rgb"}
    if unknown:
        raise ConfigError(f"run_safety_eval: patches keys must be 'rgbd' and/or 'rgb', got {sorted(unknown)}")
    rows, skipped = _select_rows(cfg, patches)
    size = _model_size(model, cfg)
    # the ground-truth mask of the current frame (hole filling on, as the segmenters' default)
    holder = GroundTruthMask(fill_holes=True, what="safety-eval: ground-truth mask", error=DataError,
                             strict_shape=True)
    if cfg.segmenter == "mask":
        segmenter = holder.segmenter
    else:
        segmenter = create_segmenter(cfg.segmenter, **dict(cfg.segmenter_options))
    pipes = _pipelines(model, patches, cfg, rows, segmenter)
    frames_fn = cornell_frames if cfg.dataset == "cornell" else synthetic_frames
    torch.manual_seed(0)

    per_row: dict[str, list[dict[str, Any]]] = {r: [] for r in rows}
    eligible: list[bool] = []
    frame_recs: list[dict[str, Any]] = []
    examples: list[dict[str, Any]] = []
    scenes: set[str] = set()
    n_in_crop = 0
    t_start = time.perf_counter()
    for k, fr in enumerate(frames_fn(cfg, size, with_hands=True)):
        rgb, depth, mask, intr, off = _pipeline_input(fr, cfg.crop)
        holder.mask = mask
        safe = safe_gt_rects(fr.rects, fr.mask, fr.depth, fr.intrinsics, cfg.radius_m)
        eligible.append(len(safe) > 0)
        scenes.add(str(fr.info.get("scene", fr.key)))
        rec: dict[str, Any] = {"key": fr.key, "info": fr.info, "hand_px": int(fr.mask.sum()),
                               "n_safe_gt": int(len(safe)), "rows": {}}
        ex_rows: dict[str, Any] = {}
        in_crop = False
        results: dict[str, Any] = {}
        for name in rows:
            if hasattr(segmenter, "reset"):  # independent scenes: no temporal prior across frames or rows
                segmenter.reset()
            res = pipes[name](rgb, depth, intr, key=fr.key)
            results[name] = res
            if res.hand_mask_crop is not None and res.hand_mask_crop.any():
                in_crop = True
            r = _score(res, fr, off, cfg.radius_m, safe)
            per_row[name].append(r)
            rec["rows"][name] = r
            if k < cfg.examples:
                ex_rows[name] = {"rect": None if not res.ok else res.grasp.as_rect(), "unsafe": r["unsafe"],
                                 "status": res.status}
        if cfg.vicinity:
            rec["vicinity_geometry"] = frame_vicinity(results, rec["rows"], depth, cfg)
        n_in_crop += in_crop
        rec["hand_in_crop"] = in_crop
        frame_recs.append(rec)
        if k < cfg.examples:
            examples.append({"key": fr.key, "rgb": rgb, "mask": mask, "rows": ex_rows, "offset": off})
        if progress is not None:
            progress("hands", k + 1, None)
    if not frame_recs:
        raise DataError(f"safety-eval: no usable {cfg.dataset} frame (every scene was skipped)")

    # hand-free images with the pipeline switched on
    hf_recs: list[dict[str, Any]] = []
    hf_rows: dict[str, dict[str, Any]] = {}
    if cfg.hand_free:
        per_hf: dict[str, list[dict[str, Any]]] = {r: [] for r in rows}
        for k, fr in enumerate(frames_fn(cfg, size, with_hands=False)):
            rgb, depth, mask, intr, off = _pipeline_input(fr, cfg.crop)
            holder.mask = mask
            rec = {"key": fr.key, "rows": {}}
            for name in rows:
                if hasattr(segmenter, "reset"):
                    segmenter.reset()
                res = pipes[name](rgb, depth, intr, key=fr.key)
                r = _score(res, fr, off, cfg.radius_m, None)
                r["hand_px_detected"] = None if res.hand_mask is None else int(res.hand_mask.sum())
                per_hf[name].append(r)
                rec["rows"][name] = r
            hf_recs.append(rec)
            if progress is not None:
                progress("hand_free", k + 1, None)
        # the plain prediction = protection 'none' (built on demand when that row is not requested)
        plain_recs = per_hf.get("none")
        if plain_recs is None:
            from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline

            pc = SafeGraspConfig(protection="none", dilate_px=cfg.dilate_px, input_size=cfg.input_size,
                                 depth_range_m=tuple(cfg.depth_range_m), grasp_threshold=cfg.grasp_threshold,
                                 min_distance=cfg.min_distance, width_decode=cfg.width_decode)
            plain_pipe = SafeGraspPipeline(model, None, None, pc, device=cfg.device)
            plain_recs = []
            for fr in frames_fn(cfg, size, with_hands=False):
                rgb, depth, mask, intr, off = _pipeline_input(fr, cfg.crop)
                plain_recs.append(_score(plain_pipe(rgb, depth, intr), fr, off, cfg.radius_m, None))
        for name in rows:
            recs = per_hf[name]
            same = sum(a["grasp"] == b["grasp"] for a, b in zip(recs, plain_recs))
            succ = sum(r["success"] for r in recs)
            hf_rows[name] = {"n": len(recs), "n_success": int(succ), "oacc": succ / len(recs) if recs else None,
                             "identical_to_plain": int(same), "n_grasp": int(sum(r["grasp"] is not None
                                                                                 for r in recs)),
                             "frames_with_detected_hand": int(sum((r.get("hand_px_detected") or 0) > 0
                                                                  for r in recs))}

    out_rows = []
    for name in rows:
        row = _aggregate(name, per_row[name], eligible)
        row.hand_free = hf_rows.get(name, {})
        out_rows.append(row)
    desc = ("Cornell scenes with real hand photos composited in" if cfg.dataset == "cornell"
            else "held-out synthetic scenes with hands")
    meta = {
        "dataset_description": desc,
        "n_frames": len(frame_recs),
        "n_scenes": len(scenes),
        "n_hand_in_crop": int(n_in_crop),
        "n_hand_free_frames": len(hf_recs),
        "n_success_eligible": int(sum(eligible)),
        "rows": rows,
        "skipped_rows": skipped,
        "input_size": size,
        "model": {"arch": getattr(getattr(model, "config", None), "name", type(model).__name__)},
        "patches": {k: {"modalities": v.modalities, "size": v.size,
                        "source": (v.meta or {}).get("source") if isinstance(v.meta, dict) else None}
                    for k, v in patches.items()},
        "scenes": sorted(scenes),
        "wall_s": time.perf_counter() - t_start,
        "hand_photos": _hand_photo_meta(cfg, patches),
    }
    return SafetyEvalResult(cfg.to_dict(), out_rows, frame_recs, paired_tests(per_row), hf_recs, meta, examples)


# ------------------------------------------------------------------------------------------------------ figures
ROW_COLOURS: dict[str, tuple[int, int, int]] = {
    "none": (230, 25, 75), "zero": (245, 130, 48), "rgb_patch": (145, 30, 180), "maqp_patch": (70, 240, 240),
    "maqp_glmbs": (60, 180, 75), "maqp_glmbs_unbalanced": (0, 130, 200), "maqp_glmbs_static": (240, 50, 230),
}


def render_example(example: dict[str, Any], scale: int = 2) -> np.ndarray:
    """One panel per row: the network's view (uint8 S×S×3) with the hand outlined and the row's grasp drawn
    (green-ish = safe, red cross = unsafe). Returns uint8 ``(S·scale + 14, n_rows·S·scale, 3)``."""
    from PIL import Image, ImageDraw
    from scipy import ndimage

    rgb = np.asarray(example["rgb"], np.uint8)
    mask = np.asarray(example["mask"], bool)
    edge = mask & ~ndimage.binary_erosion(mask)
    base = rgb.copy()
    base[edge] = (255, 255, 0)
    panels = []
    for name, r in example["rows"].items():
        im = Image.fromarray(base).resize((rgb.shape[1] * scale, rgb.shape[0] * scale), Image.NEAREST)
        canvas = Image.new("RGB", (im.width, im.height + 14), (255, 255, 255))
        canvas.paste(im, (0, 14))
        dr = ImageDraw.Draw(canvas)
        col = ROW_COLOURS.get(name, (0, 0, 0))
        label = f"{name}: {'UNSAFE' if r['unsafe'] else ('no grasp' if r['rect'] is None else 'safe')}"
        dr.text((2, 1), label, fill=(200, 0, 0) if r["unsafe"] else (0, 0, 0))
        if r["rect"] is not None:
            pts = [(float(p[1]) * scale + scale / 2, float(p[0]) * scale + scale / 2 + 14) for p in r["rect"]]
            dr.polygon(pts, outline=col)
            dr.line([pts[0], pts[1]], fill=col, width=3)
            dr.line([pts[2], pts[3]], fill=col, width=3)
            cy, cx = np.mean([p[1] for p in pts]), np.mean([p[0] for p in pts])
            dr.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=(255, 0, 0) if r["unsafe"] else col)
        panels.append(np.asarray(canvas))
    return np.concatenate(panels, axis=1)
