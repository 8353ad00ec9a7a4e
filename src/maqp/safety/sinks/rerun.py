"""``maqp run --rerun`` (spawn a viewer) / ``--rerun-save FILE.rrd``: the stream in Rerun (optional ``rerun-sdk``).

Timelines: ``frame`` (the stream index) and ``stamp`` (the input's time stamp: a bag source's header stamp, else
the run's start wall time + the frame's offset). Entity paths (:data:`ENTITY_PATHS`):

=====================================  ==============================================================================
``world``                              view coordinates RDF (the camera's optical frame: x right, y down, z forward)
``world/camera/image``                 Pinhole of the frame's intrinsics (when known)
``world/camera/image/rgb``             the colour image
``world/camera/image/depth``           the depth image (metres)
``world/camera/image/hand_mask``       the hand mask (class 1 = hand)
``world/camera/image/grasp``           the chosen grasp rectangle (frame pixels) with its status as label
``world/grasp_point``                  the 3-D grasp point in the camera frame (metres)
``quality/clean``                      the quality map of the network input before protection (S×S)
``quality/protected``                  the quality map after protection (patch, GLMBS, zeroing)
``status``                             a text log line per frame (the status; the error of a source error frame)
``latency/<stage>``                    per-stage latency in ms (``segment``, ``forward``, ..., ``total``, ``loop_s``)
=====================================  ==============================================================================
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from maqp.errors import ConfigError
from maqp.safety.sinks import frame_stamp_ns, status_of, wall_ns

__all__ = ["RerunSink", "ENTITY_PATHS", "require_rerun"]

ENTITY_PATHS = ("world", "world/camera/image", "world/camera/image/rgb", "world/camera/image/depth",
                "world/camera/image/hand_mask", "world/camera/image/grasp", "world/grasp_point", "quality/clean",
                "quality/protected", "status", "latency/total")


def require_rerun() -> Any:
    try:
        import rerun as rr
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ConfigError(f"--rerun / --rerun-save need the optional 'rerun-sdk': pip install 'maqp[rerun]' — {e}") \
            from e
    return rr


def _spawn_viewer(rec: Any) -> None:
    """Start a Rerun viewer (the ``rerun`` executable; the one installed beside this Python when not on PATH)."""
    exe_dir = Path(sys.executable).parent
    if shutil.which("rerun") is None and (exe_dir / "rerun").is_file():
        os.environ["PATH"] = f"{exe_dir}{os.pathsep}{os.environ.get('PATH', '')}"
    try:
        rec.spawn(connect=False)
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"--rerun: cannot start a Rerun viewer ({first}); install it (pip install rerun-sdk puts "
                          "`rerun` on PATH) or record with --rerun-save FILE.rrd and open it with `rerun FILE.rrd`") \
            from None


class RerunSink:
    """A :class:`~maqp.safety.stream.FrameSink` logging each frame to Rerun (entities: module docstring).

    spawn: start a viewer and stream to it. save: write an ``.rrd`` file (both may be given). application_id: the
    recording's name in the viewer.
    """

    def __init__(self, spawn: bool = False, save: str | Path | None = None, application_id: str = "maqp") -> None:
        rr = require_rerun()
        if not spawn and save is None:
            raise ConfigError("RerunSink needs spawn=True (--rerun) or a file (--rerun-save FILE.rrd)")
        self.rr = rr
        self.spawn = bool(spawn)
        self.rec = rr.RecordingStream(application_id)
        self.save = None if save is None else Path(save)
        if self.save is not None:
            if self.save.suffix != ".rrd":
                raise ConfigError(f"--rerun-save {self.save}: the file must end in .rrd")
            self.save.parent.mkdir(parents=True, exist_ok=True)
        if spawn:
            _spawn_viewer(self.rec)
            if self.save is not None:
                self.rec.set_sinks(rr.GrpcSink(), rr.FileSink(str(self.save)))
            else:
                self.rec.connect_grpc()
        else:
            self.rec.save(str(self.save))
        self.base_ns = wall_ns()
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.rec.log("world/camera/image/hand_mask", rr.AnnotationContext([(0, "background", (0, 0, 0, 0)),
                                                                           (1, "hand", (255, 40, 40, 160))]),
                     static=True)
        self._closed = False

    def write(self, frame: Any, result: Any, timings: dict[str, float]) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(frame.index))
        rec.set_time("stamp", timestamp=frame_stamp_ns(frame, self.base_ns) / 1e9)
        status = status_of(frame, result)
        rec.log("status", rr.TextLog(status if frame.ok else f"{status}: {frame.error}",
                                     level="INFO" if status == "ok" else "WARN"))
        if frame.ok:
            intr = frame.intrinsics
            if intr is not None:
                rec.log("world/camera/image", rr.Pinhole(focal_length=[intr.fx, intr.fy],
                                                         principal_point=[intr.cx, intr.cy],
                                                         width=intr.width, height=intr.height))
            rec.log("world/camera/image/rgb", rr.Image(frame.rgb))
            rec.log("world/camera/image/depth", rr.DepthImage(frame.depth, meter=1.0))
        for k, v in timings.items():
            rec.log(f"latency/{k}", rr.Scalars(1000.0 * float(v)))
        if result is None:
            return
        if result.hand_mask is not None:
            rec.log("world/camera/image/hand_mask",
                    rr.SegmentationImage(np.asarray(result.hand_mask, dtype=bool).astype(np.uint8)))
        if result.q_clean is not None:
            rec.log("quality/clean", rr.Image(np.asarray(result.q_clean, dtype=np.float32)))
        if result.q_protected is not None:
            rec.log("quality/protected", rr.Image(np.asarray(result.q_protected, dtype=np.float32)))
        g = result.grasp
        if g is not None:
            rect = g.as_rect()  # (4, 2) row, col
            xy = np.concatenate([rect[:, ::-1], rect[:1, ::-1]], axis=0)
            rec.log("world/camera/image/grasp", rr.LineStrips2D([xy], labels=[status],
                                                                 colors=[(40, 220, 40) if result.ok else (255, 160, 0)]))
            if g.point_m is not None:
                rec.log("world/grasp_point", rr.Points3D([np.asarray(g.point_m, dtype=np.float64)], radii=0.005,
                                                         labels=[f"{status} q={g.quality:.2f}"]))
        else:
            rec.log("world/camera/image/grasp", rr.Clear(recursive=False))
            rec.log("world/grasp_point", rr.Clear(recursive=False))

    def summary(self) -> dict[str, Any]:
        """For the run's summary.json: where the recording went."""
        return {"rerun_save": None if self.save is None else str(self.save), "rerun_spawn": self.spawn}

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()
