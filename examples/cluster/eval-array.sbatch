#!/bin/bash
# `stageact eval` split over a Slurm job array: task K of N runs shard K/N and writes its JSON;
# merge them afterwards with `stageact eval merge`. An episode's outcome depends only on its seed
# and cell, so the merged tables are those of one unsharded run.
#
#   sbatch --array=0-9 eval-array.sbatch
#   stageact eval merge results/shard-*.json --out results/eval.json
#
#SBATCH --job-name=stageact-eval
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=02:00:00
#SBATCH --output=results/slurm-%A_%a.log
set -euo pipefail
mkdir -p results
N=${SLURM_ARRAY_TASK_COUNT:-10}
stageact eval \
  --models policy/models/stageact_door.onnx,policy/models/act_door.onnx,policy/models/act_history_door.onnx \
  --variant latched,no-latch,mixed --n 500 --seed 10000 \
  --jobs "${SLURM_CPUS_PER_TASK:-2}" \
  --shard "${SLURM_ARRAY_TASK_ID}/${N}" \
  --out "results/shard-${SLURM_ARRAY_TASK_ID}.json"
