#!/usr/bin/env bash
# What a GPU machine does for tacimag, measured in one go (issue 12): the device
# profiles (bench imagination, bench policy and bench sim) at both presets, a short
# paper-preset training of each stage with its step time, and a tiny study with
# its rollouts on the machine's cores. Budget: at most 8 minutes on one H100 with
# 16 cores (not yet measured there: no GPU has been lent to this project so far).
#
#   scripts/gpu_check.sh              # on the GPU machine (see scripts/gpu_env.sh)
#   SIZE=tiny scripts/gpu_check.sh    # the smoke size, on any machine (tested on the CPU)
#
# Everything goes to $OUT (the device tool's return folder) or runs/gpu-check:
# profile-{quick,paper}.json (tacimag study --dry-run --profile), train-*.jsonl
# (the trainings' logs), study/ (the tiny study's summaries), summary.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/gpu_env.sh

SIZE=${SIZE:-full}
DEVICE=${DEVICE:-auto}
DEST=${OUT:-runs/gpu-check}
if [ "$SIZE" = tiny ]; then
  PRESETS="quick"; TRAIN_PRESET=quick; TRAIN_STEPS=4; EVERY=2; EPISODES=2; JOBS=2
else
  PRESETS="quick paper"; TRAIN_PRESET=paper; TRAIN_STEPS=60; EVERY=20; EPISODES=4; JOBS=8
fi
mkdir -p "$DEST"
work=$(mktemp -d)
tacimag() { "$PY" -m tacimag.cli "$@"; }
started=$(date +%s)
stamp() { echo "gpu_check: $1 at $(( $(date +%s) - started )) s"; }

for preset in $PRESETS; do
  tacimag bench profile --preset "$preset" --device "$DEVICE" --out "$DEST/profile-$preset.json"
  stamp "profile $preset"
done

# a short training of each stage at the paper preset, on a few demonstrations
tacimag collect --task pih --episodes "$EPISODES" --preset "$TRAIN_PRESET" --workers 4 \
  --out "$work/pih.zarr" >/dev/null
tacimag train-imagination --data "$work/pih.zarr" --modality tacff --preset "$TRAIN_PRESET" \
  --steps "$TRAIN_STEPS" --checkpoint-every "$EVERY" --device "$DEVICE" \
  --out "$work/imagination" >/dev/null
cp "$work/imagination/log.jsonl" "$DEST/train-imagination-$TRAIN_PRESET.jsonl"
stamp "stage 1 trained"
tacimag train-policy --data "$work/pih.zarr" --tactile ff_real --preset "$TRAIN_PRESET" \
  --steps "$TRAIN_STEPS" --checkpoint-every "$EVERY" --device "$DEVICE" \
  --out "$work/policy" >/dev/null
cp "$work/policy/log.jsonl" "$DEST/train-policy-$TRAIN_PRESET.jsonl"
stamp "stage 2 trained"

# a tiny study: training units on the GPU, rollouts on the cores
tacimag study --tasks pih --tactile vision,ff_real --seeds 0 --size tiny --jobs "$JOBS" \
  --videos 0 --out "$work/study" >/dev/null
tacimag report --study "$work/study" --save-summaries "$DEST/study" >/dev/null
stamp "tiny study done"

"$PY" - "$DEST" "$TRAIN_PRESET" <<'PYEOF' | tee "$DEST/summary.txt"
import json, sys
from pathlib import Path
dest, preset = Path(sys.argv[1]), sys.argv[2]
for path in sorted(dest.glob("profile-*.json")):
    p = json.loads(path.read_text())
    print(f"{path.name}: {p['device']}; sim {p['sim_steps_per_s']:.0f} steps/s; stage-1 step "
          + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in p["imagination_step_s"].items())
          + "; stage-2 step " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in p["policy_step_s"].items())
          + "; ff_imag query " + f"{1e3 * p['query_s']['ff_imag']:.1f} ms")
for stage in ("imagination", "policy"):
    lines = [json.loads(x) for x in (dest / f"train-{stage}-{preset}.jsonl").read_text().splitlines()]
    timed = [x for x in lines if "elapsed_s" in x and "step" in x]
    a, b = timed[0], timed[-1]
    rate = (b["step"] - a["step"]) / max(1e-9, b["elapsed_s"] - a["elapsed_s"])
    print(f"train-{stage} at the {preset} preset: {rate:.2f} steps/s over steps {a['step']}-{b['step']}")
PYEOF
rm -rf "$work"
stamp "finished"
