#!/usr/bin/env bash
# One short GPU session (for the `device` tool): fine-tune the shipped weights on CUDA for
# MINUTES (default 8) with the current recipe (inverse-depth planes, plane-unit loss, level
# norms, clutter + single-object synthetic scenes), then copy the checkpoints to $OUT.
#
# The training cache (1.1 GB) is too big to carry, so it is generated there first, on all of
# that machine's cores (about 3 minutes for 1,538 scenes on 16 cores), before training starts.
#
# Real projects (session 13's best real-data recipe, run s13ph: sparse points + photometric
# consistency on a quarter of the batches): the GPU machine has no ../shared, so their cache
# files are carried instead (29 MB; made here by `aacvp train --project ...` or
# `data.sparse_projects.sparse_project_to_cache`), e.g. with the device tool:
#   run  command="bash scripts/gpu_train.sh 8"
#        carry=["cache/synthetic/real/project_south_building.npz",
#               "cache/synthetic/real/project_sceaux.npz"]
# Every carried project_NAME.npz of REAL_PROJECTS (default: south_building sceaux) joins the
# run; with none of them there the run is synthetic only, as before.
set -euo pipefail
minutes=${1:-8}
clutter=${CLUTTER_SCENES:-1138}
objects=${OBJECT_SCENES:-400}
real=()
for name in ${REAL_PROJECTS:-south_building sceaux}; do
  # found by name in cache/synthetic/real/ (the project folder itself is not needed then)
  if [ -f "cache/synthetic/real/project_${name}.npz" ]; then real+=(--project "$name"); fi
done
if [ ${#real[@]} -gt 0 ]; then real+=(--real-share 0.25 --photometric 1.0); fi
python -m pip install -q -e . --no-deps
python - "$clutter" "$objects" <<'EOF'
import os, sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from aacvp_cli.training.train import fill_cache

clutter, objects = int(sys.argv[1]), int(sys.argv[2])
jobs = os.cpu_count() or 4
cache = Path("cache/synthetic")
work = [(range(k, clutter, jobs), "clutter") for k in range(jobs)]
work += [(range(k, objects, jobs), "object") for k in range(jobs)]
with ProcessPoolExecutor(jobs) as pool:
    list(pool.map(fill_cache, [cache] * len(work), [list(s) for s, _ in work],
                  [8] * len(work), [(160, 128)] * len(work), [f for _, f in work]))
print(f"cache: {len(list(cache.glob('*.npz')))} scenes")
EOF
aacvp -v train --device cuda --precision fp32 --out runs/gpu --cache cache/synthetic \
    --init aacvp_cli/weights/aacvp_synthetic.pt --iterations 20000 --lr 0.00025 \
    --batch-size 16 --levels 1 --views 3 --size 160x128 --scenes "$clutter" \
    --object-scenes "$objects" --val-every 250 --val-scenes 16 --checkpoint-minutes 2 \
    --max-minutes "$minutes" --keep-checkpoints "${real[@]}"
mkdir -p "${OUT:-out}"
cp runs/gpu/last.pt runs/gpu/best.pt runs/gpu/train_log.csv "${OUT:-out}/"
