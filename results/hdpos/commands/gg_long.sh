#!/usr/bin/env bash
# GG-CNN2 (real weights): 800 steps of batch 8 (8 epochs x 100), depth patch range [-1, 1], 1 thread.
set -u
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
name=gg_long_d11
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/$name --epochs 8 --steps-per-epoch 100 --eval-every 2 --depth-range=-1,1 --threads 1 --no-progress --json \
  > runs/hdpos/$name.json 2> runs/hdpos/$name.log
