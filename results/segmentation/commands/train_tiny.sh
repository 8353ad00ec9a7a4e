#!/usr/bin/env bash
# The small trainable segmenter: 48 synthetic scenes + the 'train' half of the seeded photo split (the 'eval'
# half stays held out for the comparison with the fused segmenter).
set -euo pipefail
OMP_NUM_THREADS=1 nice -n 5 .venv/bin/maqp segmenter train --out runs/seg17/tiny_unet --synthetic 48 \
  --folder ../shared/data/hands --folder-split train --folder-repeat 4 --epochs 12 --threads 1 --json \
  > runs/seg17/tiny_unet.json 2> runs/seg17/tiny_unet.log
