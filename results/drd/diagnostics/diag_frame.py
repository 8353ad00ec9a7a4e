"""Diagnostic: save the wrist frames of one DRD trial at hold1 (protection 'none' drives) to an npz, then compare the
raw quality map (before zeroing) of the clean / patched / GLMBS-adapted input on the hand, next to the hand, on the
target object and elsewhere."""
import os, sys, json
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
scene, trial, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
weights = sys.argv[4] if len(sys.argv) > 4 else os.path.join(os.environ.get("MAQP_SHARED", "../shared"), "weights", "grconvnet3_cornell_rgbd_ch16.safetensors")
model = load_model(weights).eval()
cfg = DRDConfig(scenes=(scene,), trials=1)
seed = trial_seed(cfg.seed, scene, trial)
rng = np.random.default_rng(np.random.SeedSequence([seed, 17])); script = cfg.hand.jittered(rng)
world = DRDWorld(scene_layout(scene), seed, SimConfig()); robot = SimRobot(world)
seg = create_segmenter("mask", fn=robot.hand_mask)
pipe = SafeGraspPipeline(model, segmenter=seg, config=SafeGraspConfig(protection="none", clean_reference=False))
saved = {}
def detect(frame):
    ph = world.hand_phase()
    if ph.startswith("hold") and ph not in saved:
        saved[ph] = dict(rgb=frame.rgb, depth=frame.depth, labels=frame.meta["labels"], t=world.time)
    return pipe(frame.rgb, frame.depth, frame.intrinsics)
ctrl = ClosedLoopController(robot, detect, cfg.controller)
tr = _Tracker(world, cfg, keep_images=False)
world.attach_hand(script, tr.hand_target, tr.ready, tr.turned_away)
ctrl.run(float(os.environ.get("TMAX", "4")), on_step=tr)
np.savez_compressed(out, **{f"{k}_{n}": v for k, d in saved.items() for n, v in d.items()},
                    fx=world.intrinsics.fx, target=world.hand_plans[1].target)
print("saved", list(saved), "target", world.hand_plans[1].target)
