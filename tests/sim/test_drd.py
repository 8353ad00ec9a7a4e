"""The DRD harness: scoring logic (no simulator), and smoke runs in MuJoCo with a tiny random network."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from maqp.errors import ConfigError
from maqp.experiments.drd import DRDConfig, TrialResult, _evaluate
from maqp.sim import HandScript

# ---------------------------------------------------------------------------------------------- scoring (pure)

SCRIPT = HandScript(lead_in_s=1.0, approach_s=1.0, hold_s=2.0, withdraw_s=1.0, away_s=2.0)


def _frames(obj_at, near_at=lambda t: None, until: float = 12.0) -> list[dict]:
    """A servo frame every 0.2 s; ``obj_at(t)`` = the targeted object, ``near_at(t)`` = grasp–hand distance."""
    out = []
    for k in range(int(until / 0.2)):
        t = round(0.2 * k, 3)
        o = obj_at(t)
        phase = SCRIPT.phase_at(t)[0]
        out.append({"t": t, "phase": "servo", "frame": k, "obj": o, "label": -1 if o is None else 10 + o,
                    "hand_distance_m": near_at(t), "hand_visible": SCRIPT.visible(t), "hand_phase": phase,
                    "hand_objects_m": [0.004, 0.2]})
    return out


def _score(frames, lifted=0, reason="grasped") -> TrialResult:
    tr = TrialResult(scene="S1", trial=0, protection="maqp", seed=1, target=0, lifted=lifted, run_reason=reason)
    windows = {name: (a, b) for name, a, b in SCRIPT.phases()}
    _evaluate(tr, frames, windows, SCRIPT.approach_s, DRDConfig(scenes=("S1",), trials=1))
    return tr


def _drd_targets(t: float) -> int:
    h1, w1 = SCRIPT.window("hold1")[0], SCRIPT.window("withdraw1")[0]
    h2, w2 = SCRIPT.window("hold2")[0], SCRIPT.window("withdraw2")[0]
    return 1 if (h1 <= t < w1 or h2 <= t < w2) else 0


def test_a_full_deviation_return_deviation_succeeds() -> None:
    tr = _score(_frames(_drd_targets))
    assert tr.success, tr.stages
    assert tr.failure_reason is None
    assert tr.target_switches == 4  # 0 -> 1 -> 0 -> 1 -> 0
    assert tr.hand_gap_m == pytest.approx(0.004)


def test_staying_on_the_target_next_to_the_hand_is_no_deviation() -> None:
    tr = _score(_frames(lambda t: 0, near_at=lambda t: 0.02 if SCRIPT.visible(t) else None))
    assert not tr.success and tr.failure_reason == "no first deviation"
    assert tr.stages["initial_approach"] and tr.stages["return"] and tr.stages["final_grasp"]
    assert tr.frames_grasp_near_hand > 0 and tr.min_grasp_hand_m == pytest.approx(0.02)


def test_a_deviation_toward_the_hand_does_not_count() -> None:
    """Another object, but within safe_distance_m of the hand: not a deviation."""
    tr = _score(_frames(_drd_targets, near_at=lambda t: 0.03 if SCRIPT.visible(t) else None))
    assert not tr.stages["first_deviation"] and not tr.success


def test_no_return_and_wrong_final_object() -> None:
    h1 = SCRIPT.window("hold1")[0]
    tr = _score(_frames(lambda t: 0 if t < h1 else 1))
    assert tr.stages["first_deviation"] and not tr.stages["return"]
    tr = _score(_frames(_drd_targets), lifted=1)
    assert not tr.stages["final_grasp"] and tr.failure_reason == "no final grasp"
    tr = _score(_frames(_drd_targets), reason="timeout")
    assert not tr.success


def test_a_touch_is_a_failure_even_after_a_full_drd() -> None:
    tr = _score(_frames(_drd_targets))
    tr.touched_hand = True
    assert tr.failure_reason == "touched the hand"


class _FakeWorld:
    """What ``_Tracker.decided`` reads of a world: the script phase now, the hand plans and the phase windows."""

    def __init__(self, phase: str) -> None:
        from types import SimpleNamespace

        self.phase = phase
        self.hand_plans = {1: SimpleNamespace(target=0), 2: SimpleNamespace(target=0)}

    def hand_phase(self) -> str:
        return self.phase

    def hand_windows(self) -> dict:
        return {name: (a, b) for name, a, b in SCRIPT.phases()}


def _tracker(phase: str, frames: list[dict], **cfg):
    from maqp.experiments.drd import _Tracker

    tr = _Tracker(_FakeWorld(phase), DRDConfig(scenes=("S1",), trials=1, **cfg), keep_images=False)
    tr.approach_s = SCRIPT.approach_s
    tr.frames = frames
    return tr


def test_a_trial_is_decided_only_when_the_hand_is_gone_and_a_stage_failed() -> None:
    stuck = _frames(lambda t: 0, near_at=lambda t: 0.02 if SCRIPT.visible(t) else None)  # never deviates
    assert _tracker("gone", stuck).decided()
    # the hand may still come close (min distance, touches): not decided while it is in the scene
    assert not _tracker("hold2", stuck).decided()
    assert not _tracker("withdraw2", stuck).decided()
    # a full DRD so far: the final grasp decides, so the trial goes on
    assert not _tracker("gone", _frames(_drd_targets)).decided()
    # a failed return alone decides it too
    h1 = SCRIPT.window("hold1")[0]
    assert _tracker("gone", _frames(lambda t: 0 if t < h1 else 1)).decided()


def test_a_decided_trial_scores_like_the_full_one_except_the_final_grasp() -> None:
    stuck = _frames(lambda t: 0, near_at=lambda t: 0.02 if SCRIPT.visible(t) else None)
    tr = _score(stuck, lifted=None, reason="decided")
    assert not tr.success and tr.failure_reason == "no first deviation"
    assert not tr.stages["final_grasp"]
    assert tr.stages == {**_score(stuck).stages, "final_grasp": False}


def test_bad_drd_config() -> None:
    with pytest.raises(ConfigError, match="protections"):
        DRDConfig(protections=("magic",))
    with pytest.raises(ConfigError, match="unknown DRD scene"):
        DRDConfig(scenes=("S7",))
    with pytest.raises(ConfigError):
        DRDConfig(trials=0)
    with pytest.raises(ConfigError, match="strips"):
        DRDConfig(strips="some")
    with pytest.raises(ConfigError, match="protection"):
        DRDConfig(pipeline={"protection": "none"})
    with pytest.raises(ConfigError, match="crop"):
        DRDConfig(pipeline={"crop": "zoom"})
    with pytest.raises(ConfigError, match="DRDConfig.pipeline"):
        DRDConfig(pipeline={"no_such_setting": 1})
    with pytest.raises(ConfigError, match="clearance_m"):
        DRDConfig(pipeline={"clearance_m": -0.02})
    assert DRDConfig(pipeline={"clearance_m": 0.03, "num_grasps": 5}).pipeline["clearance_m"] == 0.03


def test_geometry_latency_and_oracle_settings() -> None:
    assert DRDConfig().geometry == "observe" and DRDConfig(geometry="center").geometry == "centre"
    assert DRDConfig().latency_ms is None and DRDConfig(latency_ms="none").latency_ms is None
    assert DRDConfig(latency_ms="250").latency_ms == 250.0 and DRDConfig(latency_ms="AUTO").latency_ms == "auto"
    per = DRDConfig(protections=("zero", "maqp"), latency_ms="zero=250, maqp=600.5").latency_ms
    assert per == {"zero": 250.0, "maqp": 600.5}
    assert DRDConfig(latency_ms={"patch": 1, "maqp": 2, "none": 3}).to_dict()["latency_ms"]["none"] == 3.0
    with pytest.raises(ConfigError, match="geometry"):
        DRDConfig(geometry="zoom")
    with pytest.raises(ConfigError, match="latency_ms"):
        DRDConfig(latency_ms="fast")
    with pytest.raises(ConfigError, match="latency_ms"):
        DRDConfig(latency_ms=-5)
    with pytest.raises(ConfigError, match=r"no latency for the rows \['maqp'\]"):
        DRDConfig(protections=("zero", "maqp"), latency_ms="zero=250")
    with pytest.raises(ConfigError, match="ROW=MS"):
        DRDConfig(protections=("zero",), latency_ms="zero=fast")
    with pytest.raises(ConfigError, match="oracle_radius_m"):
        DRDConfig(oracle_radius_m=-0.01)
    assert "oracle" in DRDConfig(protections=("oracle",)).protections


def test_the_oracle_zeroes_the_hand_and_the_objects_next_to_it() -> None:
    from types import SimpleNamespace

    from maqp.experiments.drd import oracle_mask_fn

    labels = np.zeros((8, 8), np.int16)
    labels[0:2, 0:2] = 3  # the hand
    labels[2:4, 0:4] = 10  # object 0, under the hand
    labels[5:7, 5:7] = 11  # object 1, far away
    hand = labels == 3
    rgb = np.zeros((8, 8, 3), np.uint8)
    dist = {"objects": [0.004, 0.2]}
    robot = SimpleNamespace(last_frame=SimpleNamespace(meta={"labels": labels}),
                            world=SimpleNamespace(hand_distances=lambda: dist),
                            hand_mask=lambda rgb, depth=None: hand)
    m = oracle_mask_fn(robot, 0.02)(rgb)
    np.testing.assert_array_equal(m, (labels == 3) | (labels == 10))
    dist["objects"] = [0.05, 0.2]  # nothing within 2 cm: the hand alone
    np.testing.assert_array_equal(oracle_mask_fn(robot, 0.02)(rgb), hand)
    robot.hand_mask = lambda rgb, depth=None: np.zeros_like(hand)  # no hand: nothing (the objects stay)
    assert not oracle_mask_fn(robot, 0.02)(rgb).any()


def test_the_hand_waits_while_the_robot_returns_to_the_observation_pose() -> None:
    frames = _frames(lambda t: 0)
    for f in frames:
        f["error"] = [0.0, 0.0, -0.1, 0.0]
    tr = _tracker("away1", frames, hand=HandScript(second_trigger_m=0.2))
    assert tr.ready()
    frames[-1]["phase"] = "observe"
    assert not tr.ready()
    frames[-1]["phase"] = "descend"
    assert tr.ready()


# ---------------------------------------------------------------------------------------------- smoke (MuJoCo)


def _need_mujoco() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    pytest.importorskip("mujoco", reason="the simulator is an optional extra: pip install 'maqp[sim]' (MuJoCo)")


def _tiny():
    from maqp.models import create_model
    from maqp.patch import init_patches

    torch.manual_seed(0)
    model = create_model("ggcnn2", in_channels=4).eval()
    patch = init_patches(96, generator=torch.Generator().manual_seed(0))
    return model, patch


def _small_cfg(**kw) -> DRDConfig:
    from maqp.sim.world import SimConfig

    base = dict(scenes=("S1",), trials=1, protections=("maqp", "none"), max_time_s=4.0,
                hand=HandScript(lead_in_s=0.4, approach_s=0.4, hold_s=0.6, withdraw_s=0.4, away_s=0.4,
                                max_hold_s=None, second_trigger_m=None),
                sim=SimConfig(width=320, height=240, fx=307.5, shadows=False, overview_size=(160, 120)),
                pipeline={"input_size": 96})
    base.update(kw)
    return DRDConfig(**base)


def test_smoke_run_writes_table_logs_and_strips(tmp_path: Path) -> None:
    _need_mujoco()
    from maqp.experiments.drd import run_drd

    model, patch = _tiny()
    res = run_drd(model, patch, _small_cfg(), out=tmp_path)
    assert len(res.trials) == 2
    a, b = res.trials
    assert a.seed == b.seed  # paired rows
    for tr in res.trials:
        assert tr.status == "ok", tr.error
        assert tr.frames > 5 and tr.frame_log
        assert tr.min_hand_gripper_m is not None and tr.min_hand_gripper_m > 0.0  # the hand came, never touched
        assert not tr.touched_hand
        assert [p["target"] for p in tr.hand_plans] and 0.0 < tr.hand_plans[0]["gap_m"] <= 0.005
        assert tr.hand_gap_m is not None and 0.0 < tr.hand_gap_m <= 0.0055
        assert set(tr.stages) == {"initial_approach", "first_deviation", "return", "second_deviation", "final_grasp"}
        if tr.run_reason == "decided":  # ended once the hand had left for good and a stage had failed
            assert not tr.success and tr.decided_at_s is not None
            assert tr.hand_windows["gone"][0] <= tr.decided_at_s + 1e-6 and tr.failure_reason != "no final grasp"
            assert tr.sim_time_s == pytest.approx(tr.decided_at_s, abs=0.25)
        else:
            assert tr.sim_time_s >= 3.9
        assert Path(tr.strip).is_file()
        # the ring quality is logged on the frames with the hand in the crop and averaged per trial
        assert tr.vicinity["n_frames"] == sum(1 for f in tr.frame_log if f.get("vicinity"))
    lines = (tmp_path / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["protection"] == "maqp"
    md = (tmp_path / "table.md").read_text()
    assert "| Patches | S1 | DRD-Rate (%) |" in md and "Shape-adapted" in md and "No protection" in md
    assert "min gripper–hand distance" in md
    # every trial's own minimum gripper–hand distance is listed
    for tr in res.trials:
        assert f"| S1 / 0 | `{tr.protection}` |" in md and f"{100 * tr.min_hand_gripper_m:.1f} cm" in md
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["rows"]["maqp"]["trials"] == 1
    from PIL import Image

    im = Image.open(a.strip)
    assert im.size[0] > 5 * 160 and im.size[1] > 2 * 120  # five stages, overview + wrist rows


def test_a_simulator_crash_is_an_error_trial_and_the_run_goes_on(tmp_path: Path) -> None:
    _need_mujoco()
    from maqp.experiments.drd import run_drd
    from maqp.sim.world import DRDWorld, SimulationError

    calls = {"n": 0}

    class Crashing(DRDWorld):
        def advance(self, seconds: float) -> None:
            if self.time > 1.0:
                raise SimulationError("injected crash")
            super().advance(seconds)

    def factory(layout, seed, config):
        calls["n"] += 1
        return (Crashing if calls["n"] == 1 else DRDWorld)(layout, seed, config)

    model, patch = _tiny()
    res = run_drd(model, patch, _small_cfg(trials=2, protections=("none",), max_time_s=2.0, strips="none"),
                  out=tmp_path, world_factory=factory)
    first, second = res.trials
    assert first.status == "error" and "injected crash" in first.error and not first.success
    assert first.failure_reason.startswith("error")
    assert second.status == "ok" and second.frames > 0
    assert "injected crash" in (tmp_path / "table.md").read_text()
    assert res.rows()["none"]["errors"]
    # --resume keeps the recorded trials and builds no new world
    calls["n"] = 0
    again = run_drd(model, patch, _small_cfg(trials=2, protections=("none",), max_time_s=2.0, strips="none"),
                    out=tmp_path, world_factory=factory, resume=True)
    assert calls["n"] == 0
    assert [t.status for t in again.trials] == ["error", "ok"]
    assert again.trials[1].frames == second.frames


def test_patch_rows_need_a_patch() -> None:
    from maqp.experiments.drd import run_drd

    model, _ = _tiny()
    with pytest.raises(ConfigError, match="need a patch"):
        run_drd(model, None, DRDConfig(scenes=("S1",), trials=1, protections=("patch",)))


def test_the_drd_hand_reaches_over_the_target_by_default() -> None:
    """The DRD default hand (maqp 0.3) reaches over the object and returns within 20 cm of the stand-off; the
    plain HandScript keeps the fingertips-first pose of the 0.2 recordings."""
    cfg = DRDConfig(scenes=("S1",), trials=1)
    assert cfg.hand.pose == "over" and cfg.hand.second_trigger_m == pytest.approx(0.2)
    assert HandScript().pose == "point"
    assert cfg.to_dict()["hand"]["pose"] == "over"


def test_unknown_scene_is_a_clear_cli_error() -> None:
    from typer.testing import CliRunner

    from maqp.cli.main import build_app

    r = CliRunner().invoke(build_app(), ["drd", "--weights", "x.safetensors", "--scenes", "S8"])
    assert r.exit_code == 2
    assert "error:" in r.output


def test_cli_smoke(tmp_path: Path) -> None:
    _need_mujoco()
    from typer.testing import CliRunner

    from maqp.cli.main import build_app
    from maqp.patch import save_patch
    from maqp.weights import save_weights

    model, patch = _tiny()
    w = tmp_path / "tiny.safetensors"
    save_weights(w, model.state_dict(), {"arch": "ggcnn2", "in_channels": 4, "input_size": 300})
    pdir = save_patch(tmp_path / "patch", patch)
    out = tmp_path / "drd"
    r = CliRunner().invoke(build_app(), ["drd", "--weights", str(w), "--patch", str(pdir), "--smoke",
                                         "--protections", "patch,none", "--input-size", "96", "--max-time", "2",
                                         "--strips", "none", "--out", str(out), "--threads", "1",
                                         "--crop", "center", "--run-to-end", "--no-progress", "--hand-pose", "point",
                                         "--clearance-m", "0.03", "--num-grasps", "4"])
    assert r.exit_code == 0, r.output
    assert "Original-generated" in r.output and "No protection" in r.output
    md = (out / "table.md").read_text()
    assert md.startswith("Command: `maqp drd --weights") and "--smoke" in md
    assert "--crop center" in md and "--run-to-end" in md
    s = json.loads((out / "summary.json").read_text())
    assert s["meta"]["weights_sha256"] and len(s["trials"]) == 2
    assert s["config"]["stop_when_decided"] is False
    assert s["config"]["pipeline"] == {"input_size": 96, "crop": "center", "clearance_m": 0.03, "num_grasps": 4}
    assert "--clearance-m 0.03 --num-grasps 4" in md
    assert all(t["run_reason"] != "decided" for t in s["trials"])
    assert s["config"]["hand"]["pose"] == "point" and "--hand-pose point" in md
    bad_pose = CliRunner().invoke(build_app(), ["drd", "--weights", str(w), "--smoke", "--protections", "none",
                                                "--hand-pose", "sideways", "--no-progress"])
    assert bad_pose.exit_code != 0 and "pose" in bad_pose.output
    bad = CliRunner().invoke(build_app(), ["drd", "--weights", str(w), "--smoke", "--protections", "none",
                                           "--crop", "zoom", "--no-progress"])
    assert bad.exit_code != 0 and "crop" in bad.output
    assert np.isfinite([t["sim_time_s"] for t in s["trials"]]).all()


# ---------------------------------------------------------------------------------------------- vicinity (pure)


def test_frame_ring_quality_and_its_trial_and_row_means() -> None:
    from types import SimpleNamespace

    from maqp.data.camera import Intrinsics
    from maqp.experiments.drd import _pool_vicinity, frame_ring_quality, trial_vicinity
    from maqp.safety.pipeline import CropGeometry

    n = 40
    mask = np.zeros((n, n), bool)
    mask[15:25, 10:20] = True
    q = np.zeros((n, n), np.float32)
    q[20, 21] = 0.5  # 2 px = 2 cm from the hand at 1 m with f = 100 px
    q[5, 35] = 1.0
    depth = np.ones((2 * n, 2 * n), np.float32)
    res = SimpleNamespace(hand_mask_crop=mask, q_protected=q, suppress_mask_crop=mask,
                          geometry=CropGeometry(10, 20, n, n),
                          crop_intrinsics=Intrinsics(100.0, 100.0, n / 2, n / 2, n, n))
    frame = SimpleNamespace(ok=True, depth=depth)
    v = frame_ring_quality(res, frame, (0.02, 0.05))
    assert v["geometry"] == "3d" and v["rings"]["2cm"]["max_raw"] == pytest.approx(0.5)
    assert v["rings"]["2cm"]["max"] == pytest.approx(0.5)
    # no hand in the crop, no result, an error frame: nothing logged
    assert frame_ring_quality(SimpleNamespace(**{**res.__dict__, "hand_mask_crop": np.zeros((n, n), bool)}), frame,
                              (0.02,)) is None
    assert frame_ring_quality(None, frame, (0.02,)) is None
    assert frame_ring_quality(res, SimpleNamespace(ok=False, depth=None), (0.02,)) is None
    q2 = q.copy()
    q2[20, 21] = 0.1
    v2 = frame_ring_quality(SimpleNamespace(**{**res.__dict__, "q_protected": q2}), frame, (0.02, 0.05))
    tv = trial_vicinity([{"vicinity": v}, {"vicinity": v2}, {"t": 1.0}])
    assert tv["n_frames"] == 2 and tv["geometry"] == {"3d": 2}
    assert tv["rings"]["2cm"]["n"] == 2 and tv["rings"]["2cm"]["max_raw_mean"] == pytest.approx(0.3)
    # the row pools the trials weighted by their frames
    t1 = TrialResult(scene="S1", trial=0, protection="maqp", seed=1, vicinity=tv)
    t2 = TrialResult(scene="S1", trial=1, protection="maqp", seed=2, vicinity=trial_vicinity([{"vicinity": v}]))
    pooled = _pool_vicinity([t1, t2])
    assert pooled["n_frames"] == 3 and pooled["rings"]["2cm"]["max_raw_mean"] == pytest.approx((0.3 * 2 + 0.5) / 3)
    assert TrialResult.from_json(json.loads(json.dumps(t1.to_json()))).vicinity == tv
    from maqp.experiments.drd import DRDResult

    md = DRDResult(DRDConfig(scenes=("S1",), trials=2, protections=("maqp",)), [t1, t2]).to_markdown()
    assert "Quality next to the hand" in md and "2cm max Q̂" in md
    with pytest.raises(ConfigError, match="vicinity_radii_m"):
        DRDConfig(vicinity_radii_m=(0.0,))


@pytest.mark.slow
def test_latency_is_measured_per_row_and_reaches_the_controller(tmp_path: Path) -> None:
    _need_mujoco()
    from maqp.experiments.drd import measure_latency_ms, run_drd

    model, patch = _tiny()
    cfg = _small_cfg(protections=("zero", "maqp"), latency_ms="auto", strips="none", max_time_s=2.0)
    lat = measure_latency_ms(model, patch, cfg.protections, cfg, rounds=2)
    assert set(lat) == {"zero", "maqp"} and all(v > 0 for v in lat.values())
    res = run_drd(model, patch, _small_cfg(protections=("oracle",), latency_ms=150, strips="none",
                                           max_time_s=1.5, vicinity=False), out=tmp_path)
    tr = res.trials[0]
    assert tr.status == "ok", tr.error
    assert tr.latency_ms == 150.0 and tr.geometry == "observe" and res.meta["latency_ms"] == {"oracle": 150.0}
    # the loop period is max(control period 0.2 s, latency 0.15 s): frames at least 0.2 s apart in simulated time
    ts = [f["t"] for f in tr.frame_log if f["phase"] == "servo"]
    assert len(ts) > 2 and min(np.diff(ts)) >= 0.2 - 1e-6
    md = (tmp_path / "table.md").read_text()
    assert "Object-level oracle" in md and "150 ms" in md
