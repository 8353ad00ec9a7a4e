"""The MuJoCo world: rendering, metric depth, physics grasps, the hand, touches, bad input. Skips without MuJoCo."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before MuJoCo is first imported
pytest.importorskip("mujoco", reason="the simulator is an optional extra: pip install 'maqp[sim]' (MuJoCo)")

from maqp.errors import ConfigError  # noqa: E402
from maqp.robot import Robot, RobotError  # noqa: E402
from maqp.robot.transforms import tool_yaw, wrap_half_pi  # noqa: E402
from maqp.sim import HandScript, scene_layout  # noqa: E402
from maqp.sim.world import (LABEL_HAND, LABEL_OBJECT0, DRDWorld, SimConfig, SimRobot,  # noqa: E402
                            SimulationError)

SMALL = dict(width=320, height=240, fx=307.5, overview=False, shadows=False)


def _world(scene: str = "S1", seed: int = 0, **kw) -> DRDWorld:
    return DRDWorld(scene_layout(scene), seed=seed, config=SimConfig(**{**SMALL, **kw}))


def _move(robot: SimRobot, goal, yaw=None, speed=0.05, timeout=10.0) -> None:
    t_end = robot.time() + timeout
    while robot.time() < t_end:
        P = robot.pose()
        e = np.asarray(goal) - P[:3, 3]
        ey = 0.0 if yaw is None else wrap_half_pi(yaw - tool_yaw(P))
        if np.linalg.norm(e) < 0.002 and abs(ey) < 0.03:
            break
        v = 2.5 * e
        n = np.linalg.norm(v)
        if n > speed:
            v *= speed / n
        robot.send_tool_velocity([v[0], v[1], v[2], 0.0, 0.0, float(np.clip(2 * ey, -0.8, 0.8))])
        robot.wait(0.05)
    robot.stop()


def test_frame_is_a_d435_like_rgbd_frame() -> None:
    w = _world(width=640, height=480, fx=615.0)
    robot = SimRobot(w)
    assert isinstance(robot, Robot)
    f = robot.get_frame()
    assert f.ok and f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
    assert f.intrinsics.fx == pytest.approx(615.0) and f.intrinsics.cx == pytest.approx(319.5)
    assert 0.01 < float((f.depth == 0).mean()) < 0.5  # holes, but not everywhere
    np.testing.assert_allclose(f.meta["T_base_camera"], robot.pose() @ robot.camera_to_tool, atol=1e-9)
    assert not f.meta["hand_mask"].any()
    labels = f.meta["labels"]
    # metric depth: every object's centre projects onto its own label, at the right distance
    T = f.meta["T_base_camera"]
    clean = f.meta["depth_clean"]
    for k in range(w.n_objects):
        p = w.data.xpos[w.obj_body[k]] + np.array([0.0, 0.0, 0.005])
        pc = (np.linalg.inv(T) @ np.append(p, 1.0))[:3]
        r, c = (int(round(v[0])) for v in f.intrinsics.project(pc[None]))
        assert labels[r, c] == LABEL_OBJECT0 + k
        assert clean[r, c] < pc[2] + 1e-3  # the visible surface is on or above the footprint
    # the table in the middle of the view is at the camera height
    tab = labels == 1
    assert abs(float(np.median(clean[tab])) - T[2, 3]) < 0.03


def test_camera_that_sees_nothing_is_a_clear_error() -> None:
    with pytest.raises(ConfigError, match="sees nothing"):
        _world(start_xy=(1.3, 0.0), start_jitter_m=0.0)


def test_bad_sim_config() -> None:
    with pytest.raises(ConfigError, match="start_height_m"):
        SimConfig(start_height_m=5.0)
    with pytest.raises(ConfigError, match="camera_offset_m"):
        SimConfig(camera_offset_m=0.2)


def test_real_grasp_lifts_the_object() -> None:
    w = _world("S1")
    robot = SimRobot(w)
    k = 2  # the block
    p = w.data.xpos[w.obj_body[k]].copy()
    q = w.data.xquat[w.obj_body[k]]
    yaw = 2 * math.atan2(q[3], q[0]) + math.pi / 2  # open across the block's long axis
    h = w.layout.objects[w.layout.placements[k].index].height
    _move(robot, p + [0.0, 0.0, 0.2], yaw)
    robot.open_gripper(None)
    robot.wait(0.3)
    _move(robot, [p[0], p[1], max(h - 0.015, 0.018)], yaw, speed=0.03)
    robot.close_gripper()
    robot.wait(0.8)
    held = robot.gripper_width()
    assert 0.02 < held < 0.08  # stopped by the block, not closed
    _move(robot, robot.pose()[:3, 3] + [0.0, 0.0, 0.1])
    robot.wait(0.5)
    assert w.lifted_object() == k
    assert w.object_rise()[k] > 0.08
    others = np.delete(w.object_rise(), k)
    assert np.all(np.abs(others) < 0.01)


def test_hand_hovers_within_half_a_centimetre_without_contact() -> None:
    w = _world("S1", seed=3)
    s = HandScript()
    w.attach_hand(s, lambda: 0)
    a, b = s.window("hold1")
    while w.time < 0.5 * (a + b):
        w.advance(0.2)
    plan = w.hand_plans[1]
    assert plan.target == 0 and 0.0 < plan.gap_m <= 0.005
    d = w.hand_distances()
    assert 0.0 < d["objects"][0] <= 0.005
    assert min(d["objects"]) > 0.0  # no contact with anything
    assert w._hand_distances(w.data, np.array([w.table_geom])) > 0.005  # above the table
    f = w.render_frame()
    assert f.meta["hand_mask"].sum() > 200
    assert (f.meta["labels"] == LABEL_HAND).sum() == f.meta["hand_mask"].sum()
    assert not w.touched_hand
    # after the second withdrawal the hand is gone from the view
    while w.time < s.window("gone")[0] + 0.2:
        w.advance(0.2)
    assert not w.render_frame().meta["hand_mask"].any()
    assert 2 in w.hand_plans


def test_hand_trajectories_into_the_table_are_refused() -> None:
    w = _world("S1")
    with pytest.raises(ConfigError, match="table"):
        w.plan_hand(0, HandScript(height_m=0.0))
    with pytest.raises(ConfigError, match="passes over"):
        w.plan_hand(0, HandScript(height_m=0.35))
    with pytest.raises(ConfigError, match="not in the scene"):
        w.plan_hand(7, HandScript())


def test_touching_the_hand_is_detected() -> None:
    w = _world("S1", seed=3)
    robot = SimRobot(w)
    s = HandScript(lead_in_s=0.0, approach_s=0.2, hold_s=30.0)
    w.attach_hand(s, lambda: 0)
    robot.wait(0.4)
    assert not w.touched_hand
    palm = w.data.geom_xpos[w.hand_geoms[0]].copy()  # the palm box
    robot.close_gripper()  # closed fingers come down onto the back of the hand
    _move(robot, palm + [0.0, 0.0, 0.2], speed=0.1, timeout=12.0)
    assert not w.touched_hand and 0.1 < w.hand_distances()["robot"] < 0.25
    assert w.min_hand_robot_m == pytest.approx(w.hand_distances()["robot"])
    _move(robot, palm + [0.0, 0.0, 0.01], speed=0.05, timeout=8.0)
    assert w.touched_hand
    assert w.min_hand_robot_m == 0.0
    assert w.touch_times


def test_instability_is_a_simulation_error() -> None:
    w = _world("S1")
    w.data.qvel[:] = np.nan
    with pytest.raises(SimulationError):
        w.advance(0.01)


def test_gantry_has_no_roll_or_pitch() -> None:
    robot = SimRobot(_world("S1"))
    with pytest.raises(RobotError, match="roll/pitch"):
        robot.send_tool_velocity([0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
    robot.send_tool_velocity([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # clipped to the robot's own limit
    assert np.linalg.norm(robot.world.command[:3]) == pytest.approx(robot.world.config.max_speed)


def test_second_approach_waits_until_the_robot_is_about_to_grasp() -> None:
    w = _world("S1", seed=3)
    s = HandScript(lead_in_s=0.2, approach_s=0.2, hold_s=0.2, withdraw_s=0.2, away_s=0.2, max_wait_s=5.0,
                   max_hold_s=None)
    state = {"ready": False}
    w.attach_hand(s, lambda: 0, lambda: state["ready"])
    while w.time < 2.0 - 1e-9:
        w.advance(0.2)
    assert w.hand_phase() == "away1" and not w.hand_visible()
    state["ready"] = True
    w.advance(0.1)
    assert w.hand_phase() == "approach2" and w.hand_visible()
    wins = w.hand_windows()
    assert wins["approach2"][0] == pytest.approx(2.0, abs=0.01)
    assert wins["away1"][1] == pytest.approx(wins["approach2"][0])
    assert wins["hold1"] == pytest.approx(s.window("hold1"))  # the first cycle is not shifted


def test_second_approach_waits_at_most_max_wait() -> None:
    w = _world("S1", seed=3)
    s = HandScript(lead_in_s=0.2, approach_s=0.2, hold_s=0.2, withdraw_s=0.2, away_s=0.2, max_wait_s=0.5,
                   max_hold_s=None)
    w.attach_hand(s, lambda: 0, lambda: False)
    while w.time < 2.0 - 1e-9:
        w.advance(0.2)
    assert w.hand_windows()["approach2"][0] == pytest.approx(1.0 + 0.5, abs=0.01)
    assert 2 in w.hand_plans


def test_a_hold_lasts_until_the_robot_turns_away_or_max_hold() -> None:
    w = _world("S1", seed=3)
    s = HandScript(lead_in_s=0.2, approach_s=0.2, hold_s=0.4, withdraw_s=0.2, away_s=0.2, max_hold_s=1.5,
                   second_trigger_m=None)
    away = {"v": False}
    w.attach_hand(s, lambda: 0, None, lambda: away["v"])
    while w.time < 1.6 - 1e-9:  # past the nominal hold end (0.8 s): still holding
        w.advance(0.2)
    assert w.hand_phase() == "hold1" and w.hand_visible()
    away["v"] = True  # the robot turned away: the person withdraws
    w.advance(0.1)
    assert w.hand_phase() == "withdraw1"
    wins = w.hand_windows()
    assert wins["hold1"][1] == pytest.approx(1.6, abs=0.01)
    assert wins["approach2"][0] == pytest.approx(1.6 + 0.2 + 0.2, abs=0.01)
    # the second hold: nobody turns away -> it ends at max_hold_s
    away["v"] = False
    while w.time < 6.0 - 1e-9:
        w.advance(0.2)
    wins = w.hand_windows()
    assert wins["hold2"][1] - wins["hold2"][0] == pytest.approx(1.5, abs=0.01)


def test_a_surrounded_object_is_reached_from_a_little_higher() -> None:
    """S2's prism sits between four objects: no path at the lowest height, one 1.5–3 cm higher."""
    w = _world("S2")
    plan = w.plan_hand(0, HandScript())
    assert 0.0 < plan.gap_m <= 0.005
    assert plan.hover[2] > HandScript().clearance_m - w.hand_spec.lowest_z() + 0.01
    pose = w._pose_hand_scratch(plan.hover, plan.quat)
    others = np.concatenate([w.obj_geoms[k] for k in range(1, w.n_objects)])
    assert w._hand_distances(pose, others) >= 0.01


@pytest.mark.parametrize("scene", ["S1", "S3"])
def test_the_over_pose_reaches_over_the_object_within_half_a_centimetre(scene: str) -> None:
    """pose='over': the fingertips end above the aim point and the hand's lowest point hovers within 0.5 cm above
    the target (no contact, clear of the other objects and the table), and it covers much more of a camera view
    centred on the target than the fingertips-first 'point' pose does."""
    w = _world(scene)
    c = w.data.xpos[w.obj_body[0]].copy()
    over = w.plan_hand(0, HandScript(pose="over"), aim=c)
    point = w.plan_hand(0, HandScript(pose="point"), aim=c)
    assert 0.0 < over.gap_m <= 0.005
    pose = w._pose_hand_scratch(over.hover, over.quat)
    assert 0.0 < w._hand_distances(pose, w.obj_geoms[0]) <= 0.005
    others = np.concatenate([w.obj_geoms[k] for k in range(1, w.n_objects)])
    assert w._hand_distances(pose, others) >= 0.01
    assert w._hand_distances(pose, np.array([w.table_geom])) > 0.005
    u = np.array([math.cos(over.direction), math.sin(over.direction)])
    tips = over.hover[:2] + u * w.hand_spec.reach_x()
    assert np.linalg.norm(tips - c[:2]) < 1e-6
    # the wrist is higher than in the 'point' pose (the hand passes over the object) ...
    assert over.hover[2] > point.hover[2]

    def hand_px(plan) -> int:  # ... and a camera 30 cm above the object sees more of it
        w.data.mocap_pos[w.hand_mocap] = plan.hover
        w.data.mocap_quat[w.hand_mocap] = plan.quat
        w._reset_robot(np.array([c[0], c[1], 0.3]), 0.0)
        w.settle(0.05)
        return int(w.render_frame().meta["hand_mask"][60:180, 100:220].sum())

    assert hand_px(over) > 1.8 * max(hand_px(point), 1)  # measured 3341 vs 1127 (S1), 3515 vs 1608 (S3)


def test_hand_pose_is_checked() -> None:
    with pytest.raises(ConfigError, match="pose"):
        HandScript(pose="sideways")
