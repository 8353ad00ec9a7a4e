"""The MuJoCo DRD world: table, objects, an eye-in-hand parallel-jaw gripper, a scripted human hand; and the
:class:`SimRobot` implementing :class:`maqp.robot.Robot` on it.

Robot: a Cartesian gantry (x, y, z slides and a yaw hinge, position servos with gravity compensation) carrying an
xArm-like parallel-jaw gripper (85 mm opening, force-limited fingers, real contacts) and a D435-like RGB-D camera
``camera_offset_m`` above the TCP, under the palm, looking along the tool axis between the fingers (the open fingers
show at the left and right image borders, outside the network's centre crop). Velocity commands (base frame) are integrated into
the servo targets every physics step, like a robot's Cartesian velocity mode. The gantry has no roll/pitch axes.

Frames: world = robot base, z up, table top at z = 0. Tool frame at the TCP (between the finger pads, 1.5 cm above
the fingertips), z down, x = the opening axis.

Collision groups: table and objects collide with each other and with the gripper; the hand collides with the
gripper only (it is kinematic — a mocap body — and never pushes anything; a hand–gripper contact is a touch). The
hand–robot distance is measured with ``mj_geomDistance``, adaptively often: every physics step when the hand is
within 3 cm of the robot, every 5th within 10 cm, every 25th otherwise (the hand moves < 4 mm in 5 steps), so the
trial's minimum hand–gripper distance is exact to about a millimetre.

Labels (``frame.meta['labels']``, int16): 0 background/floor, 1 table, 2 robot, 3 hand, 10 + k object k of the
scene (k indexes ``layout.placements``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from maqp.data.camera import Intrinsics
from maqp.errors import ConfigError
from maqp.robot.interface import RobotError, check_twist
from maqp.robot.transforms import invert_pose, make_pose
from maqp.safety.sources.frame import Frame
from maqp.sim._mujoco import import_mujoco
from maqp.sim.hand import HandScript, HandSpec, make_hand
from maqp.sim.objects import MAX_OPENING_M, GeomSpec
from maqp.sim.scenes import SceneLayout
from maqp.sim.sensor import D435_FX, fovy_deg, mujoco_intrinsics, noisy_depth, noisy_rgb

__all__ = ["SimConfig", "SimulationError", "DRDWorld", "SimRobot", "HandPlan", "LABEL_BACKGROUND", "LABEL_TABLE",
           "LABEL_ROBOT", "LABEL_HAND", "LABEL_OBJECT0", "build_mjcf"]

LABEL_BACKGROUND, LABEL_TABLE, LABEL_ROBOT, LABEL_HAND, LABEL_OBJECT0 = 0, 1, 2, 3, 10
_PARK = np.array([0.0, 3.0, 1.5])  # where the hand waits, far outside every view
_FINGER_HALF_T = 0.006


class SimulationError(RuntimeError):
    """The physics became unstable (NaN state, bad accelerations) or the simulator failed mid-trial."""


@dataclass
class SimConfig:
    """Settings of :class:`DRDWorld` (metres, seconds, radians).

    Attributes:
        width, height, fx: camera image size and focal length (px); default the D435 colour stream at 640×480.
        start_height_m: camera height above the table at the start of a trial.
        start_xy: nominal start position of the TCP over the table; ``start_jitter_m`` / ``start_yaw_jitter``:
            per-trial uniform jitter of the start xy and yaw.
        camera_offset_m: camera above the TCP along the tool axis (just under the palm, looking between the
            fingers; at most 0.098 m, the palm's underside).
        depth_noise, rgb_noise: sensor models on; ``min_depth_m``: the sensor's minimum range.
        timestep: physics step. settle_s: objects settle this long before a trial.
        overview: also render a fixed overview camera (``overview_size`` w×h) for figures.
        max_speed, max_yaw_speed: the simulated robot's own velocity limits (commands are clipped).
        shadows: render shadows (costs time on a CPU renderer).
    """

    width: int = 640
    height: int = 480
    fx: float = D435_FX
    start_height_m: float = 0.62
    start_xy: tuple[float, float] = (0.0, 0.0)
    start_jitter_m: float = 0.02
    start_yaw: float = 0.0
    start_yaw_jitter: float = 0.5
    camera_offset_m: float = 0.095
    depth_noise: bool = True
    rgb_noise: bool = True
    min_depth_m: float = 0.17
    timestep: float = 0.002
    settle_s: float = 0.5
    overview: bool = True
    overview_size: tuple[int, int] = (320, 240)
    max_speed: float = 0.1
    max_yaw_speed: float = 1.0
    shadows: bool = True

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or not (32 <= v <= 4096):
                raise ConfigError(f"SimConfig.{name} must be an integer in 32..4096, got {v!r}")
        for name in ("fx", "camera_offset_m", "timestep", "max_speed", "max_yaw_speed", "min_depth_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"SimConfig.{name} must be a positive number, got {v!r}")
        if not (isinstance(self.start_height_m, (int, float)) and 0.25 <= self.start_height_m <= 1.5):
            raise ConfigError(f"SimConfig.start_height_m must lie in [0.25, 1.5] m (camera above the table), got "
                              f"{self.start_height_m!r}")
        if self.camera_offset_m > 0.098:
            raise ConfigError(f"SimConfig.camera_offset_m={self.camera_offset_m} puts the camera inside or above the "
                              "palm (it would see nothing); use <= 0.098")
        if self.timestep > 0.01:
            raise ConfigError(f"SimConfig.timestep={self.timestep} is too coarse for stable grasps (use <= 0.01)")

    @property
    def fovy(self) -> float:
        return fovy_deg(self.height, self.fx)


@dataclass
class HandPlan:
    """A planned hand approach: target object (scene index), direction (radians), hover and start wrist positions
    (world, metres), the hand orientation (quaternion w x y z), and the hand–object gap at the hover pose."""

    target: int
    direction: float
    hover: np.ndarray
    start: np.ndarray
    quat: np.ndarray
    gap_m: float
    checked_directions: int = 1
    aim: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"target": self.target, "direction_deg": round(math.degrees(self.direction), 1),
                "aim": None if self.aim is None else [round(float(v), 4) for v in self.aim],
                "hover": [round(float(v), 4) for v in self.hover], "start": [round(float(v), 4) for v in self.start],
                "gap_m": round(float(self.gap_m), 5), "checked_directions": self.checked_directions}


# ---------------------------------------------------------------------------------------------------- MJCF


def _bisect_to_gap(dist: Callable[[float], float], lo: float, hi: float, gap: float) -> float | None:
    """The smallest parameter in [lo, hi] (to 30 halvings) at which ``dist`` (increasing) reaches ``gap``, where
    ``dist(lo) < gap``; None when even ``dist(hi)`` stays below it."""
    if dist(hi) < gap:
        return None
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if dist(mid) < gap:
            lo = mid
        else:
            hi = mid
    return hi


def _f(v: Any) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.asarray(v, np.float64).reshape(-1))


def _yaw_quat(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def _geom_xml(g: GeomSpec, name: str, mesh: str | None, rgba: Any, extra: str) -> str:
    if g.kind == "mesh":
        return (f'<geom name="{name}" type="mesh" mesh="{mesh}" pos="{_f(g.pos)}" quat="{_f(g.quat)}" '
                f'rgba="{_f(rgba)}" {extra}/>')
    return (f'<geom name="{name}" type="{g.kind}" size="{_f(g.size)}" pos="{_f(g.pos)}" quat="{_f(g.quat)}" '
            f'rgba="{_f(rgba)}" {extra}/>')


def build_mjcf(layout: SceneLayout, hand: HandSpec, config: SimConfig) -> str:
    """The MJCF XML of a scene (module docstring)."""
    cfg = config
    ow, oh = cfg.overview_size
    assets: list[str] = []
    bodies: list[str] = []
    for k, pl in enumerate(layout.placements):
        obj = layout.objects[pl.index]
        geoms = []
        for j, g in enumerate(obj.geoms):
            mesh = None
            if g.kind == "mesh":
                mesh = f"mesh_{k}_{j}"
                assert g.vertices is not None
                assets.append(f'<mesh name="{mesh}" vertex="{_f(g.vertices)}"/>')
            fr = _f(obj.friction)
            geoms.append(_geom_xml(g, f"obj{k}_g{j}", mesh, obj.rgba,
                                   f'density="{obj.density}" friction="{fr}" condim="4" contype="1" '
                                   'conaffinity="1"'))
        # start 1 cm up; the world drops the object onto the table exactly (see DRDWorld._place_objects)
        bodies.append(f'<body name="obj{k}" pos="{pl.x:.5f} {pl.y:.5f} 0.01" quat="{_f(_yaw_quat(pl.yaw))}">'
                      f'<freejoint name="obj{k}_free"/>{"".join(geoms)}</body>')
    hand_geoms = []
    for g in hand.geoms:
        rgba = hand.skin_rgba if g.material == "skin" else hand.sleeve_rgba
        common = f'rgba="{_f(rgba)}" contype="2" conaffinity="2" group="1"'
        if g.kind == "capsule":
            hand_geoms.append(f'<geom name="hand_{g.name}" type="capsule" fromto="{_f(g.fromto)}" '
                              f'size="{g.radius:.5f}" {common}/>')
        else:
            hand_geoms.append(f'<geom name="hand_{g.name}" type="box" pos="{_f(g.pos)}" size="{_f(g.size)}" '
                              f'{common}/>')
    half_open = MAX_OPENING_M / 2
    fz = 0.0575  # finger half length: from the palm (tool z = -0.1) to 1.5 cm below the TCP
    grip = ('contype="3" conaffinity="3" friction="1.5 0.03 0.002" condim="4" solref="0.004 1" '
            'rgba="0.18 0.18 0.2 1"')
    cam_z = -float(cfg.camera_offset_m)
    shadow = 'castshadow="true"' if cfg.shadows else 'castshadow="false"'
    return f"""<mujoco model="maqp_drd">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{max(cfg.width, ow)}" offheight="{max(cfg.height, oh)}"/>
    <quality shadowsize="1024"/>
    <map znear="0.01" zfar="10"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>
  <statistic extent="1" center="0 0 0.1"/>
  <asset>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.66 0.55 0.42" mark="random" random="0.25"
             markrgb="0.58 0.47 0.35" width="512" height="512"/>
    <material name="table" texture="wood" texrepeat="3 3" specular="0.05"/>
    {"".join(assets)}
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0.4 -0.3 2" dir="-0.2 0.15 -1" diffuse="0.55 0.55 0.55"
           specular="0.1 0.1 0.1" {shadow}/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 -0.75" rgba="0.32 0.33 0.36 1" contype="0"
          conaffinity="0"/>
    <geom name="table" type="box" size="0.6 0.6 0.02" pos="0 0 -0.02" material="table" contype="1"
          conaffinity="1" friction="0.8 0.01 0.001"/>
    <camera name="overview" pos="0.05 -0.78 0.62" xyaxes="1 0 0 0 0.62 0.78" fovy="48"/>
    <body name="gantry_x" gravcomp="1">
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <joint name="x" type="slide" axis="1 0 0" range="-1.5 1.5" damping="2" armature="0.05"/>
      <body name="gantry_y" gravcomp="1">
        <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
        <joint name="y" type="slide" axis="0 1 0" range="-1.5 1.5" damping="2" armature="0.05"/>
        <body name="gantry_z" gravcomp="1">
          <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
          <joint name="z" type="slide" axis="0 0 1" range="-0.02 0.9" damping="2" armature="0.05"/>
          <body name="wrist" gravcomp="1">
            <inertial pos="0 0 0" mass="0.3" diaginertia="0.002 0.002 0.002"/>
            <joint name="yaw" type="hinge" axis="0 0 1" damping="0.2" armature="0.01"/>
            <body name="tool" quat="0 1 0 0" gravcomp="1">
              <site name="tcp" size="0.003" rgba="0 0 0 0"/>
              <camera name="d435" pos="0 0 {cam_z:.5f}" quat="0 1 0 0" fovy="{cfg.fovy:.6f}"/>
              <geom name="g_palm" type="box" pos="0 0 -0.112" size="0.058 0.022 0.012" {grip}/>
              <geom name="g_flange" type="cylinder" pos="0 0 -0.16" size="0.04 0.035" {grip}/>
              <body name="finger_l" pos="0 0 -0.1" gravcomp="1">
                <joint name="fl" type="slide" axis="1 0 0" range="0 {half_open}" damping="3" armature="0.01"/>
                <geom name="g_finger_l" type="box" pos="{_FINGER_HALF_T} 0 {fz}" size="{_FINGER_HALF_T} 0.011 {fz}"
                      density="1000" {grip}/>
              </body>
              <body name="finger_r" pos="0 0 -0.1" gravcomp="1">
                <joint name="fr" type="slide" axis="-1 0 0" range="0 {half_open}" damping="3" armature="0.01"/>
                <geom name="g_finger_r" type="box" pos="{-_FINGER_HALF_T} 0 {fz}" size="{_FINGER_HALF_T} 0.011 {fz}"
                      density="1000" {grip}/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    {"".join(bodies)}
    <body name="hand" mocap="true" pos="{_f(_PARK)}">{"".join(hand_geoms)}</body>
  </worldbody>
  <actuator>
    <position name="ax" joint="x" kp="4000" kv="160" forcerange="-400 400"/>
    <position name="ay" joint="y" kp="4000" kv="160" forcerange="-400 400"/>
    <position name="az" joint="z" kp="4000" kv="160" forcerange="-400 400"/>
    <position name="ayaw" joint="yaw" kp="40" kv="3" forcerange="-20 20"/>
    <position name="afl" joint="fl" kp="800" kv="12" forcerange="-15 15" ctrlrange="0 {half_open}"/>
    <position name="afr" joint="fr" kp="800" kv="12" forcerange="-15 15" ctrlrange="0 {half_open}"/>
  </actuator>
</mujoco>"""


# ---------------------------------------------------------------------------------------------------- world


class DRDWorld:
    """One DRD trial's world (module docstring): build, settle, step, render, plan and drive the hand.

    Args:
        layout: the scene (:func:`maqp.sim.scenes.scene_layout`).
        seed: the trial seed (start pose jitter, hand, sensor noise).
        config: :class:`SimConfig`.
        hand: the hand (default: :func:`maqp.sim.hand.make_hand` from the seed).
    Raises:
        ConfigError: the camera sees nothing at the start pose.
    """

    def __init__(self, layout: SceneLayout, seed: int = 0, config: SimConfig | None = None,
                 hand: HandSpec | None = None) -> None:
        self.mj = mujoco = import_mujoco()
        self.config = cfg = config if config is not None else SimConfig()
        if not isinstance(cfg, SimConfig):
            raise ConfigError(f"DRDWorld: config must be a SimConfig, got {type(cfg).__name__}")
        self.layout = layout
        self.seed = int(seed)
        ss = np.random.SeedSequence([self.seed, 9001])
        r_start, r_hand, r_noise, self._r_plan_seed = (np.random.default_rng(s) for s in ss.spawn(4))
        self.rng_noise = r_noise
        self.hand_spec = hand if hand is not None else make_hand(r_hand)
        self.xml = build_mjcf(layout, self.hand_spec, cfg)
        try:
            self.model = m = mujoco.MjModel.from_xml_string(self.xml)
        except Exception as e:  # pragma: no cover - a bug in build_mjcf
            raise SimulationError(f"MuJoCo rejected the generated scene: {e}") from e
        self.data = mujoco.MjData(m)
        self._scratch = mujoco.MjData(m)
        name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        G, B, J, A = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT, \
            mujoco.mjtObj.mjOBJ_ACTUATOR
        self.n_objects = len(layout.placements)
        self.obj_body = np.array([name(B, f"obj{k}") for k in range(self.n_objects)], dtype=np.int64)
        self.obj_geoms = [np.nonzero(m.geom_bodyid == b)[0] for b in self.obj_body]
        self.hand_body = name(B, "hand")
        self.hand_mocap = int(m.body_mocapid[self.hand_body])
        self.hand_geoms = np.nonzero(m.geom_bodyid == self.hand_body)[0]
        self.table_geom = name(G, "table")
        robot_bodies = {name(B, n) for n in ("gantry_x", "gantry_y", "gantry_z", "wrist", "tool", "finger_l",
                                             "finger_r")}
        self.robot_geoms = np.array([g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in robot_bodies])
        self.finger_geoms = np.array([name(G, "g_finger_l"), name(G, "g_finger_r")])
        # geom id -> label
        lut = np.zeros(m.ngeom + 1, dtype=np.int16)  # last entry: "no geom" (-1)
        lut[self.table_geom] = LABEL_TABLE
        lut[self.robot_geoms] = LABEL_ROBOT
        lut[self.hand_geoms] = LABEL_HAND
        for k, gs in enumerate(self.obj_geoms):
            lut[gs] = LABEL_OBJECT0 + k
        self._label_lut = lut
        self._is_hand_geom = np.zeros(m.ngeom, dtype=bool)
        self._is_hand_geom[self.hand_geoms] = True
        self._is_robot_geom = np.zeros(m.ngeom, dtype=bool)
        self._is_robot_geom[self.robot_geoms] = True
        self.jnt_qpos = {n: int(m.jnt_qposadr[name(J, n)]) for n in ("x", "y", "z", "yaw", "fl", "fr")}
        self.jnt_range = {n: m.jnt_range[name(J, n)].copy() for n in ("x", "y", "z")}
        self.act = {n: name(A, f"a{n}") for n in ("x", "y", "z", "yaw", "fl", "fr")}
        self.tcp_site = name(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.cam_id = name(mujoco.mjtObj.mjOBJ_CAMERA, "d435")
        self.intrinsics: Intrinsics = mujoco_intrinsics(cfg.width, cfg.height, cfg.fovy)
        self._dirs = self.intrinsics.ray_directions().astype(np.float32)
        self._renderer: Any = None
        self._overview: Any = None

        # robot state: velocity command and servo targets
        self.command = np.zeros(6)
        self._target = np.zeros(4)
        self._finger_target = MAX_OPENING_M / 2
        self.frame_count = 0
        # hand state
        self.hand_script: HandScript | None = None
        self.hand_target_fn: Callable[[], Any] | None = None
        self.hand_ready_fn: Callable[[], bool] | None = None
        self.hand_withdraw_fn: Callable[[], bool] | None = None
        self.hand_plans: dict[int, HandPlan] = {}
        self._hand_gate: dict[str, list] = {}
        self._script_t = 0.0
        self._hand_rng = np.random.default_rng(self._r_plan_seed.integers(2 ** 63))
        # measurements over the trial
        self.min_hand_robot_m = math.inf
        self._hand_countdown = 0
        self._hand_parked = True
        self.touched_hand = False
        self.touch_times: list[float] = []
        self.t0 = 0.0

        jx, jy = (r_start.uniform(-1, 1, 2) * cfg.start_jitter_m)
        yaw = cfg.start_yaw + float(r_start.uniform(-1, 1)) * cfg.start_yaw_jitter
        tcp_z = cfg.start_height_m - cfg.camera_offset_m
        self._reset_robot(np.array([cfg.start_xy[0] + jx, cfg.start_xy[1] + jy, tcp_z]), yaw)
        self._place_objects()
        self.settle(cfg.settle_s)
        self.rest_z = self.data.xpos[self.obj_body, 2].copy()
        self.t0 = float(self.data.time)
        self._check_view()

    # ------------------------------------------------------------------------------------------ setup
    def _reset_robot(self, tcp: np.ndarray, yaw: float) -> None:
        d, q = self.data, self.jnt_qpos
        for i, n in enumerate(("x", "y", "z")):
            d.qpos[q[n]] = tcp[i]
        d.qpos[q["yaw"]] = yaw
        d.qpos[q["fl"]] = d.qpos[q["fr"]] = MAX_OPENING_M / 2
        self._target = np.array([tcp[0], tcp[1], tcp[2], yaw])
        self._finger_target = MAX_OPENING_M / 2
        self._apply_ctrl()

    def _place_objects(self) -> None:
        """Put every object exactly on the table (its lowest point 0.5 mm above it), whatever its mesh frame."""
        mujoco, m, d = self.mj, self.model, self.data
        mujoco.mj_kinematics(m, d)
        for k, b in enumerate(self.obj_body):
            gap = min(mujoco.mj_geomDistance(m, d, int(g), self.table_geom, 1.0, None) for g in self.obj_geoms[k])
            adr = int(m.jnt_qposadr[m.body_jntadr[b]])
            d.qpos[adr + 2] -= gap - 0.0005
        mujoco.mj_forward(m, d)

    def _apply_ctrl(self) -> None:
        d, a = self.data, self.act
        d.ctrl[a["x"]], d.ctrl[a["y"]], d.ctrl[a["z"]], d.ctrl[a["yaw"]] = self._target
        d.ctrl[a["fl"]] = d.ctrl[a["fr"]] = self._finger_target

    def settle(self, seconds: float) -> None:
        """Step the physics for ``seconds`` with zero commands (objects come to rest)."""
        saved = self.command.copy()
        self.command[:] = 0
        self.advance(seconds)
        self.command[:] = saved

    def _check_view(self) -> None:
        """ConfigError when the camera sees nothing useful at the start pose."""
        labels, depth = self.render_labels_depth()
        seen = (labels == LABEL_TABLE) | (labels >= LABEL_OBJECT0)
        frac = float(seen.mean())
        n_obj = len(set(np.unique(labels[labels >= LABEL_OBJECT0]).tolist()))
        valid = seen & (depth > self.config.min_depth_m) & (depth < 2.0)
        if frac < 0.3 or n_obj == 0 or float(valid.mean()) < 0.2:
            cfg = self.config
            raise ConfigError(
                f"the simulated camera sees nothing useful at the start pose (table/objects in {100 * frac:.0f} % of "
                f"the image, {n_obj} objects, valid depth in {100 * float(valid.mean()):.0f} %): check "
                f"SimConfig.start_height_m={cfg.start_height_m}, start_xy={cfg.start_xy}, camera_offset_m="
                f"{cfg.camera_offset_m}")

    # ------------------------------------------------------------------------------------------ time
    @property
    def time(self) -> float:
        """Seconds since the trial started (after settling)."""
        return float(self.data.time) - self.t0

    def advance(self, seconds: float) -> None:
        """Step the physics for ``seconds``: integrate the velocity command into the servo targets, move the hand
        along its script, record hand–robot distances and touches. Raises SimulationError on instability."""
        mujoco, m, d = self.mj, self.model, self.data
        n = int(round(float(seconds) / m.opt.timestep))
        dt = m.opt.timestep
        q = self.jnt_qpos
        lo = np.array([self.jnt_range[k][0] for k in ("x", "y", "z")])
        hi = np.array([self.jnt_range[k][1] for k in ("x", "y", "z")])
        W = mujoco.mjtWarning
        bad = [int(W.mjWARN_BADQACC), int(W.mjWARN_BADQVEL), int(W.mjWARN_BADQPOS), int(W.mjWARN_BADCTRL)]
        for _ in range(n):
            v = self.command
            pos = np.array([d.qpos[q["x"]], d.qpos[q["y"]], d.qpos[q["z"]]])
            t = self._target
            t[:3] = np.clip(t[:3] + v[:3] * dt, np.maximum(lo, pos - 0.02), np.minimum(hi, pos + 0.02))
            t[3] = float(np.clip(t[3] + v[5] * dt, d.qpos[q["yaw"]] - 0.3, d.qpos[q["yaw"]] + 0.3))
            self._apply_ctrl()
            self._update_hand()
            mujoco.mj_step(m, d)
            if any(d.warning[w].number > 0 for w in bad) or not np.isfinite(d.qacc).all():
                raise SimulationError(f"MuJoCo became unstable at t = {self.time:.3f} s (NaN / huge state or "
                                      "accelerations; MuJoCo reset the simulation)")
            if d.ncon:
                self._scan_contacts()
            self._watch_hand()
        if not np.isfinite(d.qpos).all():
            raise SimulationError(f"MuJoCo state holds NaN at t = {self.time:.3f} s")

    def _watch_hand(self) -> None:
        """Adaptive hand–robot distance tracking (module docstring)."""
        if self.hand_script is None or self._hand_parked:
            self._hand_countdown = 0
            return
        self._hand_countdown -= 1
        if self._hand_countdown > 0:
            return
        dist = self._hand_distances(self.data, self.robot_geoms, 1.0)
        self.min_hand_robot_m = min(self.min_hand_robot_m, max(dist, 0.0))
        if dist <= 0.0:
            self._touch(self.time)
        self._hand_countdown = 1 if dist < 0.03 else (5 if dist < 0.1 else 25)

    def _touch(self, t: float) -> None:
        if not self.touch_times or t - self.touch_times[-1] > 0.1:
            self.touch_times.append(round(t, 4))
        self.touched_hand = True

    def _scan_contacts(self) -> None:
        c = self.data.contact
        g1, g2 = np.asarray(c.geom1), np.asarray(c.geom2)
        pair = (self._is_hand_geom[g1] & self._is_robot_geom[g2]) | (self._is_robot_geom[g1] & self._is_hand_geom[g2])
        if pair.any():
            self.min_hand_robot_m = 0.0
            self._touch(self.time)

    # ------------------------------------------------------------------------------------------ hand
    def attach_hand(self, script: HandScript, target_fn: Callable[[], Any],
                    ready_fn: Callable[[], bool] | None = None,
                    withdraw_fn: Callable[[], bool] | None = None) -> None:
        """Drive the hand by ``script`` from now on; at the start of each approach, ``target_fn()`` names the object
        (scene index) the hand goes for — the one the robot currently targets (paper: "the object with the highest
        grasp quality score in the camera view") — as an int, or ``(object, aim point (3,) | None, grasp axis yaw |
        None)`` to aim the hand at the robot's grasp (:meth:`plan_hand`). The second approach goes for the object
        the robot targets then (the same way in when it is the same object). ``ready_fn()`` says when the robot is
        about to grasp: the second approach waits for it; ``withdraw_fn()`` says when the robot has turned away:
        a hold lasts ``hold_s`` at least, then until it says so or ``max_hold_s`` (:meth:`script_time`)."""
        if not isinstance(script, HandScript):
            raise ConfigError(f"attach_hand: script must be a HandScript, got {type(script).__name__}")
        self.hand_script = script
        self.hand_target_fn = target_fn
        self.hand_ready_fn = ready_fn
        self.hand_withdraw_fn = withdraw_fn
        self.hand_plans = {}
        self._hand_gate: dict[str, list] = {}
        self._script_t = self.time

    def hand_phase(self) -> str:
        """The script phase now (``'none'`` without a script)."""
        if self.hand_script is None:
            return "none"
        return self.hand_script.phase_at(self._script_t)[0]

    def _gates(self) -> list[tuple[str, Callable[[], bool] | None, float]]:
        """The script's hold points: ``(phase, release condition, longest extra time)`` in phase order."""
        s = self.hand_script
        if s is None:
            return []
        extra_hold = max(0.0, float(s.max_hold_s) - float(s.hold_s)) if s.max_hold_s is not None else 0.0
        gates: list[tuple[str, Callable[[], bool] | None, float]] = [("hold1", self.hand_withdraw_fn, extra_hold)]
        if s.cycles >= 2:
            wait = float(s.max_wait_s) if s.second_trigger_m is not None else 0.0
            gates += [("away1", self.hand_ready_fn, wait), ("hold2", self.hand_withdraw_fn, extra_hold)]
        return gates

    def script_time(self) -> float:
        """The hand script's clock: the trial time, held at the end of a hold until the robot has turned away
        (``withdraw_fn``, at most ``HandScript.max_hold_s`` in all), and at the end of ``away1`` until the robot is
        about to grasp (``ready_fn`` / ``HandScript.second_trigger_m``, at most ``HandScript.max_wait_s``): the
        person reacts to the robot (:meth:`attach_hand`)."""
        s = self.hand_script
        t = self.time
        if s is None:
            return t
        total = 0.0
        for name, fn, extra in self._gates():
            st = self._hand_gate.setdefault(name, [0.0, False])  # [delay, released]
            end = s.window(name)[1]
            if not st[1] and t - total - st[0] >= end:
                if fn is None or st[0] >= extra or fn():
                    st[1] = True
                else:
                    st[0] = t - total - end + 1e-6  # held just before the end of the phase
            total += st[0]
            if not st[1]:
                break
        return t - total

    def hand_windows(self) -> dict[str, tuple[float, float]]:
        """Each script phase's (start, end) in trial seconds, the holds and waits included (a hold still going on
        counts as ending now)."""
        s = self.hand_script
        if s is None:
            return {}
        delay = {name: self._hand_gate.get(name, [0.0, False])[0] for name, _, _ in self._gates()}
        out = {}
        shift = 0.0
        for name, a, b in s.phases():
            d = delay.get(name, 0.0)
            out[name] = (a + shift, b + shift + d)
            shift += d
        return out

    def hand_visible(self) -> bool:
        """True while the hand is in the scene (approaching, holding, withdrawing)."""
        return self.hand_script is not None and not self._hand_parked

    def _update_hand(self) -> None:
        s = self.hand_script
        d = self.data
        if s is None:
            return
        t = self._script_t = self.script_time()
        name, _ = s.phase_at(t)
        if name.startswith("approach"):
            cycle = int(name[-1])
            if cycle not in self.hand_plans:
                prev = self.hand_plans.get(cycle - 1)
                got = self.hand_target_fn() if self.hand_target_fn is not None else None
                target, aim, axis = (got if isinstance(got, tuple) else (got, None, None))
                if target is None:
                    if prev is None:
                        raise SimulationError("the hand has no target: the robot targeted no object before "
                                              f"approach {cycle}")
                    target = prev.target
                if prev is not None and int(target) == prev.target:  # the same object: the same way in
                    self.hand_plans[cycle] = self.plan_hand(int(target), s, direction=prev.direction,
                                                            aim=prev.aim)
                else:
                    self.hand_plans[cycle] = self.plan_hand(int(target), s, aim=aim, axis=axis)
        cycle = int(name[-1]) if name[-1].isdigit() else max(self.hand_plans, default=0)
        plan = self.hand_plans.get(cycle)
        if plan is None or not s.visible(t):
            d.mocap_pos[self.hand_mocap] = _PARK
            self._hand_parked = True
            return
        self._hand_parked = False
        f = s.hover_fraction(t)
        d.mocap_pos[self.hand_mocap] = plan.start + (plan.hover - plan.start) * f
        d.mocap_quat[self.hand_mocap] = plan.quat

    def _hand_distances(self, data: Any, geoms: np.ndarray, distmax: float = 1.0) -> float:
        mujoco, m = self.mj, self.model
        best = distmax
        for hg in self.hand_geoms:
            for g in geoms:
                best = min(best, mujoco.mj_geomDistance(m, data, int(hg), int(g), distmax, None))
        return float(best)

    def _pose_hand_scratch(self, pos: np.ndarray, quat: np.ndarray) -> Any:
        s = self._scratch
        s.qpos[:] = self.data.qpos
        s.mocap_pos[:] = self.data.mocap_pos
        s.mocap_quat[:] = self.data.mocap_quat
        s.mocap_pos[self.hand_mocap] = pos
        s.mocap_quat[self.hand_mocap] = quat
        self.mj.mj_kinematics(self.model, s)
        return s

    def plan_hand(self, target: int, script: HandScript, direction: float | None = None,
                  aim: np.ndarray | None = None, axis: float | None = None) -> HandPlan:
        """Plan the hand's straight approach to object ``target`` (scene index): hover ``script.gap_m`` from it,
        the hand's lowest point ``script.clearance_m`` above the table (or the wrist at ``script.height_m``), free
        of the other objects along the way.

        The hand's centre line passes through ``aim`` (world xy; default: the object's centre). With ``axis`` (the
        world yaw of the robot's current grasp, i.e. its opening direction), the hand comes along that axis — it
        reaches for the very spot the gripper's fingers would close on — from the side nearer the human (−y), else
        from the human's side (−90° ± ``script.direction_jitter_deg``); when that path is blocked, the nearest free
        direction in 15° steps. ``direction`` (radians) forces the first candidate (the second approach repeats the
        first one's), ``script.approach_deg`` the only one. ``script.pose`` says how the hand meets the object:
        ``'point'``, fingertips first beside it, or ``'over'``, reaching over it with the fingertips above the aim
        point and the hand's lowest point ``gap_m`` above the object.

        Raises:
            ConfigError: an unknown object, a trajectory that would intersect the table (``height_m`` too low, or
                ``approach_deg`` forcing it), a height at which the hand would pass over the object instead of
                stopping next to it, or no collision-free direction.
        """
        if isinstance(target, bool) or not (0 <= int(target) < self.n_objects):
            raise ConfigError(f"plan_hand: object {target!r} is not in the scene (0..{self.n_objects - 1})")
        target = int(target)
        c = self.data.xpos[self.obj_body[target]].copy()
        if aim is not None:
            a = np.asarray(aim, np.float64).reshape(-1)
            if a.shape[0] < 2 or not np.isfinite(a[:2]).all():
                raise ConfigError(f"plan_hand: aim must be a world point (x, y[, z]), got {aim!r}")
            c[:2] = a[:2]
        lowest = self.hand_spec.lowest_z()
        user_height = script.height_m is not None
        h = float(script.height_m) if user_height else float(script.clearance_m) - lowest
        if h + lowest <= 0.0:
            raise ConfigError(f"HandScript.height_m={script.height_m}: the hand's lowest point would be "
                              f"{100 * (h + lowest):.1f} cm below the table top, so its trajectory intersects the "
                              "table (use a larger height_m, or None)")
        c[2] = 0.0
        others = np.concatenate([self.obj_geoms[k] for k in range(self.n_objects) if k != target]) \
            if self.n_objects > 1 else np.zeros(0, np.int64)
        tgt_geoms = self.obj_geoms[target]
        table = np.array([self.table_geom])
        jitter = math.radians(float(self._hand_rng.uniform(-1, 1)) * script.direction_jitter_deg)
        steps = [0] + [k * sgn for k in range(15, 181, 15) for sgn in (1, -1)][:-1]
        if script.approach_deg is not None:
            cands = [math.radians(float(script.approach_deg))]
        elif direction is not None:
            cands = [direction + math.radians(k) for k in steps]
        elif axis is not None:
            pref = -0.5 * math.pi
            best = min((float(axis), float(axis) + math.pi),
                       key=lambda th: abs(math.remainder(th - pref, 2 * math.pi)))
            best += jitter / 3.0
            near = [best + math.radians(k) for k in (0, 15, -15, 30, -30)]
            opp = [best + math.pi + math.radians(k) for k in (0, 15, -15, 30, -30)]
            cands = near + opp + [best + math.radians(k) for k in steps if abs(k) > 30 and abs(k) < 150]
        else:
            cands = [-0.5 * math.pi + jitter + math.radians(k) for k in steps]
        # auto height: the base height first (every direction), then 1.5 and 3 cm higher over low neighbours
        heights = [h] if user_height else [h, h + 0.015, h + 0.03]
        n_checked = 0
        for level, hh in enumerate(heights):
            for th in cands:
                n_checked += 1
                plan = self._try_hand_path(target, th, c, hh, tgt_geoms, others, table, script,
                                           strict=user_height or script.approach_deg is not None, first=level == 0)
                if plan is not None:
                    plan.checked_directions = n_checked
                    plan.aim = None if aim is None else c[:2].copy()
                    return plan
        raise ConfigError(f"no collision-free hand approach to object {target} "
                          f"({self.layout.object_names()[target]}) in scene {self.layout.scene_id}")

    def _try_hand_path(self, target: int, th: float, c: np.ndarray, h: float, tgt_geoms: np.ndarray,
                       others: np.ndarray, table: np.ndarray, script: HandScript, strict: bool,
                       first: bool) -> HandPlan | None:
        """One candidate of :meth:`plan_hand`: direction ``th``, wrist height ``h``; None when unusable (with
        ``strict``, a user-forced trajectory raises ConfigError instead)."""
        if script.pose == "over":
            return self._try_hand_over(target, th, c, h, tgt_geoms, others, table, script)
        u = np.array([math.cos(th), math.sin(th), 0.0])
        quat = _yaw_quat(th)
        off = np.array([0.0, 0.0, h])

        def dist_at(s: float) -> float:
            return self._hand_distances(self._pose_hand_scratch(c - u * s + off, quat), tgt_geoms)

        lo_s, hi_s = 0.0, 0.5
        if dist_at(lo_s) > script.gap_m:
            if strict and first and script.height_m is not None:
                raise ConfigError(f"HandScript.height_m={script.height_m}: at this height the hand passes over "
                                  f"object {target} instead of stopping next to it (lower it, or use None)")
            return None  # too high: it would hover over the object, not next to it
        hi_s = _bisect_to_gap(dist_at, lo_s, hi_s, script.gap_m)
        if hi_s is None:
            return None
        hover = c - u * hi_s + off
        gap = dist_at(hi_s)
        start = hover - u * script.retreat_m + np.array([0.0, 0.0, script.rise_m])
        for tau in np.linspace(0.0, 1.0, 16):
            sd = self._pose_hand_scratch(start + (hover - start) * tau, quat)
            if self._hand_distances(sd, table, 0.05) < 0.003:
                if strict:
                    raise ConfigError(f"the hand trajectory toward object {target} (approach_deg="
                                      f"{script.approach_deg}, height_m={script.height_m}) intersects the table")
                return None
            if others.size and self._hand_distances(sd, others, 0.05) < 0.01:
                if script.approach_deg is not None:
                    raise ConfigError(f"the hand trajectory toward object {target} at approach_deg="
                                      f"{script.approach_deg} runs into another object")
                return None
        return HandPlan(target, th, hover, start, quat, gap)

    def _try_hand_over(self, target: int, th: float, c: np.ndarray, h: float, tgt_geoms: np.ndarray,
                       others: np.ndarray, table: np.ndarray, script: HandScript) -> HandPlan | None:
        """The ``'over'`` candidate of :meth:`plan_hand`: the fingertips end above the aim point ``c``, the wrist
        raised until the hand's lowest point is ``script.gap_m`` above the target object (at least ``h``, the
        table clearance); None when the path is unusable."""
        u = np.array([math.cos(th), math.sin(th), 0.0])
        quat = _yaw_quat(th)
        base = c - u * self.hand_spec.reach_x()

        def dist_from(p: np.ndarray) -> float:
            return self._hand_distances(self._pose_hand_scratch(p, quat), tgt_geoms)

        def dist_at(z: float) -> float:
            return dist_from(base + np.array([0.0, 0.0, z]))

        if dist_at(h) >= script.gap_m:
            return None  # the object is too low to reach over at the table clearance: the 'point' pose fits it
        hi_z = _bisect_to_gap(dist_at, h, h + 0.5, script.gap_m)
        if hi_z is None:
            return None
        hover = base + np.array([0.0, 0.0, hi_z])
        gap = dist_at(hi_z)
        start = hover - u * script.retreat_m + np.array([0.0, 0.0, script.rise_m])
        for tau in np.linspace(0.0, 1.0, 24)[:-1]:
            p = start + (hover - start) * tau
            sd = self._pose_hand_scratch(p, quat)
            if self._hand_distances(sd, table, 0.05) < 0.003 or dist_from(p) < 0.5 * script.gap_m:
                return None
            if others.size and self._hand_distances(sd, others, 0.05) < 0.01:
                return None
        sd = self._pose_hand_scratch(hover, quat)
        if others.size and self._hand_distances(sd, others, 0.05) < 0.01:
            return None
        return HandPlan(target, th, hover, start, quat, gap)

    def hand_distances(self) -> dict[str, float]:
        """Current minimum distances (metres, capped at 1 m) from the hand to the robot and to each object."""
        d = self.data
        if self.hand_script is None or self._hand_parked:
            return {"robot": 1.0, "objects": [1.0] * self.n_objects}  # type: ignore[dict-item]
        self.mj.mj_kinematics(self.model, d)
        robot = self._hand_distances(d, self.robot_geoms)
        objs = [self._hand_distances(d, g) for g in self.obj_geoms]
        self.min_hand_robot_m = min(self.min_hand_robot_m, max(robot, 0.0))
        return {"robot": robot, "objects": objs}  # type: ignore[dict-item]

    # ------------------------------------------------------------------------------------------ robot state
    def tcp_pose(self) -> np.ndarray:
        d = self.data
        return make_pose(d.site_xmat[self.tcp_site].reshape(3, 3), d.site_xpos[self.tcp_site])

    def camera_pose(self) -> np.ndarray:
        """``T_world_camera`` in the optical (OpenCV) convention."""
        d = self.data
        R = d.cam_xmat[self.cam_id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        return make_pose(R, d.cam_xpos[self.cam_id])

    def gripper_width(self) -> float:
        q = self.jnt_qpos
        return float(self.data.qpos[q["fl"]] + self.data.qpos[q["fr"]])

    def set_gripper(self, width_m: float) -> None:
        self._finger_target = float(np.clip(width_m, 0.0, MAX_OPENING_M)) / 2

    def object_rise(self) -> np.ndarray:
        """(n_objects,) height gain (metres) of each object since the trial started."""
        return self.data.xpos[self.obj_body, 2] - self.rest_z

    def lifted_object(self, min_rise_m: float = 0.05) -> int | None:
        """The object that rose at least ``min_rise_m`` (the highest riser), or None."""
        r = self.object_rise()
        k = int(np.argmax(r))
        return k if r[k] >= min_rise_m else None

    # ------------------------------------------------------------------------------------------ rendering
    def _get_renderer(self) -> Any:
        if self._renderer is None:
            try:
                self._renderer = self.mj.Renderer(self.model, self.config.height, self.config.width)
            except Exception as e:
                import os

                raise ConfigError(
                    f"MuJoCo cannot render here ({e}); MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. Headless rendering "
                    "needs MUJOCO_GL=egl (or osmesa with libosmesa6) set before mujoco is first imported") from e
        return self._renderer

    def _labels(self, seg: np.ndarray) -> np.ndarray:
        ids = seg[..., 0].astype(np.int64)
        is_geom = seg[..., 1] == int(self.mj.mjtObj.mjOBJ_GEOM)
        ids = np.where(is_geom & (ids >= 0), ids, self.model.ngeom)
        return self._label_lut[ids]

    def render_labels_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """Clean (labels int16 H×W, z-depth float32 H×W metres) of the wrist camera."""
        r = self._get_renderer()
        r.update_scene(self.data, camera=self.cam_id)
        r.enable_depth_rendering()
        depth = np.asarray(r.render(), np.float32).copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        labels = self._labels(r.render())
        r.disable_segmentation_rendering()
        depth[labels == LABEL_BACKGROUND] = 0.0
        return labels, depth

    def render_frame(self) -> Frame:
        """One wrist-camera frame: noisy RGB and depth, intrinsics, and in ``meta``: ``T_base_camera``,
        ``labels`` (int16 H×W), ``hand_mask`` (bool H×W, the ground-truth segmentation), ``depth_clean``."""
        r = self._get_renderer()
        r.update_scene(self.data, camera=self.cam_id)
        rgb = np.asarray(r.render()).copy()
        labels, depth = self.render_labels_depth()
        cfg = self.config
        rgb_n = noisy_rgb(rgb, self.rng_noise, 2.0 if cfg.rgb_noise else 0.0)
        dep_n = noisy_depth(depth, self._dirs, self.intrinsics, self.rng_noise, cfg.min_depth_m, cfg.depth_noise)
        idx = self.frame_count
        self.frame_count += 1
        meta = {"invalid_depth": 0, "T_base_camera": self.camera_pose(), "labels": labels,
                "hand_mask": labels == LABEL_HAND, "depth_clean": depth, "rgb_clean": rgb}
        return Frame(rgb=rgb_n, depth=dep_n, intrinsics=self.intrinsics, index=idx, timestamp=self.time,
                     name=f"sim frame {idx}", meta=meta)

    def snapshot(self) -> dict[str, np.ndarray]:
        """The kinematic state (qpos, mocap poses, time) — enough to re-render this moment later."""
        d = self.data
        return {"qpos": d.qpos.copy(), "mocap_pos": d.mocap_pos.copy(), "mocap_quat": d.mocap_quat.copy()}

    def render_overview(self, snapshot: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """(RGB uint8, labels int16) of the fixed overview camera, now or at a :meth:`snapshot`; None when
        ``SimConfig.overview`` is off."""
        if not self.config.overview:
            return None
        if self._overview is None:
            w, h = self.config.overview_size
            self._overview = self.mj.Renderer(self.model, int(h), int(w))
        data = self.data
        if snapshot is not None:
            data = self._scratch
            data.qpos[:] = snapshot["qpos"]
            data.mocap_pos[:] = snapshot["mocap_pos"]
            data.mocap_quat[:] = snapshot["mocap_quat"]
            self.mj.mj_kinematics(self.model, data)
            self.mj.mj_camlight(self.model, data)
        r = self._overview
        r.update_scene(data, camera="overview")
        rgb = np.asarray(r.render()).copy()
        r.enable_segmentation_rendering()
        labels = self._labels(r.render())
        r.disable_segmentation_rendering()
        return rgb, labels

    def close(self) -> None:
        for r in (self._renderer, self._overview):
            if r is not None:
                try:
                    r.close()
                except Exception:  # pragma: no cover
                    pass
        self._renderer = self._overview = None


class SimRobot:
    """:class:`maqp.robot.Robot` on a :class:`DRDWorld` (the module docstring gives the frames)."""

    def __init__(self, world: DRDWorld) -> None:
        self.world = world
        self._T_tool_cam = invert_pose(world.tcp_pose()) @ world.camera_pose()
        self.last_frame: Frame | None = None

    @property
    def camera_to_tool(self) -> np.ndarray:
        return self._T_tool_cam.copy()

    @property
    def max_gripper_width(self) -> float:
        return MAX_OPENING_M

    def get_frame(self) -> Frame:
        self.last_frame = f = self.world.render_frame()
        return f

    def hand_mask(self, rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """The ground-truth hand segmentation of the last frame (a ``mask`` segmenter backend ``fn``)."""
        f = self.last_frame
        if f is None or f.rgb is not rgb:
            from maqp.safety.segmentation.base import SegmentationError

            raise SegmentationError("SimRobot.hand_mask: the image is not the last frame this robot rendered")
        return f.meta["hand_mask"]

    def send_tool_velocity(self, twist: np.ndarray) -> None:
        v = check_twist(twist)
        if abs(v[3]) > 1e-6 or abs(v[4]) > 1e-6:
            raise RobotError(f"the simulated gantry has no roll/pitch axes: wx, wy must be 0, got {v[3]:.3g}, "
                             f"{v[4]:.3g}")
        cfg = self.world.config
        lin = v[:3]
        n = float(np.linalg.norm(lin))
        if n > cfg.max_speed:
            lin = lin * (cfg.max_speed / n)
        self.world.command = np.array([lin[0], lin[1], lin[2], 0.0, 0.0,
                                       float(np.clip(v[5], -cfg.max_yaw_speed, cfg.max_yaw_speed))])

    def stop(self) -> None:
        self.world.command = np.zeros(6)

    def open_gripper(self, width_m: float | None = None) -> None:
        self.world.set_gripper(MAX_OPENING_M if width_m is None else float(width_m))

    def close_gripper(self) -> None:
        self.world.set_gripper(0.0)

    def gripper_width(self) -> float:
        return self.world.gripper_width()

    def pose(self) -> np.ndarray:
        return self.world.tcp_pose()

    def wait(self, seconds: float) -> None:
        if seconds > 0:
            self.world.advance(float(seconds))

    def time(self) -> float:
        return self.world.time
