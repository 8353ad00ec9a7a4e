"""Diagnostic: replay one DRD trial (protection P drives the robot) and, on frames with the hand in view, run every
protection on the same frame; print per-protection: chosen object, max quality per object / on the hand's
neighbourhood (<5 cm in 3-D of the hand), and per-stage timings."""
import os, sys, time, math, json
os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np, torch
torch.set_num_threads(1)
from maqp.experiments.drd import DRDConfig, _Tracker, trial_seed
from maqp.robot.controller import ClosedLoopController
from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline
from maqp.safety.segmentation import create_segmenter
from maqp.sim.scenes import scene_layout
from maqp.sim.world import DRDWorld, SimConfig, SimRobot, LABEL_OBJECT0, LABEL_HAND
from maqp.weights import load_model
from maqp.patch import load_patch

scene, trial, drive = sys.argv[1], int(sys.argv[2]), sys.argv[3]
weights = sys.argv[4] if len(sys.argv) > 4 else os.path.join(os.environ.get("MAQP_SHARED", "../shared"), "weights", "grconvnet3_cornell_rgbd_ch16.safetensors")
patchdir = sys.argv[5] if len(sys.argv) > 5 else "runs/hdpos/gr_rgbd_hdpos"
crop = os.environ.get("CROP", "center")
tmax = float(os.environ.get("TMAX", "12"))
model = load_model(weights).eval(); patch = load_patch(patchdir)
cfg = DRDConfig(scenes=(scene,), trials=1)
seed = trial_seed(cfg.seed, scene, trial)
rng = np.random.default_rng(np.random.SeedSequence([seed, 17])); script = cfg.hand.jittered(rng)
world = DRDWorld(scene_layout(scene), seed, SimConfig()); robot = SimRobot(world)
seg = create_segmenter("mask", fn=robot.hand_mask)
pipes = {p: SafeGraspPipeline(model, segmenter=seg, patch=patch if p in ("patch", "maqp") else None,
                              config=SafeGraspConfig(protection=p, clean_reference=False, crop=crop)) for p in ("none", "zero", "patch", "maqp")}
stats = []
def detect(frame):
    res = {}
    for p in (["none", "zero", "patch", "maqp"] if world.hand_visible() else [drive]):
        t0 = time.perf_counter(); r = pipes[p](frame.rgb, frame.depth, frame.intrinsics); res[p] = (r, time.perf_counter() - t0)
    if world.hand_visible():
        labels = frame.meta["labels"]; row = {"t": round(world.time, 2), "phase": world.hand_phase()}
        for p, (r, dt) in res.items():
            g = r.grasp if r.ok else None
            lab = int(labels[g.row, g.col]) if g is not None else None
            q = r.q_protected; geo = r.geometry
            if q is None: row[p] = {"status": r.status}; continue
            L = labels[geo.top:geo.top + geo.side, geo.left:geo.left + geo.side]
            per = {int(l) - LABEL_OBJECT0: round(float(q[L == l].max()), 3) for l in np.unique(L) if l >= LABEL_OBJECT0}
            row[p] = {"obj": None if lab is None else lab - LABEL_OBJECT0, "q": None if g is None else round(float(g.quality), 3),
                      "per_obj_max": per, "hand_px_crop": int((L == LABEL_HAND).sum()), "dt": round(dt, 3),
                      "timings": {k: round(v, 3) for k, v in r.timings.items()}}
        stats.append(row); print(json.dumps(row), flush=True)
    return res[drive][0]
ctrl = ClosedLoopController(robot, detect, cfg.controller)
tracker = _Tracker(world, cfg, keep_images=False)
world.attach_hand(script, tracker.hand_target, tracker.ready, tracker.turned_away)
t0 = time.perf_counter()
ctrl.run(tmax, on_step=tracker)
print("wall", time.perf_counter() - t0, "frames", len(tracker.frames), "plans", {k: v.to_dict() for k, v in world.hand_plans.items()})
