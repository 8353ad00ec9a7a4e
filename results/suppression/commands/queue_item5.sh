#!/usr/bin/env bash
# Session 8: the rest of the item-5 / item-3 sweep on the selection frames (Cornell TRAIN split x training photos,
# 126 frames, patch c2), each paired against eval_csel_c2_hands_vic5_b24. Run from the repository root.
set -u
S=results/suppression/commands/sweep_item5.sh
bash $S glmbs3 --glmbs-iterations 3
bash $S glmbs10 --glmbs-iterations 10
bash $S reveal2 --reveal-dilate 2
bash $S nopost --no-post-zero
bash $S thr005 --threshold 0.05
bash $S thr02 --threshold 0.2
