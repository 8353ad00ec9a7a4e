#!/usr/bin/env bash
# usage: train_cornell.sh NAME EXTRA...  (real GR-ConvNet, Cornell train split, 400 steps of batch 8 as results/hdpos)
name=$1; shift
.venv/bin/maqp patch train --arch grconvnet --weights ../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors \
  --dataset cornell --root ../shared/data/cornell --out runs/exp15/$name --epochs 8 --steps-per-epoch 50 \
  --eval-every 0 --final-positions 0 --threads 1 --no-progress --no-tensorboard "$@" > runs/exp15/$name.log 2>&1
echo "exit $?" >> runs/exp15/$name.log
