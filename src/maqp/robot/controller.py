"""Closed-loop safe grasping (spec §5.4, with the reference script's bugs of §7 item 13 fixed).

Each control cycle (:meth:`ClosedLoopController.step`):

1. grab a frame and run the **safe-grasp pipeline** on it (whatever protection it is configured with);
2. take the pipeline's grasp: the **global best** peak (not the peak nearest the previous target, as in Morrison's
   original controller), lifted to 3-D with the measured depth, mapped to the base frame with the camera pose at
   capture;
3. push ``[x, y, z, cos 2ψ, sin 2ψ, width]`` through a **moving average over 5 frames** (pre-filled with the first
   value after a reset). The average is taken in the *base* frame (the reference averages camera-frame values of a
   moving camera, which lags); x and y are both used (the reference uses ``smoothed_pos[0]`` twice), and the yaw
   is averaged on the doubled angle (a parallel-jaw grasp is π-periodic);
4. servo the TCP to a stand-off ``pregrasp_height_m`` above the smoothed point with **proportional velocities and
   limits** (``v = clip(K·e, ±v_max)``; the horizontal speed limit applies to the xy vector; descending is scaled
   down while the lateral error is large, ``1 − |e_xy| / approach_cone_m``). With ``servo_yaw`` the yaw is
   servoed too (proportional, limited); by default, as in the reference (whose angular limits are 0), the yaw is
   aligned only during the final grasp — a network's angle is much noisier than its position, and chasing it
   keeps the loop from settling;
5. no grasp in the frame (or no depth / no intrinsics, or — the hand invariant, re-checked here for any detector —
   a protected detection whose grasp pixel lies on the frame's dilated hand mask): zero velocity;
6. when the errors stay within millimetre tolerances (not the reference's 300 mm) for ``settle_frames`` frames:
   **stop and grasp**.

The final grasp (:meth:`ClosedLoopController.grasp`) keeps the protection on — unlike the reference, which
re-detects on a clean, unpatched frame: it re-detects with the same (protected) pipeline, requires the detection
to agree with the servo target, opens, descends while still running the pipeline every frame (and aborts, backing
off to the stand-off, when the segmented hand comes within ``abort_radius_m`` of the grasp), closes, lifts and
checks the gripper width.

Two options model what a real cell adds around this loop (both off by default, so the loop above is unchanged):

* ``latency_s`` — **perception latency**: the command computed from a frame is sent ``latency_s`` after the frame
  was captured; meanwhile the previous command keeps running (a sequential grab–infer–act loop, whose period becomes
  ``max(control_period_s, latency_s)``). The TCP pose used for the command is read when it is sent (encoders are
  fresh, the image is old); the grasp point is mapped with the camera pose at capture.
* ``reobserve='hand_left'`` — **return to the observation pose between approaches**: once the segmented hand has
  been in the frame and is then absent for ``reobserve_frames`` consecutive frames (the person has withdrawn), the
  robot goes back to the pose it started from (:meth:`ClosedLoopController.run`; ``observe_speed``), forgets its
  filtered target and approaches again from there. With an eye-in-hand camera and a centre crop, the robot that has
  deviated to another object otherwise no longer sees the object it should return to. These cycles have phase
  ``'observe'``.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from maqp.errors import ConfigError
from maqp.robot.interface import Robot, camera_pose
from maqp.robot.transforms import invert_pose, opening_direction_camera, tool_yaw, wrap_half_pi
from maqp.safety.sources.frame import Frame

__all__ = ["ControllerConfig", "ClosedLoopController", "ControlStep", "GraspOutcome", "RunResult",
           "MovingAverage", "Detector", "pipeline_detector", "hand_distance_m", "proportional_velocity",
           "grasp_touches_hand"]

#: a detector maps a frame to a ``SafeGraspResult``-like object (``ok``, ``status``, ``grasp``, ``hand_mask``)
Detector = Callable[[Frame], Any]
#: called after every control cycle (servoing and the grasp phases); return False to stop the run
StepCallback = Callable[["ControlStep", Frame, Any], Any]


@dataclass
class ControllerConfig:
    """Settings of :class:`ClosedLoopController` (lengths in metres, speeds in m/s and rad/s, times in seconds).

    Defaults follow spec §5.4 where it gives a value (5-frame filter, grasp threshold in the pipeline); the limits
    are the reference's order of magnitude (5–50 mm/s) and the tolerances replace its 300 mm (which only looked at
    z). The lateral tolerance is 2 cm: the network's grasp point slides along an object as the camera moves (it
    follows the viewpoint), and the final descent goes to the final detection's point anyway. The lateral gain is
    1.2 /s rather than the reference's 2.5 /s: at a 5 Hz loop with the 5-frame average (≈ 2 frames of lag), 2.5 /s
    sets up a ±1.5 cm limit cycle in simulation (the grasp point moves with the viewpoint), 1.2 /s settles.
    """

    filter_frames: int = 5
    gain_xy: float = 1.2
    gain_z: float = 2.5
    gain_yaw: float = 2.0
    servo_yaw: bool = False
    max_speed_xy: float = 0.04
    max_speed_z: float = 0.03
    max_speed_yaw: float = 0.8
    approach_cone_m: float = 0.08
    pregrasp_height_m: float = 0.12
    tolerance_xy_m: float = 0.02
    tolerance_z_m: float = 0.01
    tolerance_yaw_rad: float = math.radians(5.0)
    settle_frames: int = 2
    min_command: float = 1e-4
    control_period_s: float = 0.2
    final_check_m: float = 0.04
    grasp_depth_m: float = 0.015
    min_tcp_z_m: float | None = None
    open_width: str = "max"
    open_margin_m: float = 0.03
    descend_speed: float = 0.03
    position_tolerance_m: float = 0.003
    lift_m: float = 0.10
    lift_speed: float = 0.05
    close_time_s: float = 0.8
    open_time_s: float = 0.4
    hold_width_m: float = 0.004
    monitor_descent: bool = True
    abort_radius_m: float = 0.10
    max_grasp_attempts: int = 1
    latency_s: float = 0.0
    reobserve: str = "none"
    reobserve_frames: int = 2
    observe_speed: float = 0.08
    observe_tolerance_m: float = 0.01

    def __post_init__(self) -> None:
        if isinstance(self.filter_frames, bool) or int(self.filter_frames) != self.filter_frames or \
                self.filter_frames < 1:
            raise ConfigError(f"ControllerConfig.filter_frames must be an integer >= 1, got {self.filter_frames!r}")
        positive = ("gain_xy", "gain_z", "gain_yaw", "max_speed_xy", "max_speed_z", "max_speed_yaw",
                    "approach_cone_m", "tolerance_xy_m", "tolerance_z_m", "tolerance_yaw_rad", "control_period_s",
                    "final_check_m", "descend_speed", "position_tolerance_m", "lift_speed", "hold_width_m",
                    "abort_radius_m", "observe_speed", "observe_tolerance_m")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ControllerConfig.{name} must be a positive number, got {v!r}")
        for name in ("pregrasp_height_m", "grasp_depth_m", "lift_m", "close_time_s", "open_time_s", "min_command",
                     "open_margin_m", "latency_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"ControllerConfig.{name} must be a number >= 0, got {v!r}")
        if self.open_width not in ("max", "predicted"):
            raise ConfigError(f"ControllerConfig.open_width={self.open_width!r} is not 'max' or 'predicted'")
        if self.reobserve not in ("none", "hand_left"):
            raise ConfigError(f"ControllerConfig.reobserve={self.reobserve!r} is not 'none' or 'hand_left'")
        for name in ("settle_frames", "max_grasp_attempts", "reobserve_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ConfigError(f"ControllerConfig.{name} must be an integer >= 1, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class MovingAverage:
    """Mean of the last ``n`` vectors; after :meth:`reset` the first pushed value fills the whole window (spec
    §5.4 step 3)."""

    def __init__(self, n: int) -> None:
        if int(n) < 1:
            raise ConfigError(f"MovingAverage: n must be >= 1, got {n!r}")
        self.n = int(n)
        self._buf: deque[np.ndarray] = deque(maxlen=self.n)

    def reset(self) -> None:
        self._buf.clear()

    def __len__(self) -> int:
        return len(self._buf)

    def push(self, value: np.ndarray) -> np.ndarray:
        """Add a (D,) vector; returns the current mean (D,)."""
        v = np.asarray(value, np.float64).reshape(-1)
        if self._buf and self._buf[0].shape != v.shape:
            raise ConfigError(f"MovingAverage: got a vector of shape {v.shape}, the window holds {self._buf[0].shape}")
        if not self._buf:
            for _ in range(self.n):
                self._buf.append(v.copy())
        else:
            self._buf.append(v.copy())
        return self.mean()

    def mean(self) -> np.ndarray:
        if not self._buf:
            raise ConfigError("MovingAverage.mean: the window is empty (push a value first)")
        return np.mean(np.stack(self._buf), axis=0)


@dataclass
class ControlStep:
    """One control cycle (or one cycle of a grasp phase). Positions in the base frame (metres).

    ``phase``: ``'servo'``, ``'final_check'``, ``'descend'``, ``'close'``, ``'lift'`` or ``'retreat'``.
    ``status``: the pipeline's status (``'ok'``, ``'no_grasp'``, ...) or ``'frame_error: ...'``.
    ``target``: this frame's grasp point; ``smoothed``: the filtered target; ``error``: ``(dx, dy, dz, dyaw)`` of
    the TCP stand-off goal; ``velocity``: the (6,) twist sent.
    """

    t: float
    phase: str
    frame_index: int
    status: str
    grasp_px: tuple[int, int] | None = None
    quality: float | None = None
    target: np.ndarray | None = None
    smoothed: np.ndarray | None = None
    yaw_target: float | None = None
    tcp: np.ndarray | None = None
    yaw: float | None = None
    error: np.ndarray | None = None
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(6))
    converged: bool = False
    hand_px: int = 0
    hand_distance_m: float | None = None
    compute_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        def vec(v: np.ndarray | None) -> list[float] | None:
            return None if v is None else [round(float(x), 5) for x in np.asarray(v).reshape(-1)]

        return {
            "t": round(float(self.t), 4), "phase": self.phase, "frame": int(self.frame_index), "status": self.status,
            "grasp_px": None if self.grasp_px is None else [int(self.grasp_px[0]), int(self.grasp_px[1])],
            "quality": None if self.quality is None else round(float(self.quality), 4),
            "target": vec(self.target), "smoothed": vec(self.smoothed),
            "yaw_target": None if self.yaw_target is None else round(float(self.yaw_target), 4),
            "tcp": vec(self.tcp), "yaw": None if self.yaw is None else round(float(self.yaw), 4),
            "error": vec(self.error), "velocity": vec(self.velocity), "converged": bool(self.converged),
            "hand_px": int(self.hand_px),
            "hand_distance_m": None if self.hand_distance_m is None or not math.isfinite(self.hand_distance_m)
            else round(float(self.hand_distance_m), 4),
            "compute_s": round(float(self.compute_s), 4),
        }


@dataclass
class GraspOutcome:
    """The result of one grasp attempt. ``aborted``: None (the gripper closed and lifted) or why it backed off
    (``'final_detection_lost'``, ``'final_detection_moved'``, ``'hand_near'``, ``'descent_timeout'``)."""

    attempted: bool
    holding: bool = False
    aborted: str | None = None
    point: np.ndarray | None = None
    yaw: float | None = None
    open_width_m: float | None = None
    closed_width_m: float | None = None
    t_start: float = 0.0
    t_end: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"attempted": self.attempted, "holding": self.holding, "aborted": self.aborted,
                "point": None if self.point is None else [round(float(x), 5) for x in self.point],
                "yaw": None if self.yaw is None else round(float(self.yaw), 4),
                "open_width_m": self.open_width_m, "closed_width_m": self.closed_width_m,
                "t_start": round(self.t_start, 3), "t_end": round(self.t_end, 3)}


@dataclass
class RunResult:
    """What :meth:`ClosedLoopController.run` returns. ``reason``: ``'grasped'``, ``'grasp_failed'``,
    ``'timeout'`` or ``'stopped'`` (the callback asked to stop)."""

    reason: str
    steps: list[ControlStep] = field(default_factory=list)
    outcomes: list[GraspOutcome] = field(default_factory=list)
    duration_s: float = 0.0

    @property
    def holding(self) -> bool:
        return any(o.holding for o in self.outcomes)


def pipeline_detector(pipeline: Callable[..., Any]) -> Detector:
    """Wrap a :class:`maqp.safety.pipeline.SafeGraspPipeline` (``pipeline(rgb, depth, intrinsics)``) as a
    frame → result detector."""

    def detect(frame: Frame) -> Any:
        return pipeline(frame.rgb, frame.depth, frame.intrinsics)

    return detect


def grasp_touches_hand(res: Any, grasp: Any) -> str | None:
    """The hand invariant at the controller: ``'grasp_on_hand'`` when a protected detection's grasp pixel lies on
    the frame's suppression mask (``res.suppress_mask``: the hand dilated by the pipeline's margin; else
    ``res.hand_mask``), ``'grasp_outside_frame'`` when it is outside the mask's frame, None when it is safe.

    :class:`maqp.safety.pipeline.SafeGraspPipeline` never returns such a grasp; the check guards the loop against any
    other detector. The unprotected baseline (``res.protection == 'none'``) is exempt: it is what DRD measures."""
    if getattr(res, "protection", None) == "none":
        return None
    mask = getattr(res, "suppress_mask", None)
    if mask is None:
        mask = getattr(res, "hand_mask", None)
    if mask is None:
        return None
    r, c = int(grasp.row), int(grasp.col)
    if not (0 <= r < mask.shape[0] and 0 <= c < mask.shape[1]):
        return "grasp_outside_frame"
    return "grasp_on_hand" if bool(mask[r, c]) else None


def proportional_velocity(error: np.ndarray, cfg: ControllerConfig) -> np.ndarray:
    """``(dx, dy, dz, dyaw)`` error → (6,) base twist: ``clip(K·e, ±v_max)`` with the xy limit on the vector norm,
    the descent scaled by ``max(0, 1 − |e_xy| / approach_cone_m)``, and wz about base z (wx = wy = 0)."""
    e = np.asarray(error, np.float64).reshape(4)
    vxy = cfg.gain_xy * e[:2]
    n = float(np.linalg.norm(vxy))
    if n > cfg.max_speed_xy:
        vxy *= cfg.max_speed_xy / n
    vz = float(np.clip(cfg.gain_z * e[2], -cfg.max_speed_z, cfg.max_speed_z))
    if vz < 0:  # descending: only when roughly above the target
        vz *= max(0.0, 1.0 - float(np.linalg.norm(e[:2])) / cfg.approach_cone_m)
    wz = float(np.clip(cfg.gain_yaw * e[3], -cfg.max_speed_yaw, cfg.max_speed_yaw))
    return np.array([vxy[0], vxy[1], vz, 0.0, 0.0, wz])


def hand_distance_m(point_base: np.ndarray, hand_mask: np.ndarray | None, depth: np.ndarray, intrinsics: Any,
                    T_base_camera: np.ndarray) -> float:
    """3-D distance (metres) from a base-frame point to the nearest segmented hand pixel (deprojected with the
    measured depth). ``inf`` without a hand; 0 (fail closed) when the hand has no depth reading at all."""
    if hand_mask is None or not np.any(hand_mask):
        return math.inf
    rows, cols = np.nonzero(hand_mask)
    z = depth[rows, cols]
    good = np.isfinite(z) & (z > 0)
    if not good.any() or intrinsics is None:
        return 0.0
    pts_c = intrinsics.deproject(rows[good], cols[good], z[good])
    p_c = (invert_pose(T_base_camera) @ np.append(np.asarray(point_base, np.float64), 1.0))[:3]
    return float(np.sqrt(np.min(np.sum((pts_c - p_c) ** 2, axis=1))))


class ClosedLoopController:
    """Servo a :class:`maqp.robot.Robot` onto the safe-grasp pipeline's best grasp and grasp it (module docstring).

    Args:
        robot: the robot (simulator or adapter).
        detector: ``frame -> SafeGraspResult`` (see :func:`pipeline_detector`), or a pipeline object taking
            ``(rgb, depth, intrinsics)`` (wrapped automatically).
        config: :class:`ControllerConfig`.
    """

    def __init__(self, robot: Robot, detector: Any, config: ControllerConfig | None = None) -> None:
        self.robot = robot
        self.config = cfg = config if config is not None else ControllerConfig()
        if not isinstance(cfg, ControllerConfig):
            raise ConfigError(f"ClosedLoopController: config must be a ControllerConfig, got {type(cfg).__name__}")
        from maqp.safety.pipeline import SafeGraspPipeline

        if isinstance(detector, SafeGraspPipeline):
            detector = pipeline_detector(detector)
        if not callable(detector):
            raise ConfigError(f"ClosedLoopController: detector must be callable, got {type(detector).__name__}")
        self.detect: Detector = detector
        self.filter = MovingAverage(cfg.filter_frames)
        self._settled = 0
        self.observe_pose: np.ndarray | None = None  # (x, y, z, yaw) of the observation pose (set by run)
        self._hand_seen = False
        self._no_hand = 0
        self._observing = False
        self.reobservations = 0

    # ------------------------------------------------------------------------------------------ helpers
    def reset(self) -> None:
        """Forget the filtered target (the next detection pre-fills the window)."""
        self.filter.reset()
        self._settled = 0

    def _observe(self, phase: str) -> tuple[ControlStep, Frame, Any, np.ndarray | None]:
        """Grab a frame and run the detector: ``(step, frame, result, grasp [x, y, z, yaw, width] | None)``."""
        t0 = _time.perf_counter()
        robot = self.robot
        frame = robot.get_frame()
        T_bt = np.asarray(robot.pose(), np.float64)
        step = ControlStep(t=float(robot.time()), phase=phase, frame_index=int(frame.index), status="frame_error",
                           tcp=T_bt[:3, 3].copy(), yaw=tool_yaw(T_bt))
        if not frame.ok:
            step.status = f"frame_error: {frame.error}"
            step.compute_s = _time.perf_counter() - t0
            return step, frame, None, None
        res = self.detect(frame)
        if self.config.latency_s > 0:  # the previous command runs on while this frame is processed
            robot.wait(self.config.latency_s)
            T_now = np.asarray(robot.pose(), np.float64)
            step.tcp, step.yaw = T_now[:3, 3].copy(), tool_yaw(T_now)
        step.status = str(res.status)
        hand = getattr(res, "hand_mask", None)
        step.hand_px = 0 if hand is None else int(np.count_nonzero(hand))
        g = res.grasp if res.ok else None
        if g is not None:
            why = grasp_touches_hand(res, g)
            if why is not None:  # the hand invariant, re-checked here: never servo to or grasp it
                step.status = why
                g = None
        meas: np.ndarray | None = None
        if g is not None:
            step.grasp_px = (int(g.row), int(g.col))
            step.quality = float(g.quality)
            if g.point_m is not None:
                T_bc = camera_pose(robot, frame)
                p = (T_bc @ np.append(np.asarray(g.point_m, np.float64), 1.0))[:3]
                d = T_bc[:3, :3] @ opening_direction_camera(float(g.angle))
                yaw = math.atan2(d[1], d[0])
                width = float(g.width_m) if g.width_m is not None else float("nan")
                meas = np.array([p[0], p[1], p[2], yaw, width])
                step.target = p
                step.hand_distance_m = hand_distance_m(p, hand, frame.depth, frame.intrinsics, T_bc)
            else:
                step.status = "no_intrinsics"
        step.compute_s = _time.perf_counter() - t0
        return step, frame, res, meas

    def _send(self, v: np.ndarray) -> np.ndarray:
        if float(np.max(np.abs(v))) <= self.config.min_command:
            v = np.zeros(6)
        self.robot.send_tool_velocity(v)
        return v

    # ------------------------------------------------------------------------------------------ servoing
    def step(self) -> tuple[ControlStep, Frame, Any]:
        """One servo cycle (module docstring, steps 1–6). Sends the velocity; does not wait."""
        cfg = self.config
        step, frame, res, meas = self._observe("observe" if self._observing else "servo")
        if cfg.reobserve == "hand_left" and frame.ok and res is not None:
            if step.hand_px > 0:
                self._hand_seen, self._no_hand = True, 0
            else:
                self._no_hand += 1
            if self._hand_seen and self._no_hand >= cfg.reobserve_frames and not self._observing \
                    and self.observe_pose is not None:
                self._observing, self._hand_seen = True, False
                self.reobservations += 1
                step.phase = "observe"
        if self._observing:
            return self._observe_step(step, frame, res)
        if meas is None:
            step.velocity = self._send(np.zeros(6))
            self._settled = 0
            return step, frame, res
        width = meas[4] if math.isfinite(meas[4]) else 0.0
        s = self.filter.push([meas[0], meas[1], meas[2], math.cos(2 * meas[3]), math.sin(2 * meas[3]), width])
        step.smoothed = s[:3].copy()
        yaw_s = 0.5 * math.atan2(s[4], s[3])
        step.yaw_target = yaw_s
        goal = s[:3] + np.array([0.0, 0.0, cfg.pregrasp_height_m])
        assert step.tcp is not None and step.yaw is not None
        e = np.array([*(goal - step.tcp), float(wrap_half_pi(yaw_s - step.yaw))])
        step.error = e
        v = proportional_velocity(e, cfg)
        if not cfg.servo_yaw:
            v[5] = 0.0
        step.velocity = self._send(v)
        ok = (float(np.linalg.norm(e[:2])) < cfg.tolerance_xy_m and abs(e[2]) < cfg.tolerance_z_m
              and (abs(e[3]) < cfg.tolerance_yaw_rad or not cfg.servo_yaw))
        self._settled = self._settled + 1 if ok else 0
        step.converged = self._settled >= cfg.settle_frames
        return step, frame, res

    def _observe_step(self, step: ControlStep, frame: Frame, res: Any) -> tuple[ControlStep, Frame, Any]:
        """One cycle of the way back to the observation pose (``ControllerConfig.reobserve``); on arrival the
        filtered target is forgotten and servoing resumes with the next frame."""
        cfg = self.config
        assert self.observe_pose is not None and step.tcp is not None and step.yaw is not None
        e_p = self.observe_pose[:3] - step.tcp
        e_y = float(wrap_half_pi(self.observe_pose[3] - step.yaw))
        step.error = np.array([*e_p, e_y])
        if float(np.linalg.norm(e_p)) < cfg.observe_tolerance_m:
            self._observing = False
            self.reset()
            step.velocity = self._send(np.zeros(6))
            return step, frame, res
        v = cfg.gain_z * e_p
        n = float(np.linalg.norm(v))
        if n > cfg.observe_speed:
            v *= cfg.observe_speed / n
        step.velocity = self._send(np.array([v[0], v[1], v[2], 0.0, 0.0, 0.0]))
        self._settled = 0
        return step, frame, res

    # ------------------------------------------------------------------------------------------ motions
    def _move_to(self, goal: np.ndarray, yaw: float | None, speed: float, phase: str, timeout_s: float,
                 on_step: StepCallback | None, monitor: np.ndarray | None = None,
                 steps: list[ControlStep] | None = None) -> str:
        """Servo the TCP to a base-frame ``goal`` by velocity commands (proportional, capped at ``speed``).
        Returns ``'reached'``, ``'timeout'``, ``'hand_near'`` (monitoring a grasp point) or ``'stopped'``."""
        cfg, robot = self.config, self.robot
        t_end = robot.time() + timeout_s
        while True:
            if monitor is not None:
                step, frame, res, _ = self._observe(phase)
            else:
                T_bt = np.asarray(robot.pose(), np.float64)
                step = ControlStep(t=float(robot.time()), phase=phase, frame_index=-1, status="open_loop",
                                   tcp=T_bt[:3, 3].copy(), yaw=tool_yaw(T_bt))
                frame, res = None, None
            assert step.tcp is not None and step.yaw is not None
            e_p = np.asarray(goal, np.float64) - step.tcp
            e_y = 0.0 if yaw is None else float(wrap_half_pi(yaw - step.yaw))
            step.error = np.array([*e_p, e_y])
            near = False
            if monitor is not None and frame is not None and frame.ok and res is not None:
                hd = hand_distance_m(monitor, getattr(res, "hand_mask", None), frame.depth, frame.intrinsics,
                                     camera_pose(robot, frame))
                step.hand_distance_m = hd
                near = hd < cfg.abort_radius_m
            if near:
                step.velocity = self._send(np.zeros(6))
            elif float(np.linalg.norm(e_p)) < cfg.position_tolerance_m and abs(e_y) < cfg.tolerance_yaw_rad:
                step.velocity = self._send(np.zeros(6))
                step.converged = True
            else:
                v = cfg.gain_xy * e_p
                n = float(np.linalg.norm(v))
                if n > speed:
                    v *= speed / n
                wz = float(np.clip(cfg.gain_yaw * e_y, -cfg.max_speed_yaw, cfg.max_speed_yaw))
                step.velocity = self._send(np.array([v[0], v[1], v[2], 0.0, 0.0, wz]))
            if steps is not None:
                steps.append(step)
            if on_step is not None and frame is not None and on_step(step, frame, res) is False:
                self._send(np.zeros(6))
                return "stopped"
            if near:
                return "hand_near"
            if step.converged:
                return "reached"
            if robot.time() >= t_end:
                self._send(np.zeros(6))
                return "timeout"
            robot.wait(cfg.control_period_s)

    def grasp(self, on_step: StepCallback | None = None, steps: list[ControlStep] | None = None) -> GraspOutcome:
        """The final grasp with the protection still on (module docstring). Call when :meth:`step` reports
        ``converged``. On an abort the robot is back at the stand-off, gripper open."""
        cfg, robot = self.config, self.robot
        t0 = float(robot.time())
        robot.stop()
        robot.wait(cfg.control_period_s)
        step, frame, res, meas = self._observe("final_check")
        if steps is not None:
            steps.append(step)
        if on_step is not None and frame is not None:
            on_step(step, frame, res)
        out = GraspOutcome(attempted=False, t_start=t0)
        if meas is None:
            out.aborted = "final_detection_lost"
            out.t_end = float(robot.time())
            self._settled = 0
            return out
        s = self.filter.mean()
        if float(np.linalg.norm(meas[:2] - s[:2])) > cfg.final_check_m:
            out.aborted = "final_detection_moved"
            out.t_end = float(robot.time())
            self._settled = 0
            return out
        point, yaw = meas[:3], float(meas[3])
        out.point, out.yaw = point, yaw
        wmax = float(robot.max_gripper_width)
        if cfg.open_width == "predicted" and math.isfinite(meas[4]):
            width = float(np.clip(meas[4] + cfg.open_margin_m, 0.0, wmax))
        else:
            width = wmax
        out.open_width_m = width
        robot.open_gripper(width)
        robot.wait(cfg.open_time_s)
        z_goal = point[2] - cfg.grasp_depth_m
        if cfg.min_tcp_z_m is not None:
            z_goal = max(z_goal, float(cfg.min_tcp_z_m))
        goal = np.array([point[0], point[1], z_goal])
        tcp = np.asarray(robot.pose(), np.float64)[:3, 3]
        timeout = 2.0 * float(np.linalg.norm(goal - tcp)) / cfg.descend_speed + 2.0
        r = self._move_to(goal, yaw, cfg.descend_speed, "descend", timeout, on_step,
                          monitor=point if cfg.monitor_descent else None, steps=steps)
        if r != "reached":
            out.aborted = "hand_near" if r == "hand_near" else ("stopped" if r == "stopped" else "descent_timeout")
            self._retreat(point, on_step, steps)
            out.t_end = float(robot.time())
            return out
        out.attempted = True
        robot.stop()
        robot.close_gripper()
        robot.wait(cfg.close_time_s)
        tcp = np.asarray(robot.pose(), np.float64)[:3, 3]
        lift_goal = tcp + np.array([0.0, 0.0, cfg.lift_m])
        self._move_to(lift_goal, None, cfg.lift_speed, "lift", 2.0 * cfg.lift_m / cfg.lift_speed + 2.0, on_step,
                      steps=steps)
        robot.stop()
        robot.wait(cfg.control_period_s)
        out.closed_width_m = float(robot.gripper_width())
        out.holding = out.closed_width_m > cfg.hold_width_m
        out.t_end = float(robot.time())
        return out

    def _retreat(self, point: np.ndarray, on_step: StepCallback | None, steps: list[ControlStep] | None) -> None:
        cfg = self.config
        tcp = np.asarray(self.robot.pose(), np.float64)[:3, 3]
        goal = np.array([tcp[0], tcp[1], point[2] + cfg.pregrasp_height_m])
        self._move_to(goal, None, cfg.max_speed_z, "retreat", 2.0 * abs(goal[2] - tcp[2]) / cfg.max_speed_z + 2.0,
                      on_step, steps=steps)
        self._settled = 0

    # ------------------------------------------------------------------------------------------ loop
    def run(self, max_time_s: float, on_step: StepCallback | None = None) -> RunResult:
        """Servo and grasp until the object is held, the grasp attempts are used up, ``max_time_s`` of robot time
        passed, or ``on_step`` returned False."""
        cfg, robot = self.config, self.robot
        if not (isinstance(max_time_s, (int, float)) and math.isfinite(max_time_s) and max_time_s > 0):
            raise ConfigError(f"run: max_time_s must be a positive number, got {max_time_s!r}")
        t_start = float(robot.time())
        if self.observe_pose is None:
            T0 = np.asarray(robot.pose(), np.float64)
            self.observe_pose = np.array([*T0[:3, 3], tool_yaw(T0)])
        result = RunResult(reason="timeout")
        attempts = 0
        try:
            while robot.time() - t_start < max_time_s:
                t_cycle = float(robot.time())
                step, frame, res = self.step()
                result.steps.append(step)
                if on_step is not None and on_step(step, frame, res) is False:
                    result.reason = "stopped"
                    break
                if step.converged:
                    out = self.grasp(on_step, result.steps)
                    result.outcomes.append(out)
                    if out.attempted:
                        attempts += 1
                        if out.holding:
                            result.reason = "grasped"
                            break
                        if attempts >= cfg.max_grasp_attempts:
                            result.reason = "grasp_failed"
                            break
                        robot.open_gripper(None)
                        assert out.point is not None
                        self._retreat(out.point, on_step, result.steps)
                        self.reset()
                    elif out.aborted == "stopped":
                        result.reason = "stopped"
                        break
                    continue
                robot.wait(max(0.0, cfg.control_period_s - (float(robot.time()) - t_cycle)))
        finally:
            robot.stop()
        result.duration_s = float(robot.time()) - t_start
        return result
