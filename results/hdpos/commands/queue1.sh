#!/usr/bin/env bash
# Session-2 queue (one job at a time, 1 thread): diagnostics, GR-ConvNet depth-only patch, then the cpu reproduce record.
set -u
cd "$(dirname "$0")/../../.."  # the repository root
export OMP_NUM_THREADS=1
W=../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors
D=../shared/data/cornell
/usr/bin/time -f "%e s wall %U s user" .venv/bin/python results/hdpos/diagnose.py --out results/hdpos/diagnostics.json \
  --ub-steps 120 --ub-scales 0.3,0.6,0.9 > runs/hdpos/diagnose.out 2>&1
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch train --arch grconvnet --weights $W --dataset cornell --root $D \
  --out runs/hdpos/gr_depth --epochs 8 --steps-per-epoch 50 --eval-every 2 --threads 1 --no-progress --json --modalities depth \
  > runs/hdpos/gr_depth.json 2> runs/hdpos/gr_depth.log
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp reproduce --budget cpu --tables 1,2,3,4,5 --weights-dir ../shared/weights \
  --networks grconvnet,ggcnn2 --dataset cornell --root ../shared/data/cornell --out results/reproduce/cpu --work runs/reproduce/cpu \
  --device cpu --seed 0 --threads 1 --resume > runs/reproduce/cpu_session2.out 2>&1
echo done > runs/hdpos/queue1.done
