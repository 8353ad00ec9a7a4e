#!/usr/bin/env bash
# Session-2 queue, part 2 (after queue1): GG-CNN2-tc with a 10x variance weight (alpha_var 1, which penalises the peaky
# in-patch quality the diagnostics found) on top of the best 150-step setting (depth range [-1,1], gg_drange11: 42.6 %).
# Same 150-step schedule as explore1.sh so it compares with gg_drange11. (A 400-step version and resuming gg_long_d11
# to 800 steps were planned but dropped for lack of CPU time.)
set -u
cd "$(dirname "$0")/../../.."  # the repository root
export OMP_NUM_THREADS=1
# (started after queue1 had finished)
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
name=gg_d11_a1
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/$name --epochs 3 --steps-per-epoch 50 --depth-range=-1,1 --alpha-var 1.0 --threads 1 \
  --no-progress --json > runs/hdpos/$name.json 2> runs/hdpos/$name.log
echo done > runs/hdpos/queue2.done
