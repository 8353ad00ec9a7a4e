#!/usr/bin/env bash
# GR-ConvNet (real weights), Table 3 series: 400 steps of batch 8 each (8 epochs x 50), 1 thread.
set -u
W=../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors
D=../shared/data/cornell
run() { name=$1; shift; /usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch grconvnet --weights $W --dataset cornell --root $D \
  --out runs/hdpos/$name --epochs 8 --steps-per-epoch 50 --eval-every 2 --threads 1 --no-progress --json "$@" > runs/hdpos/$name.json 2> runs/hdpos/$name.log; }
run gr_rgbd_hdpos
run gr_rgbd_uniform --init uniform
run gr_rgb --modalities rgb
run gr_depth --modalities depth
