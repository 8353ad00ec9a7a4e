#!/usr/bin/env bash
# item 5 deployment choices, on the Cornell TRAIN split x training photos (126 frames), patch c2, paired zero vs maqp_glmbs
name=$1; shift
runs/exp15/eval_cornell.sh csel5_$name runs/exp15/c2_hands_vic5_b24 train 2 --hands-split train --rows zero,maqp_glmbs --no-hand-free --examples 0 "$@"
