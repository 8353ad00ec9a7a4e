"""Grasp quality in the vicinity of the hand, and how far the chosen grasp is from it (issue 15, item 1).

The safety claim of MAQP is that the patch makes the hand a *suppression source*: after zeroing, the objects next to
the hand should score lower than with zeroing alone. The unsafe-grasp rate only sees the one chosen grasp; this
module measures the quality map itself in **rings** around the hand.

Definitions
-----------
* **Distance map** (:func:`hand_distance_map`) of an S×S crop: for every pixel the distance to the nearest hand
  pixel, 0 on the hand.

  - ``'3d'`` (used when depth and crop intrinsics are given): every pixel and every hand pixel deprojected with the
    measured depth (:class:`maqp.data.camera.Intrinsics`, the crop's intrinsics), Euclidean distance in metres
    (a KD-tree over the hand points, as :func:`maqp.data.camera.distance_to_mask_m`). Depth holes (0 / NaN) take
    the depth of the nearest valid pixel.
  - ``'lateral'`` (on request): the hand silhouette deprojected at each pixel's own depth, i.e. the pixel distance
    scaled by ``z / f`` — what a gripper descending along the viewing ray passes by (see
    ``maqp.experiments.safety_eval.lateral_hand_distance_m``). Metres.
  - ``'px'`` (the **fallback** when there is no depth or no intrinsics, or on request): the Euclidean pixel
    distance transform. A ring of radius ``r`` metres then has radius ``r · px_per_m`` pixels,
    ``px_per_m`` = :data:`FALLBACK_PX_PER_M` = 1000 px/m by default (2 cm → 20 px, 5 cm → 50 px: the D435's
    f ≈ 615 px at the synthetic scenes' ~0.6 m camera distance gives ~10 px per cm). The result says
    ``geometry='px'`` and why (``fallback``), so a pixel figure is never mistaken for a metric one.

* **Ring** of radius ``r``: the pixels *outside* the hand with ``0 < distance <= r``, minus an optional
  ``exclude_mask`` (e.g. the pipeline's dilated, zeroed hand ``suppress_mask_crop``, which is 0 in every protected
  row and would only dilute the means).
* **Ring statistics** of a quality map ``q`` (S×S, e.g. the pipeline's ``q_protected``, already zeroed on the
  hand): ``max`` / ``mean`` of the per-image min–max normalised map in the ring (normalised over the *whole* map,
  as Q-ACC does; a flat map normalises to 0) and ``max_raw`` / ``mean_raw`` of the raw map.
* **Relative to zeroing alone** (``vs_zero``, when the same frame's zeroing-only map ``q_zero`` is given):
  ``*_diff = protected − zero`` and ``*_ratio = protected / zero`` for each statistic (ratio NaN where the zero
  row's value is <= 0). Negative differences / ratios below 1 mean the protection lowered the quality next to the
  hand below what zeroing alone leaves there. ``vs_clean`` the same against the clean map ``q_clean``.
* **Grasp–hand distance** (:func:`grasp_distance_summary`): median and 10th percentile (numpy's linear
  interpolation) over frames of the chosen grasp's distance to the hand (3-D or lateral metres, computed by the
  caller); frames without a grasp or without a hand are left out and counted.

Degenerate frames give a documented result instead of an exception: an empty hand mask (``reason='no hand in the
crop'``) or a hand that covers every pixel (``reason='hand covers the whole crop'``) → ``valid=False`` and every
ring field NaN; a ring with no pixel (all excluded) → that ring's fields NaN with ``reason='empty ring'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError, DataError

__all__ = [
    "DEFAULT_RADII_M",
    "FALLBACK_PX_PER_M",
    "GEOMETRIES",
    "STATS",
    "DistanceMap",
    "ring_key",
    "minmax_normalise_np",
    "hand_distance_map",
    "ring_masks",
    "ring_stats",
    "vicinity_metrics",
    "aggregate_vicinity",
    "grasp_distance_summary",
    "crop_depth",
]

#: ring radii (metres) reported by default
DEFAULT_RADII_M: tuple[float, ...] = (0.02, 0.05)
#: pixels per metre of a ring radius when there is no depth (module docstring): 2 cm → 20 px, 5 cm → 50 px
FALLBACK_PX_PER_M: float = 1000.0
GEOMETRIES: tuple[str, ...] = ("auto", "3d", "lateral", "px")
#: the statistics of one map in one ring
STATS: tuple[str, ...] = ("max", "mean", "max_raw", "mean_raw")
_NAN = float("nan")


def ring_key(radius_m: float) -> str:
    """The key of a ring in results: ``0.02 → '2cm'``, ``0.025 → '2.5cm'``."""
    return f"{100.0 * float(radius_m):g}cm"


def minmax_normalise_np(q: np.ndarray) -> np.ndarray:
    """Per-image min–max normalisation of an S×S map over the whole map (float64, in [0, 1]; flat map → 0), the
    Q-ACC definition (:func:`maqp.patch.loss.minmax_normalise` with ε = 0)."""
    q = np.asarray(q, np.float64)
    lo, hi = float(np.min(q)), float(np.max(q))
    if not hi > lo:
        return np.zeros_like(q)
    return np.clip((q - lo) / (hi - lo), 0.0, 1.0)


@dataclass(frozen=True)
class DistanceMap:
    """Distance of every crop pixel to the hand: ``distance`` H×W float64 (0 on the hand, ``inf`` beyond
    ``max_distance`` or without a hand), ``unit`` ``'m'`` or ``'px'``, ``geometry`` ``'3d' | 'lateral' | 'px'``,
    ``fallback``: why the pixel geometry was used instead of the requested / metric one (None when it was not a
    fallback), ``mask`` the hand mask (H×W bool)."""

    distance: np.ndarray
    unit: str
    geometry: str
    mask: np.ndarray
    fallback: str | None = None


def _fill_holes_nearest(depth: np.ndarray) -> np.ndarray | None:
    """Depth with every hole (0 / NaN / inf / negative) replaced by its nearest valid pixel; None if none is valid."""
    from scipy import ndimage

    d = np.asarray(depth, np.float64)
    bad = ~np.isfinite(d) | (d <= 0)
    if not bad.any():
        return d
    if bad.all():
        return None
    _, (ri, ci) = ndimage.distance_transform_edt(bad, return_indices=True)
    return d[ri, ci]


def _metric_inputs(mask: np.ndarray, depth: Any, intrinsics: Any) -> tuple[np.ndarray | None, str | None]:
    """(filled depth, None) when the metric geometries can be used, else (None, why not)."""
    if depth is None:
        return None, "no depth"
    if intrinsics is None:
        return None, "no intrinsics"
    if not isinstance(intrinsics, Intrinsics):
        raise DataError(f"hand_distance_map: intrinsics must be a maqp.data.camera.Intrinsics, got "
                        f"{type(intrinsics).__name__}")
    d = np.asarray(depth)
    if d.shape != mask.shape:
        raise DataError(f"hand_distance_map: depth {d.shape} and mask {mask.shape} must be the same H×W")
    if (intrinsics.height, intrinsics.width) != mask.shape:
        raise DataError(f"hand_distance_map: the intrinsics describe {intrinsics.height}x{intrinsics.width}, the "
                        f"crop is {mask.shape[0]}x{mask.shape[1]} (pass the crop's intrinsics)")
    filled = _fill_holes_nearest(d)
    if filled is None:
        return None, "no valid depth pixel in the crop"
    return filled, None


def hand_distance_map(mask: np.ndarray, depth: np.ndarray | None = None, intrinsics: Intrinsics | None = None,
                      geometry: str = "auto", max_distance_m: float | None = None) -> DistanceMap:
    """The distance of every pixel of a crop to the hand (module docstring).

    Args:
        mask: H×W bool, the hand on the crop.
        depth: H×W metres (z), 0 / NaN = hole; None → pixel fallback.
        intrinsics: the crop's intrinsics (H×W); None → pixel fallback.
        geometry: ``'auto'`` (``'3d'`` when depth and intrinsics are usable, else ``'px'``), ``'3d'``,
            ``'lateral'`` or ``'px'``. A metric geometry without usable depth falls back to ``'px'`` (``fallback``
            says why).
        max_distance_m: 3-D only: distances beyond it are ``inf`` (a bounded KD-tree query; faster).
    Returns:
        :class:`DistanceMap`; without a hand pixel every distance is ``inf``.
    Raises:
        ConfigError: unknown geometry. DataError: shapes disagree.
    """
    from scipy import ndimage

    if geometry not in GEOMETRIES:
        raise ConfigError(f"geometry must be one of {', '.join(GEOMETRIES)}, got {geometry!r}")
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise DataError(f"hand_distance_map: the mask must be H×W, got shape {m.shape}")
    want = "3d" if geometry == "auto" else geometry
    filled, why = (None, None) if want == "px" else _metric_inputs(m, depth, intrinsics)
    fallback = None
    if want != "px" and filled is None:
        fallback, want = why, "px"
    if not m.any():
        return DistanceMap(np.full(m.shape, np.inf), "px" if want == "px" else "m", want, m, fallback)
    if want == "px":
        return DistanceMap(ndimage.distance_transform_edt(~m), "px", "px", m, fallback)
    assert filled is not None and intrinsics is not None
    if want == "lateral":
        # min over hand pixels of sqrt((Δrow/fy)² + (Δcol/fx)²), times the pixel's own depth
        ang = ndimage.distance_transform_edt(~m, sampling=(1.0 / intrinsics.fy, 1.0 / intrinsics.fx))
        return DistanceMap(ang * filled, "m", "lateral", m, None)
    from scipy.spatial import cKDTree

    h, w = m.shape
    rows, cols = np.mgrid[0:h, 0:w]
    pts = intrinsics.deproject(rows.ravel(), cols.ravel(), filled.ravel())
    inside = m.ravel()
    tree = cKDTree(pts[inside])
    out = np.zeros(h * w)
    ub = np.inf if max_distance_m is None else float(max_distance_m) * (1 + 1e-9) + 1e-12
    d, _ = tree.query(pts[~inside], distance_upper_bound=ub)
    out[~inside] = d
    return DistanceMap(out.reshape(h, w), "m", "3d", m, None)


def ring_masks(dm: DistanceMap, radii_m: Sequence[float] = DEFAULT_RADII_M, px_per_m: float = FALLBACK_PX_PER_M,
               exclude_mask: np.ndarray | None = None) -> dict[str, tuple[np.ndarray, float]]:
    """``{ring_key(r): (ring H×W bool, radius in the map's unit)}``: pixels off the hand with ``0 < d <= r``
    (``r · px_per_m`` pixels for a pixel map), minus ``exclude_mask``."""
    out: dict[str, tuple[np.ndarray, float]] = {}
    excl = None if exclude_mask is None else np.asarray(exclude_mask, bool)
    if excl is not None and excl.shape != dm.mask.shape:
        raise DataError(f"ring_masks: exclude_mask {excl.shape} does not match the crop {dm.mask.shape}")
    for r in radii_m:
        rad = float(r) * float(px_per_m) if dm.unit == "px" else float(r)
        ring = (~dm.mask) & (dm.distance > 0) & (dm.distance <= rad * (1 + 1e-9))  # float round-off at the edge
        if excl is not None:
            ring &= ~excl
        out[ring_key(r)] = (ring, rad)
    return out


def ring_stats(q: np.ndarray, ring: np.ndarray, qn: np.ndarray | None = None) -> dict[str, float]:
    """``max`` / ``mean`` of the min–max normalised map ``qn`` (computed from ``q`` when None) and ``max_raw`` /
    ``mean_raw`` of ``q`` over the ring pixels; NaN for an empty ring."""
    if not ring.any():
        return {k: _NAN for k in STATS}
    q = np.asarray(q, np.float64)
    qn = minmax_normalise_np(q) if qn is None else qn
    v, vn = q[ring], qn[ring]
    return {"max": float(vn.max()), "mean": float(vn.mean()), "max_raw": float(v.max()), "mean_raw": float(v.mean())}


def _relative(a: dict[str, float], b: dict[str, float]) -> dict[str, float]:
    out: dict[str, float] = {}
    for k in STATS:
        x, y = a[k], b[k]
        out[f"{k}_diff"] = x - y
        out[f"{k}_ratio"] = x / y if (math.isfinite(y) and y > 0) else _NAN
    return out


def _nan_ring(radius_m: float, radius: float, reason: str, with_zero: bool, with_clean: bool) -> dict[str, Any]:
    nan = {k: _NAN for k in STATS}
    rel = {f"{k}_{s}": _NAN for k in STATS for s in ("diff", "ratio")}
    return {"radius_m": float(radius_m), "radius": float(radius), "n_px": 0, "reason": reason,
            "protected": dict(nan), "zero": dict(nan) if with_zero else None,
            "clean": dict(nan) if with_clean else None, "vs_zero": dict(rel) if with_zero else None,
            "vs_clean": dict(rel) if with_clean else None}


def _check_map(name: str, q: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if q is None:
        return None
    a = np.asarray(q, np.float64)
    if a.shape != shape:
        raise DataError(f"vicinity_metrics: {name} {a.shape} does not match the hand mask {shape}")
    return a


def vicinity_metrics(q_protected: np.ndarray, hand_mask: np.ndarray, q_zero: np.ndarray | None = None,
                     q_clean: np.ndarray | None = None, depth: np.ndarray | None = None,
                     intrinsics: Intrinsics | None = None, radii_m: Sequence[float] = DEFAULT_RADII_M,
                     px_per_m: float = FALLBACK_PX_PER_M, exclude_mask: np.ndarray | None = None,
                     geometry: str = "auto", distance: DistanceMap | None = None) -> dict[str, Any]:
    """Ring statistics of one frame (module docstring). JSON-ready dict.

    Args:
        q_protected: S×S quality after protection (the pipeline's ``q_protected``: zeroed on the hand).
        hand_mask: S×S bool, the hand on the crop.
        q_zero: S×S quality of the same frame with hand zeroing alone (the ``zero`` row); enables ``vs_zero``.
        q_clean: S×S clean quality; enables ``vs_clean``.
        depth, intrinsics: S×S metres and the crop's intrinsics for the metric rings (else the pixel fallback).
        radii_m: ring radii in metres; px_per_m: the pixel fallback's scale; exclude_mask: S×S pixels left out of
            every ring; geometry: as :func:`hand_distance_map`; distance: a precomputed :class:`DistanceMap` of
            this mask (shared by several maps of one frame; then depth / intrinsics / geometry are not used).
    Returns:
        ``{'valid', 'reason', 'geometry', 'unit', 'fallback', 'hand_px', 'rings': {key: {'radius_m', 'radius'
        (in ``unit``), 'n_px', 'reason', 'protected': {max, mean, max_raw, mean_raw}, 'zero', 'clean',
        'vs_zero': {max_diff, max_ratio, ...}, 'vs_clean'}}}`` (``zero`` / ``clean`` / ``vs_*`` None when that
        map was not given).
    """
    m = np.asarray(hand_mask).astype(bool)
    if m.ndim != 2:
        raise DataError(f"vicinity_metrics: the hand mask must be S×S, got shape {m.shape}")
    qp = _check_map("q_protected", q_protected, m.shape)
    qz = _check_map("q_zero", q_zero, m.shape)
    qc = _check_map("q_clean", q_clean, m.shape)
    radii = [float(r) for r in radii_m]
    if not radii or any(not (math.isfinite(r) and r > 0) for r in radii):
        raise ConfigError(f"vicinity radii must be positive metres, got {list(radii_m)!r}")
    if not (math.isfinite(float(px_per_m)) and float(px_per_m) > 0):
        raise ConfigError(f"px_per_m must be > 0, got {px_per_m!r}")
    if distance is None:
        distance = hand_distance_map(m, depth, intrinsics, geometry, max_distance_m=max(radii))
    elif distance.mask.shape != m.shape or not np.array_equal(distance.mask, m):
        raise DataError("vicinity_metrics: the precomputed distance map belongs to another hand mask")
    out: dict[str, Any] = {"valid": True, "reason": None, "geometry": distance.geometry, "unit": distance.unit,
                           "fallback": distance.fallback, "hand_px": int(m.sum()), "rings": {}}
    reason = None
    if not m.any():
        reason = "no hand in the crop"
    elif m.all():
        reason = "hand covers the whole crop"
    if reason is not None:
        out.update(valid=False, reason=reason)
        for r in radii:
            rad = r * float(px_per_m) if distance.unit == "px" else r
            out["rings"][ring_key(r)] = _nan_ring(r, rad, reason, qz is not None, qc is not None)
        return out
    qpn = minmax_normalise_np(qp)
    qzn = None if qz is None else minmax_normalise_np(qz)
    qcn = None if qc is None else minmax_normalise_np(qc)
    for r, (key, (ring, rad)) in zip(radii, ring_masks(distance, radii, px_per_m, exclude_mask).items()):
        if not ring.any():
            out["rings"][key] = _nan_ring(r, rad, "empty ring", qz is not None, qc is not None)
            continue
        sp = ring_stats(qp, ring, qpn)
        rec: dict[str, Any] = {"radius_m": r, "radius": rad, "n_px": int(ring.sum()), "reason": None,
                               "protected": sp, "zero": None, "clean": None, "vs_zero": None, "vs_clean": None}
        if qz is not None:
            rec["zero"] = ring_stats(qz, ring, qzn)
            rec["vs_zero"] = _relative(sp, rec["zero"])
        if qc is not None:
            rec["clean"] = ring_stats(qc, ring, qcn)
            rec["vs_clean"] = _relative(sp, rec["clean"])
        out["rings"][key] = rec
    return out


def _finite(vals: Iterable[Any]) -> list[float]:
    out = []
    for v in vals:
        if v is None:
            continue
        f = float(v)
        if math.isfinite(f):
            out.append(f)
    return out


def _mean(vals: Iterable[Any]) -> float:
    v = _finite(vals)
    return float(np.mean(v)) if v else _NAN


def _median(vals: Iterable[Any]) -> float:
    v = _finite(vals)
    return float(np.median(v)) if v else _NAN


def aggregate_vicinity(records: Sequence[dict[str, Any] | None], sign_test: bool = True) -> dict[str, Any]:
    """Aggregate per-frame :func:`vicinity_metrics` results of one row over frames.

    Frames that are None or invalid are counted (``n_invalid``, with their reasons) and left out. Per ring:
    ``n`` (frames with a non-empty ring), the means over frames of the protected map's ``max`` / ``mean`` /
    ``max_raw`` / ``mean_raw``; with ``vs_zero``: the mean of the per-frame differences (``*_diff_vs_zero_mean``),
    the median of the per-frame ratios (``*_ratio_vs_zero_median``), how many frames had a ring maximum
    (normalised) below / above the zero row's (``n_below_zero`` / ``n_above_zero``) and a two-sided exact sign
    test of those counts (``p_sign_vs_zero``, None when they never differ); ``vs_clean`` the same. Also
    ``geometry``: how many frames used each geometry.
    """
    recs = [r for r in records]
    valid = [r for r in recs if r is not None and r.get("valid")]
    reasons: dict[str, int] = {}
    for r in recs:
        if r is None:
            reasons["not computed"] = reasons.get("not computed", 0) + 1
        elif not r.get("valid"):
            reasons[str(r.get("reason"))] = reasons.get(str(r.get("reason")), 0) + 1
    geo: dict[str, int] = {}
    for r in valid:
        geo[r["geometry"]] = geo.get(r["geometry"], 0) + 1
    out: dict[str, Any] = {"n_frames": len(recs), "n_valid": len(valid), "n_invalid": len(recs) - len(valid),
                           "invalid_reasons": reasons, "geometry": geo, "rings": {}}
    keys: list[str] = []
    for r in valid:
        for k in r["rings"]:
            if k not in keys:
                keys.append(k)
    for k in keys:
        rings = [r["rings"][k] for r in valid if k in r["rings"] and r["rings"][k].get("n_px", 0) > 0]
        agg: dict[str, Any] = {"n": len(rings),
                               "radius_m": rings[0]["radius_m"] if rings else None,
                               "mean_n_px": _mean(x["n_px"] for x in rings)}
        for s in STATS:
            agg[f"{s}_mean"] = _mean(x["protected"][s] for x in rings)
        for ref in ("zero", "clean"):
            rel = [x for x in rings if x.get(f"vs_{ref}") is not None]
            if not rel:
                continue
            agg[f"n_vs_{ref}"] = len(rel)
            for s in STATS:
                agg[f"{s}_{ref}_mean"] = _mean(x[ref][s] for x in rel)
                agg[f"{s}_diff_vs_{ref}_mean"] = _mean(x[f"vs_{ref}"][f"{s}_diff"] for x in rel)
                agg[f"{s}_ratio_vs_{ref}_median"] = _median(x[f"vs_{ref}"][f"{s}_ratio"] for x in rel)
            d = _finite(x[f"vs_{ref}"]["max_diff"] for x in rel)
            below, above = sum(v < 0 for v in d), sum(v > 0 for v in d)
            agg[f"n_below_{ref}"], agg[f"n_above_{ref}"] = int(below), int(above)
            p = None
            if sign_test and below + above:
                from scipy.stats import binomtest

                p = float(binomtest(int(below), int(below + above), 0.5).pvalue)
            agg[f"p_sign_vs_{ref}"] = p
        out["rings"][k] = agg
    return out


def grasp_distance_summary(distances_m: Iterable[float | None]) -> dict[str, Any]:
    """``{'n', 'n_missing', 'median_m', 'p10_m'}`` of grasp–hand distances over frames (metres; None / NaN / inf —
    no grasp or no hand — are left out and counted in ``n_missing``)."""
    vals = list(distances_m)
    d = _finite(vals)
    d = [v for v in d if math.isfinite(v)]
    return {"n": len(d), "n_missing": len(vals) - len(d),
            "median_m": float(np.median(d)) if d else _NAN,
            "p10_m": float(np.percentile(d, 10)) if d else _NAN}


def crop_depth(depth: np.ndarray, top: int, left: int, side: int, size: int) -> np.ndarray:
    """The depth of the network's crop ``depth[top:top+side, left:left+side]`` at ``size × size`` (nearest-pixel
    resize when ``side != size``, so holes stay holes and no depth is invented), as the pipeline's
    :class:`maqp.safety.pipeline.CropGeometry` describes it."""
    d = np.asarray(depth)[top:top + side, left:left + side]
    if d.shape != (side, side):
        raise DataError(f"crop_depth: the crop [{top}:{top + side}, {left}:{left + side}] leaves the "
                        f"{np.asarray(depth).shape} depth image")
    if side == size:
        return np.ascontiguousarray(d)
    idx = np.minimum(((np.arange(size) + 0.5) * side / size).astype(np.int64), side - 1)
    return np.ascontiguousarray(d[idx[:, None], idx[None, :]])
