#!/usr/bin/env bash
# Copy the runs of this study from runs/exp15 into results/suppression (run from the repository root), with the
# machine's absolute prefixes made relative. Patch tensors are not copied (each is re-made by its command).
set -eu
src=runs/exp15; dst=results/suppression
rel() { sed -e "s#$(pwd)/##g" -e "s#$(cd .. && pwd)/shared#../shared#g" "$1" > "$2"; }
for d in "$src"/eval_*/; do
  n=$(basename "$d"); mkdir -p "$dst/$n"
  for f in results.md results.json; do [ -f "$d/$f" ] && rel "$d/$f" "$dst/$n/$f"; done
done
for d in "$src"/*/; do
  n=$(basename "$d"); case "$n" in eval_*) continue;; esac
  [ -f "$d/patch.json" ] || continue
  mkdir -p "$dst/patches/$n"; rel "$d/patch.json" "$dst/patches/$n/patch.json"
  [ -f "$d/log.csv" ] && cp "$d/log.csv" "$dst/patches/$n/log.csv"
done
cp "$src"/*.sh "$dst/commands/" 2>/dev/null || { mkdir -p "$dst/commands"; cp "$src"/*.sh "$dst/commands/"; }
