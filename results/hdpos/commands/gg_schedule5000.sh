#!/usr/bin/env bash
# Issue 15: Q-ACC against steps for GG-CNN2-tc (real weights) up to 5,000 steps, train-set augmentation on.
# Recipe of the best 400-step run (gg_d11_a1_400: depth range [-1, 1], alpha_var 1.0), 20 epochs x 250 steps of
# batch 8, lr 0.03 x0.1 at 60/80 %, Q-ACC on the 7 test images every 500 steps (56 placements), final 224. 1 thread.
set -u
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
name=gg_sched5000_d11_a1_aug
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/$name --epochs 20 --steps-per-epoch 250 --eval-every 2 --depth-range=-1,1 --alpha-var 1.0 --augment \
  --threads 1 --no-progress --no-tensorboard --json > runs/hdpos/$name.json 2> runs/hdpos/$name.log
