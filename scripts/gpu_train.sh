#!/usr/bin/env bash
# One short GPU session of the shipped-weights run (for the `device` tool): continue runs/v6
# (the recipe of session 6: inverse-depth planes, plane-unit loss, level norms) on CUDA for
# MINUTES (default 8), then copy the checkpoints to $OUT.
# Carry runs/v6 and cache/synthetic with the working tree so the run resumes.
set -euo pipefail
minutes=${1:-8}
python -m pip install -q -e . --no-deps
aacvp -v train --device cuda --precision fp32 --out runs/v6 --cache cache/synthetic \
    --iterations 20000 --batch-size 16 --levels 1 --views 3 --size 160x128 --scenes 1138 \
    --val-every 250 --val-scenes 16 --checkpoint-minutes 2 --resume --max-minutes "$minutes" \
    --keep-checkpoints
mkdir -p "${OUT:-out}"
cp runs/v6/last.pt runs/v6/best.pt runs/v6/train_log.csv "${OUT:-out}/"
