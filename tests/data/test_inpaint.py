import numpy as np
import pytest

from maqp.data.inpaint import inpaint_missing, missing_depth_mask
from maqp.errors import DataError


def test_linear_depth_is_recovered_in_interior_holes():
    yy, xx = np.mgrid[0:40, 0:50]
    ramp = (0.8 + 0.01 * yy - 0.004 * xx).astype(np.float32)
    holed = ramp.copy()
    holed[10:18, 5:30] = 0          # a block
    holed[25, 40] = 0               # a single pixel
    holed[30:33, 12:14] = np.nan    # NaN also counts as missing
    out = inpaint_missing(holed)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, ramp, atol=1e-5)


def test_fill_stays_within_known_range_and_keeps_known_pixels():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 1.5, size=(30, 30))
    m = rng.random((30, 30)) < 0.3
    m[0, :] = True  # holes on the border too
    out = inpaint_missing(np.where(m, 0.0, d))
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out[~m], d[~m])
    assert out[m].min() >= d[~m].min() and out[m].max() <= d[~m].max()
    # a missing pixel is the mean of its 4 neighbours (discrete harmonic)
    r, c = np.argwhere(m[1:-1, 1:-1])[0] + 1
    assert out[r, c] == pytest.approx(np.mean([out[r - 1, c], out[r + 1, c], out[r, c - 1], out[r, c + 1]]))


def test_masks_and_errors():
    d = np.array([[1.0, -1.0], [np.inf, 0.0]])
    np.testing.assert_array_equal(missing_depth_mask(d), [[False, True], [True, True]])
    np.testing.assert_allclose(inpaint_missing(d), 1.0, rtol=1e-12)
    full = np.ones((4, 4), np.float32)
    np.testing.assert_array_equal(inpaint_missing(full), full)
    with pytest.raises(DataError, match="no valid pixel"):
        inpaint_missing(np.zeros((4, 4)))
    with pytest.raises(DataError, match="shape"):
        inpaint_missing(full, np.zeros((3, 4), bool))
    assert inpaint_missing(np.array([[1, 0], [3, 3]], np.uint16)).dtype == np.float32


def test_one_valid_pixel_fills_fast_with_its_value():
    """A 480×640 depth with one valid pixel was a 77 s / 814 MB sparse solve; the too-large hole now takes the
    nearest valid pixel (measured here: well under a second)."""
    import time

    d = np.zeros((480, 640), np.float32)
    d[240, 320] = 0.7
    t0 = time.perf_counter()
    out = inpaint_missing(d)
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.0, f"took {elapsed:.2f} s"
    np.testing.assert_array_equal(out, np.float32(0.7))


def test_large_holes_take_the_nearest_value_small_ones_stay_harmonic():
    from maqp.data.inpaint import MAX_HARMONIC_HOLE

    yy, xx = np.mgrid[0:400, 0:400]
    ramp = (0.8 + 0.001 * yy).astype(np.float64)
    holed = ramp.copy()
    holed[:, :200] = 0  # one 80 000-px hole (> MAX_HARMONIC_HOLE): nearest valid pixel = column 200 of its row
    holed[300:305, 300:305] = 0  # a small interior hole: harmonic, exact on a ramp
    assert 400 * 200 > MAX_HARMONIC_HOLE
    out = inpaint_missing(holed)
    np.testing.assert_allclose(out[:, :200], np.repeat(ramp[:, 200:201], 200, axis=1))
    np.testing.assert_allclose(out[300:305, 300:305], ramp[300:305, 300:305], atol=1e-9)
    assert out.min() >= ramp[:, 200:].min() and out.max() <= ramp.max()
