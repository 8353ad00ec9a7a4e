"""The safety_eval.sh default-segmenter run again with the fused segmenter's temporal tracking off
(segmenter_options={'tracking': False}): the composites are independent scenes, so no prior or held mask may
carry over from one frame to the next. Same config as the CLI run otherwise, without the hand-free pass.
usage: python safety_eval_untracked.py OUT_DIR"""
import json
import sys
from pathlib import Path

import torch

from maqp.experiments.safety_eval import SafetyEvalConfig, run_safety_eval
from maqp.weights import load_model

torch.set_num_threads(1)
out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
model = load_model("../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors", arch="grconvnet")
cfg = SafetyEvalConfig(dataset="cornell", root="../shared/data/cornell", hands="../shared/data/hands",
                       hands_split="eval", split="all", placements=3, seed=1, rows=("none", "zero"),
                       segmenter="default", segmenter_options={"tracking": False}, vicinity=False, hand_free=False,
                       examples=0)
res = run_safety_eval(model, {}, cfg)
(out / "results.json").write_text(json.dumps(res.to_json(frames=True), separators=(",", ":")) + "\n")
(out / "results.md").write_text(res.to_markdown())
