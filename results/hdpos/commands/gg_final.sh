#!/usr/bin/env bash
# GG-CNN2 (real weights), best recipe found at 150 steps: batch 4 + depth range [-1, 1]; 1600 steps (16 x 100), 1 thread.
set -u
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
name=gg_final_b4_d11
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/$name --epochs 16 --steps-per-epoch 100 --batch-size 4 --eval-every 4 --depth-range=-1,1 --threads 1 \
  --no-progress --json > runs/hdpos/$name.json 2> runs/hdpos/$name.log
