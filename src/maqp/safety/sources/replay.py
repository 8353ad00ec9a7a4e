"""Replay of recorded RGB-D frames from a folder (``replay:DIR``).

Accepted layout (one folder, not recursive)
-------------------------------------------
A frame is a pair of files with the same stem and a colour / depth suffix:

* ``<stem>-color.<ext>`` + ``<stem>-depth.<ext>`` (the layout of the recorded RealSense frames, e.g. ``00-color.png``
  + ``00-depth.png``), or the same with ``_`` (``<stem>_color`` / ``<stem>_depth``); ``rgb`` is accepted for
  ``color``. Suffixes are case-insensitive.
* colour: ``.png``, ``.jpg``, ``.jpeg`` (8-bit; grey or RGBA images are converted to RGB).
* depth: ``.png`` (16-bit z16 or 32-bit integer units, × ``depth_scale`` -> metres; 0 = hole), ``.tif``/``.tiff``
  (integer -> × ``depth_scale``; float -> already metres), ``.npy`` (same rule as TIFF). 8-bit or colour depth PNGs
  are rejected (error frame): they are visualisations, not measurements.

Frames are sorted naturally by stem (``2`` before ``10``). A colour file without a depth partner (or the reverse) is
skipped with a :class:`UserWarning` listing the files; a folder with no pair at all raises
:class:`~maqp.errors.DataError`. A pair that cannot be read (corrupt file) or whose colour and depth sizes differ is
yielded as an error frame (``frame.error`` names the file), and the replay goes on. So is a depth file whose median
valid reading, in metres, is above 20 m (it is in millimetres: fix ``depth_scale`` or the file), and an image larger
than :data:`maqp.data.checks.MAX_IMAGE_PIXELS` (refused from its header). Readings above 10 km (``1e30``) are no
readings: set to 0 and counted in ``meta['invalid_depth']`` (see :func:`~maqp.safety.sources.frame.sanitize_depth`).

Intrinsics, first match wins: the ``intrinsics`` argument (an :class:`~maqp.data.camera.Intrinsics`, a dict, a path to
a JSON file, ``'d435'`` or ``'none'``), else ``intrinsics.json`` in the folder, else the D435 defaults
(:meth:`Intrinsics.d435`, 640×480, scaled for uniformly resized frames) with ``meta['intrinsics_default'] = 'd435'``
and a warning. The recorded frames of the shared data set (``realsense/remote``, ``realsense/sugar``) carry no
intrinsics, so they get the D435 defaults. A JSON file holds ``fx, fy, cx, cy, width, height`` (``ppx``/``ppy`` are
accepted for ``cx``/``cy``, as pyrealsense2 names them), at the top level or under a ``"color"`` key.
"""

from __future__ import annotations

import json
import math
import re
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from maqp.data.camera import Intrinsics
from maqp.data.checks import MAX_DEPTH_M, MM_MEDIAN_M, read_npy_array, read_pil_image, read_tiff_array
from maqp.errors import ConfigError, DataError
from maqp.safety.sources.frame import BaseSource, Frame, error_frame, make_frame

__all__ = ["ReplaySource", "FramePair", "find_frame_pairs", "load_intrinsics", "resolve_intrinsics",
           "NOMINAL_FPS", "COLOR_EXTS", "DEPTH_EXTS"]

#: the camera rate of the reference real-time pipeline (spec §5.3); replay timestamps use it when ``fps`` is None.
NOMINAL_FPS = 6.0
COLOR_EXTS = (".png", ".jpg", ".jpeg")
DEPTH_EXTS = (".png", ".tif", ".tiff", ".npy")
_PATTERN = re.compile(r"^(?P<stem>.+?)[-_](?P<kind>color|colour|rgb|depth)$", re.IGNORECASE)


@dataclass(frozen=True)
class FramePair:
    """One recorded frame: its stem and the colour and depth files."""

    stem: str
    color: Path
    depth: Path


def _natural_key(s: str) -> list[Any]:
    return [(0, int(t), t) if t.isdigit() else (1, 0, t.lower()) for t in re.split(r"(\d+)", s) if t]


def find_frame_pairs(folder: Path) -> tuple[list[FramePair], list[Path]]:
    """Pair the colour and depth files of ``folder`` (see the module docstring).

    Returns ``(pairs sorted naturally by stem, unpaired files)``. Raises DataError when ``folder`` is not a folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"replay folder {str(folder)!r} does not exist or is not a folder")
    colors: dict[str, list[Path]] = {}
    depths: dict[str, list[Path]] = {}
    for p in folder.iterdir():
        if not p.is_file():
            continue
        m = _PATTERN.match(p.stem)
        if m is None:
            continue
        ext = p.suffix.lower()
        if m["kind"].lower() == "depth":
            if ext in DEPTH_EXTS:
                depths.setdefault(m["stem"], []).append(p)
        elif ext in COLOR_EXTS:
            colors.setdefault(m["stem"], []).append(p)
    pairs, unpaired = [], []
    for stem in sorted(set(colors) | set(depths), key=_natural_key):
        c, d = sorted(colors.get(stem, [])), sorted(depths.get(stem, []))
        if c and d:
            pairs.append(FramePair(stem, c[0], d[0]))
            unpaired.extend(c[1:] + d[1:])  # duplicates (00-color.png and 00-color.jpg): first one wins
        else:
            unpaired.extend(c + d)
    return pairs, unpaired


def _intrinsics_from_obj(obj: Any, where: str) -> Intrinsics:
    if not isinstance(obj, dict):
        raise DataError(f"intrinsics in {where} must be a JSON object with fx, fy, cx, cy, width, height")
    if "color" in obj and isinstance(obj["color"], dict):
        obj = obj["color"]
    d = dict(obj)
    if "cx" not in d and "ppx" in d:
        d["cx"] = d["ppx"]
    if "cy" not in d and "ppy" in d:
        d["cy"] = d["ppy"]
    try:
        return Intrinsics.from_dict(d)
    except (DataError, ConfigError, TypeError, ValueError) as e:
        raise DataError(f"bad intrinsics in {where}: {e}") from e


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read an intrinsics JSON file (``fx, fy, cx, cy, width, height``); DataError naming the file when invalid."""
    p = Path(path)
    try:
        obj = json.loads(p.read_text())
    except FileNotFoundError as e:
        raise DataError(f"intrinsics file {str(p)!r} does not exist") from e
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"cannot read the intrinsics file {str(p)!r}: {e}") from e
    return _intrinsics_from_obj(obj, repr(str(p)))


def resolve_intrinsics(arg: Intrinsics | dict | str | Path | None, folder: Path | None = None
                       ) -> tuple[Intrinsics | None, str]:
    """Apply the intrinsics rule of the module docstring. Returns ``(intrinsics or None, origin)`` where origin is
    ``'argument'``, ``'file'``, ``'default'`` (D435 defaults) or ``'none'``."""
    if isinstance(arg, Intrinsics):
        return arg, "argument"
    if isinstance(arg, dict):
        return _intrinsics_from_obj(arg, "the intrinsics argument"), "argument"
    if isinstance(arg, str) and arg.lower() in ("d435", "none"):
        return (Intrinsics.d435(), "argument") if arg.lower() == "d435" else (None, "none")
    if isinstance(arg, (str, Path)):
        return load_intrinsics(arg), "argument"
    if arg is not None:
        raise ConfigError(f"intrinsics must be an Intrinsics, a dict, a JSON path, 'd435' or 'none', got {arg!r}")
    if folder is not None and (folder / "intrinsics.json").is_file():
        return load_intrinsics(folder / "intrinsics.json"), "file"
    return Intrinsics.d435(), "default"


def _read_color(path: Path) -> np.ndarray:
    arr, _ = read_pil_image(path, "colour image", modes=("RGB", "L", "RGBA", "P", "LA"), convert="RGB")
    return np.ascontiguousarray(arr, dtype=np.uint8)


def _read_depth(path: Path, depth_scale: float) -> np.ndarray:
    ext = path.suffix.lower()
    if ext == ".png":
        a, mode = read_pil_image(path, "depth image")
        if mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise DataError(f"depth image {str(path)!r} has mode {mode!r}; expected a 16-bit (z16) PNG")
    elif ext in (".tif", ".tiff"):
        a = read_tiff_array(path, "depth image")
    else:
        a = read_npy_array(path, "depth image")
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise DataError(f"depth image {str(path)!r} has shape {a.shape}; expected H×W")
    if np.issubdtype(a.dtype, np.integer):
        d = a.astype(np.float32) * np.float32(depth_scale)
    elif np.issubdtype(a.dtype, np.floating):
        d = a.astype(np.float32, copy=False)
    else:
        raise DataError(f"depth image {str(path)!r} has dtype {a.dtype}; expected integer units or float metres")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0) & (d <= MAX_DEPTH_M)
    if valid.any():
        v = d[valid]
        med = float(np.median(v[:: max(1, v.size // 20_000)]))
        if med > MM_MEDIAN_M:
            unit = (f"pass --source-opt depth_scale=0.001 for millimetre units (now {depth_scale:g} m per unit)"
                    if np.issubdtype(a.dtype, np.integer) else "float depth must be metres")
            raise DataError(f"depth image {str(path)!r}: median valid depth {med:.4g} m (> {MM_MEDIAN_M:g} m) looks "
                            f"like millimetres, not metres; {unit}")
    return d


class ReplaySource(BaseSource):
    """Frames from a folder of recorded colour + depth files (layout, intrinsics and errors: module docstring).

    folder: the folder. depth_scale: metres per integer depth unit (0.001 = RealSense z16 in mm). intrinsics: see
    :func:`resolve_intrinsics`. loop: start again at the first frame after the last (endless; ``len()`` then raises
    TypeError). fps: pace the replay at this rate (sleeps between frames); ``None`` = as fast as read.
    Frame timestamps are ``index / (fps or NOMINAL_FPS)`` seconds.
    """

    def __init__(self, folder: str | Path, depth_scale: float = 0.001,
                 intrinsics: Intrinsics | dict | str | Path | None = None, loop: bool = False,
                 fps: float | None = None) -> None:
        self.folder = Path(folder)
        if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
            raise ConfigError(f"depth_scale must be a positive number of metres per unit, got {depth_scale!r}")
        if fps is not None and not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise ConfigError(f"fps must be a positive number or None, got {fps!r}")
        self.depth_scale = float(depth_scale)
        self.loop = bool(loop)
        self.fps = None if fps is None else float(fps)
        self.pairs, self.unpaired = find_frame_pairs(self.folder)
        if not self.pairs:
            raise DataError(
                f"replay folder {str(self.folder)!r} holds no colour/depth pair: expected files like "
                f"NAME-color.png + NAME-depth.png (or NAME_color / NAME_depth; depth .png/.tiff/.npy)"
                + (f"; files without a partner: {', '.join(p.name for p in self.unpaired)}" if self.unpaired else ""))
        if self.unpaired:
            warnings.warn(f"replay folder {str(self.folder)!r}: skipping {len(self.unpaired)} file(s) without a "
                          f"colour/depth partner: {', '.join(p.name for p in self.unpaired)}", stacklevel=2)
        self._intrinsics, self.intrinsics_origin = resolve_intrinsics(intrinsics, self.folder)
        if self.intrinsics_origin == "default":
            warnings.warn(f"replay folder {str(self.folder)!r} has no intrinsics.json and none were given: using the "
                          f"RealSense D435 defaults {self._intrinsics.to_dict()}", stacklevel=2)

    @property
    def intrinsics(self) -> Intrinsics | None:
        return self._intrinsics

    def __len__(self) -> int:
        if self.loop:
            raise TypeError("a looping ReplaySource is endless: it has no length")
        return len(self.pairs)

    def read(self, i: int, index: int | None = None, timestamp: float | None = None) -> Frame:
        """Frame of pair ``i`` (an error frame if it cannot be read); ``index``/``timestamp`` default from ``i``."""
        pair = self.pairs[i]
        index = i if index is None else index
        ts = index / (self.fps or NOMINAL_FPS) if timestamp is None else timestamp
        base: dict[str, Any] = {"color_file": str(pair.color), "depth_file": str(pair.depth)}
        if self.intrinsics_origin == "default":
            base["intrinsics_default"] = "d435"
        try:
            rgb = _read_color(pair.color)
        except DataError as e:
            return error_frame(index, ts, pair.stem, str(e), **base)
        except Exception as e:  # noqa: BLE001 - PIL raises many types for corrupt files
            return error_frame(index, ts, pair.stem, f"cannot read colour image {str(pair.color)!r}: {e}", **base)
        try:
            depth = _read_depth(pair.depth, self.depth_scale)
        except DataError as e:
            return error_frame(index, ts, pair.stem, str(e), **base)
        except Exception as e:  # noqa: BLE001
            return error_frame(index, ts, pair.stem, f"cannot read depth image {str(pair.depth)!r}: {e}", **base)
        return make_frame(rgb, depth, self._intrinsics, index, ts, pair.stem,
                          source=f"{pair.color.name} / {pair.depth.name} in {str(self.folder)!r}",
                          allow_scale_intrinsics=self.intrinsics_origin == "default", **base)

    def _frames(self) -> Iterator[Frame]:
        index = 0
        t0 = time.monotonic()
        while True:
            for i in range(len(self.pairs)):
                if self.fps is not None:
                    delay = t0 + index / self.fps - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                yield self.read(i, index=index)
                index += 1
            if not self.loop:
                return
