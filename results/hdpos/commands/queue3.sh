#!/usr/bin/env bash
# Session 2: the alpha_var 1 + depth [-1,1] setting at the full 400-step acceptance schedule (compare: the cpu reproduce
# GG-CNN2 patch, same settings with alpha_var 0.1: 57.1 % after PQGD). No per-epoch evaluation (does not change training).
set -u
cd "$(dirname "$0")/../../.."  # the repository root
export OMP_NUM_THREADS=1
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
name=gg_d11_a1_400
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/$name --epochs 8 --steps-per-epoch 50 --eval-every 0 --depth-range=-1,1 --alpha-var 1.0 --threads 1 \
  --no-progress --json > runs/hdpos/$name.json 2> runs/hdpos/$name.log
