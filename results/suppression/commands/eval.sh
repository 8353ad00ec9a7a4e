#!/usr/bin/env bash
# usage: eval.sh NAME PATCH SEED NUM EXTRA...  (zoo GR-ConvNet, rows zero / maqp_patch / maqp_glmbs, paired)
name=$1; patch=$2; seed=$3; num=$4; shift 4
.venv/bin/maqp safety-eval --weights zoo:grconvnet_synth_rgbd_ch16 --patch "$patch" --dataset synthetic \
  --num "$num" --seed "$seed" --rows zero,maqp_patch,maqp_glmbs --no-hand-free --vicinity-geometry lateral \
  --threads 1 --examples 0 --json --out runs/exp15/eval_$name "$@" > runs/exp15/eval_$name.json 2> runs/exp15/eval_$name.log
echo "exit $?" >> runs/exp15/eval_$name.log
