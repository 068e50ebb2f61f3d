#!/usr/bin/env bash
# Issue 11 item 4: requests per taught episode and the demo-budget outcome of each
# teacher.query setting, with the expert through the ReAct loop (teacher.engine=react: the real
# request pipeline) and, for reference, the vectorised expert (no requests). One process at a
# time, in outputs/query_settings/<name>; rerun to skip the finished ones. Then
# `python experiments/query_settings_table.py` prints the table.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
SEED=${SEED:-0}
run() {  # name, overrides...
  local name=$1; shift
  local out=outputs/query_settings/${name}_seed$SEED
  [ -f "$out/eval.json" ] && return
  echo "$(date -u +%FT%TZ) $name"
  .venv/bin/python -m ldpd.run experiment=demo algo=ldpd seed=$SEED record.enabled=false \
    "$@" hydra.run.dir=$out > /dev/null 2>&1 || echo "failed: $name (log: $out/run.log)"
}
run vectorised teacher.engine=auto
run react_every teacher.engine=react teacher.query=every
run react_conflict teacher.engine=react teacher.query=conflict
run react_every_k5 teacher.engine=react teacher.query=every_k teacher.query_k=5
