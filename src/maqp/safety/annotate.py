"""Annotated frames and videos of the safe-grasp pipeline (``maqp run``).

:func:`annotate_result` draws one frame as a single uint8 image::

    ┌ status line (colour-coded) · grasp / ρ / latency line ───────────────────────────────────────┐
    │ RGB frame: hand outline (cyan), crop box (yellow), grasp (green, jaws thick) │ q clean │ q protected │
    └──────────────────────────────────────────────────────────────────────────────────────────────┘

The two quality maps (S×S, upscaled to the frame height) share one colour scale (viridis, 0 … max of both), carry
the hand outline of the crop and the chosen grasp (red). :class:`VideoSink` turns the annotated frames into
``video.mp4`` when an H.264 encoder exists (``imageio-ffmpeg``, or an ``ffmpeg`` binary on PATH), else into an
animated ``video.gif`` written with Pillow (:func:`video_backend` says which).
"""

from __future__ import annotations

import logging
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from maqp.grasp.rectangles import grasps_to_rects

logger = logging.getLogger(__name__)

__all__ = ["annotate_result", "error_image", "quality_to_rgb", "mask_outline", "VideoSink", "video_backend"]

HAND_COLOUR = (0, 255, 255)
CROP_COLOUR = (255, 220, 0)
GRASP_COLOUR = (0, 255, 0)
MAP_GRASP_COLOUR = (255, 40, 40)
BAND_PX = 44


def _font(size: int = 14) -> Any:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed bitmap font
        return ImageFont.load_default()


def _status_colour(status: str) -> tuple[int, int, int]:
    if status == "ok":
        return (80, 255, 80)
    if status in ("no_grasp", "grasp_out_of_depth_range", "grasp_no_depth", "grasp_near_hand", "hand_covers_frame"):
        return (255, 180, 0)
    return (255, 70, 70)


def quality_to_rgb(q: np.ndarray, vmax: float | None = None, cmap: str = "viridis") -> np.ndarray:
    """A quality map (H×W float) as uint8 H×W×3 through a matplotlib colour map over ``[0, vmax]``."""
    import matplotlib

    qa = np.nan_to_num(np.asarray(q, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    top = float(vmax) if vmax is not None else float(qa.max())
    top = top if top > 1e-6 else 1.0
    rgba = matplotlib.colormaps[cmap](np.clip(qa / top, 0.0, 1.0))
    return (rgba[..., :3] * 255).astype(np.uint8)


def mask_outline(mask: np.ndarray, thickness: int = 2) -> np.ndarray:
    """The boundary pixels of a bool mask (mask minus its erosion), thickened to ``thickness`` px."""
    from scipy import ndimage

    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return m
    edge = m & ~ndimage.binary_erosion(m, border_value=1)
    if thickness > 1:
        edge = ndimage.binary_dilation(edge, iterations=thickness - 1)
    return edge


def _draw_rect(draw: ImageDraw.ImageDraw, rect_rc: np.ndarray, scale: float, offset: tuple[float, float],
               colour: tuple[int, int, int], width: int = 2) -> None:
    """Draw a grasp rectangle (4,2) (row, col): thin opening edges, thick jaw edges (p1–p2 and p3–p0)."""
    pts = [((c * scale) + offset[1], (r * scale) + offset[0]) for r, c in np.asarray(rect_rc, dtype=np.float64)]
    for i in range(4):
        a, b = pts[i], pts[(i + 1) % 4]
        draw.line([a, b], fill=colour, width=width * 2 if i in (1, 3) else width)


def _resize(img: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """uint8 H×W×3 → (height, width)."""
    h, w = size
    if img.shape[:2] == (h, w):
        return img
    im = Image.fromarray(img)
    return np.asarray(im.resize((w, h), Image.NEAREST if nearest else Image.BILINEAR))


def error_image(message: str, size: tuple[int, int] = (480, 640), rgb: np.ndarray | None = None,
                title: str = "") -> np.ndarray:
    """A placeholder frame (grey, or ``rgb`` darkened) with an error message; uint8 ``(BAND_PX + H)×W×3``."""
    h, w = int(size[0]), int(size[1])
    if rgb is not None and isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3 \
            and rgb.dtype == np.uint8:
        base = (_resize(rgb, (h, w)).astype(np.float32) * 0.4).astype(np.uint8)
    else:
        base = np.full((h, w, 3), 60, dtype=np.uint8)
    canvas = Image.new("RGB", (w, h + BAND_PX), (0, 0, 0))
    canvas.paste(Image.fromarray(base), (0, BAND_PX))
    d = ImageDraw.Draw(canvas)
    d.text((6, 4), (title + "  " if title else "") + "ERROR", fill=(255, 70, 70), font=_font(16))
    text = message if len(message) < 110 else message[:107] + "..."
    d.text((6, 24), text, fill=(255, 255, 255), font=_font(12))
    return np.asarray(canvas)


def annotate_result(rgb: np.ndarray | None, result: Any, title: str = "", show_maps: bool = True) -> np.ndarray:
    """Draw one :class:`maqp.safety.pipeline.SafeGraspResult` over its frame (module docstring).

    Args:
        rgb: the frame, uint8 H×W×3 (None or unusable → a grey placeholder of the result's frame size).
        result: the pipeline's result for this frame.
        title: prefix of the status line (e.g. the frame name).
        show_maps: add the clean and protected quality panels.
    Returns:
        uint8 ``(BAND_PX + H)×W'×3`` image.
    """
    status = str(result.status)
    ok_rgb = isinstance(rgb, np.ndarray) and rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8
    if not ok_rgb:
        shape = result.frame_shape or (480, 640)
        return error_image(status, shape, None, title)
    h, w = rgb.shape[:2]
    frame = rgb.copy()
    hand = result.hand_mask
    if hand is not None and hand.shape == (h, w) and hand.any():
        frame[mask_outline(hand)] = HAND_COLOUR
    g = result.grasp
    geo = result.geometry
    fimg = Image.fromarray(frame)
    fd = ImageDraw.Draw(fimg)
    if geo is not None:
        fd.rectangle([geo.left, geo.top, geo.left + geo.side - 1, geo.top + geo.side - 1], outline=CROP_COLOUR,
                     width=1)
    if g is not None:
        _draw_rect(fd, g.as_rect(), 1.0, (0.0, 0.0), GRASP_COLOUR, 2)
    panels = [np.asarray(fimg)]
    ph = h  # the quality panels are shown at the frame's height
    if show_maps:
        qc, qp = result.q_clean, result.q_protected
        vmax = max(float(np.max(qc)) if qc is not None else 0.0, float(np.max(qp)) if qp is not None else 0.0)
        crop_rect = None
        if g is not None and geo is not None:
            crop_rect = grasps_to_rects(np.array([[g.crop_row, g.crop_col]], float), np.array([g.angle]),
                                        np.array([g.width_px / geo.scale]), np.array([g.jaw_px / geo.scale]))[0]
        for q in (qc, qp):
            if q is None:
                panels.append(np.full((ph, ph, 3), 40, dtype=np.uint8))
                continue
            img = quality_to_rgb(q, vmax)
            mc = result.hand_mask_crop
            if mc is not None and mc.shape == q.shape and mc.any():
                img[mask_outline(mc, 1)] = HAND_COLOUR
            pimg = Image.fromarray(_resize(img, (ph, ph), nearest=True))
            if crop_rect is not None:
                _draw_rect(ImageDraw.Draw(pimg), crop_rect, ph / q.shape[0], (0.0, 0.0), MAP_GRASP_COLOUR, 1)
            panels.append(np.asarray(pimg))
    width = sum(p.shape[1] for p in panels)
    canvas = Image.new("RGB", (width, h + BAND_PX), (0, 0, 0))
    x0 = 0
    offsets = []
    for p in panels:
        canvas.paste(Image.fromarray(p), (x0, BAND_PX))
        offsets.append(x0)
        x0 += p.shape[1]
    draw = ImageDraw.Draw(canvas)
    font, small = _font(15), _font(12)
    if show_maps:
        for k, name in ((1, "q clean"), (2, f"q protected ({result.protection})")):
            draw.text((offsets[k] + 4, BAND_PX + 2), name, fill=(255, 255, 255), font=small)
    head = (title + "  " if title else "") + status
    draw.text((6, 3), head if len(head) < 120 else head[:117] + "...", fill=_status_colour(status), font=font)
    info = []
    if g is not None:
        info.append(f"grasp ({g.row},{g.col}) {np.degrees(g.angle):.0f}deg w {g.width_px:.0f}px q {g.quality:.2f} "
                    f"z {g.depth_m:.3f}m ({g.depth_source})")
        if g.point_m is not None:
            info.append("xyz " + ",".join(f"{v:.3f}" for v in g.point_m))
    if result.rho is not None:
        info.append(f"rho {result.rho:.3g}")
    if "total" in result.timings:
        info.append(f"{1000 * result.timings['total']:.0f} ms")
    flags = [k for k, v in result.flags.items() if v is True]
    if flags:
        info.append("[" + " ".join(flags) + "]")
    draw.text((6, 24), "  ".join(info), fill=(220, 220, 220), font=small)
    return np.asarray(canvas)


# ---------------------------------------------------------------------------------------------------- video


def video_backend() -> str:
    """``'imageio-ffmpeg'``, ``'ffmpeg'`` (binary on PATH) or ``'gif'`` (no H.264 encoder: Pillow GIF)."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg  # noqa: F401

        return "imageio-ffmpeg"
    except ImportError:
        pass
    if shutil.which("ffmpeg"):
        return "ffmpeg"
    return "gif"


class VideoSink:
    """Collects annotated frames into ``stem.mp4`` (H.264) or, without an encoder, ``stem.gif``.

    Every frame is resized to the first frame's size. ``path`` (after :meth:`close`) is the file written.
    The GIF is assembled at :meth:`close` from the frame files passed to :meth:`add` (``file=``) or from frames
    kept in memory, downscaled to ``gif_max_width``.
    """

    def __init__(self, stem: str | Path, fps: float = 6.0, backend: str | None = None, gif_max_width: int = 800):
        self.stem = Path(stem)
        self.fps = float(fps) if fps and fps > 0 else 6.0
        self.backend = backend or video_backend()
        self.gif_max_width = int(gif_max_width)
        self.size: tuple[int, int] | None = None
        self.count = 0
        self.path: Path | None = None
        self._writer: Any = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._gif: list[Any] = []
        self.note = {"imageio-ffmpeg": "H.264 via imageio-ffmpeg", "ffmpeg": "H.264 via the ffmpeg binary",
                     "gif": "no H.264 encoder (imageio-ffmpeg or ffmpeg): animated GIF via Pillow"}[self.backend]

    def _fit(self, img: np.ndarray) -> np.ndarray:
        if self.size is None:
            h, w = img.shape[:2]
            self.size = (h + h % 2, w + w % 2)  # even sizes for yuv420p
        return _resize(img, self.size)

    def add(self, img: np.ndarray, file: str | Path | None = None) -> None:
        img = self._fit(np.ascontiguousarray(img[..., :3]))
        self.count += 1
        if self.backend == "gif":
            self._gif.append(Path(file) if file is not None else img)
            return
        if self.backend == "imageio-ffmpeg":
            if self._writer is None:
                import imageio.v2 as iio

                self.path = self.stem.with_suffix(".mp4")
                self._writer = iio.get_writer(str(self.path), fps=self.fps, codec="libx264", macro_block_size=2)
            self._writer.append_data(img)
            return
        if self._proc is None:
            self.path = self.stem.with_suffix(".mp4")
            h, w = self.size  # type: ignore[misc]
            cmd = [shutil.which("ffmpeg") or "ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt",
                   "rgb24", "-s", f"{w}x{h}", "-r", f"{self.fps:g}", "-i", "-", "-c:v", "libx264", "-pix_fmt",
                   "yuv420p", str(self.path)]
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
        assert self._proc.stdin is not None
        self._proc.stdin.write(img.tobytes())

    def _gif_frames(self) -> Any:
        assert self.size is not None
        h, w = self.size
        f = min(1.0, self.gif_max_width / w)
        size = (max(1, int(w * f)), max(1, int(h * f)))
        for item in self._gif:
            im = Image.open(item).convert("RGB") if isinstance(item, Path) else Image.fromarray(item)
            if im.size != (w, h):
                im = im.resize((w, h), Image.BILINEAR)
            yield im.resize(size, Image.BILINEAR) if size != (w, h) else im

    def close(self) -> Path | None:
        """Finish the file; returns its path (None when no frame was added)."""
        if self.count == 0:
            return None
        if self.backend == "gif":
            if self.path is None:
                self.path = self.stem.with_suffix(".gif")
                frames = self._gif_frames()
                first = next(frames)
                first.save(self.path, save_all=True, append_images=frames, duration=int(1000 / self.fps), loop=0)
                self._gif = []
        elif self._writer is not None:
            self._writer.close()
            self._writer = None
        elif self._proc is not None:
            assert self._proc.stdin is not None
            self._proc.stdin.close()
            rc = self._proc.wait()
            self._proc = None
            if rc != 0:
                logger.warning("ffmpeg exited with code %d; %s may be incomplete", rc, self.path)
        return self.path
