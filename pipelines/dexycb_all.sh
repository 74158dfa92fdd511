#!/usr/bin/env bash
# Convert every DexYCB preset (S0-S3 and DexYCB⁻) of a real tree, then verify each output.
#
#   bash pipelines/dexycb_all.sh DEXYCB_DIR OUT_DIR [WORKERS]
#
# As a job array (SLURM, or any scheduler that sets an index): each task converts shard set
# K of N of every preset into the same directories; rerun the script once with N=1 afterwards
# (or let the last task do it) to write the index and manifest and to verify.
#   HODATA_PART=K HODATA_PARTS=N bash pipelines/dexycb_all.sh DEXYCB_DIR OUT_DIR
set -euo pipefail
root=${1:?usage: dexycb_all.sh DEXYCB_DIR OUT_DIR [WORKERS]}
out=${2:?usage: dexycb_all.sh DEXYCB_DIR OUT_DIR [WORKERS]}
workers=${3:-$(nproc)}
part=${HODATA_PART:-${SLURM_ARRAY_TASK_ID:-0}}
parts=${HODATA_PARTS:-${SLURM_ARRAY_TASK_COUNT:-1}}
presets=$(hodata presets --dataset dexycb --names)
for p in $presets; do
  hodata convert --dataset dexycb --root "$root" --split "$p" --out "$out/dexycb-$p" \
    --workers "$workers" --partition "$part/$parts"
  if [ "$parts" = 1 ]; then hodata verify "$out/dexycb-$p"; fi
done
