#!/usr/bin/env bash
# GG-CNN2 diagnostic: both patch ranges widened to [-1, 1] (RGB outside the paper's [0, 1]), 150 steps of batch 8.
set -u
while kill -0 $(cat runs/hdpos/explore5.pid) 2>/dev/null; do sleep 10; done
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
run() { name=$1; shift; /usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/gg_$name --epochs 3 --threads 1 --no-progress --final-positions 1 --json "$@" > runs/hdpos/gg_$name.json 2> runs/hdpos/gg_$name.log; }
run rgb11 --steps-per-epoch 50 --depth-range=-1,1 --rgb-range=-1,1
