#!/usr/bin/env bash
# Runs paper-budget runs one after another on one core, each in outputs/study/NAME: skips a run
# whose eval.json exists and resumes one cut short from its last checkpoint.
# Usage: experiments/queue.sh NAME "OVERRIDES" [NAME "OVERRIDES" ...]
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
mkdir -p outputs/study
while [ $# -ge 2 ]; do
  name=$1; overrides=$2; shift 2
  dir=outputs/study/$name
  if [ -f "$dir/eval.json" ]; then echo "skip $name (done)"; continue; fi
  resume=""
  if [ -f "$dir/checkpoints/last.pt" ]; then resume="resume=$dir/checkpoints/last.pt"; fi
  echo "$(date -u +%FT%TZ) start $name: $overrides $resume"
  start=$(date +%s)
  # shellcheck disable=SC2086
  .venv/bin/python -m ldpd.run $overrides train.progress=log hydra.run.dir="$dir" $resume \
    > "outputs/study/$name.log" 2>&1
  echo "$(date -u +%FT%TZ) end $name rc=$? wall=$(( $(date +%s) - start )) s"
done
