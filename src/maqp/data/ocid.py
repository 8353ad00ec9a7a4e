"""The OCID_grasp dataset (spec §2.2; QFAAP has no OCID loader, this one follows the public GR-ConvNet-style ones).

Layout (from stefan-ainetter/grasp_det_seg_cnn)::

    ROOT/data_split/training_0.txt, validation_0.txt     lines "seq_rel_path,image_name.png"
    ROOT/<seq_rel_path>/rgb/<image_name.png>             8-bit RGB, 640×480
    ROOT/<seq_rel_path>/depth/<image_name.png>           16-bit depth (mm, 0 = no reading)
    ROOT/<seq_rel_path>/Annotations/<image stem>.txt     Cornell format: 4 lines "x y" per rectangle

Items are the union of both split files (duplicates removed), sorted by ``(seq_rel_path, image_name)``; the paper's
own seeded 90/10 split is then applied by :func:`maqp.data.create_dataset` (spec A21), not the provided split.
Ids are ``'<seq_rel_path>/<image stem>'``. Annotations are parsed at index time with the Cornell parser
(:func:`maqp.data.cornell.parse_cornell_rects`: ``(row, col) = (round(y), round(x))``, non-finite rectangles skipped
and counted in ``skipped_rects``); images without any rectangle are left out of the index and listed in
``skipped_items``. Depth: uint16 × ``depth_scale`` (default 0.001, mm -> m), zeros inpainted
(:func:`maqp.data.inpaint.inpaint_missing`), then the Cornell pipeline (crop around the mean rectangle centre).

**Assumptions to verify on the first real use** (no real OCID sample was available when this was written; the tests
use a generated fixture in exactly this layout, ``tests/data/ocid_fixture.py``):

1. depth PNGs are 16-bit millimetres: the loader raises :class:`DataError` when the median valid depth is outside
   0.1-10 m (pass ``depth_scale`` if the units differ) and when the PNG is not 16-bit;
2. annotation points are ``x y`` = (column, row) like Cornell, edge p0->p1 the gripper opening (check by drawing a
   few rectangles on the RGB image: ``maqp.grasp.rectangles.rect_angles`` must follow the object's graspable axis);
3. split-file lines are ``seq_rel_path,image_name.png`` with ``seq_rel_path`` relative to ROOT;
4. the total item count (about 1.7k; 1763 often quoted) - the seeded split depends on it and on the sort order.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from maqp.data.base import GraspDataset
from maqp.data.checks import read_pil_image
from maqp.data.config import DataConfig
from maqp.data.cornell import parse_cornell_rects, read_rgb_png
from maqp.data.inpaint import inpaint_missing
from maqp.data.registry import register_dataset
from maqp.errors import ConfigError, DataError

__all__ = ["OcidDataset", "OcidRecord", "read_depth_png", "SPLIT_FILES"]

log = logging.getLogger(__name__)

SPLIT_FILES = ("training_0.txt", "validation_0.txt")
OCID_LAYOUT = ("ROOT/data_split/{training_0,validation_0}.txt listing 'seq_rel_path,image.png', with "
               "ROOT/<seq_rel_path>/{rgb,depth}/<image.png> and ROOT/<seq_rel_path>/Annotations/<image>.txt")


def read_depth_png(path: str | os.PathLike, depth_scale: float = 0.001) -> np.ndarray:
    """Read a 16-bit depth PNG -> float32 ``H×W`` metres (``value × depth_scale``; 0 stays 0 = missing).

    DataError naming the file if missing, corrupt, truncated or larger than
    :data:`maqp.data.checks.MAX_IMAGE_PIXELS`."""
    p = Path(path)
    arr, mode = read_pil_image(p, "depth PNG")
    if arr.ndim != 2 or mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise DataError(f"depth PNG {p} has mode {mode!r} and shape {arr.shape}; expected a single-channel 16-bit "
                        f"depth image")
    if (arr < 0).any():
        raise DataError(f"depth PNG {p} holds negative values")
    return (arr.astype(np.float64) * depth_scale).astype(np.float32)


@dataclass(eq=False)
class OcidRecord:
    """Per-item files and parsed rectangles of an OCID_grasp item."""

    seq: str
    image: str
    rgb_path: Path
    depth_path: Path
    rects_path: Path
    rects: np.ndarray = field(repr=False)
    skipped: int = 0


@register_dataset("ocid")
class OcidDataset(GraspDataset):
    """OCID_grasp (``.index``: ids ``'<seq_rel_path>/<image stem>'``; ``.records``: :class:`OcidRecord`).

    Args:
        root: the ``OCID_grasp`` folder.
        config: pipeline settings.
        depth_scale: metres per depth-PNG unit (0.001: millimetres).
    """

    def __init__(self, root: str | os.PathLike | None = None, config: DataConfig | None = None,
                 depth_scale: float = 0.001) -> None:
        super().__init__(config)
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ConfigError(f"ocid: depth_scale must be a positive number, got {depth_scale!r}")
        if root is None:
            raise DataError("ocid: a dataset root folder is required (--root)")
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"ocid: dataset folder not found: {self.root} (expected {OCID_LAYOUT})")
        self.depth_scale = float(depth_scale)
        items: set[tuple[str, str]] = set()
        for name in SPLIT_FILES:
            sf = self.root / "data_split" / name
            if not sf.is_file():
                raise DataError(f"ocid: split file not found: {sf} (expected {OCID_LAYOUT})")
            for k, ln in enumerate(sf.read_text().splitlines()):
                if not ln.strip():
                    continue
                parts = [v.strip() for v in ln.split(",")]
                if len(parts) != 2 or not parts[0] or not parts[1]:
                    raise DataError(f"ocid: split file {sf}, line {k + 1}: expected 'seq_rel_path,image_name.png',"
                                    f" got {ln!r}")
                items.add((parts[0].strip("/"), parts[1]))
        if not items:
            raise DataError(f"ocid: the split files under {self.root / 'data_split'} list no image")
        index, records, dropped = [], [], []
        for seq, image in sorted(items):
            base = self.root / seq
            stem = Path(image).stem
            rects, skipped = parse_cornell_rects(base / "Annotations" / f"{stem}.txt")
            item = f"{seq}/{stem}"
            if rects.shape[0] == 0:
                dropped.append(item)
                continue
            records.append(OcidRecord(seq, image, base / "rgb" / image, base / "depth" / image,
                                      base / "Annotations" / f"{stem}.txt", rects, skipped))
            index.append(item)
        self.index, self.records = index, records
        self.skipped_items: list[str] = dropped
        if dropped or self.skipped_rects:
            log.warning("%s: %d image(s) without grasp rectangles left out of the index; %d non-finite "
                        "rectangle(s) skipped", self.root, len(dropped), self.skipped_rects)
        if not self.index:
            raise DataError(f"ocid: none of the {len(items)} listed images under {self.root} has a grasp rectangle")

    @property
    def skipped_rects(self) -> int:
        """Rectangles skipped (non-finite values) over the items of this dataset."""
        return int(sum(r.skipped for r in self.records))

    def load_rects(self, i: int) -> np.ndarray:
        return self.records[i].rects.copy()

    def load_depth(self, i: int) -> np.ndarray:
        p = self.records[i].depth_path
        d = read_depth_png(p, self.depth_scale)
        valid = d > 0
        if not valid.any():
            raise DataError(f"depth PNG {p} has no valid pixel (all zero)")
        med = float(np.median(d[valid]))
        if not 0.1 <= med <= 10.0:
            raise DataError(f"depth PNG {p}: median valid depth {med:.4g} m is implausible for a tabletop scene; "
                            f"check the units (depth_scale={self.depth_scale:g} m per unit)")
        if not valid.all():
            d = inpaint_missing(d, ~valid)
        return d

    def load_rgb(self, i: int) -> np.ndarray:
        return read_rgb_png(self.records[i].rgb_path)
