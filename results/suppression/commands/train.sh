#!/usr/bin/env bash
# usage: train.sh NAME EXTRA...   (zoo GR-ConvNet, the bundled patch's schedule and data: 400 steps, seed-7 scenes)
name=$1; shift
.venv/bin/maqp patch train --weights zoo:grconvnet_synth_rgbd_ch16 --dataset synthetic --data-opt num_scenes=200 \
  --data-opt seed=7 --data-opt hands=none --data-opt cache_size=0 --out runs/exp15/$name \
  --epochs 8 --steps-per-epoch 50 --batch-size 8 --seed 0 --threads 1 --eval-every 0 --final-positions 0 \
  --no-tensorboard --no-progress "$@" > runs/exp15/$name.log 2>&1
echo "exit $?" >> runs/exp15/$name.log
