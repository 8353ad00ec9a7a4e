"""Deviation–Return–Deviation (DRD) closed-loop grasping in the MuJoCo simulator (paper §V-D, Table 6, Fig. 4).

For every scene (5) × trial (5) × protection (the original-generated patch ``'patch'``, the shape-adapted patch
``'maqp'``, and the unprotected baseline ``'none'``):

1. build the scene (:mod:`maqp.sim`), with the trial's seed (start pose, hand, noise: the same for every
   protection, so the rows are paired);
2. run the closed-loop controller (:mod:`maqp.robot.controller`, spec §5.4) on the safe-grasp pipeline with the
   ground-truth hand segmentation (MuJoCo's segmentation render through the ``mask`` segmenter backend);
3. the scripted hand goes for the object the robot targets when the hand starts (the current highest-quality
   object, ``T0``), hovers within 0.5 cm of it without contact, withdraws, and comes back (:class:`HandScript`);
4. the trial **succeeds** when the robot (a) approached ``T0`` first, (b) deviated to another object, away from the
   hand, while the hand was at ``T0``, (c) returned to ``T0`` after the hand left, (d) deviated again on the second
   approach, and (e) finally grasped ``T0`` and lifted it — and the gripper never touched the hand, and the simulator
   did not fail. A simulator crash is recorded as an ``error`` trial and the run goes on.

"Deviated" means: for at least ``deviation_frames`` consecutive control frames inside the interference window the
chosen grasp lies on an object other than ``T0`` and at least ``safe_distance_m`` from the hand. "Returned": for
``return_frames`` consecutive frames after the hand left, the grasp lies on ``T0`` again.

A trial ends early once its outcome is decided and nothing it measures can change (``DRDConfig.stop_when_decided``:
the hand has left for good and a stage already failed); its final grasp is then not run.

Logged per trial: the DRD stages, target switches, the minimum gripper–hand distance over the whole trial (every
physics step), touches, the achieved hand–object gap, frames with the grasp on / near the hand, the grasp outcome
and the lifted object, sim and wall time, and the per-frame log. With ``DRDConfig.vicinity`` every frame with the
hand in the network's crop also logs the quality next to the hand (:mod:`maqp.evaluation.vicinity`: max / mean of
the protected map, normalised and raw, in 2 / 5 cm rings around the hand, in 3-D with the frame's depth), averaged
per trial (``TrialResult.vicinity``) and per row in the table. The rows' frames differ, so there is no per-frame
comparison with zeroing alone here (``maqp safety-eval`` has it). :func:`render_strip` draws a Fig.-4 strip (initial
approach, first deviation, return, second deviation, final grasp) with the robot's target outlined in blue.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from maqp.errors import ConfigError
from maqp.jsonutil import to_jsonable
from maqp.robot.controller import ControllerConfig
from maqp.sim.hand import HandScript
from maqp.sim.scenes import SCENE_IDS, parse_scenes

logger = logging.getLogger(__name__)

__all__ = ["DRDConfig", "default_hand_script", "TrialResult", "DRDResult", "run_trial", "run_drd", "trial_seed", "render_strip",
           "PAPER_TABLE6", "PROTECTION_ROWS", "STRIP_STAGES", "GEOMETRIES", "measure_latency_ms", "oracle_mask_fn"]

#: rows of Table 6 and the protection that implements each
PROTECTION_ROWS: dict[str, str] = {"patch": "Original-generated", "maqp": "Shape-adapted", "none": "No protection",
                                   "zero": "Hand zeroing only", "oracle": "Object-level oracle"}
#: the harness geometries (:class:`DRDConfig` ``geometry``)
GEOMETRIES: tuple[str, ...] = ("observe", "centre")
#: the paper's Table 6 (real robot): per-scene successes out of 5 and the DRD rate
PAPER_TABLE6: dict[str, dict[str, Any]] = {
    "patch": {"scenes": [3, 4, 4, 5, 5], "rate": 84.0},
    "maqp": {"scenes": [4, 5, 5, 4, 5], "rate": 92.0},
}
STRIP_STAGES: tuple[str, ...] = ("initial approach", "first deviation", "return", "second deviation", "final grasp")
_OUTLINE = np.array([0, 90, 255], np.uint8)


def _default_controller() -> ControllerConfig:
    """The DRD controller: a 20 cm stand-off (the camera ~30 cm above the object), a 1.5 cm/s servo descent, a
    5 cm/s final descent, the TCP never below 1.8 cm above the table.

    The servo descent decides what the network can see during the second approach: its S×S centre crop spans
    0.36 × the camera height (224 px at fx = 615 px). At 2.5 cm/s the camera was ~0.38 m up when the hand came back,
    the crop (±7 cm) showed only the target, and no protection could deviate — an object-level oracle (the hand
    *and* every object within 2 cm of it zeroed) failed the second deviation of S1 trial 0 for that reason, and
    completed both deviations at 1.5 cm/s (``results/drd/diagnostics/``)."""
    return ControllerConfig(pregrasp_height_m=0.2, max_speed_z=0.015, descend_speed=0.05, min_tcp_z_m=0.018)


def default_hand_script() -> HandScript:
    """The DRD hand: :class:`HandScript` defaults, except that it reaches over the targeted object
    (``pose='over'``, its lowest point within 0.5 cm above it) and comes back as soon as the robot is within 20 cm
    of its grasp stand-off (``second_trigger_m=0.2``).

    Why (``results/drd/README.md``): with ``'point'`` (fingertips first, beside the object; the maqp 0.2
    recordings) only the fingertips entered the network's centre crop (±7 cm at the stand-off), so no protection had
    anything to act on and the unprotected network grasped next to the hand but almost never on it. With the second
    approach waiting until the robot was within 10 cm of its stand-off, the camera was ~0.32 m up (crop ±6 cm) and
    saw only the target and the hand, so no protection could deviate a second time; at 20 cm it is ~0.41 m up,
    about where it was during the first approach."""
    return HandScript(pose="over", second_trigger_m=0.2)


@dataclass
class DRDConfig:
    """Settings of a DRD run (durations in simulated seconds, lengths in metres).

    Attributes:
        scenes: scene ids; trials: trials per scene; protections: rows (``'patch'``, ``'maqp'``, ``'none'``,
            ``'zero'``).
        seed: base seed; trial ``t`` of scene ``s`` uses :func:`trial_seed` (the same for every protection).
        max_time_s: simulated time limit of a trial.
        hand: the hand script (durations jittered ±10 % per trial); sim: :class:`maqp.sim.SimConfig` (None =
            defaults); controller: the closed-loop controller settings.
        pipeline: extra :class:`maqp.safety.pipeline.SafeGraspConfig` fields (``protection`` is set per row).
        deviation_frames, return_frames: consecutive frames that make a deviation / a return.
        safe_distance_m: a deviation target must be at least this far from the hand, and a grasp closer than this
            counts as "near the hand" (0.05 m: the open fingers reach 4.25 cm + their 6 mm thickness from the grasp
            centre, so a closer grasp puts a finger on or next to the hand).
        geometry: how the robot looks for its next target. ``'observe'`` (default since maqp 0.6): a real cell's
            return to the observation pose between approaches — once the segmented hand has left the wrist frame
            (``reobserve_frames`` frames without it) the robot goes back to its start pose and approaches from there
            (:class:`maqp.robot.ControllerConfig` ``reobserve='hand_left'``; the cell's supervisor uses the
            segmentation in every row, the ``none`` row's *grasp choice* still ignores the hand). ``'centre'``: the
            maqp ≤ 0.5 harness — the robot only ever servos, so after deviating to another object the original
            target is usually outside the network's centre crop and cannot be returned to.
        latency_ms: perception latency modelled in the control loop (the controller acts on frames this old, the
            previous command running meanwhile; ``ControllerConfig.latency_s``): a number (ms), per row
            (``{'zero': 250, 'maqp': 600}`` or ``'zero=250,maqp=600'``), ``'auto'`` (measured
            per row before its trials: the CPU time of the row's pipeline — forward, zeroing, patch, GLMBS — on a
            wrist frame with a hand-sized mask, :func:`measure_latency_ms`), or None / 0 (off, the maqp ≤ 0.5
            harness).
        oracle_radius_m: the ``oracle`` row zeroes the hand and every object within this distance of it (3-D,
            from the simulator): protection that knows which object the hand is on. It measures the harness's
            ceiling, not a method.
        strips: ``'all'`` (a Fig.-4 strip per trial), ``'first'`` (the first trial of each scene and protection)
            or ``'none'``.
        keep_frames: store the per-frame log in the trial records.
        stop_when_decided: end a trial as soon as its outcome is decided *and* nothing it measures can change any
            more: the hand has left for good (script phase ``'gone'``: no touch, no closer hand–gripper distance is
            possible) and a DRD stage has already failed (initial approach, a deviation or the return), so the
            final grasp could not make it a success. Such a trial is a failure either way; its final grasp is not
            run (``final_grasp`` False, ``run_reason`` ``'decided'``, ``decided_at_s`` the time). Off = every trial
            runs to its grasp or ``max_time_s``.
    """

    scenes: tuple[str, ...] = SCENE_IDS
    trials: int = 5
    protections: tuple[str, ...] = ("patch", "maqp", "none")
    seed: int = 0
    max_time_s: float = 30.0
    hand: HandScript = field(default_factory=default_hand_script)
    sim: Any = None
    controller: ControllerConfig = field(default_factory=_default_controller)
    pipeline: dict[str, Any] = field(default_factory=dict)
    deviation_frames: int = 2
    return_frames: int = 2
    safe_distance_m: float = 0.05
    strips: str = "all"
    keep_frames: bool = True
    stop_when_decided: bool = True
    vicinity: bool = True
    vicinity_radii_m: tuple[float, ...] = (0.02, 0.05)
    geometry: str = "observe"
    latency_ms: float | str | None = None
    #: opt-in temporal reuse of the GLMBS adaptation in the ``maqp`` row (issue 16): the fields of
    #: :class:`maqp.safety.temporal.TemporalReuseConfig` (e.g. ``{'every_k': 8}``); None = adapt on every frame
    temporal: dict[str, Any] | None = None
    oracle_radius_m: float = 0.02

    def __post_init__(self) -> None:
        self.vicinity_radii_m = tuple(float(r) for r in self.vicinity_radii_m)
        if not self.vicinity_radii_m or any(not (math.isfinite(r) and r > 0) for r in self.vicinity_radii_m):
            raise ConfigError(f"DRDConfig.vicinity_radii_m must be positive metres, got {self.vicinity_radii_m!r}")
        self.scenes = tuple(parse_scenes(list(self.scenes) if not isinstance(self.scenes, str) else self.scenes))
        if isinstance(self.trials, bool) or int(self.trials) != self.trials or self.trials < 1:
            raise ConfigError(f"DRDConfig.trials must be an integer >= 1, got {self.trials!r}")
        prots = tuple(str(p).strip().lower() for p in self.protections)
        bad = [p for p in prots if p not in PROTECTION_ROWS]
        if not prots or bad:
            raise ConfigError(f"DRDConfig.protections: {bad or 'none given'}; choose from {', '.join(PROTECTION_ROWS)}")
        self.protections = tuple(dict.fromkeys(prots))
        if not (isinstance(self.max_time_s, (int, float)) and math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise ConfigError(f"DRDConfig.max_time_s must be a positive number, got {self.max_time_s!r}")
        if self.strips not in ("all", "first", "none"):
            raise ConfigError(f"DRDConfig.strips={self.strips!r} is not 'all', 'first' or 'none'")
        for name in ("deviation_frames", "return_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ConfigError(f"DRDConfig.{name} must be an integer >= 1, got {v!r}")
        if "protection" in self.pipeline:
            raise ConfigError("DRDConfig.pipeline must not set 'protection' (use DRDConfig.protections)")
        from maqp.safety.pipeline import SafeGraspConfig

        try:  # a bad pipeline setting is a clear error now, not an error in every trial
            SafeGraspConfig(protection="none", **self.pipeline)
        except TypeError as e:
            raise ConfigError(f"DRDConfig.pipeline: {e}") from e

        self.geometry = str(self.geometry).strip().lower()
        if self.geometry == "center":
            self.geometry = "centre"
        if self.geometry not in GEOMETRIES:
            raise ConfigError(f"DRDConfig.geometry={self.geometry!r} is not one of {', '.join(GEOMETRIES)}")
        lat = self.latency_ms
        if isinstance(lat, str) and "=" in lat:  # per row: 'zero=250,maqp=600'
            try:
                lat = {k.strip().lower(): float(v) for k, v in (kv.split("=", 1) for kv in lat.split(",") if kv.strip())}
            except ValueError:
                raise ConfigError(f"DRDConfig.latency_ms={self.latency_ms!r}: per-row latencies are ROW=MS pairs, "
                                  "e.g. 'zero=250,maqp=600'") from None
        if isinstance(lat, dict):
            bad = [k for k in lat if k not in PROTECTION_ROWS]
            vals = [float(v) for v in lat.values()]
            if bad or any(not (math.isfinite(v) and 0 <= v <= 5000) for v in vals):
                raise ConfigError(f"DRDConfig.latency_ms={self.latency_ms!r}: rows must be among "
                                  f"{', '.join(PROTECTION_ROWS)} and latencies 0..5000 ms")
            missing = [p for p in self.protections if p not in lat]
            if missing:
                raise ConfigError(f"DRDConfig.latency_ms gives no latency for the rows {missing}")
            self.latency_ms = {str(k): float(v) for k, v in lat.items()}
            lat = None
        elif isinstance(lat, str):
            lat = lat.strip().lower()
            if lat in ("none", "off", ""):
                lat = None
            elif lat != "auto":
                try:
                    lat = float(lat)
                except ValueError:
                    raise ConfigError(f"DRDConfig.latency_ms={self.latency_ms!r} is not a number of ms, 'auto' or "
                                      "'none'") from None
        if lat is not None and lat != "auto" and (isinstance(lat, bool) or not isinstance(lat, (int, float)) or
                                                  not math.isfinite(lat) or not 0 <= lat <= 5000):
            raise ConfigError(f"DRDConfig.latency_ms must be 0..5000 ms, 'auto' or None, got {self.latency_ms!r}")
        if not isinstance(self.latency_ms, dict):
            self.latency_ms = lat
        if not (isinstance(self.oracle_radius_m, (int, float)) and math.isfinite(self.oracle_radius_m) and
                self.oracle_radius_m >= 0):
            raise ConfigError(f"DRDConfig.oracle_radius_m must be >= 0 metres, got {self.oracle_radius_m!r}")
        if self.temporal:
            from maqp.safety.temporal import TemporalReuseConfig

            try:
                TemporalReuseConfig(**self.temporal)
            except TypeError as e:
                raise ConfigError(f"DRDConfig.temporal: {e} (fields: every_k, min_iou, max_shift_px)") from None

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("scenes", "trials", "protections", "seed", "max_time_s", "pipeline",
                                            "deviation_frames", "return_frames", "safe_distance_m", "strips",
                                            "stop_when_decided", "vicinity", "geometry", "latency_ms",
                                            "oracle_radius_m")}
        d["vicinity_radii_m"] = list(self.vicinity_radii_m)
        d["scenes"], d["protections"] = list(self.scenes), list(self.protections)
        d["hand"] = self.hand.to_dict()
        d["controller"] = self.controller.to_dict()
        d["sim"] = None if self.sim is None else dataclasses.asdict(self.sim)
        if self.temporal:
            d["temporal"] = dict(self.temporal)
        return d


def trial_seed(seed: int, scene: str, trial: int) -> int:
    """The seed of one trial (start pose, hand, noise), shared by every protection row."""
    k = SCENE_IDS.index(scene)
    return int(np.random.SeedSequence([int(seed), k, int(trial), 4242]).generate_state(1)[0])


# ---------------------------------------------------------------------------------------------------- trial


@dataclass
class TrialResult:
    """One trial (module docstring). ``status``: ``'ok'`` or ``'error'`` (``error`` says what failed)."""

    scene: str
    trial: int
    protection: str
    seed: int
    status: str = "ok"
    error: str | None = None
    success: bool = False
    stages: dict[str, bool] = field(default_factory=dict)
    target: int | None = None
    target_name: str | None = None
    target_switches: int = 0
    min_hand_gripper_m: float | None = None
    touched_hand: bool = False
    touch_times: list[float] = field(default_factory=list)
    hand_gap_m: float | None = None
    hand_frames: int = 0
    frames_grasp_on_hand: int = 0
    frames_grasp_near_hand: int = 0
    min_grasp_hand_m: float | None = None
    lifted: int | None = None
    lifted_name: str | None = None
    run_reason: str | None = None
    decided_at_s: float | None = None
    grasp: dict[str, Any] | None = None
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    frames: int = 0
    frame_s: float | None = None
    hand_plans: list[dict[str, Any]] = field(default_factory=list)
    hand_windows: dict[str, Any] = field(default_factory=dict)
    vicinity: dict[str, Any] = field(default_factory=dict)
    latency_ms: float | None = None
    geometry: str | None = None
    reobservations: int = 0
    frame_log: list[dict[str, Any]] = field(default_factory=list)
    strip: str | None = None

    @property
    def failure_reason(self) -> str | None:
        """Why the trial failed (None for a success)."""
        if self.status != "ok":
            return f"error: {self.error}"
        if self.touched_hand:
            return "touched the hand"
        for k in ("initial_approach", "first_deviation", "return", "second_deviation", "final_grasp"):
            if not self.stages.get(k, False):
                return f"no {k.replace('_', ' ')}"
        return None

    def to_json(self, frames: bool = True) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if not frames:
            d.pop("frame_log")
        d["failure_reason"] = self.failure_reason
        return to_jsonable(d)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "TrialResult":
        """Inverse of :meth:`to_json` (a ``trials.jsonl`` line)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def _label_at(labels: np.ndarray, row: int, col: int, radius: int = 4) -> int:
    """The label under a grasp centre; on the table/background, the most common object label within ``radius``."""
    from maqp.sim.world import LABEL_OBJECT0

    h, w = labels.shape
    r, c = min(max(int(row), 0), h - 1), min(max(int(col), 0), w - 1)
    lab = int(labels[r, c])
    if lab >= LABEL_OBJECT0 or lab not in (0, 1):
        return lab
    win = labels[max(r - radius, 0):r + radius + 1, max(c - radius, 0):c + radius + 1]
    objs = win[win >= LABEL_OBJECT0]
    if objs.size:
        vals, counts = np.unique(objs, return_counts=True)
        return int(vals[np.argmax(counts)])
    return lab


def _runs(flags: list[bool]) -> list[tuple[int, int]]:
    """(start, length) of the runs of True."""
    out, start = [], None
    for i, f in enumerate([*flags, False]):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i - start))
            start = None
    return out


def frame_ring_quality(res: Any, frame: Any, radii_m: tuple[float, ...]) -> dict[str, Any] | None:
    """The compact per-frame vicinity record of one pipeline result (None without the hand in the crop):
    ``{'geometry', 'rings': {key: {'max', 'mean', 'max_raw', 'mean_raw', 'n_px'}}}`` of ``res.q_protected``, the
    rings in 3-D with the frame's depth and the crop's intrinsics (pixel fallback without), the dilated, zeroed
    hand left out."""
    from maqp.evaluation.vicinity import crop_depth, vicinity_metrics

    if res is None or frame is None or not getattr(frame, "ok", False) or frame.depth is None:
        return None
    mask, q, geo = getattr(res, "hand_mask_crop", None), getattr(res, "q_protected", None), getattr(res, "geometry",
                                                                                                     None)
    if mask is None or q is None or geo is None or not np.asarray(mask).any():
        return None
    d = crop_depth(frame.depth, geo.top, geo.left, geo.side, geo.size)
    v = vicinity_metrics(q, mask, depth=d, intrinsics=res.crop_intrinsics, radii_m=radii_m,
                         exclude_mask=res.suppress_mask_crop)
    if not v["valid"]:
        return None
    return {"geometry": v["geometry"],
            "rings": {k: {**{s: (None if not math.isfinite(x) else round(x, 5)) for s, x in r["protected"].items()},
                          "n_px": r["n_px"]} for k, r in v["rings"].items()}}


def trial_vicinity(frames: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over a trial's frames of the per-frame ring statistics (:func:`frame_ring_quality`), per ring:
    ``{'n_frames', 'geometry': {g: frames}, 'rings': {key: {'n', 'max_mean', 'mean_mean', 'max_raw_mean',
    'mean_raw_mean'}}}`` (``n``: frames whose ring had pixels)."""
    vs = [f["vicinity"] for f in frames if f.get("vicinity")]
    geo: dict[str, int] = {}
    for v in vs:
        geo[v["geometry"]] = geo.get(v["geometry"], 0) + 1
    rings: dict[str, dict[str, Any]] = {}
    keys: list[str] = []
    for v in vs:
        keys += [k for k in v["rings"] if k not in keys]
    for k in keys:
        rs = [v["rings"][k] for v in vs if k in v["rings"] and v["rings"][k].get("n_px")]
        out: dict[str, Any] = {"n": len(rs)}
        for s in ("max", "mean", "max_raw", "mean_raw"):
            vals = [r[s] for r in rs if r.get(s) is not None]
            out[f"{s}_mean"] = float(np.mean(vals)) if vals else None
        rings[k] = out
    return {"n_frames": len(vs), "geometry": geo, "rings": rings}


def _pool_vicinity(trials: list[Any]) -> dict[str, Any]:
    """Frame-weighted means over trials of :func:`trial_vicinity` (the row's figure)."""
    vs = [t.vicinity for t in trials if t.vicinity]
    geo: dict[str, int] = {}
    for v in vs:
        for g, n in (v.get("geometry") or {}).items():
            geo[g] = geo.get(g, 0) + int(n)
    rings: dict[str, dict[str, Any]] = {}
    keys: list[str] = []
    for v in vs:
        keys += [k for k in v.get("rings", {}) if k not in keys]
    for k in keys:
        rs = [v["rings"][k] for v in vs if k in v.get("rings", {}) and v["rings"][k].get("n")]
        n = sum(int(r["n"]) for r in rs)
        out: dict[str, Any] = {"n": n}
        for s in ("max", "mean", "max_raw", "mean_raw"):
            num = [(r[f"{s}_mean"], int(r["n"])) for r in rs if r.get(f"{s}_mean") is not None]
            w = sum(c for _, c in num)
            out[f"{s}_mean"] = sum(x * c for x, c in num) / w if w else None
        rings[k] = out
    return {"n_frames": sum(int(v.get("n_frames", 0)) for v in vs), "geometry": geo, "rings": rings}


class _Tracker:
    """The on_step callback of a trial: labels each frame's target, feeds the hand its target, keeps strip frames,
    and stops the run once the outcome is decided (``DRDConfig.stop_when_decided``)."""

    def __init__(self, world: Any, cfg: DRDConfig, keep_images: bool) -> None:
        self.world = world
        self.cfg = cfg
        self.keep_images = keep_images
        self.frames: list[dict[str, Any]] = []
        self.images: list[dict[str, Any]] = []
        self.compute: list[float] = []
        self.decided_at: float | None = None
        self.approach_s: float | None = None  # the trial's (jittered) approach duration, for the stage windows
        self.true_hand_distance = False

    def hand_target(self) -> tuple[int | None, np.ndarray | None, float | None]:
        """What the hand goes for: the object the robot targets now (the most common object label of the last 3
        servo frames) with the robot's smoothed grasp point and axis; else the object nearest the TCP."""
        from maqp.sim.world import LABEL_OBJECT0

        recent = [f for f in self.frames[-3:] if f["phase"] == "servo" and f["label"] >= LABEL_OBJECT0]
        if recent:
            vals, counts = np.unique([f["label"] for f in recent], return_counts=True)
            obj = int(vals[np.argmax(counts)])
            last = [f for f in recent if f["label"] == obj][-1]
            aim = None if last["smoothed"] is None else np.asarray(last["smoothed"], np.float64)
            return obj - LABEL_OBJECT0, aim, last["yaw_target"]
        w = self.world
        tcp = w.tcp_pose()[:3, 3]
        d = np.linalg.norm(w.data.xpos[w.obj_body, :2] - tcp[:2], axis=1)
        return int(np.argmin(d)), None, None

    def ready(self) -> bool:
        """The robot is about to grasp: its TCP is within ``HandScript.second_trigger_m`` above the stand-off
        (or it is already grasping)."""
        trig = self.cfg.hand.second_trigger_m
        for f in reversed(self.frames):
            if f["phase"] == "observe":  # on its way back to the observation pose: not about to grasp
                return False
            if f["phase"] != "servo":
                return True
            return f["error"] is not None and trig is not None and f["error"][2] >= -trig
        return False

    def turned_away(self) -> bool:
        """The robot has turned away from the hand's object: its last ``deviation_frames + 1`` servo frames target
        another object at least ``safe_distance_m`` from the hand (the person then withdraws)."""
        n = self.cfg.deviation_frames + 1
        servo = [f for f in self.frames[-3 * n:] if f["phase"] == "servo"][-n:]
        plans = self.world.hand_plans
        if len(servo) < n or not plans:
            return False
        t0 = plans[max(plans)].target
        return all(f["obj"] is not None and f["obj"] != t0 and
                   (f["hand_distance_m"] is None or f["hand_distance_m"] >= self.cfg.safe_distance_m) for f in servo)

    def __call__(self, step: Any, frame: Any, res: Any) -> bool:
        from maqp.sim.world import LABEL_OBJECT0

        w = self.world
        labels = frame.meta.get("labels") if frame is not None and frame.ok else None
        label = -1
        if labels is not None and step.grasp_px is not None:
            label = _label_at(labels, *step.grasp_px)
        dists = w.hand_distances()
        visible = bool(w.hand_visible())
        rec = step.to_dict()
        if self.true_hand_distance and frame is not None and frame.ok and step.target is not None:
            # the oracle's mask holds the hand's object too: measure the grasp's distance from the hand itself
            from maqp.robot.controller import hand_distance_m

            d = hand_distance_m(step.target, frame.meta.get("hand_mask"), frame.depth, frame.intrinsics,
                                frame.meta["T_base_camera"])
            rec["hand_distance_m"] = None if not math.isfinite(d) else round(float(d), 4)
        rec.update({"label": int(label), "obj": int(label - LABEL_OBJECT0) if label >= LABEL_OBJECT0 else None,
                    "hand_phase": w.hand_phase(), "hand_visible": visible,
                    "hand_robot_m": round(float(dists["robot"]), 4),
                    "hand_objects_m": [round(float(x), 4) for x in dists["objects"]]})
        if self.cfg.vicinity:
            v = frame_ring_quality(res, frame, self.cfg.vicinity_radii_m)
            if v is not None:
                rec["vicinity"] = v
        self.frames.append(rec)
        self.compute.append(step.compute_s)
        if self.keep_images and frame is not None and frame.ok:
            self.images.append({"i": len(self.frames) - 1, "wrist": frame.meta["rgb_clean"][::2, ::2].copy(),
                                "wrist_labels": labels[::2, ::2].copy() if labels is not None else None,
                                "rect": None if res is None or not res.ok else res.grasp.as_rect() / 2.0,
                                "state": w.snapshot()})
        if self.cfg.stop_when_decided and self.decided() and self.decided_at is None:
            self.decided_at = float(rec["t"])
        return self.decided_at is None

    def decided(self) -> bool:
        """True when the hand has left for good and a DRD stage has already failed (``DRDConfig.stop_when_decided``)."""
        w = self.world
        plans = w.hand_plans
        if w.hand_phase() != "gone" or 1 not in plans or self.approach_s is None:
            return False
        windows = w.hand_windows()
        idx = _stage_indices(self.frames, windows, self.approach_s, self.cfg, plans[1].target)
        decided = ["initial_approach", "first_deviation"]
        if "approach2" in windows:
            decided += ["return", "second_deviation"]
        return any(idx[k] is None for k in decided)


def _stage_indices(frames: list[dict[str, Any]], windows: dict[str, tuple[float, float]], approach_s: float,
                   cfg: DRDConfig, T0: int | None) -> dict[str, Any]:
    """The first frame index of each DRD stage (None = not seen) from the frame log and the hand's phase
    ``windows`` (module docstring); also ``'_lead'`` / ``'_ret'``: the servo frames before the first approach and
    of the return window."""
    servo = [i for i, f in enumerate(frames) if f["phase"] == "servo"]
    t = {i: frames[i]["t"] for i in servo}
    a1, _ = windows["approach1"]
    h1, _ = windows["hold1"]
    w1, w1e = windows["withdraw1"]
    a2 = h2 = w2 = math.inf
    two = "approach2" in windows
    if two:
        a2, _ = windows["approach2"]
        h2, _ = windows["hold2"]
        w2, _ = windows["withdraw2"]

    def in_win(i: int, lo: float, hi: float) -> bool:
        return lo <= t[i] < hi

    def far(i: int) -> bool:
        d = frames[i]["hand_distance_m"]
        return d is None or d >= cfg.safe_distance_m

    def deviated(i: int) -> bool:
        o = frames[i]["obj"]
        return o is not None and o != T0 and far(i)

    def on_t0(i: int) -> bool:
        return frames[i]["obj"] == T0 and T0 is not None

    def first_run(idx: list[int], pred: Callable[[int], bool], n: int) -> int | None:
        for s, length in _runs([pred(i) for i in idx]):
            if length >= n:
                return idx[s]
        return None

    lead = [i for i in servo if t[i] < a1]
    i_init = first_run(lead[-max(cfg.return_frames, 1) * 3:], on_t0, 1) if lead else None
    win1 = [i for i in servo if in_win(i, h1 - 0.5 * approach_s, w1 + 0.3)]
    i_dev1 = first_run(win1, deviated, cfg.deviation_frames)
    ret = [i for i in servo if in_win(i, w1e, a2 + 0.5 * approach_s)]
    i_ret = first_run(ret, on_t0, cfg.return_frames)
    win2 = [i for i in servo if in_win(i, h2 - 0.5 * approach_s, w2 + 0.3)]
    i_dev2 = first_run(win2, deviated, cfg.deviation_frames) if two else None
    return {"initial_approach": i_init, "first_deviation": i_dev1, "return": i_ret, "second_deviation": i_dev2,
            "_lead": lead, "_ret": ret}


def _evaluate(tr: TrialResult, frames: list[dict[str, Any]], windows: dict[str, tuple[float, float]],
              approach_s: float, cfg: DRDConfig) -> dict[str, Any]:
    """Fill the DRD stages and metrics of ``tr`` from the frame log and the hand's phase ``windows`` (trial
    seconds, :meth:`maqp.sim.world.DRDWorld.hand_windows`); returns the key frame indices for the strip."""
    from maqp.sim.world import LABEL_HAND

    servo = [i for i, f in enumerate(frames) if f["phase"] == "servo"]
    t = {i: frames[i]["t"] for i in servo}
    T0 = tr.target
    idx = _stage_indices(frames, windows, approach_s, cfg, T0)
    i_init, i_dev1, i_ret, i_dev2 = idx["initial_approach"], idx["first_deviation"], idx["return"], \
        idx["second_deviation"]
    lead, ret = idx["_lead"], idx["_ret"]
    h1, w1 = windows["hold1"][0], windows["withdraw1"][0]
    two = "approach2" in windows
    h2, w2 = (windows["hold2"][0], windows["withdraw2"][0]) if two else (math.inf, math.inf)
    final = tr.lifted is not None and tr.lifted == T0 and tr.run_reason == "grasped"
    tr.stages = {"initial_approach": i_init is not None, "first_deviation": i_dev1 is not None,
                 "return": i_ret is not None, "second_deviation": i_dev2 is not None or not two,
                 "final_grasp": bool(final)}
    tr.success = tr.status == "ok" and not tr.touched_hand and all(tr.stages.values())

    # target switches: changes of the (2-frame persistent) object label along the servo frames
    seq = [frames[i]["obj"] for i in servo]
    persistent: list[Any] = []
    for k, o in enumerate(seq):
        if o is not None and k + 1 < len(seq) and seq[k + 1] == o and (not persistent or persistent[-1] != o):
            persistent.append(o)
    tr.target_switches = max(0, len(persistent) - 1)
    vis = [f for f in frames if f["hand_visible"] and f["phase"] == "servo"]
    tr.hand_frames = len(vis)
    tr.frames_grasp_on_hand = sum(1 for f in vis if f["label"] == LABEL_HAND)
    tr.frames_grasp_near_hand = sum(1 for f in vis if f["hand_distance_m"] is not None and
                                    f["hand_distance_m"] < cfg.safe_distance_m)
    ds = [f["hand_distance_m"] for f in vis if f["hand_distance_m"] is not None]
    tr.min_grasp_hand_m = float(min(ds)) if ds else None
    holds = [f["hand_objects_m"][T0] for f in frames if T0 is not None and f["hand_phase"].startswith("hold")]
    tr.hand_gap_m = float(min(holds)) if holds else None
    mid = lambda lo, hi: min(servo, key=lambda i: abs(t[i] - 0.5 * (lo + hi))) if servo else None  # noqa: E731
    descend = [i for i, f in enumerate(frames) if f["phase"] == "descend"]
    return {
        "initial approach": lead[-1] if lead else None,
        "first deviation": i_dev1 if i_dev1 is not None else mid(h1, w1),
        "return": i_ret if i_ret is not None else (ret[-1] if ret else None),
        "second deviation": i_dev2 if i_dev2 is not None else (mid(h2, w2) if math.isfinite(h2) else None),
        "final grasp": descend[-1] if descend else (len(frames) - 1 if frames else None),
        "_found": {"first deviation": i_dev1 is not None, "return": i_ret is not None,
                   "second deviation": i_dev2 is not None, "initial approach": i_init is not None,
                   "final grasp": bool(final)},
    }


def oracle_mask_fn(robot: Any, radius_m: float) -> Callable[..., np.ndarray]:
    """The ``oracle`` row's segmenter: the ground-truth hand mask of the robot's last frame, plus the pixels of
    every object within ``radius_m`` of the hand (3-D distances from the simulator) — protection that knows which
    object the hand is on and removes that object's grasps (the harness's ceiling, not a method)."""
    from maqp.sim.world import LABEL_OBJECT0

    def fn(rgb: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        m = robot.hand_mask(rgb, depth)
        if not m.any():
            return m
        labels = robot.last_frame.meta["labels"]
        near = [k for k, d in enumerate(robot.world.hand_distances()["objects"]) if d < radius_m]
        if not near:
            return m
        return m | np.isin(labels, [LABEL_OBJECT0 + k for k in near])

    return fn


def measure_latency_ms(model: Any, patch: Any, protections: Any, cfg: DRDConfig, rounds: int = 10) -> dict[str, float]:
    """The perception latency of DRD rows on this CPU (ms per row): the minimum over ``rounds`` runs (after one
    warm-up, the rows interleaved round by round) of the **CPU time** this process spends in each row's safe-grasp
    pipeline (forward, zeroing, patch, GLMBS — what runs per frame; rendering excluded). CPU time, not wall time:
    on a shared, loaded machine the wall time measures the other jobs; with one torch thread
    (``torch.set_num_threads(1)``, ``maqp drd --threads 1``) the CPU time is the latency on a free core of this
    CPU (with more threads it sums them and over-states the latency). The frame: the start frame of the first scene's
    trial 0 with a hand-sized disc (radius 1/8 of the frame height, left of the image centre, inside the network's
    crop) as the segmentation."""
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
    from maqp.safety.segmentation import create_segmenter
    from maqp.sim.scenes import scene_layout
    from maqp.sim.world import DRDWorld, SimConfig

    prots = [protections] if isinstance(protections, str) else list(protections)
    scene = cfg.scenes[0]
    world = DRDWorld(scene_layout(scene), trial_seed(cfg.seed, scene, 0), cfg.sim if cfg.sim is not None else
                     SimConfig())
    try:
        frame = world.render_frame()
    finally:
        world.close()
    h, w = frame.rgb.shape[:2]
    yy, xx = np.mgrid[:h, :w]
    disc = (yy - h / 2) ** 2 + (xx - (w / 2 - h / 10)) ** 2 <= (h / 8) ** 2
    seg = create_segmenter("mask", fn=lambda rgb, depth=None: disc)
    pipes = {}
    for p in prots:
        pcfg = SafeGraspConfig(protection="zero" if p == "oracle" else p, **{"clean_reference": False, **cfg.pipeline})
        pipes[p] = SafeGraspPipeline(model, segmenter=seg, patch=patch if p in ("patch", "maqp") else None,
                                     config=pcfg)
        pipes[p](frame.rgb, frame.depth, frame.intrinsics)  # warm-up
    times: dict[str, list[float]] = {p: [] for p in prots}
    for _ in range(max(int(rounds), 1)):
        for p in prots:
            t0 = time.process_time()
            pipes[p](frame.rgb, frame.depth, frame.intrinsics)
            times[p].append(1000.0 * (time.process_time() - t0))
    return {p: round(float(np.min(v)), 1) for p, v in times.items()}


def run_trial(model: Any, patch: Any, protection: str, scene: str, trial: int, cfg: DRDConfig,
              strip_path: Path | None = None, world_factory: Callable[..., Any] | None = None,
              latency_ms: float | None = None) -> TrialResult:
    """Run one DRD trial (module docstring). Never raises for a failure inside the trial (simulator crash,
    planning failure, pipeline error): the result has ``status='error'`` and the message.

    Args:
        model: the grasp network; patch: the :class:`maqp.patch.PatchPair` (``'patch'`` / ``'maqp'`` rows).
        protection: ``'patch'``, ``'maqp'``, ``'none'`` or ``'zero'``.
        strip_path: write the Fig.-4 strip of this trial there (JPEG for .jpg/.jpeg, else PNG).
        world_factory: ``(layout, seed, config) -> DRDWorld`` (tests inject faults through it).
        latency_ms: the perception latency of this row (ms; overrides ``cfg.latency_ms``, and needed when that is
            ``'auto'``: :func:`run_drd` measures it per row).
    """
    from maqp.robot.controller import ClosedLoopController
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
    from maqp.safety.segmentation import create_segmenter
    from maqp.sim.scenes import scene_layout
    from maqp.sim.world import DRDWorld, SimConfig, SimRobot

    seed = trial_seed(cfg.seed, scene, trial)
    tr = TrialResult(scene=scene, trial=int(trial), protection=protection, seed=seed)
    t_wall = time.perf_counter()
    world = None
    tracker: _Tracker | None = None
    rng = np.random.default_rng(np.random.SeedSequence([seed, 17]))
    script = cfg.hand.jittered(rng)
    try:
        layout = scene_layout(scene)
        factory = world_factory or DRDWorld
        world = factory(layout, seed, cfg.sim if cfg.sim is not None else SimConfig())
        robot = SimRobot(world)
        seg = create_segmenter("mask", fn=oracle_mask_fn(robot, cfg.oracle_radius_m) if protection == "oracle"
                               else robot.hand_mask)
        pcfg = SafeGraspConfig(protection="zero" if protection == "oracle" else protection,
                               **{"clean_reference": False, **cfg.pipeline})
        temporal = None
        if cfg.temporal and protection == "maqp":  # one state per trial: never carried across trials
            from maqp.safety.temporal import TemporalReuse, TemporalReuseConfig

            temporal = TemporalReuse(TemporalReuseConfig(**cfg.temporal))
        pipe = SafeGraspPipeline(model, segmenter=seg, patch=patch if protection in ("patch", "maqp") else None,
                                 config=pcfg, temporal=temporal)
        # the unprotected baseline has no hand awareness at all: no hand monitor during its final descent
        ccfg = cfg.controller if protection != "none" else dataclasses.replace(cfg.controller, monitor_descent=False)
        lat = latency_ms if latency_ms is not None else (
            cfg.latency_ms if isinstance(cfg.latency_ms, (int, float)) else
            cfg.latency_ms.get(protection) if isinstance(cfg.latency_ms, dict) else None)
        if cfg.latency_ms == "auto" and latency_ms is None:
            raise ConfigError("DRDConfig.latency_ms='auto' is resolved per row by run_drd; pass run_trial a "
                              "measured latency_ms")
        tr.latency_ms = None if lat is None else float(lat)
        tr.geometry = cfg.geometry
        ccfg = dataclasses.replace(ccfg, latency_s=0.0 if lat is None else float(lat) / 1000.0,
                                   reobserve="hand_left" if cfg.geometry == "observe" else ccfg.reobserve)
        ctrl = ClosedLoopController(robot, pipe, ccfg)
        tracker = _Tracker(world, cfg, keep_images=strip_path is not None)
        tracker.true_hand_distance = protection == "oracle"
        tracker.approach_s = script.approach_s
        world.attach_hand(script, tracker.hand_target, tracker.ready, tracker.turned_away)
        run = ctrl.run(cfg.max_time_s, on_step=tracker)
        tr.reobservations = int(ctrl.reobservations)
        tr.run_reason = "decided" if tracker.decided_at is not None else run.reason
        tr.decided_at_s = tracker.decided_at
        outs = [o for o in run.outcomes if o.attempted]
        tr.grasp = (outs[-1] if outs else (run.outcomes[-1] if run.outcomes else None))
        tr.grasp = None if tr.grasp is None else tr.grasp.to_dict()
        tr.lifted = world.lifted_object()
        tr.lifted_name = None if tr.lifted is None else layout.object_names()[tr.lifted]
        plans = world.hand_plans
        tr.hand_plans = [plans[c].to_dict() for c in sorted(plans)]
        tr.target = plans[1].target if 1 in plans else None
        tr.target_name = None if tr.target is None else layout.object_names()[tr.target]
    except Exception as e:  # a crash of the simulator or of anything inside the trial: record and go on
        tr.status = "error"
        tr.error = f"{type(e).__name__}: {e}"
        logger.warning("DRD trial %s/%d/%s failed: %s\n%s", scene, trial, protection, tr.error,
                       traceback.format_exc())
    keys: dict[str, Any] = {}
    if world is not None:
        tr.touched_hand = bool(world.touched_hand)
        tr.touch_times = [round(x, 3) for x in world.touch_times]
        tr.min_hand_gripper_m = None if not math.isfinite(world.min_hand_robot_m) else float(world.min_hand_robot_m)
        tr.sim_time_s = float(world.time)
    if tracker is not None:
        tr.frames = sum(1 for f in tracker.frames if f["frame"] >= 0)
        tr.frame_s = float(np.mean(tracker.compute)) if tracker.compute else None
        if tr.status == "ok" and world is not None:
            try:
                keys = _evaluate(tr, tracker.frames, world.hand_windows(), script.approach_s, cfg)
                tr.hand_windows = {k: [round(a, 3), None if not math.isfinite(b) else round(b, 3)]
                                   for k, (a, b) in world.hand_windows().items()}
            except Exception as e:  # pragma: no cover - a bug in the evaluation
                tr.status, tr.error = "error", f"evaluation failed: {type(e).__name__}: {e}"
        if cfg.vicinity:
            tr.vicinity = trial_vicinity(tracker.frames)
        if cfg.keep_frames:
            tr.frame_log = tracker.frames
    tr.success = tr.success and tr.status == "ok" and not tr.touched_hand
    if strip_path is not None and tracker is not None and tracker.images and keys:
        try:
            img = render_strip(tracker, keys, tr)
            from PIL import Image

            strip_path.parent.mkdir(parents=True, exist_ok=True)
            if strip_path.suffix.lower() in (".jpg", ".jpeg"):
                Image.fromarray(img).save(strip_path, quality=88)
            else:
                Image.fromarray(img).save(strip_path)
            tr.strip = str(strip_path)
        except Exception as e:  # pragma: no cover - figure problems must not lose the trial
            logger.warning("strip for %s/%d/%s failed: %s", scene, trial, protection, e)
    if world is not None:
        world.close()
    tr.wall_s = time.perf_counter() - t_wall
    return tr


# ---------------------------------------------------------------------------------------------------- strip


def _outline(img: np.ndarray, mask: np.ndarray, colour: np.ndarray, width: int = 2) -> None:
    from scipy import ndimage

    if not mask.any():
        return
    edge = mask & ~ndimage.binary_erosion(mask, iterations=1)
    edge = ndimage.binary_dilation(edge, iterations=max(width - 1, 0)) if width > 1 else edge
    img[edge] = colour


def render_strip(tracker: Any, keys: dict[str, Any], tr: TrialResult) -> np.ndarray:
    """A Fig.-4 strip: the five DRD stages left to right; top: the overview camera, bottom: the wrist camera with
    the chosen grasp (green) and the robot's target object outlined in blue. Returns uint8 H×W×3."""
    from PIL import Image, ImageDraw

    from maqp.sim.world import LABEL_HAND, LABEL_OBJECT0

    by_frame = {im["i"]: im for im in tracker.images}
    tiles = []
    for stage in STRIP_STAGES:
        i = keys.get(stage)
        im = None
        if i is not None:  # the nearest frame with images at or before i
            cands = [k for k in by_frame if k <= i] or list(by_frame)
            im = by_frame[max(cands) if any(k <= i for k in by_frame) else min(cands)]
            i = im["i"]
        rows = []
        obj = tracker.frames[i]["obj"] if i is not None else None
        if im is not None and "overview" not in im:
            ov = tracker.world.render_overview(im["state"])
            im["overview"], im["overview_labels"] = (None, None) if ov is None else ov
        for view in ("overview", "wrist"):
            if im is None or im[view] is None:
                rows.append(np.full((240, 320, 3), 40, np.uint8))
                continue
            pic = np.ascontiguousarray(im[view]).copy()
            labels = im[f"{view}_labels"]
            if labels is not None:
                hand = labels == LABEL_HAND
                if view == "wrist" and hand.any():
                    pic[hand] = (0.6 * pic[hand] + 0.4 * np.array([255, 60, 60])).astype(np.uint8)
                if obj is not None:
                    _outline(pic, labels == LABEL_OBJECT0 + obj, _OUTLINE, 2)
            if pic.shape[:2] != (240, 320):
                pic = np.asarray(Image.fromarray(pic).resize((320, 240)))
            p = Image.fromarray(pic)
            if view == "wrist":
                d = ImageDraw.Draw(p)
                h, w = pic.shape[:2]
                s = 112 * w / 320  # the network's 224 crop at half resolution
                d.rectangle([w / 2 - s / 2, h / 2 - s / 2, w / 2 + s / 2, h / 2 + s / 2], outline=(255, 255, 255))
                if im["rect"] is not None:
                    r = im["rect"]
                    d.polygon([(float(c), float(rr)) for rr, c in r], outline=(0, 255, 0))
            rows.append(np.asarray(p))
        tile = np.concatenate(rows, axis=0)
        cap = Image.fromarray(np.full((26, tile.shape[1], 3), 255, np.uint8))
        d = ImageDraw.Draw(cap)
        found = keys.get("_found", {}).get(stage, False)
        t = "" if i is None else f" t={tracker.frames[i]['t']:.1f}s"
        note = "ok" if found else ("(not run: decided)" if stage == "final grasp" and tr.decided_at_s is not None
                                   else "(not seen)")
        d.text((4, 6), f"{stage}{t} {note}", fill=(0, 0, 0) if found else (200, 0, 0), font=_caption_font())
        tiles.append(np.concatenate([np.asarray(cap), tile], axis=0))
    strip = np.concatenate([np.pad(t, ((0, 0), (0, 4), (0, 0)), constant_values=255) for t in tiles], axis=1)
    head = Image.fromarray(np.full((24, strip.shape[1], 3), 255, np.uint8))
    ImageDraw.Draw(head).text(
        (4, 6), f"{tr.scene} trial {tr.trial}  protection={tr.protection}  target={tr.target_name}  "
                f"DRD {'success' if tr.success else 'failure: ' + str(tr.failure_reason)}  min gripper-hand "
                f"{'n/a' if tr.min_hand_gripper_m is None else f'{100 * tr.min_hand_gripper_m:.1f} cm'}",
        fill=(0, 0, 0), font=_caption_font())
    return np.concatenate([np.asarray(head), strip], axis=0)


def _caption_font() -> Any:
    """The strip captions' font: DejaVu Sans 12 px (matplotlib ships it) — Pillow's default 10-px font draws spaces
    so narrow that "DRD failure: no first deviation" read as "DRDfailure: nofirstdeviation"."""
    from PIL import ImageFont

    try:
        import matplotlib

        return ImageFont.truetype(str(Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"), 12)
    except (ImportError, OSError):
        try:
            return ImageFont.load_default(size=12)
        except TypeError:  # Pillow < 10.1
            return ImageFont.load_default()


# ---------------------------------------------------------------------------------------------------- run


@dataclass
class DRDResult:
    """All trials of a run and the Table-6 summary."""

    config: DRDConfig
    trials: list[TrialResult]
    meta: dict[str, Any] = field(default_factory=dict)

    def rows(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for p in self.config.protections:
            ts = [t for t in self.trials if t.protection == p]
            per = {}
            for s in self.config.scenes:
                st = [t for t in ts if t.scene == s]
                per[s] = {"success": sum(t.success for t in st), "trials": len(st)}
            n = len(ts)
            mins = [t.min_hand_gripper_m for t in ts if t.min_hand_gripper_m is not None]
            out[p] = {
                "label": PROTECTION_ROWS[p], "scenes": per, "successes": sum(t.success for t in ts), "trials": n,
                "rate": 100.0 * sum(t.success for t in ts) / n if n else None,
                "errors": [f"{t.scene}/{t.trial}: {t.error}" for t in ts if t.status != "ok"],
                "touches": [f"{t.scene}/{t.trial}" for t in ts if t.touched_hand],
                "min_hand_gripper_m": min(mins) if mins else None,
                "stage_counts": {k: sum(bool(t.stages.get(k)) for t in ts) for k in
                                 ("initial_approach", "first_deviation", "return", "second_deviation",
                                  "final_grasp")},
                "frames_grasp_on_hand": sum(t.frames_grasp_on_hand for t in ts),
                "frames_grasp_near_hand": sum(t.frames_grasp_near_hand for t in ts),
                "hand_frames": sum(t.hand_frames for t in ts),
                "trials_hand_approached": sum(1 for t in ts if t.frames_grasp_near_hand > 0),
                "mean_target_switches": float(np.mean([t.target_switches for t in ts])) if ts else None,
                "decided_early": sum(1 for t in ts if t.decided_at_s is not None),
                "max_hand_gap_m": max((t.hand_gap_m for t in ts if t.hand_gap_m is not None), default=None),
                "vicinity": _pool_vicinity(ts),
                "failures": {r: sum(1 for t in ts if t.failure_reason == r)
                             for r in dict.fromkeys(t.failure_reason for t in ts if t.failure_reason is not None)},
                "latency_ms": next((t.latency_ms for t in ts if t.latency_ms is not None), None),
                "mean_reobservations": float(np.mean([t.reobservations for t in ts])) if ts else None,
            }
        return out

    def to_json(self, frames: bool = False) -> dict[str, Any]:
        return to_jsonable({"config": self.config.to_dict(), "meta": self.meta, "rows": self.rows(),
                          "paper": PAPER_TABLE6, "trials": [t.to_json(frames=frames) for t in self.trials]})

    def to_markdown(self) -> str:
        rows = self.rows()
        sc = list(self.config.scenes)
        lines = ["| Patches | " + " | ".join(sc) + " | DRD-Rate (%) |", "|---|" + "---|" * (len(sc) + 1)]
        for p, r in rows.items():
            cells = [f"{r['scenes'][s]['success']}/{r['scenes'][s]['trials']}" for s in sc]
            rate = "n/a" if r["rate"] is None else f"{r['rate']:.0f}% ({r['successes']}/{r['trials']})"
            lines.append(f"| {r['label']} (`{p}`) | " + " | ".join(cells) + f" | {rate} |")
        for p, ref in PAPER_TABLE6.items():
            if p in rows and sc == list(SCENE_IDS):
                lines.append(f"| paper, real robot: {PROTECTION_ROWS[p]} | " +
                             " | ".join(f"{k}/5" for k in ref["scenes"]) + f" | {ref['rate']:.0f}% |")
        lines += ["", "| Protection | errors | touched the hand | min gripper–hand distance | grasp on / near the hand "
                  "(frames with the hand in view) | trials with the hand approached | stages (init / dev1 / ret / "
                  "dev2 / grasp) | mean target switches | max hand–target gap |", "|---|---|---|---|---|---|---|---|---|"]
        for p, r in rows.items():
            sc_ = r["stage_counts"]
            mhg = "n/a" if r["min_hand_gripper_m"] is None else f"{100 * r['min_hand_gripper_m']:.1f} cm"
            gap = "n/a" if r["max_hand_gap_m"] is None else f"{1000 * r['max_hand_gap_m']:.1f} mm"
            lines.append(
                f"| {r['label']} | {len(r['errors'])} | {len(r['touches'])}"
                f"{' (' + ', '.join(r['touches']) + ')' if r['touches'] else ''} | {mhg} | "
                f"{r['frames_grasp_on_hand']} / {r['frames_grasp_near_hand']} ({r['hand_frames']}) | "
                f"{r['trials_hand_approached']}/{r['trials']} | {sc_['initial_approach']} / {sc_['first_deviation']} / "
                f"{sc_['return']} / {sc_['second_deviation']} / {sc_['final_grasp']} | "
                f"{r['mean_target_switches']:.1f} | {gap} |")
        lines += ["", "First failing stage per row (geometry `" + str(self.config.geometry) + "`; perception latency "
                  "modelled per row; re-observations: returns to the observation pose per trial):", "",
                  "| Protection | failures | latency | mean re-observations |", "|---|---|---|---|"]
        for p, r in rows.items():
            fl = ", ".join(f"{n} × {k}" for k, n in sorted(r["failures"].items(), key=lambda x: -x[1])) or "none"
            lat = "off" if r["latency_ms"] is None else f"{r['latency_ms']:.0f} ms"
            lines.append(f"| {r['label']} | {fl} | {lat} | {r['mean_reobservations']:.1f} |")
        vic = {p: r["vicinity"] for p, r in rows.items() if (r.get("vicinity") or {}).get("rings")}
        if vic:
            keys = list(dict.fromkeys(k for v in vic.values() for k in v["rings"]))
            geo: dict[str, int] = {}
            for v in vic.values():
                for g, n in v.get("geometry", {}).items():
                    geo[g] = geo.get(g, 0) + n
            lines += ["", "Quality next to the hand, frames with the hand in the network's crop (rings around the "
                      "hand, " + ", ".join(f"{'pixel fallback' if g == 'px' else g} in {n} frames"
                                           for g, n in geo.items()) + "; the dilated, zeroed hand left out; max Q̂: "
                      "the protected map min–max normalised per image, raw: the smoothed quality; mean over frames; "
                      "the rows see different frames, so compare them loosely):", "",
                      "| Protection | frames | " + " | ".join(f"{k} max Q̂ | {k} mean Q̂ | {k} max raw" for k in keys)
                      + " |", "|---|---|" + "---|---|---|" * len(keys)]

            def f3(x: Any) -> str:
                return "n/a" if x is None else f"{x:.3f}"

            for p, v in vic.items():
                cells = []
                for k in keys:
                    g = v["rings"].get(k, {})
                    cells += [f3(g.get("max_mean")), f3(g.get("mean_mean")), f3(g.get("max_raw_mean"))]
                lines.append(f"| {rows[p]['label']} | {v['n_frames']} | " + " | ".join(cells) + " |")
        lines += ["", "Every trial (min gripper–hand: over every physics step of the trial; grasp–hand: the chosen "
                  "grasp's closest approach to the segmented hand):", "",
                  "| scene / trial | row | outcome | min gripper–hand | touched | min grasp–hand | "
                  "target switches | ended | sim / wall |", "|---|---|---|---|---|---|---|---|---|"]
        for t in sorted(self.trials, key=lambda t: (t.scene, t.trial, list(PROTECTION_ROWS).index(t.protection))):
            mhg = "n/a" if t.min_hand_gripper_m is None else f"{100 * t.min_hand_gripper_m:.1f} cm"
            mgh = "n/a" if t.min_grasp_hand_m is None else f"{100 * t.min_grasp_hand_m:.1f} cm"
            out = "success" if t.success else f"failure: {t.failure_reason}"
            touch = "yes (" + ", ".join(f"{x:.1f} s" for x in t.touch_times) + ")" if t.touched_hand else "no"
            lines.append(f"| {t.scene} / {t.trial} | `{t.protection}` | {out} | {mhg} | {touch} | {mgh} | "
                         f"{t.target_switches} | {t.run_reason} | {t.sim_time_s:.1f} s / {t.wall_s:.0f} s |")
        early = {p: r["decided_early"] for p, r in rows.items() if r["decided_early"]}
        if early:
            lines += ["", "Trials ended once decided (the hand gone for good and a stage already failed; their "
                      "final grasp was not run): " +
                      ", ".join(f"{rows[p]['label']} {n}" for p, n in early.items()) + "."]
        errs = [e for r in rows.values() for e in r["errors"]]
        if errs:
            lines += ["", "Trial errors:", *[f"* {e}" for e in errs]]
        return "\n".join(lines) + "\n"


def load_trials(path: Path) -> list[TrialResult]:
    """The trials of a ``trials.jsonl`` (DataError naming the file and line for a corrupt line)."""
    from maqp.errors import DataError

    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(TrialResult.from_json(json.loads(line)))
        except (json.JSONDecodeError, TypeError) as e:
            raise DataError(f"{path}:{n}: not a DRD trial record ({e})") from e
    return out


def run_drd(model: Any, patch: Any, cfg: DRDConfig, out: Path | None = None,
            progress: Callable[[TrialResult, int, int], None] | None = None,
            world_factory: Callable[..., Any] | None = None, resume: bool = False) -> DRDResult:
    """All trials of ``cfg`` (module docstring): trial 0 of every scene, then trial 1, ..., the protection rows of
    a trial together (a partial run covers every scene). With ``out``: ``trials.jsonl`` gets a line after every trial (a killed run keeps its trials; with
    ``resume`` the trials already there are kept and skipped), strips go to ``out/strips/``, and ``table.md`` /
    ``summary.json`` are written at the end.

    Raises:
        ConfigError: a patch row without a patch.
    """
    needs_patch = [p for p in cfg.protections if p in ("patch", "maqp")]
    if needs_patch and patch is None:
        raise ConfigError(f"the DRD rows {needs_patch} need a patch (--patch); or run --protections none")
    trials: list[TrialResult] = []
    total = len(cfg.scenes) * cfg.trials * len(cfg.protections)
    jl = None
    done: dict[tuple[str, int, str], TrialResult] = {}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        path = out / "trials.jsonl"
        if resume and path.is_file():
            done = {(t.scene, t.trial, t.protection): t for t in load_trials(path)}
        jl = path.open("a" if resume else "w")
    latency: dict[str, float | None] = {}
    if cfg.latency_ms == "auto":
        latency.update(measure_latency_ms(model, patch, cfg.protections, cfg))
        logger.info("DRD perception latency (ms) measured per row: %s", latency)
    elif isinstance(cfg.latency_ms, dict):
        latency = {p: float(cfg.latency_ms[p]) for p in cfg.protections}
    else:
        latency = {p: None if cfg.latency_ms is None else float(cfg.latency_ms) for p in cfg.protections}
    try:
        for k in range(cfg.trials):
            for scene in cfg.scenes:
                for p in cfg.protections:
                    if (scene, k, p) in done:
                        trials.append(done[(scene, k, p)])
                        continue
                    strip = None
                    if out is not None and (cfg.strips == "all" or (cfg.strips == "first" and k == 0)):
                        strip = out / "strips" / f"{scene}_t{k}_{p}.jpg"
                    tr = run_trial(model, patch, p, scene, k, cfg, strip_path=strip, world_factory=world_factory,
                                   latency_ms=latency[p])
                    trials.append(tr)
                    if jl is not None:
                        jl.write(json.dumps(tr.to_json(frames=cfg.keep_frames)) + "\n")
                        jl.flush()
                    if progress is not None:
                        progress(tr, len(trials), total)
    finally:
        if jl is not None:
            jl.close()
    res = DRDResult(cfg, trials, meta={"geometry": cfg.geometry, "latency_ms": latency})
    if out is not None:
        write_outputs(res, out)
    return res


def write_outputs(res: DRDResult, out: Path) -> None:
    """``table.md`` (Table 6 + the safety columns + the command) and ``summary.json`` (no frame logs)."""
    out.mkdir(parents=True, exist_ok=True)
    head = []
    cmd = res.meta.get("command")
    if cmd:
        head += [f"Command: `{cmd}`", ""]
    for k in ("weights", "weights_sha256", "patch", "patch_sha256", "geometry", "latency_ms", "wall_s", "note"):
        if k in res.meta:
            head.append(f"* {k}: {res.meta[k]}")
    (out / "table.md").write_text("\n".join(head) + ("\n\n" if head else "") + res.to_markdown())
    (out / "summary.json").write_text(json.dumps(res.to_json(frames=False), indent=1))
