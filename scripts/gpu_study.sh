#!/usr/bin/env bash
# The quick study on one GPU machine (one H100, 16 cores), in one go, leaving
# its summaries in one folder to commit:
#
#   scripts/gpu_study.sh                 # sorting + sorting_blind, vision/ff_real/ff_imag
#   SIZE=tiny scripts/gpu_study.sh       # the smoke size (tested on the CPU)
#
# Training units take the GPU (--device auto, the default; rollout workers are CPU
# processes); JOBS units run side by side and share the 16 cores. On the lent
# machine tacimag runs on the image's CUDA torch with the wheels of
# scripts/gpu_wheels.sh (scripts/gpu_env.sh). Budget: at most 8 minutes on the
# H100 for SIZE=quick (not yet measured there: no GPU has been lent to this
# project's sessions so far).
# Output: runs/gpu-study-$SIZE (everything) and results/gpu-study-$SIZE, or
# $OUT/gpu-study-$SIZE on the lent machine (summaries only:
# study.json, eval.json, metrics.json, configs and training logs; no weights).
set -euo pipefail
cd "$(dirname "$0")/.."

SIZE=${SIZE:-quick}
TASKS=${TASKS:-sorting,sorting_blind}
TACTILE=${TACTILE:-vision,ff_real,ff_imag}
SEEDS=${SEEDS:-0}
JOBS=${JOBS:-8}
STUDY=${STUDY:-runs/gpu-study-$SIZE}
# on the lent machine $OUT is the folder the device tool brings back: the summaries go there
RESULTS=${RESULTS:-${OUT:-results}/gpu-study-$SIZE}

source scripts/gpu_env.sh
started=$(date +%s)
"$PY" -m tacimag.cli study --tasks "$TASKS" --tactile "$TACTILE" --seeds "$SEEDS" \
    --size "$SIZE" --jobs "$JOBS" --out "$STUDY" --videos 0
"$PY" -m tacimag.cli report --study "$STUDY" --save-summaries "$RESULTS"
echo "gpu_study: $SIZE study finished in $(( $(date +%s) - started )) s; summaries in $RESULTS"
