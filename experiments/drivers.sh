#!/usr/bin/env bash
# (env.speed_limit=20: made before the lineage's HVs became the default, in highway-env's env)
# Table I / III rows that need no API key: the offline expert (driver=expert, the teacher) and
# the DiLu-style driver with the expert model (driver=dilu), 30 evaluation seeds per cell.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True OMP_NUM_THREADS=1 WANDB_MODE=disabled
for driver in expert dilu; do for s in 1 2; do for d in easy medium hard; do
  out=results/drivers/${driver}_s${s}_${d}
  [ -f "$out/eval.json" ] && continue
  echo "$(date -u +%FT%TZ) $driver s$s $d"
  .venv/bin/python -m ldpd.evaluate driver=$driver scenario=$s density=$d record.enabled=false env.speed_limit=20 \
    hydra.run.dir=$out > /dev/null 2>&1 || echo "failed: $driver s$s $d"
  rm -rf "$out/.hydra/hydra.yaml"
done; done; done
