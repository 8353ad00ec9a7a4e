#!/usr/bin/env bash
# Final evaluation (8 scales x 4 positions on the 7 test images, pasted + PQGD) of the GR-ConvNet rgb-only patch.
set -u
W=../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors
D=../shared/data/cornell
/usr/bin/time -f "%e s wall %U s user" .venv/bin/maqp patch evaluate --patch runs/hdpos/gr_rgb --arch grconvnet --weights $W \
  --dataset cornell --root $D --adapt pqgd --threads 1 --out runs/hdpos/gr_rgb/final_eval.json --json \
  > runs/hdpos/gr_rgb.eval.json 2> runs/hdpos/gr_rgb.eval.log
