#!/usr/bin/env bash
# The quick study on one GPU machine (one H100, 16 cores), in one go, leaving
# its summaries in one folder to commit:
#
#   scripts/gpu_study.sh                 # sorting + sorting_blind, vision/ff_real/ff_imag
#   SIZE=tiny scripts/gpu_study.sh       # the smoke size (tested on the CPU)
#
# Training units find the GPU through accelerate when torch has CUDA (rollout
# workers are CPU processes); JOBS units run side by side and share the 16
# cores. Note: scripts/setup.sh pins the CPU torch wheel (constraints.txt), and
# the lent machine has no network to fetch a CUDA one; with the CPU wheel the
# GPU idles and the gain is the 16 cores (8 units at once instead of 2). Budget: at most 8 minutes on the H100 for SIZE=quick (not yet
# measured there: no GPU has been lent to this project's sessions so far).
# Output: runs/gpu-study (everything) and results/gpu-study-$SIZE (summaries only:
# study.json, eval.json, metrics.json, configs and training logs; no weights).
set -euo pipefail
cd "$(dirname "$0")/.."

SIZE=${SIZE:-quick}
TASKS=${TASKS:-sorting,sorting_blind}
TACTILE=${TACTILE:-vision,ff_real,ff_imag}
SEEDS=${SEEDS:-0}
JOBS=${JOBS:-8}
OUT=${OUT:-runs/gpu-study-$SIZE}
RESULTS=${RESULTS:-results/gpu-study-$SIZE}

scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/python - <<'EOF'
import os, torch
print(f"device: {torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'cpu'}; "
      f"cores: {os.cpu_count()}")
EOF
started=$(date +%s)
.venv/bin/tacimag study --tasks "$TASKS" --tactile "$TACTILE" --seeds "$SEEDS" \
    --size "$SIZE" --jobs "$JOBS" --out "$OUT"
.venv/bin/tacimag report --study "$OUT" --save-summaries "$RESULTS"
echo "gpu_study: $SIZE study finished in $(( $(date +%s) - started )) s; summaries in $RESULTS"
