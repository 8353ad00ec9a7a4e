#!/usr/bin/env bash
# GG-CNN2: loss variants aimed at the peaky quality map (150 steps of batch 8, 1 thread).
set -u
while kill -0 $(cat runs/hdpos/explore1.pid) 2>/dev/null; do sleep 10; done
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
run() { name=$1; shift; /usr/bin/time -f "%e s wall" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/gg_$name --epochs 3 --steps-per-epoch 50 --threads 1 --no-progress --final-positions 1 --json "$@" > runs/hdpos/gg_$name.json 2> runs/hdpos/gg_$name.log; }
run alpha1 --alpha-var 1.0
run soft1 --soft-weight 1.0
run alpha3 --alpha-var 3.0
