"""The closed-loop controller (spec §5.4) on a kinematic fake robot and a fake detector."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from maqp.errors import ConfigError
from maqp.robot import ClosedLoopController, ControllerConfig, MovingAverage, Robot, proportional_velocity
from maqp.robot.controller import hand_distance_m
from maqp.robot.transforms import tool_yaw, wrap_half_pi

from tests.robot._fakes import INTR, FakeDetector, FakeRobot


def test_moving_average_prefills_after_reset() -> None:
    f = MovingAverage(5)
    np.testing.assert_allclose(f.push([1.0, 2.0]), [1.0, 2.0])
    assert len(f) == 5
    np.testing.assert_allclose(f.push([6.0, 2.0]), [2.0, 2.0])  # (4·1 + 6) / 5
    for _ in range(4):
        f.push([6.0, 2.0])
    np.testing.assert_allclose(f.mean(), [6.0, 2.0])
    f.reset()
    np.testing.assert_allclose(f.push([0.0, 0.0]), [0.0, 0.0])
    with pytest.raises(ConfigError):
        MovingAverage(0)


def test_proportional_velocity_limits_and_descent_gating() -> None:
    cfg = ControllerConfig()
    v = proportional_velocity(np.array([0.3, 0.4, 0.0, 0.0]), cfg)
    assert np.linalg.norm(v[:2]) == pytest.approx(cfg.max_speed_xy)
    np.testing.assert_allclose(v[:2] / np.linalg.norm(v[:2]), [0.6, 0.8])
    v = proportional_velocity(np.array([0.001, 0.0, -1.0, 2.0]), cfg)
    assert v[2] == pytest.approx(-cfg.max_speed_z * (1 - 0.001 / cfg.approach_cone_m))
    assert v[5] == pytest.approx(cfg.max_speed_yaw)
    assert v[3] == v[4] == 0.0
    # far off laterally: no descent, but climbing is allowed
    assert proportional_velocity(np.array([0.2, 0.0, -0.5, 0.0]), cfg)[2] == 0.0
    assert proportional_velocity(np.array([0.2, 0.0, 0.5, 0.0]), cfg)[2] == pytest.approx(cfg.max_speed_z)
    # small errors: linear in the error (gain /s)
    assert proportional_velocity(np.array([0.004, 0.0, 0.0, 0.0]), cfg)[0] == pytest.approx(0.004 * cfg.gain_xy)


def test_fake_robot_is_a_robot() -> None:
    assert isinstance(FakeRobot(), Robot)


def test_servo_converges_and_grasps_with_the_protected_detector() -> None:
    robot = FakeRobot(tcp=(0.0, 0.0, 0.4), object_pos=(0.05, -0.02, 0.03))
    det = FakeDetector(robot.object_pos.copy(), world_yaw=0.4)
    cfg = ControllerConfig(pregrasp_height_m=0.15)
    ctrl = ClosedLoopController(robot, det, cfg)
    res = ctrl.run(60.0)
    assert res.reason == "grasped", res
    assert res.holding
    servo = [s for s in res.steps if s.phase == "servo"]
    conv = [s for s in servo if s.converged]
    assert conv, "the servo loop never settled"
    s = conv[0]
    np.testing.assert_allclose(s.tcp[:2], [0.05, -0.02], atol=cfg.tolerance_xy_m)
    assert abs(s.tcp[2] - (0.03 + 0.15)) < cfg.tolerance_z_m
    # the final check re-ran the SAME detector (protection stays on), and the yaw was aligned before closing
    phases = [st.phase for st in res.steps]
    assert "final_check" in phases and "descend" in phases
    assert det.calls >= len([p for p in phases if p in ("servo", "final_check", "descend")])
    out = res.outcomes[-1]
    assert out.attempted and out.aborted is None
    assert abs(wrap_half_pi(out.yaw - 0.4)) < 1e-6
    # no yaw servoing by default: the yaw changed only in the grasp phases
    assert all(st.velocity[5] == 0.0 for st in servo)
    # speeds never exceeded the limits
    for c in robot.commands:
        assert np.linalg.norm(c[:2]) <= max(cfg.max_speed_xy, cfg.descend_speed, cfg.lift_speed) + 1e-9
        assert abs(c[5]) <= cfg.max_speed_yaw + 1e-9


def test_servo_yaw_option_aligns_the_gripper_while_servoing() -> None:
    robot = FakeRobot(tcp=(0.05, -0.02, 0.2), yaw=0.0, object_pos=(0.05, -0.02, 0.03))
    det = FakeDetector(robot.object_pos.copy(), world_yaw=0.6)
    ctrl = ClosedLoopController(robot, det, ControllerConfig(pregrasp_height_m=0.15, servo_yaw=True))
    for _ in range(30):
        step, _, _ = ctrl.step()
        robot.wait(0.2)
    assert abs(wrap_half_pi(tool_yaw(robot.pose()) - 0.6)) < math.radians(5)


def test_no_grasp_sends_zero_velocity() -> None:
    robot = FakeRobot()
    ctrl = ClosedLoopController(robot, FakeDetector(lambda: None))
    step, _, _ = ctrl.step()
    assert step.status == "no_grasp"
    np.testing.assert_array_equal(robot.commands[-1], np.zeros(6))
    res = ctrl.run(1.0)
    assert res.reason == "timeout" and not res.outcomes


def test_target_switch_goes_through_the_five_frame_average() -> None:
    a, b = np.array([0.0, 0.0, 0.03]), np.array([0.1, 0.0, 0.03])
    state = {"p": a}
    robot = FakeRobot(tcp=(0.0, 0.0, 0.4))
    ctrl = ClosedLoopController(robot, FakeDetector(lambda: state["p"]))
    ctrl.step()
    state["p"] = b
    s1, _, _ = ctrl.step()
    np.testing.assert_allclose(s1.smoothed, 0.8 * a + 0.2 * b, atol=1e-9)
    for _ in range(4):
        s, _, _ = ctrl.step()
    np.testing.assert_allclose(s.smoothed, b, atol=1e-9)


def test_final_grasp_aborts_when_the_detection_moved() -> None:
    robot = FakeRobot(tcp=(0.05, -0.02, 0.18), object_pos=(0.05, -0.02, 0.03))
    state = {"p": robot.object_pos.copy()}
    ctrl = ClosedLoopController(robot, FakeDetector(lambda: state["p"]), ControllerConfig(pregrasp_height_m=0.15))
    for _ in range(5):
        ctrl.step()
    state["p"] = state["p"] + np.array([0.08, 0.0, 0.0])  # the protected re-detection now points elsewhere
    out = ctrl.grasp()
    assert out.aborted == "final_detection_moved" and not out.attempted
    assert robot.width == pytest.approx(0.085)  # never closed


def test_descent_aborts_and_backs_off_when_the_hand_comes_near() -> None:
    robot = FakeRobot(tcp=(0.05, -0.02, 0.18), object_pos=(0.05, -0.02, 0.03))
    hand_on = {"v": False}

    def hand(frame):
        m = np.zeros((48, 64), bool)
        if hand_on["v"]:
            m[20:28, 30:36] = True  # right under the camera, i.e. at the grasp point
        return m

    det = FakeDetector(robot.object_pos.copy(), hand=hand)
    cfg = ControllerConfig(pregrasp_height_m=0.15)
    ctrl = ClosedLoopController(robot, det, cfg)
    for _ in range(5):
        ctrl.step()
    seen: list[str] = []

    def on_step(step, frame, res):
        seen.append(step.phase)
        if step.phase == "descend" and len([p for p in seen if p == "descend"]) == 3:
            hand_on["v"] = True

    out = ctrl.grasp(on_step)
    assert out.aborted == "hand_near" and not out.attempted
    assert robot.p[2] == pytest.approx(0.03 + cfg.pregrasp_height_m, abs=cfg.position_tolerance_m)
    assert robot.width == pytest.approx(0.085)


def test_hand_distance() -> None:
    T = np.eye(4)
    m = np.zeros((48, 64), bool)
    depth = np.full((48, 64), 0.5, np.float32)
    assert hand_distance_m(np.array([0.0, 0.0, 0.5]), m, depth, INTR, T) == math.inf
    m[23, 31] = True  # ~ the principal point
    assert hand_distance_m(np.array([0.0, 0.0, 0.5]), m, depth, INTR, T) < 0.005
    assert hand_distance_m(np.array([0.1, 0.0, 0.5]), m, depth, INTR, T) == pytest.approx(0.1, abs=0.005)
    assert hand_distance_m(np.array([0.1, 0.0, 0.5]), m, np.zeros_like(depth), INTR, T) == 0.0  # fail closed


@pytest.mark.parametrize("kw", [{"filter_frames": 0}, {"max_speed_xy": -1.0}, {"open_width": "wide"},
                                {"settle_frames": 0}, {"gain_z": float("nan")}])
def test_bad_controller_config(kw) -> None:
    with pytest.raises(ConfigError):
        ControllerConfig(**kw)


def test_bad_run_arguments() -> None:
    ctrl = ClosedLoopController(FakeRobot(), FakeDetector([0.0, 0.0, 0.0]))
    with pytest.raises(ConfigError):
        ctrl.run(0.0)
    with pytest.raises(ConfigError):
        ClosedLoopController(FakeRobot(), "not a detector")


def test_controller_never_servos_to_or_grasps_a_detection_on_the_hand() -> None:
    """The hand invariant at the controller: a detector that returns a grasp on the hand mask (a buggy or foreign
    detector; SafeGraspPipeline never does) is treated as no detection — zero velocity, no grasp."""
    robot = FakeRobot(tcp=(0.05, -0.02, 0.2), object_pos=(0.05, -0.02, 0.03))
    det = FakeDetector(robot.object_pos.copy(), hand=lambda f: np.ones((48, 64), bool))  # the hand is everywhere
    ctrl = ClosedLoopController(robot, det, ControllerConfig(pregrasp_height_m=0.15))
    res = ctrl.run(5.0)
    assert res.reason == "timeout" and not res.outcomes
    assert {s.status for s in res.steps} == {"grasp_on_hand"}
    assert all(np.all(c == 0) for c in robot.commands)
    # the unprotected baseline is exempt (DRD measures it grasping the hand)
    from maqp.robot.controller import grasp_touches_hand

    r = det(robot.get_frame())
    assert grasp_touches_hand(r, r.grasp) == "grasp_on_hand"
    r.protection = "none"
    assert grasp_touches_hand(r, r.grasp) is None
    r.protection = "zero"
    r.grasp.row = 99
    assert grasp_touches_hand(r, r.grasp) == "grasp_outside_frame"


# ---------------------------------------------------------------------------------------------- cell options


def test_latency_the_command_comes_from_a_frame_that_old() -> None:
    robot = FakeRobot(tcp=(0.0, 0.0, 0.4), object_pos=(0.1, 0.0, 0.03))
    ctrl = ClosedLoopController(robot, FakeDetector(robot.object_pos.copy()),
                                ControllerConfig(pregrasp_height_m=0.15, latency_s=0.3))
    s1, _, _ = ctrl.step()
    assert s1.t == 0.0 and robot.t == pytest.approx(0.3)  # the frame was taken at 0, the command sent at 0.3
    np.testing.assert_allclose(robot.p, [0.0, 0.0, 0.4])  # no command ran before the first one
    v1 = robot.commands[-1].copy()
    assert v1[0] > 0
    robot.wait(0.2)
    p_before = robot.p.copy()
    s2, _, _ = ctrl.step()
    assert s2.t == pytest.approx(0.5) and robot.t == pytest.approx(0.8)
    # while the second frame was processed, the first command kept running
    np.testing.assert_allclose(robot.p, p_before + v1[:3] * 0.3, atol=1e-12)
    # the TCP pose of the step is the one read when the command was sent (fresh encoders, old image)
    np.testing.assert_allclose(s2.tcp, robot.p, atol=1e-12)
    # a run still grasps, just later
    robot2 = FakeRobot(tcp=(0.0, 0.0, 0.4), object_pos=(0.05, -0.02, 0.03))
    res = ClosedLoopController(robot2, FakeDetector(robot2.object_pos.copy()),
                               ControllerConfig(pregrasp_height_m=0.15, latency_s=0.25)).run(60.0)
    assert res.reason == "grasped"


def test_reobserve_returns_to_the_observation_pose_once_the_hand_has_left() -> None:
    a, b = np.array([0.0, 0.0, 0.03]), np.array([0.12, 0.0, 0.03])
    state = {"p": a, "hand": False}
    hand = np.zeros((48, 64), bool)
    hand[10:20, 10:20] = True
    robot = FakeRobot(tcp=(0.0, 0.0, 0.4))
    det = FakeDetector(lambda: state["p"], hand=lambda f: hand if state["hand"] else np.zeros_like(hand))
    cfg = ControllerConfig(pregrasp_height_m=0.15, reobserve="hand_left", reobserve_frames=2, max_speed_z=0.015)
    ctrl = ClosedLoopController(robot, det, cfg)
    steps: list = []

    def on_step(step, frame, res):
        steps.append(step)
        t = step.t
        state["hand"] = 1.0 <= t < 4.0  # the hand is in view from 1 s to 4 s
        state["p"] = b if t >= 1.0 else a  # the robot deviates to b while the hand is there
        return t < 12.0

    ctrl.run(30.0, on_step=on_step)
    assert ctrl.reobservations == 1
    obs = [s for s in steps if s.phase == "observe"]
    assert obs and obs[0].t >= 4.0 + 0.2  # only after two frames without the hand
    # it went back to where it started (x 0, the start height) before servoing again
    first_servo_after = next(s for s in steps if s.phase == "servo" and s.t > obs[-1].t)
    np.testing.assert_allclose(first_servo_after.tcp, [0.0, 0.0, 0.4], atol=cfg.observe_tolerance_m + 0.01)
    # and the filter was reset there: the next target is b, not an average with the old one
    np.testing.assert_allclose(first_servo_after.smoothed, b, atol=1e-9)
    # without the option the robot never goes back up
    robot2 = FakeRobot(tcp=(0.0, 0.0, 0.4))
    state.update(p=a, hand=False)
    steps.clear()
    c2 = ClosedLoopController(robot2, det, dataclasses.replace(cfg, reobserve="none"))
    c2.run(30.0, on_step=on_step)
    assert c2.reobservations == 0 and not [s for s in steps if s.phase == "observe"]


@pytest.mark.parametrize("kw", [{"latency_s": -0.1}, {"reobserve": "always"}, {"reobserve_frames": 0},
                                {"observe_speed": 0.0}])
def test_bad_cell_options(kw) -> None:
    with pytest.raises(ConfigError):
        ControllerConfig(**kw)
