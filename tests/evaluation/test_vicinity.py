"""The vicinity metric on hand-made maps with known answers (rings in px and in 3-D, relative-to-zero, edge cases)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from maqp.data.camera import Intrinsics, distance_to_mask_m
from maqp.errors import ConfigError, DataError
from maqp.evaluation.vicinity import (
    aggregate_vicinity,
    crop_depth,
    grasp_distance_summary,
    hand_distance_map,
    ring_key,
    vicinity_metrics,
)

S = 32


def _dot_mask(r: int = 10, c: int = 10) -> np.ndarray:
    m = np.zeros((S, S), bool)
    m[r, c] = True
    return m


def test_ring_key() -> None:
    assert ring_key(0.02) == "2cm" and ring_key(0.05) == "5cm" and ring_key(0.025) == "2.5cm"


def test_pixel_ring_membership_and_known_statistics() -> None:
    m = _dot_mask()
    q = np.zeros((S, S))
    q[10, 13] = 1.0  # distance 3 px: in the 5-px ring
    q[14, 10] = 0.5  # distance 4 px: in it
    q[10, 16] = 0.9  # distance 6 px: outside the 5-px ring, inside the 10-px ring
    q[30, 30] = 2.0  # far: sets the normalisation
    res = vicinity_metrics(q, m, radii_m=(0.005, 0.01), px_per_m=1000.0)
    assert res["valid"] and res["geometry"] == "px" and res["unit"] == "px" and res["fallback"] == "no depth"
    r5, r10 = res["rings"]["0.5cm"], res["rings"]["1cm"]
    assert r5["radius"] == pytest.approx(5.0) and r10["radius"] == pytest.approx(10.0)
    # lattice points with dx² + dy² <= 25, minus the hand pixel itself
    assert r5["n_px"] == 80
    p = r5["protected"]
    assert p["max_raw"] == pytest.approx(1.0) and p["max"] == pytest.approx(0.5)
    assert p["mean_raw"] == pytest.approx(1.5 / 80) and p["mean"] == pytest.approx(0.75 / 80)
    assert r10["protected"]["max_raw"] == pytest.approx(1.0)
    assert r5["zero"] is None and r5["vs_zero"] is None


def test_relative_to_zeroing_alone() -> None:
    m = _dot_mask()
    q_zero = np.zeros((S, S))
    q_zero[10, 12] = 2.0  # the zero row leaves a 2.0 peak next to the hand
    q_zero[30, 30] = 2.0
    q_prot = np.zeros((S, S))
    q_prot[10, 12] = 0.5  # the patch lowered it to 0.5
    q_prot[30, 30] = 2.0
    res = vicinity_metrics(q_prot, m, q_zero=q_zero, q_clean=q_zero, radii_m=(0.005,), px_per_m=1000.0)
    v = res["rings"]["0.5cm"]["vs_zero"]
    assert v["max_raw_ratio"] == pytest.approx(0.25) and v["max_raw_diff"] == pytest.approx(-1.5)
    assert v["max_ratio"] == pytest.approx(0.25) and v["max_diff"] == pytest.approx(0.25 - 1.0)
    assert res["rings"]["0.5cm"]["vs_clean"]["max_raw_ratio"] == pytest.approx(0.25)
    # a zero row that leaves nothing in the ring: ratio undefined (NaN), the difference still defined
    res2 = vicinity_metrics(q_prot, m, q_zero=np.where(np.arange(S)[None] < 20, 0.0, 1.0) * np.ones((S, S)),
                            radii_m=(0.005,), px_per_m=1000.0)
    v2 = res2["rings"]["0.5cm"]["vs_zero"]
    assert math.isnan(v2["max_raw_ratio"]) and v2["max_raw_diff"] == pytest.approx(0.5)


def test_exclude_mask_leaves_pixels_out() -> None:
    m = _dot_mask()
    excl = np.zeros((S, S), bool)
    excl[9:12, 9:12] = True  # the 1-px dilated, zeroed hand
    res = vicinity_metrics(np.ones((S, S)), m, radii_m=(0.005,), px_per_m=1000.0, exclude_mask=excl)
    assert res["rings"]["0.5cm"]["n_px"] == 80 - 8


def _flat_intr(f: float = 100.0) -> Intrinsics:
    return Intrinsics(fx=f, fy=f, cx=(S - 1) / 2, cy=(S - 1) / 2, width=S, height=S)


def test_metric_ring_on_a_flat_table_matches_pixels_times_depth() -> None:
    # table at 1 m, f = 100 px: 1 px = 1 cm on the table; the hand lies on the table (same depth)
    m = np.zeros((S, S), bool)
    m[:, :10] = True
    depth = np.ones((S, S))
    intr = _flat_intr()
    res = vicinity_metrics(np.zeros((S, S)), m, depth=depth, intrinsics=intr, radii_m=(0.02, 0.05))
    assert res["geometry"] == "3d" and res["unit"] == "m" and res["fallback"] is None
    # columns 10 and 11 are within 2 cm (≈ 1 px = 1 cm, up to the perspective of a 1-m plane)
    assert res["rings"]["2cm"]["n_px"] == 2 * S
    assert res["rings"]["5cm"]["n_px"] == 5 * S
    dm = hand_distance_map(m, depth, intr, "3d")
    ref = distance_to_mask_m(np.array([[16.0, 20.0], [3.0, 25.0]]), m, depth, intr)
    assert dm.distance[16, 20] == pytest.approx(ref[0]) and dm.distance[3, 25] == pytest.approx(ref[1])
    lat = hand_distance_map(m, depth, intr, "lateral")
    assert lat.geometry == "lateral" and lat.distance[16, 20] == pytest.approx(0.11)


def test_metric_ring_of_a_raised_hand_is_empty_in_3d_but_not_laterally() -> None:
    m = np.zeros((S, S), bool)
    m[:, :10] = True
    depth = np.ones((S, S))
    depth[m] = 0.9  # the hand hovers 10 cm above the table
    depth[5, 12] = 0.0  # a hole next to the hand takes its neighbours' depth (the table)
    intr = _flat_intr()
    q = np.random.default_rng(0).random((S, S))
    res = vicinity_metrics(q, m, depth=depth, intrinsics=intr, radii_m=(0.02,))
    r = res["rings"]["2cm"]
    assert r["n_px"] == 0 and r["reason"] == "empty ring" and math.isnan(r["protected"]["max"])
    lat = vicinity_metrics(q, m, depth=depth, intrinsics=intr, radii_m=(0.02,), geometry="lateral")
    assert lat["geometry"] == "lateral" and lat["rings"]["2cm"]["n_px"] == 2 * S


def test_empty_and_full_masks_give_documented_nan_results() -> None:
    q = np.random.default_rng(1).random((S, S))
    empty = vicinity_metrics(q, np.zeros((S, S), bool), q_zero=q)
    assert not empty["valid"] and empty["reason"] == "no hand in the crop"
    assert all(math.isnan(v) for v in empty["rings"]["2cm"]["protected"].values())
    assert math.isnan(empty["rings"]["5cm"]["vs_zero"]["max_ratio"])
    full = vicinity_metrics(q, np.ones((S, S), bool), depth=np.ones((S, S)), intrinsics=_flat_intr())
    assert not full["valid"] and full["reason"] == "hand covers the whole crop"
    assert full["rings"]["2cm"]["n_px"] == 0


def test_fallbacks_and_bad_inputs() -> None:
    m = _dot_mask()
    q = np.zeros((S, S))
    assert vicinity_metrics(q, m, depth=np.ones((S, S)))["fallback"] == "no intrinsics"
    assert vicinity_metrics(q, m, depth=np.zeros((S, S)), intrinsics=_flat_intr())["fallback"] == \
        "no valid depth pixel in the crop"
    with pytest.raises(DataError, match="does not match"):
        vicinity_metrics(np.zeros((S, S + 1)), m)
    with pytest.raises(DataError, match="intrinsics"):
        vicinity_metrics(q, m, depth=np.ones((S, S)), intrinsics=Intrinsics(100, 100, 5, 5, 10, 10))
    with pytest.raises(ConfigError):
        vicinity_metrics(q, m, radii_m=(0.0,))
    with pytest.raises(ConfigError):
        hand_distance_map(m, geometry="euclid")


def test_aggregate_over_frames_counts_and_sign_test() -> None:
    m = _dot_mask()
    recs = []
    for k in range(6):
        q_zero = np.zeros((S, S))
        q_zero[10, 12] = 1.0
        q_zero[30, 30] = 1.0
        q_prot = q_zero.copy()
        q_prot[10, 12] = 0.2 if k < 5 else 1.0  # lower than zeroing in 5 frames, equal in one
        recs.append(vicinity_metrics(q_prot, m, q_zero=q_zero, radii_m=(0.005,), px_per_m=1000.0))
    recs.append(vicinity_metrics(np.zeros((S, S)), np.zeros((S, S), bool), q_zero=np.zeros((S, S))))
    recs.append(None)
    agg = aggregate_vicinity(recs)
    assert agg["n_frames"] == 8 and agg["n_valid"] == 6 and agg["n_invalid"] == 2
    assert agg["invalid_reasons"] == {"no hand in the crop": 1, "not computed": 1}
    assert agg["geometry"] == {"px": 6}
    r = agg["rings"]["0.5cm"]
    assert r["n"] == 6 and r["max_raw_mean"] == pytest.approx((5 * 0.2 + 1.0) / 6)
    assert r["n_below_zero"] == 5 and r["n_above_zero"] == 0
    assert r["p_sign_vs_zero"] == pytest.approx(2 * 0.5 ** 5)
    assert r["max_raw_ratio_vs_zero_median"] == pytest.approx(0.2)
    assert r["max_raw_diff_vs_zero_mean"] == pytest.approx(-0.8 * 5 / 6)


def test_grasp_distance_summary() -> None:
    s = grasp_distance_summary([0.0, 0.01, 0.02, 0.03, 0.04, None, float("inf"), float("nan")])
    assert s["n"] == 5 and s["n_missing"] == 3
    assert s["median_m"] == pytest.approx(0.02) and s["p10_m"] == pytest.approx(0.004)
    e = grasp_distance_summary([None])
    assert e["n"] == 0 and math.isnan(e["median_m"])


def test_crop_depth_nearest_resize() -> None:
    d = np.arange(64, dtype=np.float64).reshape(8, 8)
    assert np.array_equal(crop_depth(d, 2, 2, 4, 4), d[2:6, 2:6])
    up = crop_depth(d, 0, 0, 4, 8)
    assert up.shape == (8, 8) and np.array_equal(up[::2, ::2], d[:4, :4])
    with pytest.raises(DataError):
        crop_depth(d, 6, 6, 4, 4)
