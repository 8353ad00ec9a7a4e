"""The dataset base class (:class:`GraspDataset`) and the batch collate function.

A subclass implements the loaders (``load_depth``, ``load_rgb``, ``load_rects``, optionally ``load_hand_mask`` and
``crop_center``) and fills ``self.index`` with one str-able id per item (for example a relative path). Any other
per-item state goes into ``self.records``, a list parallel to ``self.index``; :meth:`GraspDataset.select` (used by
the train/test split) subsets both. ``__getitem__`` runs the common pipeline of :mod:`maqp.data.pipeline`.

Augmentation randomness (``DataConfig.random_rotate`` / ``random_zoom``): the draws of item ``i`` come from a fresh
``numpy.random.Generator`` seeded with ``SeedSequence([seed, epoch, i])`` when ``DataConfig.seed`` is set, so they are
a pure function of ``(seed, epoch, i)``: identical in every DataLoader worker layout and across runs. Call
:meth:`GraspDataset.set_epoch` at the start of every epoch (like ``DistributedSampler.set_epoch``), otherwise every
epoch repeats epoch 0's augmentation. With ``seed=None`` each draw uses fresh OS entropy (never reproducible, never
duplicated across workers).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch

from maqp.data.checks import check_rects_in_image
from maqp.data.config import DataConfig
from maqp.data.pipeline import ROTATIONS, Geometry, process_depth, process_mask, process_rects, process_rgb
from maqp.errors import ConfigError, DataError

__all__ = ["GraspDataset", "collate_samples", "SPLITS"]

#: accepted values of the ``split`` argument.
SPLITS = ("all", "train", "test")


class GraspDataset(torch.utils.data.Dataset):
    """Base class of the grasp datasets. ``dataset[i]`` is a dict (see :meth:`sample`).

    Class attributes:
        name: the registry name (set by :func:`maqp.data.register_dataset`).
        geometry: ``'crop'`` (an ``S×S`` window around :meth:`crop_center`) or ``'whole'`` (the whole image resized).
        requires_root: whether :func:`maqp.data.create_dataset` needs a ``root`` folder.
    """

    name: ClassVar[str] = "base"
    geometry: ClassVar[str] = "crop"
    requires_root: ClassVar[bool] = True

    def __init__(self, config: DataConfig | None = None) -> None:
        if config is None:
            config = DataConfig()
        if not isinstance(config, DataConfig):
            raise ConfigError(f"config: expected a maqp.data.DataConfig, got {type(config).__name__}")
        self.config: DataConfig = dataclasses.replace(config)  # a validated private copy
        self.index: list[Any] = []
        self.records: list[Any] | None = None
        self.epoch: int = 0
        self.split: str = "all"
        self.source_indices: np.ndarray = np.zeros(0, dtype=np.int64)
        #: ``{item id: message}`` of the items whose depth did not look like metres (see :meth:`sample`)
        self.depth_warnings: dict[str, str] = {}

    # ------------------------------------------------------------------ loaders (subclasses)
    def __len__(self) -> int:
        return len(self.index)

    def load_depth(self, i: int) -> np.ndarray:
        """Depth of item ``i``: float32 ``H×W`` metres."""
        raise NotImplementedError

    def load_rgb(self, i: int) -> np.ndarray:
        """RGB of item ``i``: uint8 ``H×W×3``."""
        raise NotImplementedError

    def load_rects(self, i: int) -> np.ndarray:
        """Grasp rectangles of item ``i``: float ``(N,4,2)`` (row, col), full-frame pixel coordinates."""
        raise NotImplementedError

    def load_hand_mask(self, i: int) -> np.ndarray | None:
        """Hand mask of item ``i``: bool ``H×W``, or ``None`` (default) when the item has none."""
        return None

    def crop_center(self, i: int) -> tuple[int, int]:
        """Crop centre ``(row, col)`` of item ``i``: the int-truncated mean of all rectangle corners."""
        return self._rect_center(self.load_rects(i), i)

    def _rect_center(self, rects: np.ndarray, i: int) -> tuple[int, int]:
        r = np.asarray(rects, dtype=np.float64).reshape(-1, 2)
        if r.shape[0] == 0:
            raise DataError(f"{self.name} item {i} ({self.item_id(i)}) has no grasp rectangle: cannot place the "
                            f"crop window")
        c = r.mean(axis=0).astype(np.int64)
        return int(c[0]), int(c[1])

    # ------------------------------------------------------------------ ids, split, epoch
    def item_id(self, i: int) -> str:
        """Readable id of item ``i`` (``str(self.index[i])``)."""
        try:
            return str(self.index[i])
        except (IndexError, TypeError):
            return str(i)

    def select(self, indices: Sequence[int] | np.ndarray) -> None:
        """Keep only the items at ``indices`` (positions in the current index), in that order."""
        idx = [int(j) for j in np.asarray(indices, dtype=np.int64).reshape(-1)]
        n = len(self.index)
        bad = [j for j in idx if not 0 <= j < n]
        if bad:
            raise DataError(f"select: indices {bad[:5]} are out of range for {n} items")
        if self.records is not None and len(self.records) != n:
            raise DataError(f"{type(self).__name__}: records ({len(self.records)}) and index ({n}) differ in length")
        self.index = [self.index[j] for j in idx]
        if self.records is not None:
            self.records = [self.records[j] for j in idx]
        base = self.source_indices if len(self.source_indices) == n else np.arange(n, dtype=np.int64)
        self.source_indices = base[np.asarray(idx, dtype=np.int64)] if idx else np.zeros(0, dtype=np.int64)

    def apply_split(self, split: str, train_fraction: float = 0.9, seed: int = 123) -> None:
        """Restrict to the ``'train'`` or ``'test'`` part of :func:`maqp.data.seeded_split` (``'all'``: keep all).

        The split is over the current (sorted) index; ``source_indices`` keeps the positions in it.
        """
        from maqp.data.split import seeded_split

        if split not in SPLITS:
            raise ConfigError(f"split: expected one of {list(SPLITS)}, got {split!r}")
        n = len(self.index)
        self.source_indices = np.arange(n, dtype=np.int64)
        if split != "all":
            train, test = seeded_split(n, train_fraction, seed)
            self.select(train if split == "train" else test)
        self.split = split

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch that keys the augmentation draws (with ``DataConfig.seed``)."""
        if isinstance(epoch, bool) or int(epoch) != epoch or epoch < 0:
            raise ConfigError(f"epoch: expected a non-negative integer, got {epoch!r}")
        self.epoch = int(epoch)

    def augmentation(self, i: int) -> tuple[float, float]:
        """``(rot, zoom)`` drawn for item ``i``: rot from {0, pi/2, pi, 3pi/2} if ``random_rotate`` else 0, zoom from
        ``U(zoom_range)`` if ``random_zoom`` else 1 (see the module docstring for the seeding)."""
        cfg = self.config
        if not cfg.augmenting:
            return 0.0, 1.0
        if cfg.seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, self.epoch, int(i)]))
        k = int(rng.integers(len(ROTATIONS)))
        z = float(rng.uniform(cfg.zoom_range[0], cfg.zoom_range[1]))
        return (float(ROTATIONS[k]) if cfg.random_rotate else 0.0), (z if cfg.random_zoom else 1.0)

    # ------------------------------------------------------------------ samples
    def _check_index(self, i: Any) -> int:
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"dataset index must be an int, got {type(i).__name__}")
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"index {int(i)} out of range for a dataset of {n} items")
        return j

    def describe_item(self, i: int, kind: str) -> str:
        """``'<name> item <i> (<id>)'``, followed by the file of item ``i`` holding ``kind`` (``'depth'`` or
        ``'rects'``) when the records name it (for messages)."""
        attrs = {"depth": ("depth_path",), "rects": ("rects_path", "grasps_path")}.get(kind, ())
        rec = self.records[i] if self.records is not None and 0 <= i < len(self.records) else None
        where = f"{self.name} item {i} ({self.item_id(i)})"
        for a in attrs:
            v = getattr(rec, a, None)
            if v is not None:
                return f"{where}, {kind} file {v}"
        return where

    def _filled_depth(self, i: int) -> np.ndarray:
        """``load_depth(i)`` with missing readings (0, negative, NaN) inpainted (:mod:`maqp.data.inpaint`), after the
        units check of :meth:`sample`."""
        import warnings

        from maqp.data.checks import DepthUnitsWarning, depth_problem
        from maqp.data.inpaint import inpaint_missing, missing_depth_mask

        depth = np.asarray(self.load_depth(i))
        if depth.ndim != 2:
            raise DataError(f"{self.name} item {i} ({self.item_id(i)}): depth must be H×W, got shape {depth.shape}")
        missing = missing_depth_mask(depth)
        problem, absurd = depth_problem(depth, missing)
        if problem is not None:
            msg = f"{self.describe_item(i, 'depth')}: {problem}"
            if self.config.strict_depth:
                raise DataError(f"{msg} (refused: --strict-depth / DataConfig.strict_depth is on)")
            if not self.depth_warnings:
                warnings.warn(f"{msg}; depth is expected in metres (strict depth checking refuses such items)",
                              DepthUnitsWarning, stacklevel=3)
            self.depth_warnings[self.item_id(i)] = msg
            missing = missing | absurd  # readings beyond any camera's range are no readings
        if missing.any():
            try:
                depth = inpaint_missing(depth, missing)
            except DataError as e:
                raise DataError(f"{self.describe_item(i, 'depth')}: {e}") from None
        return depth

    def __getitem__(self, i: int) -> dict[str, Any]:
        j = self._check_index(i)
        rot, zoom = self.augmentation(j)
        return self.sample(j, rot, zoom)

    def sample(self, i: int, rot: float = 0.0, zoom: float = 1.0, exact: bool = False) -> dict[str, Any]:
        """Build item ``i`` with the given augmentation (``rot`` radians, ``zoom`` in (0, 1]).

        Missing depth readings (0, negative or NaN) are inpainted first (harmonic fill, as the loaders of Cornell
        and OCID do for their depth). Depth must be metres: when it does not look like it (readings above
        :data:`maqp.data.checks.MAX_DEPTH_M`, or a median valid reading above
        :data:`maqp.data.checks.MM_MEDIAN_M` = 20 m, i.e. millimetres) the item is refused with a
        :class:`DataError` naming the depth file under ``DataConfig.strict_depth``; otherwise it is used, recorded
        in ``self.depth_warnings`` (``{item id: message}``; a :class:`maqp.data.checks.DepthUnitsWarning` is issued
        for the first one), and the absurd readings are treated as missing. A rectangle corner more than one image
        size outside the image is a DataError naming the rectangle file.

        Returns a dict: ``'x'`` float32 tensor ``C×S×S`` (depth first), ``'pos'``, ``'cos'``, ``'sin'``, ``'width'``
        float32 ``1×S×S``, ``'rects'`` float64 ``(N,4,2)`` in sample coordinates, ``'index'`` int, ``'rot'`` and
        ``'zoom'`` floats, and ``'hand_mask'`` bool ``1×S×S`` when the item has a hand mask. ``exact=True`` runs
        every skimage step as the reference does, even identities (for tests).
        """
        from maqp.grasp.rectangles import as_rects, grasp_targets

        i = self._check_index(i)
        cfg = self.config
        s = cfg.input_size
        rects = as_rects(self.load_rects(i), name=f"{self.name} item {i} ({self.item_id(i)}) rectangles")
        use_depth = cfg.channels in ("rgbd", "depth")
        use_rgb = cfg.channels in ("rgbd", "rgb")
        depth = self._filled_depth(i) if use_depth else None
        rgb = self.load_rgb(i) if use_rgb else None
        mask = self.load_hand_mask(i)
        shapes = {k: tuple(np.shape(v)[:2]) for k, v in (("depth", depth), ("rgb", rgb), ("hand_mask", mask))
                  if v is not None}
        if len(set(shapes.values())) != 1:
            raise DataError(f"{self.name} item {i} ({self.item_id(i)}): image sizes differ: {shapes}")
        shape = next(iter(shapes.values()))
        check_rects_in_image(rects, shape, self.describe_item(i, "rects"))
        if self.geometry == "whole":
            g = Geometry.whole(shape, s, rot, zoom, exact=exact)
        else:
            overridden = type(self).crop_center is not GraspDataset.crop_center
            center = self.crop_center(i) if overridden else self._rect_center(rects, i)
            try:
                g = Geometry.crop(center, shape, s, rot, zoom, exact=exact)
            except DataError as e:
                raise DataError(f"{self.name} item {i} ({self.item_id(i)}): {e}") from None
        chans = []
        if depth is not None:
            chans.append(process_depth(depth, g)[None])
        if rgb is not None:
            chans.append(process_rgb(rgb, g, cfg.rgb_norm))
        x = np.concatenate(chans, axis=0).astype(np.float32, copy=False)
        if not np.isfinite(x).all():
            raise DataError(f"{self.name} item {i} ({self.item_id(i)}): the network input contains NaN/inf")
        r = process_rects(rects, g)
        pos, cos, sin, width = grasp_targets(r, (s, s), cfg.effective_width_scale)
        out: dict[str, Any] = {
            "x": torch.from_numpy(np.ascontiguousarray(x)),
            "pos": torch.from_numpy(pos[None]),
            "cos": torch.from_numpy(cos[None]),
            "sin": torch.from_numpy(sin[None]),
            "width": torch.from_numpy(width[None]),
            "rects": r,
            "index": int(i),
            "rot": float(rot),
            "zoom": float(zoom),
        }
        if mask is not None:
            out["hand_mask"] = torch.from_numpy(process_mask(mask, g)[None])
        return out

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, n={len(self)}, split={self.split!r}, "
                f"input_size={self.config.input_size}, channels={self.config.channels!r})")


def collate_samples(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch a list of sample dicts: tensors are stacked (``N×...``), ``'index'`` becomes an int64 tensor, ``'rot'``
    and ``'zoom'`` float64 tensors, ``'rects'`` (and any other non-tensor value) stays a list.

    All samples must have the same keys (e.g. all or none with ``'hand_mask'``); :class:`DataError` otherwise.
    """
    if len(samples) == 0:
        raise DataError("collate_samples: got an empty list of samples")
    keys = list(samples[0].keys())
    for k, s in enumerate(samples[1:], start=1):
        if set(s.keys()) != set(keys):
            diff = sorted(set(s.keys()) ^ set(keys))
            raise DataError(f"collate_samples: sample {k} has different keys from sample 0 (differing: {diff}); "
                            f"mixing items with and without a hand mask is not supported")
    out: dict[str, Any] = {}
    for key in keys:
        vals = [s[key] for s in samples]
        if key == "rects":
            out[key] = vals
        elif all(isinstance(v, torch.Tensor) for v in vals):
            out[key] = torch.stack(vals, dim=0)
        elif all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in vals):
            out[key] = torch.tensor([int(v) for v in vals], dtype=torch.int64)
        elif all(isinstance(v, (float, np.floating)) for v in vals):
            out[key] = torch.tensor([float(v) for v in vals], dtype=torch.float64)
        else:
            out[key] = vals
    return out
