"""The Jacquard dataset (spec §2.3).

Layout: ``ROOT/<object id>/<view>_<object id>_{RGB.png, perfect_depth.tiff, stereo_depth.tiff, mask.png,
grasps.txt}`` (the TIFFs are float32, LZW-compressed: read with tifffile + imagecodecs). The index is
``sorted(glob(ROOT/*/*_grasps.txt))``; ids are ``'<object id>/<view>_<object id>'``.

Grasp lines are ``x;y;theta_deg;opening;jaw``; each becomes a rectangle with centre ``(row, col) = (y, x)``, angle
``-theta·pi/180``, length = opening, width = jaw (:func:`maqp.grasp.rectangles.grasps_to_rects`), in full-image
pixels. There is no crop (``geometry = 'whole'``): the whole image is rotated about its centre, zoomed and resized to
``S``; rectangles are scaled by ``S / image size`` (the actual size; 1024 in the real data), then rotated and
zoomed about ``(S//2, S//2)`` (see :mod:`maqp.data.pipeline`).

``depth='perfect'`` (default, the reference) reads the rendered depth; ``depth='stereo'`` the simulated stereo
depth, whose missing pixels (stored as -1) are inpainted (:func:`maqp.data.inpaint.inpaint_missing`). Lines with a
non-finite value are skipped and counted (``dataset.skipped_rects`` after the items were loaded; per item in
``load_rects``). The grasp files are parsed lazily (the full dataset has ~54k of them).
"""

from __future__ import annotations

import glob
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maqp.data.base import GraspDataset
from maqp.data.checks import check_rect_values
from maqp.data.config import DataConfig
from maqp.data.cornell import read_depth_tiff, read_rgb_png
from maqp.data.inpaint import inpaint_missing, missing_depth_mask
from maqp.data.registry import register_dataset
from maqp.errors import ConfigError, DataError

__all__ = ["JacquardDataset", "JacquardRecord", "parse_jacquard_grasps"]

log = logging.getLogger(__name__)

JACQUARD_LAYOUT = "ROOT/<id>/<view>_<id>_grasps.txt with _RGB.png and _perfect_depth.tiff beside it"


def parse_jacquard_grasps(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read a Jacquard grasp file -> ``(rects (N,4,2) float64 (row, col), skipped)``.

    Raises:
        DataError: unreadable file, a line that is not five ``;``-separated numbers, or a finite value beyond
        :data:`maqp.data.checks.MAX_RECT_COORD` (naming file and line).
    """
    from maqp.grasp.rectangles import grasps_to_rects

    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise DataError(f"grasp file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(f"cannot read grasp file {p}: {e}") from None
    rows, linenos = [], []
    for k, ln in enumerate(text.splitlines()):
        if not ln.strip():
            continue
        parts = ln.strip().split(";")
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            vals = []
        if len(vals) != 5:
            raise DataError(f"grasp file {p}, line {k + 1}: expected 'x;y;theta_deg;opening;jaw', got {ln!r}")
        rows.append(vals)
        linenos.append(k + 1)
    if not rows:
        return np.zeros((0, 4, 2), dtype=np.float64), 0
    a = np.array(rows, dtype=np.float64)
    check_rect_values(a, linenos, p)  # 1e300 and the like: corrupt, not skipped
    ok = np.isfinite(a).all(axis=1)
    a = a[ok]
    x, y, theta, opening, jaw = a.T
    rects = grasps_to_rects(np.stack([y, x], axis=1), -theta / 180.0 * np.pi, opening, jaw)
    return rects, int((~ok).sum())


@dataclass(eq=False)
class JacquardRecord:
    """Per-item files of a Jacquard item."""

    grasps_path: Path
    depth_path: Path
    rgb_path: Path


@register_dataset("jacquard")
class JacquardDataset(GraspDataset):
    """Jacquard grasp dataset (whole-image geometry).

    Args:
        root: the dataset folder (holding one folder per object).
        config: pipeline settings.
        depth: ``'perfect'`` (rendered, default) or ``'stereo'`` (simulated stereo, holes inpainted).
    """

    geometry = "whole"

    def __init__(self, root: str | os.PathLike | None = None, config: DataConfig | None = None,
                 depth: str = "perfect") -> None:
        super().__init__(config)
        if depth not in ("perfect", "stereo"):
            raise ConfigError(f"jacquard: depth must be 'perfect' or 'stereo', got {depth!r}")
        if root is None:
            raise DataError("jacquard: a dataset root folder is required (--root)")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"jacquard: dataset folder not found: {self.root} (expected {JACQUARD_LAYOUT})")
        self.depth_kind = depth
        files = sorted(glob.glob(os.path.join(str(self.root), "*", "*_grasps.txt")))
        if not files:
            hint = (" (this looks like one object folder: pass its parent folder)"
                    if glob.glob(os.path.join(str(self.root), "*_grasps.txt")) else "")
            raise DataError(f"jacquard: no *_grasps.txt files under {self.root}/*/ (expected {JACQUARD_LAYOUT})"
                            f"{hint}")
        self.records = []
        for f in files:
            d = f.replace("grasps.txt", f"{depth}_depth.tiff")
            rgb = f.replace("grasps.txt", "RGB.png")
            self.records.append(JacquardRecord(Path(f), Path(d), Path(rgb)))
        self.index = [os.path.relpath(f, self.root)[: -len("_grasps.txt")].replace(os.sep, "/") for f in files]
        self._skipped: dict[str, int] = {}

    @property
    def skipped_rects(self) -> int:
        """Grasp lines skipped (non-finite values) among the items loaded so far."""
        return int(sum(self._skipped.values()))

    def load_rects(self, i: int) -> np.ndarray:
        rects, skipped = parse_jacquard_grasps(self.records[i].grasps_path)
        if skipped and self.index[i] not in self._skipped:
            log.warning("%s: skipped %d grasp line(s) with non-finite values", self.records[i].grasps_path, skipped)
        self._skipped[self.index[i]] = skipped
        return rects

    def load_depth(self, i: int) -> np.ndarray:
        p = self.records[i].depth_path
        d = read_depth_tiff(p)
        if missing_depth_mask(d).any():
            try:
                d = inpaint_missing(d)
            except DataError as e:
                raise DataError(f"depth TIFF {p}: {e}") from None
        return d

    def load_rgb(self, i: int) -> np.ndarray:
        return read_rgb_png(self.records[i].rgb_path)
