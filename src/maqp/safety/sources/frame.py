"""The :class:`Frame` every source yields, the :class:`FrameSource` protocol, and the shared frame checks.

The contract with the pipeline loop
-----------------------------------
* A source **never raises mid-stream because of one bad frame**. A frame that cannot be read or fails a check
  (colour and depth of different sizes, a corrupt file, a frameset without a depth frame) is yielded as a Frame
  whose :attr:`Frame.error` is a message naming the file or the reason, with ``rgb`` and ``depth`` set to ``None``.
  The loop logs it and goes on with the next frame (``if not frame.ok: log(frame.error); continue``).
* Depth is float32 metres with 0 = no reading. NaN, ±inf, negative values and values above 10 km
  (:data:`maqp.data.checks.MAX_DEPTH_M`: ``1e30`` is no reading) coming from any source are set to 0, and their count
  is stored in ``frame.meta['invalid_depth']`` (always present, 0 for a clean frame).
* ``frame.intrinsics`` is a :class:`maqp.data.camera.Intrinsics` describing exactly the ``H×W`` of the frame, or
  ``None`` — then ``frame.meta['intrinsics_missing'] = True`` and anything metric (3-D distances, deprojection) must
  be skipped by the caller. When intrinsics were defaulted (no file, no argument), ``meta['intrinsics_default']``
  names the default used (``'d435'``).
* Errors that concern the source as a whole (a folder that does not exist, no colour/depth pair at all, an
  unreadable ``intrinsics.json``, pyrealsense2 not installed, no camera connected) are raised when the source is
  created or opened, as :class:`maqp.errors.DataError` / :class:`maqp.errors.ConfigError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Iterator, Protocol, runtime_checkable

import numpy as np

from maqp.data.camera import Intrinsics

__all__ = ["Frame", "FrameSource", "BaseSource", "sanitize_depth", "make_frame", "error_frame", "fit_intrinsics"]


@dataclass(eq=False)
class Frame:
    """One RGB-D frame.

    rgb: ``uint8 (H, W, 3)`` (C-contiguous) or ``None`` for an error frame.
    depth: ``float32 (H, W)`` metres, 0 = no reading, always finite, or ``None`` for an error frame.
    intrinsics: intrinsics of the ``H×W`` image, or ``None`` (then ``meta['intrinsics_missing']`` is True).
    index: position in the stream (0, 1, ...; counts error frames too). timestamp: seconds since the stream start.
    name: a human-readable id (file stem, ``'frame 12'``). meta: extra information — ``'invalid_depth'`` (int),
    ``'error'`` (str, error frames only), ``'hand_mask'`` (bool ``(H, W)``, synthetic frames), ...
    """

    rgb: np.ndarray | None
    depth: np.ndarray | None
    intrinsics: Intrinsics | None
    index: int
    timestamp: float
    name: str
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def error(self) -> str | None:
        """The reason this frame could not be produced, or ``None`` for a good frame."""
        return self.meta.get("error")

    @property
    def ok(self) -> bool:
        """True when the frame has images (no error)."""
        return self.error is None

    @property
    def shape(self) -> tuple[int, int] | None:
        """``(H, W)`` of a good frame, ``None`` for an error frame."""
        return None if self.depth is None else (int(self.depth.shape[0]), int(self.depth.shape[1]))


def sanitize_depth(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """Depth ``(H, W)`` (any real dtype, metres) -> ``(float32 copy with NaN/±inf/negative/above
    :data:`~maqp.data.checks.MAX_DEPTH_M` set to 0, their count)``."""
    from maqp.data.checks import MAX_DEPTH_M

    with np.errstate(over="ignore", invalid="ignore"):
        d = np.array(depth, dtype=np.float32, copy=True, order="C")
        bad = ~np.isfinite(d) | (d < 0) | (d > MAX_DEPTH_M)
    n = int(np.count_nonzero(bad))
    if n:
        d[bad] = 0.0
    return d, n


def fit_intrinsics(intr: Intrinsics, height: int, width: int, allow_scale: bool) -> Intrinsics | None:
    """``intr`` if it describes an ``height×width`` image; else, with ``allow_scale``, ``intr`` scaled to that size
    when the size is a uniform rescale of it (same aspect ratio); else ``None``."""
    if intr.height == height and intr.width == width:
        return intr
    if not allow_scale:
        return None
    scaled = intr.scale(width / intr.width)
    if scaled.width == width and scaled.height == height:
        return scaled
    return None


def error_frame(index: int, timestamp: float, name: str, message: str, **meta: Any) -> Frame:
    """A frame that carries only an error message (``rgb``/``depth`` None)."""
    m: dict[str, Any] = {"error": message}
    m.update(meta)
    return Frame(rgb=None, depth=None, intrinsics=None, index=index, timestamp=timestamp, name=name, meta=m)


def make_frame(rgb: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics | None, index: int, timestamp: float,
               name: str, source: str = "", allow_scale_intrinsics: bool = False, **meta: Any) -> Frame:
    """Check and normalise one frame; returns an error frame instead of raising.

    rgb: ``(H, W, 3)`` uint8 (``(H, W, 4)`` loses its alpha; ``(H, W)`` grey is replicated). depth_m: ``(H, W)``
    metres, any real dtype. ``source`` (a file name or device) is quoted in error messages. The intrinsics must
    describe ``H×W``; with ``allow_scale_intrinsics`` (defaulted intrinsics) a uniformly rescaled frame gets scaled
    intrinsics (``meta['intrinsics_scaled']``), otherwise a mismatch is an error frame.
    """
    where = f" ({source})" if source else ""
    rgb = np.asarray(rgb)
    depth_m = np.asarray(depth_m)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[:, :, None], 3, axis=2)
    elif rgb.ndim == 3 and rgb.shape[2] == 4:
        rgb = rgb[:, :, :3]
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        return error_frame(index, timestamp, name, f"colour image has shape {rgb.shape}, expected H×W×3{where}",
                           **meta)
    if rgb.dtype != np.uint8:
        return error_frame(index, timestamp, name, f"colour image has dtype {rgb.dtype}, expected uint8{where}", **meta)
    if depth_m.ndim == 3 and depth_m.shape[2] == 1:
        depth_m = depth_m[:, :, 0]
    if depth_m.ndim != 2:
        return error_frame(index, timestamp, name, f"depth image has shape {depth_m.shape}, expected H×W{where}",
                           **meta)
    if not (np.issubdtype(depth_m.dtype, np.floating) or np.issubdtype(depth_m.dtype, np.integer)):
        return error_frame(index, timestamp, name, f"depth image has dtype {depth_m.dtype}, expected a number{where}",
                           **meta)
    if rgb.shape[:2] != depth_m.shape:
        return error_frame(index, timestamp, name,
                           f"size mismatch: color {rgb.shape[1]}x{rgb.shape[0]} vs depth "
                           f"{depth_m.shape[1]}x{depth_m.shape[0]}{where}", **meta)
    h, w = depth_m.shape
    depth, n_bad = sanitize_depth(depth_m)
    m: dict[str, Any] = {"invalid_depth": n_bad}
    m.update(meta)
    intr_out: Intrinsics | None = None
    if intrinsics is not None:
        intr_out = fit_intrinsics(intrinsics, h, w, allow_scale_intrinsics)
        if intr_out is None:
            return error_frame(index, timestamp, name,
                               f"intrinsics describe a {intrinsics.width}x{intrinsics.height} image but the frame is "
                               f"{w}x{h}{where}; give intrinsics for this size", **meta)
        if intr_out is not intrinsics:
            m["intrinsics_scaled"] = True
    if intr_out is None:
        m["intrinsics_missing"] = True
    return Frame(rgb=np.ascontiguousarray(rgb), depth=depth, intrinsics=intr_out, index=index, timestamp=timestamp,
                 name=name, meta=m)


@runtime_checkable
class FrameSource(Protocol):
    """What the pipeline loop consumes: an iterable of :class:`Frame` and a context manager.

    ``open()`` acquires the device / checks the folder (idempotent; iteration opens implicitly), ``close()``
    releases it (idempotent). ``intrinsics`` is the stream's intrinsics (``None`` when unknown, or for a live camera
    before ``open()``). Sources whose length is known also define ``__len__``.
    """

    def open(self) -> "FrameSource": ...

    def close(self) -> None: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def __enter__(self) -> "FrameSource": ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...

    @property
    def intrinsics(self) -> Intrinsics | None: ...


class BaseSource:
    """Context-manager plumbing shared by the sources: subclasses implement ``_open``, ``_close`` and ``_frames``."""

    _is_open: bool = False

    def open(self) -> "BaseSource":
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def close(self) -> None:
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self) -> "BaseSource":
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        self.open()
        return self._frames()

    # -- to implement
    def _open(self) -> None:  # pragma: no cover - trivial default
        pass

    def _close(self) -> None:  # pragma: no cover - trivial default
        pass

    def _frames(self) -> Iterator[Frame]:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def intrinsics(self) -> Intrinsics | None:  # pragma: no cover - overridden
        return None
