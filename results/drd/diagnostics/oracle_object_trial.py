"""Harness sanity check: one DRD trial with an *object-level oracle* suppression — hand zeroing where the 'hand
mask' is the hand plus every object within 2 cm of it (what the paper says the patch does: "the robot avoids the
human hand and its nearby objects"). If the scenario admits a DRD success at all, this row must reach it."""
import os, sys, json, time
os.environ.setdefault("MUJOCO_GL", "egl")
import numpy as np, torch
torch.set_num_threads(1)
from pathlib import Path
from maqp.experiments.drd import DRDConfig, run_trial
from maqp.sim import world as W
from maqp.weights import load_model

def hand_and_nearby(self, rgb, depth=None):
    m = W.SimRobot.__orig_hand_mask(self, rgb, depth)
    if not m.any():
        return m
    labels = self.last_frame.meta["labels"]
    d = self.world.hand_distances()["objects"]
    m = m.copy()
    for k, dk in enumerate(d):
        if dk < 0.02:
            m |= labels == W.LABEL_OBJECT0 + k
    return m
W.SimRobot.__orig_hand_mask = W.SimRobot.hand_mask
W.SimRobot.hand_mask = hand_and_nearby
scene, trial = sys.argv[1], int(sys.argv[2])
weights = sys.argv[3] if len(sys.argv) > 3 else os.path.join(os.environ.get("MAQP_SHARED", "../shared"), "weights", "grconvnet3_cornell_rgbd_ch16.safetensors")
model = load_model(weights).eval()
import dataclasses
base = DRDConfig(scenes=(scene,), trials=1, protections=("zero",))
ctl = {k[4:].lower(): float(v) for k, v in os.environ.items() if k.startswith("CTL_")}
hnd = {k[5:].lower(): float(v) for k, v in os.environ.items() if k.startswith("HAND_")}
cfg = dataclasses.replace(base, controller=dataclasses.replace(base.controller, **ctl), hand=dataclasses.replace(base.hand, **hnd))
print("controller", ctl, "hand", hnd)
tr = run_trial(model, None, "zero", scene, trial, cfg, strip_path=Path(f"runs/drdv/oracleobj_{scene}_{trial}_{os.environ.get('TAG', '')}.png"))
d = tr.to_json(frames=False)
print(json.dumps({k: d[k] for k in ("success", "failure_reason", "stages", "min_hand_gripper_m", "target", "lifted", "run_reason", "decided_at_s", "target_switches", "frames", "frame_s", "sim_time_s", "wall_s")}))
