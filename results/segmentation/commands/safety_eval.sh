#!/usr/bin/env bash
# Cornell x real hands, the pipeline's default segmenter vs the ground-truth mask, paired (same seed = same
# composites, frame by frame). Hand photos: the held-out 'eval' half of the seeded split (the fused segmenter's
# options were chosen on the 'train' half). usage: safety_eval.sh PYTHON_ENV_BIN SEGMENTER OUT
set -euo pipefail
bin=$1; seg=$2; out=$3
mkdir -p "$out"
nice -n 5 "$bin/maqp" safety-eval --arch grconvnet --weights ../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors \
  --dataset cornell --root ../shared/data/cornell --hands ../shared/data/hands --hands-split eval \
  --split all --placements 3 --seed 1 --rows none,zero --segmenter "$seg" --no-vicinity \
  --threads 1 --examples 4 --json --out "$out" > "$out/summary.json" 2> "$out/log.txt"
