#!/usr/bin/env bash
# GG-CNN2: optimiser (plain Adam instead of AMSGrad), 150 steps of batch 8, 1 thread.
set -u
while kill -0 $(cat runs/hdpos/explore4.pid) 2>/dev/null; do sleep 10; done
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
run() { name=$1; shift; /usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/gg_$name --epochs 3 --threads 1 --no-progress --final-positions 1 --json "$@" > runs/hdpos/gg_$name.json 2> runs/hdpos/gg_$name.log; }
run noams --steps-per-epoch 50 --no-amsgrad
