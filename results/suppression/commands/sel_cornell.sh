#!/usr/bin/env bash
# selection on the Cornell TRAIN split x the TRAINING half of the hand photos: 63 scenes x 2 placements
for c in "$@"; do
  runs/exp15/eval_cornell.sh csel_$c runs/exp15/$c train 2 --hands-split train --rows zero,maqp_glmbs --no-hand-free --examples 0
done
