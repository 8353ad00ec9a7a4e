"""The Cornell Grasp Dataset (spec §2.1) and its depth-TIFF generation.

Layout: ``ROOT/<NN>/pcdNNNN{r.png, d.tiff, cpos.txt}`` (folders ``01``..``10``; the point clouds ``pcdNNNN.txt`` are
only needed once, by :func:`generate_cornell_depth`). The index is ``sorted(glob(ROOT/*/pcd*cpos.txt))`` as strings,
so the seeded split reproduces the reference test set. Depth ``pcdNNNNd.tiff`` is float32 metres, RGB
``pcdNNNNr.png``.

Rectangle files hold 4 lines ``x y`` (column, row; floats) per rectangle; each point becomes
``(row, col) = (round(y), round(x))`` (Python/NumPy round-half-to-even, like the reference). A rectangle with any
non-finite value (the real files contain ``NaN NaN`` lines) is skipped whole; the count is kept per item
(``dataset.skipped_rects``, ``dataset.skipped_rects_by_item``) and logged once per dataset. A file whose number of
non-blank lines is not a multiple of 4, or holding a value that is not a number, raises :class:`DataError`. Items
whose every rectangle was skipped are dropped from the index (``dataset.skipped_items``; the reference would crash
on them).
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from maqp.data.base import GraspDataset
from maqp.data.checks import check_rect_values, read_pil_image, read_tiff_array
from maqp.data.config import DataConfig
from maqp.data.registry import register_dataset
from maqp.errors import DataError

__all__ = [
    "CornellDataset",
    "CornellRecord",
    "parse_cornell_rects",
    "read_depth_tiff",
    "read_rgb_png",
    "read_cornell_pcd",
    "generate_cornell_depth",
    "DepthGenerationResult",
]

log = logging.getLogger(__name__)

CORNELL_LAYOUT = ("ROOT/<NN>/pcdNNNNcpos.txt with pcdNNNNd.tiff and pcdNNNNr.png beside it (the Cornell Grasp "
                  "Dataset folders 01..10)")


def parse_cornell_rects(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read a Cornell-format rectangle file.

    Returns:
        ``(rects, skipped)``: float64 ``(N,4,2)`` (row, col) with integer (rounded) values, and the number of
        rectangles skipped because they hold a non-finite value.

    Raises:
        DataError: unreadable file, a line without exactly two numbers, a finite value beyond
        :data:`maqp.data.checks.MAX_RECT_COORD` (``1e300``), or a non-blank line count that is not a multiple of 4
        (each naming the file, and the line where there is one).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise DataError(f"rectangle file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read rectangle file {p}: {e}") from None
    lines = [(k + 1, ln.split()) for k, ln in enumerate(text.splitlines()) if ln.strip()]
    if len(lines) % 4:
        raise DataError(f"rectangle file {p} has {len(lines)} non-blank lines, not a multiple of 4 (4 lines "
                        f"'x y' per rectangle): the file is truncated or corrupt")
    if not lines:
        return np.zeros((0, 4, 2), dtype=np.float64), 0
    for lineno, parts in lines:
        if len(parts) != 2:
            raise DataError(f"rectangle file {p}, line {lineno}: expected two numbers 'x y', got "
                            f"{' '.join(parts)!r}")
    try:
        xy = np.array([parts for _, parts in lines], dtype=np.float64)
    except ValueError:
        for lineno, parts in lines:
            try:
                [float(v) for v in parts]
            except ValueError:
                raise DataError(f"rectangle file {p}, line {lineno}: not a number: {' '.join(parts)!r}") from None
        raise  # pragma: no cover
    check_rect_values(xy, [lineno for lineno, _ in lines], p)  # 1e300 and the like: corrupt, not skipped
    pts = np.round(xy[:, ::-1]).reshape(-1, 4, 2)  # (row, col) = (round(y), round(x))
    ok = np.isfinite(pts).all(axis=(1, 2))
    return np.ascontiguousarray(pts[ok]), int((~ok).sum())


def read_depth_tiff(path: str | os.PathLike) -> np.ndarray:
    """Read a float depth TIFF (``H×W``, metres) as float32; :class:`DataError` naming the file if missing, corrupt,
    truncated or larger than :data:`maqp.data.checks.MAX_IMAGE_PIXELS`."""
    p = Path(path)
    d = read_tiff_array(p, "depth TIFF")
    if d.ndim == 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if d.ndim != 2 or d.size == 0:
        raise DataError(f"cannot read depth TIFF {p}: it holds an array of shape {d.shape}, expected a "
                        f"single-channel H×W image (corrupt or not a depth file)")
    if not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
        raise DataError(f"depth TIFF {p} holds {d.dtype} values, expected numbers (metres)")
    return d.astype(np.float32, copy=False)


def read_rgb_png(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit colour image as uint8 ``H×W×3`` (grey/RGBA/palette converted); :class:`DataError` naming the
    file if missing, corrupt, truncated or larger than :data:`maqp.data.checks.MAX_IMAGE_PIXELS`."""
    arr, _ = read_pil_image(path, "RGB image", modes=("RGB", "RGBA", "L", "P", "LA"), convert="RGB")
    return np.ascontiguousarray(arr, dtype=np.uint8)


@dataclass(eq=False)
class CornellRecord:
    """Per-item files and parsed rectangles of a Cornell-layout item."""

    rects_path: Path
    depth_path: Path
    rgb_path: Path
    rects: np.ndarray = field(repr=False)
    skipped: int = 0


@register_dataset("cornell")
class CornellDataset(GraspDataset):
    """Cornell grasp dataset (``.index``: ids ``'<NN>/pcdNNNN'``; ``.records``: :class:`CornellRecord`).

    Args:
        root: the dataset folder (holding ``01``..``10``).
        config: pipeline settings.
    """

    def __init__(self, root: str | os.PathLike | None = None, config: DataConfig | None = None) -> None:
        super().__init__(config)
        if root is None:
            raise DataError("cornell: a dataset root folder is required (--root)")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"cornell: dataset folder not found: {self.root} (expected {CORNELL_LAYOUT})")
        files = sorted(glob.glob(os.path.join(str(self.root), "*", "pcd*cpos.txt")))
        if not files:
            raise DataError(f"cornell: no pcd*cpos.txt files under {self.root}/*/ (expected {CORNELL_LAYOUT})")
        index, records, dropped = [], [], []
        for f in files:
            rects, skipped = parse_cornell_rects(f)
            depth = f.replace("cpos.txt", "d.tiff")
            rec = CornellRecord(Path(f), Path(depth), Path(depth.replace("d.tiff", "r.png")), rects, skipped)
            item = os.path.relpath(f, self.root)[: -len("cpos.txt")]
            if rects.shape[0] == 0:
                dropped.append(item)
                continue
            index.append(item.replace(os.sep, "/"))
            records.append(rec)
        self.index, self.records = index, records
        self.skipped_items: list[str] = dropped
        self._report_skips()

    def _report_skips(self) -> None:
        n_rects = self.skipped_rects
        if n_rects or self.skipped_items:
            log.warning("%s: skipped %d grasp rectangle(s) with non-finite values in %d file(s)%s", self.root,
                        n_rects, sum(1 for r in self.records if r.skipped),
                        f"; dropped {len(self.skipped_items)} item(s) without any valid rectangle: "
                        f"{self.skipped_items[:5]}" if self.skipped_items else "")

    @property
    def skipped_rects(self) -> int:
        """Rectangles skipped (non-finite values) over the items of this dataset."""
        return int(sum(r.skipped for r in self.records))

    @property
    def skipped_rects_by_item(self) -> dict[str, int]:
        """``{item id: skipped rectangles}`` for the items that had any."""
        return {i: r.skipped for i, r in zip(self.index, self.records) if r.skipped}

    def load_rects(self, i: int) -> np.ndarray:
        return self.records[i].rects.copy()

    def load_depth(self, i: int) -> np.ndarray:
        p = self.records[i].depth_path
        if not p.is_file():
            raise DataError(f"depth file not found: {p} (generate the depth TIFFs from the point clouds with "
                            f"`maqp data cornell-depth {self.root}`)")
        return read_depth_tiff(p)

    def load_rgb(self, i: int) -> np.ndarray:
        return read_rgb_png(self.records[i].rgb_path)


# ---------------------------------------------------------------------------------------------- depth generation
def read_cornell_pcd(path: str | os.PathLike, shape: tuple[int, int] = (480, 640)) -> np.ndarray:
    """Depth image ``H×W`` float32 (metres, 0 = no point) from an ASCII Cornell PCD file.

    Every line with exactly 5 whitespace fields whose first field is a number (``x y z rgb index``) sets pixel
    ``(index // W, index % W)`` to the Euclidean norm ``sqrt(x²+y²+z²) / 1000`` (millimetres -> metres; not z).
    """
    p = Path(path)
    h, w = int(shape[0]), int(shape[1])
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read point cloud {p}: {e}") from None
    a = _fast_points(text)
    if a is None:  # general rule, line by line
        vals = []
        for ln in text.splitlines():
            parts = ln.split()
            if len(parts) != 5:
                continue
            try:
                float(parts[0])
            except ValueError:
                continue
            vals.append(parts)
        if not vals:
            raise DataError(f"point cloud {p} has no 'x y z rgb index' lines")
        try:
            a = np.array(vals, dtype=np.float64)
        except ValueError as e:
            raise DataError(f"point cloud {p} has a malformed point line: {e}") from None
    img = np.zeros((h, w), dtype=np.float64)
    idx = a[:, 4].astype(np.int64)
    if (idx < 0).any() or (idx >= h * w).any():
        raise DataError(f"point cloud {p}: pixel index out of range for a {h}×{w} image")
    img.reshape(-1)[idx] = np.sqrt((a[:, :3] ** 2).sum(axis=1)) / 1000.0
    return img.astype(np.float32)


def _fast_points(text: str) -> np.ndarray | None:
    """``(N,5)`` points when every non-blank line after the ``DATA`` header line is 5 numbers, else ``None``."""
    k = text.find("\nDATA")
    if k < 0:
        return None
    start = text.find("\n", k + 1)
    body = text[start + 1:] if start >= 0 else ""
    n_lines = sum(1 for ln in body.splitlines() if ln.strip())
    if n_lines == 0:
        return None
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # older NumPy warns (and stops) at the first non-number
        try:
            arr = np.fromstring(body, dtype=np.float64, sep=" ")
        except ValueError:  # NumPy >= 2 raises instead
            return None
    if arr.size != 5 * n_lines or len(body.split()) != arr.size:
        return None
    return arr.reshape(-1, 5)


@dataclass
class DepthGenerationResult:
    """Outcome of :func:`generate_cornell_depth`: TIFFs written and point clouds skipped (TIFF already there)."""

    written: list[Path]
    skipped: list[Path]


def _pcd_files(root: Path) -> list[Path]:
    found = set(glob.glob(os.path.join(str(root), "*", "pcd*[0-9].txt")))
    found |= set(glob.glob(os.path.join(str(root), "pcd*[0-9].txt")))
    return [Path(f) for f in sorted(found)]


def generate_cornell_depth(root: str | os.PathLike, overwrite: bool = False, shape: tuple[int, int] = (480, 640),
                           progress: Callable[[int, int], None] | None = None) -> DepthGenerationResult:
    """Write ``pcdNNNNd.tiff`` (float32 metres) next to every point cloud ``pcdNNNN.txt`` under ``root`` (spec §2.1).

    Each image is :func:`read_cornell_pcd` followed by :func:`maqp.data.inpaint.inpaint_missing` of the zero pixels
    (harmonic fill instead of OpenCV Navier-Stokes; see that module). Existing TIFFs are kept unless ``overwrite``.
    Files are written atomically (hidden temporary file ``.NAMEd.tiff.tmp`` in the same folder, fsync, rename); a
    failed or interrupted write removes its temporary file.

    Args:
        root: Cornell folder (``root/<NN>/pcdNNNN.txt``, or the point clouds directly in ``root``).
        overwrite: regenerate existing TIFFs.
        shape: ``(H, W)`` of the images (Cornell: 480×640).
        progress: called as ``progress(done, total)`` after each file.

    Raises:
        DataError: missing folder, no point cloud, unreadable/empty point cloud.
    """
    import tifffile

    from maqp.data.inpaint import inpaint_missing

    r = Path(root)
    if not r.is_dir():
        raise DataError(f"cornell-depth: folder not found: {r}")
    files = _pcd_files(r)
    if not files:
        raise DataError(f"cornell-depth: no point clouds pcdNNNN.txt under {r} or {r}/*/ (expected the Cornell "
                        f"layout ROOT/<NN>/pcdNNNN.txt)")
    written, skipped = [], []
    for k, f in enumerate(files):
        out = f.with_name(f.stem + "d.tiff")
        if out.exists() and not overwrite:
            skipped.append(f)
        else:
            img = read_cornell_pcd(f, shape)
            try:
                img = inpaint_missing(img, img == 0)
            except DataError as e:
                raise DataError(f"point cloud {f}: {e}") from None
            tmp = out.with_name(f".{out.name}.tmp")
            try:
                with open(tmp, "wb") as fh:
                    tifffile.imwrite(fh, img.astype(np.float32))
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, out)
            except BaseException as e:  # a failed or interrupted write leaves no temporary file behind
                tmp.unlink(missing_ok=True)
                if isinstance(e, OSError):
                    raise DataError(f"cannot write {out}: {e.strerror or e}") from None
                raise
            written.append(out)
        if progress is not None:
            progress(k + 1, len(files))
    return DepthGenerationResult(written, skipped)
