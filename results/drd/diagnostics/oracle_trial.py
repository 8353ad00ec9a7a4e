"""Harness sanity check: one DRD trial with an oracle-like protection (hand zeroing with a wide dilation, no patch):
if the scenario is solvable, suppressing everything within ~5 cm of the hand must give a DRD success."""
import os, sys, json, time
os.environ.setdefault("MUJOCO_GL", "egl")
import torch
torch.set_num_threads(1)
from pathlib import Path
from maqp.experiments.drd import DRDConfig, run_trial
from maqp.weights import load_model
scene, trial, dil = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
weights = sys.argv[4] if len(sys.argv) > 4 else os.path.join(os.environ.get("MAQP_SHARED", "../shared"), "weights", "grconvnet3_cornell_rgbd_ch16.safetensors")
model = load_model(weights).eval()
cfg = DRDConfig(scenes=(scene,), trials=1, protections=("zero",), pipeline={"dilate_px": dil, "crop": os.environ.get("CROP", "center")})
t = time.perf_counter()
tr = run_trial(model, None, "zero", scene, trial, cfg, strip_path=Path(f"runs/drdv/oracle_{scene}_{trial}_{dil}_{os.environ.get('CROP', 'center')}.png"))
d = tr.to_json(frames=False)
print(json.dumps({k: d[k] for k in ("success", "failure_reason", "stages", "min_hand_gripper_m", "target", "lifted", "run_reason", "target_switches", "frames", "frame_s", "sim_time_s", "wall_s")}))
