#!/usr/bin/env bash
# One short GPU session (for the `device` tool): fine-tune the shipped weights on CUDA for
# MINUTES (default 8) with the current recipe (320 x 256 samples, so the coarse level is
# 160 x 128 as a 640 x 480 image's is at inference; inverse-depth planes, plane-unit loss,
# level norms, clutter + single-object synthetic scenes), then copy the checkpoints to $OUT.
#
# The training cache (2.8 GB at 320 x 256) is too big to carry, so it is generated there
# first on all of that machine's cores (600 clutter + 200 object scenes took 58 core-minutes
# on the 2-core EPYC here, so about 4 minutes on 16 cores). A call may not run past 10
# minutes, and the cache stays on a warm machine between calls, so make two calls:
#   run  command="bash scripts/gpu_train.sh 0"  timeout_s=420   # the cache only
#   run  command="bash scripts/gpu_train.sh 7"  timeout_s=560   # training, checkpoints to $OUT
# Missing scenes are generated again by either call, so a cut-off first call costs nothing.
#
# Environment: CLUTTER_SCENES (600), OBJECT_SCENES (200), SIZE (320x256), BATCH (8),
# LR (0.000125), DEVICE (cuda; cpu for a smoke test here), REAL_PROJECTS (south_building
# sceaux): every carried CACHE/real/project_NAME.npz of those joins the run with session
# 13's real-data recipe (sparse points + photometric consistency on a quarter of the
# batches; the GPU machine has no ../shared, so the projects' cache files are carried, made
# here by `aacvp train --project ...` or `data.sparse_projects.sparse_project_to_cache`).
set -euo pipefail
minutes=${1:-8}
clutter=${CLUTTER_SCENES:-600}
objects=${OBJECT_SCENES:-200}
size=${SIZE:-320x256}
cache="cache/synthetic${size%%x*}"
[ "$size" = "160x128" ] && cache="cache/synthetic"
real=()
for name in ${REAL_PROJECTS:-south_building sceaux}; do
  # found by name in CACHE/real/ (the project folder itself is not needed then)
  if [ -f "$cache/real/project_${name}.npz" ]; then real+=(--project "$name"); fi
done
if [ ${#real[@]} -gt 0 ]; then real+=(--real-share 0.25 --photometric 1.0); fi
python -m pip install -q -e . --no-deps
python - "$clutter" "$objects" "$size" "$cache" <<'EOF'
import os, sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from aacvp_cli.training.train import fill_cache

clutter, objects = int(sys.argv[1]), int(sys.argv[2])
width, height = map(int, sys.argv[3].split("x"))
cache = Path(sys.argv[4])
jobs = os.cpu_count() or 4
work = [(range(k, clutter, jobs), "clutter") for k in range(jobs)]
work += [(range(k, objects, jobs), "object") for k in range(jobs)]
with ProcessPoolExecutor(jobs) as pool:
    list(pool.map(fill_cache, [cache] * len(work), [list(s) for s, _ in work],
                  [8] * len(work), [(width, height)] * len(work), [f for _, f in work]))
print(f"cache {cache}: {len(list(cache.glob('*.npz')))} scenes")
EOF
if [ "$minutes" = "0" ]; then exit 0; fi
aacvp -v train --device "${DEVICE:-cuda}" --precision fp32 --out runs/gpu --cache "$cache" \
    --init aacvp_cli/weights/aacvp_synthetic.pt --iterations 20000 --lr "${LR:-0.000125}" \
    --batch-size "${BATCH:-8}" --levels 1 --views 3 --size "$size" --scenes "$clutter" \
    --object-scenes "$objects" --val-every 250 --val-scenes 8 --checkpoint-minutes 2 \
    --max-minutes "$minutes" --keep-checkpoints "${real[@]}"
mkdir -p "${OUT:-out}"
cp runs/gpu/last.pt runs/gpu/best.pt runs/gpu/train_log.csv runs/gpu/iter_*.pt "${OUT:-out}/" \
    2>/dev/null || cp runs/gpu/last.pt runs/gpu/train_log.csv "${OUT:-out}/"
