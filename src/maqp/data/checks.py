"""Bounds on what the loaders accept: image sizes, rectangle coordinates, depth units.

Every reader of an image file (the dataset loaders and the ``replay:DIR`` frame source) goes through
:func:`read_pil_image`, :func:`read_tiff_array` or :func:`read_npy_array`, so that a corrupt, truncated or huge file
ends as one :class:`~maqp.errors.DataError` naming the file, never as a raw PIL / tifffile / NumPy exception:

* images larger than :data:`MAX_IMAGE_PIXELS` (50 Mpx; the largest image of the supported data sets is Jacquard's
  1024×1024) are refused from their header, before any pixel is decoded (this also replaces PIL's
  ``DecompressionBombError``/``Warning``);
* an empty (0-pixel) image, a truncated or corrupt file are refused.

Rectangle files: a coordinate whose magnitude exceeds :data:`MAX_RECT_COORD` pixels (``1e300`` and the like) is a
DataError naming the file and line (:func:`check_rect_values`); at sample time a rectangle corner more than one image
size outside the image is a DataError naming the file too (:func:`check_rects_in_image`).

Depth (metres): :func:`depth_problem` reports depth that does not look like metres: readings above
:data:`MAX_DEPTH_M` (no depth camera reads 10 km: ``1e30`` is a corrupt file or a unit error) or a median valid
reading above :data:`MM_MEDIAN_M` (20 m: millimetres). What the datasets do with the report is described in
:meth:`maqp.data.GraspDataset.sample` (warn, or refuse with ``DataConfig.strict_depth``).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
import numpy as np

from maqp.errors import DataError

__all__ = ["MAX_IMAGE_PIXELS", "MAX_RECT_COORD", "MAX_DEPTH_M", "MM_MEDIAN_M", "DepthUnitsWarning",
           "check_image_size", "read_pil_image", "read_tiff_array", "read_npy_array", "check_rect_values",
           "check_rects_in_image", "depth_problem"]

#: the largest image (pixels, H×W) any loader decodes: 50 Mpx, far above the 1024×1024 of the largest data set.
MAX_IMAGE_PIXELS = 50_000_000
#: the largest magnitude (pixels) of a rectangle coordinate in a rectangle / grasp file.
MAX_RECT_COORD = 1.0e5
#: a depth reading above this (metres) is not a measurement (corrupt file or wrong units).
MAX_DEPTH_M = 1.0e4
#: a median valid depth above this (metres) means the depth is in millimetres (or another unit), not metres.
MM_MEDIAN_M = 20.0


class DepthUnitsWarning(UserWarning):
    """Depth that does not look like metres was accepted (``DataConfig.strict_depth`` / ``--strict-depth``
    refuses it instead)."""


def check_image_size(height: int, width: int, path: str | os.PathLike, what: str) -> None:
    """DataError naming ``path`` if an ``height×width`` image is empty or larger than :data:`MAX_IMAGE_PIXELS`."""
    h, w = int(height), int(width)
    if h <= 0 or w <= 0:
        raise DataError(f"{what} {path} is empty ({w}×{h} pixels)")
    if h * w > MAX_IMAGE_PIXELS:
        raise DataError(f"{what} {path} is {w}×{h} pixels ({h * w / 1e6:.0f} Mpx), larger than the "
                        f"{MAX_IMAGE_PIXELS / 1e6:.0f} Mpx limit of maqp's loaders (corrupt header, or not a camera "
                        f"image): refused without decoding it")


def read_pil_image(path: str | os.PathLike, what: str, modes: tuple[str, ...] | None = None,
                   convert: str | None = None) -> tuple[np.ndarray, str]:
    """Decode an image file with PIL, bounded: ``(array, original mode)``.

    ``modes``: the accepted PIL modes (another one is a DataError naming the file); ``convert``: convert to this
    mode after the check. Missing, corrupt, truncated, empty or too large (:data:`MAX_IMAGE_PIXELS`) files are a
    :class:`DataError` naming the file.
    """
    from PIL import Image

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{what} not found: {p}")
    try:
        with warnings.catch_warnings():
            # our own bound is stricter; PIL's bomb check must not print a warning on the way
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(p) as im:
                w, h = im.size
                check_image_size(h, w, p, what)
                im.load()
                mode = im.mode
                if modes is not None and mode not in modes:
                    raise DataError(f"{what} {p} has mode {mode!r}; expected one of {', '.join(modes)}")
                arr = np.asarray(im.convert(convert) if convert is not None and mode != convert else im)
    except DataError:
        raise
    except Image.DecompressionBombError as e:  # PIL's own check (over 2x its limit) already fires in Image.open
        raise DataError(f"{what} {p} is larger than the {MAX_IMAGE_PIXELS / 1e6:.0f} Mpx limit of maqp's loaders "
                        f"({_short(e)}): refused without decoding it") from None
    except Exception as e:  # noqa: BLE001 - PIL raises many types (OSError, SyntaxError, zlib.error, ...) on bad files
        raise DataError(f"cannot read {what} {p} (corrupt, truncated or not an image): {_short(e)}") from None
    return arr, mode


def read_tiff_array(path: str | os.PathLike, what: str) -> np.ndarray:
    """Read a TIFF with tifffile, bounded (the size comes from the header first); DataError naming the file."""
    import tifffile

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{what} not found: {p}")
    try:
        with tifffile.TiffFile(str(p)) as tf:
            if not tf.series:
                raise DataError(f"cannot read {what} {p} (corrupt, truncated or not a TIFF): it holds no image")
            shape = tuple(int(v) for v in tf.series[0].shape)
            _check_array_size(shape, p, what)
            arr = tf.series[0].asarray()
    except DataError:
        raise
    except Exception as e:  # noqa: BLE001 - tifffile raises many types for corrupt files
        raise DataError(f"cannot read {what} {p} (corrupt, truncated or not a TIFF): {_short(e)}") from None
    return np.asarray(arr)


def read_npy_array(path: str | os.PathLike, what: str) -> np.ndarray:
    """Read a ``.npy`` file (no pickles), bounded (the shape comes from the header first); DataError naming it."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{what} not found: {p}")
    try:
        mm = np.load(p, mmap_mode="r", allow_pickle=False)
        _check_array_size(tuple(mm.shape), p, what)
        arr = np.array(mm)
    except DataError:
        raise
    except Exception as e:  # noqa: BLE001 - ValueError, OSError, EOFError, ... for bad files
        raise DataError(f"cannot read {what} {p} (corrupt, truncated or not a .npy array): {_short(e)}") from None
    return arr


def _check_array_size(shape: tuple[int, ...], p: Path, what: str) -> None:
    if len(shape) < 2:
        raise DataError(f"{what} {p} holds an array of shape {shape}, expected an H×W image")
    n = int(np.prod(shape, dtype=np.float64))
    if n == 0:
        raise DataError(f"{what} {p} is empty (shape {shape})")
    if n > MAX_IMAGE_PIXELS:
        raise DataError(f"{what} {p} holds {n / 1e6:.0f} M values (shape {shape}), more than the "
                        f"{MAX_IMAGE_PIXELS / 1e6:.0f} Mpx limit of maqp's loaders: refused without reading it")


def _short(e: BaseException) -> str:
    """One line of an exception's text."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def check_rect_values(values: np.ndarray, linenos: list[int] | np.ndarray, path: str | os.PathLike) -> None:
    """DataError naming ``path`` and the first line whose finite value exceeds :data:`MAX_RECT_COORD` in magnitude.

    ``values``: ``(L, K)`` numbers, one row per file line (non-finite values are left to the caller's skip rule).
    """
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(v) & (np.abs(v) > MAX_RECT_COORD)
    if bad.any():
        k = int(np.nonzero(bad.any(axis=1))[0][0])
        raise DataError(f"rectangle file {path}, line {int(linenos[k])}: value {v[k][bad[k]][0]:.6g} is out of "
                        f"range (|value| <= {MAX_RECT_COORD:g} px): the file is corrupt")


def check_rects_in_image(rects: np.ndarray, shape: tuple[int, int], where: str) -> None:
    """DataError (``where`` names the item / file) when a rectangle corner lies more than one image size outside the
    ``H×W`` image: such a rectangle is not a grasp in this image (corrupt file, or the wrong image)."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 2)
    if r.size == 0:
        return
    h, w = float(shape[0]), float(shape[1])
    bad = (r[:, 0] < -h) | (r[:, 0] > 2 * h) | (r[:, 1] < -w) | (r[:, 1] > 2 * w)
    if bad.any():
        k = int(np.nonzero(bad)[0][0])
        raise DataError(f"{where}: rectangle {k // 4} has a corner at (row {r[k, 0]:.6g}, col {r[k, 1]:.6g}), "
                        f"far outside the {int(h)}×{int(w)} image: the rectangle file is corrupt or belongs to "
                        f"another image")


def depth_problem(depth: np.ndarray, missing: np.ndarray) -> tuple[str | None, np.ndarray]:
    """Check that ``depth`` (``H×W``) looks like metres: ``(problem or None, absurd)``.

    ``missing``: the pixels without a reading (already excluded). ``absurd``: bool ``H×W``, the readings above
    :data:`MAX_DEPTH_M`. The problem is a short text: absurd readings, or a median valid reading above
    :data:`MM_MEDIAN_M` (millimetres).
    """
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        absurd = ~missing & (d > MAX_DEPTH_M)
    n = int(np.count_nonzero(absurd))
    if n:
        return (f"{n} depth reading(s) above {MAX_DEPTH_M:g} m (largest {float(np.max(d[absurd])):.3g}); no depth "
                f"camera reads that far: the file is corrupt or not in metres"), absurd
    v = d[~missing]
    if v.size == 0:
        return None, absurd
    if v.size > 20_000:  # the median of a regular subsample: the same verdict, ~10× faster on 640×480
        v = v[:: v.size // 20_000]
    med = float(np.median(v))
    if med > MM_MEDIAN_M:
        return (f"median valid depth {med:.4g} m (> {MM_MEDIAN_M:g} m) looks like millimetres, not metres"), absurd
    return None, absurd
