#!/usr/bin/env bash
# usage: eval_cornell.sh NAME PATCH SPLIT PLACEMENTS EXTRA...  (real GR-ConvNet, Cornell x real hands, paired rows)
name=$1; patch=$2; split=$3; pl=$4; shift 4
.venv/bin/maqp safety-eval --arch grconvnet --weights ../shared/weights/grconvnet3_cornell_rgbd_ch16.safetensors \
  --patch "$patch" --dataset cornell --root ../shared/data/cornell --hands ../shared/data/hands --split "$split" \
  --placements "$pl" --seed 1 --rows none,zero,maqp_patch,maqp_glmbs --vicinity-geometry lateral \
  --threads 1 --examples 4 --json --out runs/exp15/eval_$name "$@" > runs/exp15/eval_$name.json 2> runs/exp15/eval_$name.log
echo "exit $?" >> runs/exp15/eval_$name.log
