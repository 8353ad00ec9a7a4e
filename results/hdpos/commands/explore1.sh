#!/usr/bin/env bash
# GG-CNN2 quick variants: 150 steps of batch 8, 1 thread, per-epoch Q-ACC (8 scales x 1 position), final 8x4.
set -u
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
run() { name=$1; shift; /usr/bin/time -f "%e s wall" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/gg_$name --epochs 3 --steps-per-epoch 50 --threads 1 --no-progress --json "$@" > runs/hdpos/gg_$name.json 2> runs/hdpos/gg_$name.log; }
run base
run drange11 --depth-range=-1,1
run lr003 --lr 0.003
run code --loss qfaap-code
