"""Filling missing depth pixels (spec §2.1 step "inpaint the zeros").

The reference uses OpenCV's Navier-Stokes inpainting (``cv2.inpaint(..., 1, cv2.INPAINT_NS)``), which is not a
dependency of maqp. We use **harmonic (Laplace) interpolation** instead: every missing pixel takes the value that
makes the 4-neighbour discrete Laplacian vanish, with the known pixels as Dirichlet boundary values and a reflecting
(Neumann) image border — the 1-px reflected border of the reference. It is solved exactly with one sparse direct
solve (``scipy.sparse.linalg.spsolve``) over the missing pixels only.

Why this one: the Navier-Stokes method transports the image smoothly from the hole boundary into the hole; for the
small, scattered holes of Cornell/OCID depth and radius 1 its result is a smooth continuation of the boundary values,
which is what the harmonic fill computes (it is the steady state of isotropic diffusion, the limit NS approaches on
smooth depth). It is deterministic, linear (so the reference's "divide by max |value|" rescaling is unnecessary),
exact for locally linear depth away from the image border, never leaves the range of the known values (maximum
principle) and takes ~0.1-0.2 s for a 640×480 image with 20 % missing pixels. ``skimage.restoration.
inpaint_biharmonic`` was rejected: several times slower on images with many holes and it can overshoot.

**Bounded cost.** The direct solve grows much faster than linearly with the size of one connected hole: a 640×480
image with a single valid pixel (one 307 199-pixel hole) took 3.6-4.8 s and ~670 MB peak memory on the 2-core
development machine (77 s and 814 MB in the report that found it). So each 4-connected hole larger than
:data:`MAX_HARMONIC_HOLE` pixels (65 536, a 256×256 block: ~0.3 s), and every hole when the holes together exceed
:data:`MAX_HARMONIC_TOTAL` pixels, is filled with the **nearest valid pixel** instead (exact Euclidean nearest, via
``scipy.ndimage.distance_transform_edt``: milliseconds, and it also stays within the range of the known values).
Smaller holes keep the harmonic fill, so the usual sensor holes are filled exactly as before. A 640×480 depth with
one valid pixel now fills in 0.03-0.05 s, about 11 MB (tested: under a second).
"""

from __future__ import annotations

import numpy as np

from maqp.errors import DataError

__all__ = ["inpaint_missing", "missing_depth_mask", "MAX_HARMONIC_HOLE", "MAX_HARMONIC_TOTAL"]

#: a 4-connected hole larger than this (pixels) is filled with the nearest valid pixel, not the harmonic solve.
MAX_HARMONIC_HOLE = 65_536
#: when the holes together exceed this many pixels, every hole is filled with the nearest valid pixel.
MAX_HARMONIC_TOTAL = 2_000_000


def missing_depth_mask(depth: np.ndarray) -> np.ndarray:
    """Bool ``H×W``: pixels without a reading (``<= 0`` or not finite)."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return ~np.isfinite(d) | (d <= 0)


def inpaint_missing(depth: np.ndarray, missing: np.ndarray | None = None) -> np.ndarray:
    """Harmonic fill of the ``missing`` pixels of ``depth`` (``H×W``), returned as a new array of ``depth``'s float
    dtype (float32 for integer input). Holes larger than :data:`MAX_HARMONIC_HOLE` pixels (or all holes, beyond
    :data:`MAX_HARMONIC_TOTAL` missing pixels) take the nearest valid pixel instead (module docstring).

    Args:
        depth: ``H×W`` image.
        missing: bool ``H×W``; default :func:`missing_depth_mask` (``<= 0`` or NaN/inf).

    Raises:
        DataError: when every pixel is missing (nothing to interpolate from).
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    d = np.asarray(depth)
    if d.ndim != 2:
        raise DataError(f"inpaint_missing: expected an H×W depth image, got shape {d.shape}")
    out_dtype = d.dtype if np.issubdtype(d.dtype, np.floating) else np.dtype(np.float32)
    m = missing_depth_mask(d) if missing is None else np.asarray(missing, dtype=bool)
    if m.shape != d.shape:
        raise DataError(f"inpaint_missing: mask shape {m.shape} differs from depth shape {d.shape}")
    out = d.astype(np.float64, copy=True)
    n = int(m.sum())
    if n == 0:
        return out.astype(out_dtype)
    if n == m.size:
        raise DataError("inpaint_missing: the depth image has no valid pixel to inpaint from")
    out[m] = 0.0
    m = _nearest_fill_large_holes(out, m)  # fills the large holes in place; the rest is solved exactly
    n = int(m.sum())
    if n == 0:
        return out.astype(out_dtype)
    h, w = d.shape
    rr, cc = np.nonzero(m)
    lin = np.full((h, w), -1, dtype=np.int64)
    lin[rr, cc] = np.arange(n)
    diag = np.zeros(n)
    rhs = np.zeros(n)
    rows, cols = [np.arange(n)], []
    nbr_rows = []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        r2, c2 = rr + dr, cc + dc
        inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        diag += inside
        src = np.nonzero(inside)[0]
        j = lin[r2[inside], c2[inside]]
        unknown = j >= 0
        nbr_rows.append(src[unknown])
        cols.append(j[unknown])
        known = ~unknown
        np.add.at(rhs, src[known], out[r2[inside][known], c2[inside][known]])
    rows += nbr_rows
    vals = [diag] + [-np.ones(len(c)) for c in cols]
    a = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate([np.arange(n)] + cols))),
                      shape=(n, n))
    out[rr, cc] = spsolve(a, rhs)
    return out.astype(out_dtype)


def _nearest_fill_large_holes(out: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Fill (in ``out``, in place) the holes of ``m`` too large for the direct solve with the nearest valid pixel;
    returns the mask of the holes left for the harmonic solve."""
    from scipy import ndimage

    n = int(m.sum())
    if n <= MAX_HARMONIC_HOLE:
        return m  # no hole can be too large
    if n > MAX_HARMONIC_TOTAL:
        large = m
    else:
        labels, count = ndimage.label(m)  # 4-connectivity: the coupling of the Laplacian
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        sizes[0] = 0
        big = sizes > MAX_HARMONIC_HOLE
        if not big.any():
            return m
        large = big[labels]
    idx = ndimage.distance_transform_edt(m, return_distances=False, return_indices=True)
    out[large] = out[idx[0][large], idx[1][large]]
    return m & ~large
