#!/usr/bin/env bash
# GG-CNN2: depth range, lr, modality (150 steps of batch 8, 1 thread).
set -u
while kill -0 $(cat runs/hdpos/explore2.pid) 2>/dev/null; do sleep 10; done
W=../shared/weights/ggcnn2tc_cornell_rgbd.safetensors
D=../shared/data/cornell
run() { name=$1; shift; /usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch ggcnn2tc --weights $W --dataset cornell --root $D \
  --out runs/hdpos/gg_$name --epochs 3 --steps-per-epoch 50 --threads 1 --no-progress --final-positions 1 --json "$@" > runs/hdpos/gg_$name.json 2> runs/hdpos/gg_$name.log; }
run d02 --depth-range 0,0.2
run lr01 --lr 0.1
run rgb --modalities rgb
run depth --modalities depth
