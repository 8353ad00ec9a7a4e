#!/usr/bin/env bash
# Session 8: a replication of the selected patch c2 on fresh placements (--seed 2) of the 7 TEST images x the
# held-out photos (210 new frames), declared before it ran; reported as measured and not pooled with seed 1.
set -u
bash results/suppression/commands/eval_cornell.sh ctest2_c2 runs/exp15/c2_hands_vic5_b24 test 30 --hands-split eval \
  --seed 2 --rows none,zero,maqp_glmbs --no-hand-free --examples 0
