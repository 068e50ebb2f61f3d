#!/usr/bin/env bash
# Issue 13: the drivers with the lineage's HVs (env.speed_limit=30, the default since the fourth
# session; the expert runs of the third session said +env.overrides.speed_limit=30, the same env),
# 30 evaluation seeds per cell. VARIANT=default|fast (the expert, default or faster settings
# chosen on seeds 1001..1581) or dilu (the DiLu-style driver with the expert model).
# END=lineage (default since the seventh session: CAVs drive on past the road's end to step 100,
# env.remove_exited=false, dirs *_lineage_end_*) or leave (vehicles leave at x 520, the runs
# before it: env.remove_exited=true, dirs *_lineage_hv_*).
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True OMP_NUM_THREADS=1 WANDB_MODE=disabled
driver=expert extra=""
case ${VARIANT:-default} in
  default) name=expert_lineage_hv ;;
  fast) name=expert_fast_lineage_hv; extra="teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6" ;;
  dilu) name=dilu_lineage_hv; driver=dilu ;;
  *) echo "VARIANT=${VARIANT}: allowed default, fast, dilu" >&2; exit 2 ;;
esac
case ${END:-lineage} in
  lineage) name=${name%_hv}_end; extra="$extra env.remove_exited=false" ;;
  leave) extra="$extra env.remove_exited=true" ;;
  *) echo "END=${END}: allowed lineage, leave" >&2; exit 2 ;;
esac
for s in 1 2; do for d in easy medium hard; do
  out=results/drivers/${name}_s${s}_${d}
  [ -f "$out/eval.json" ] && continue
  cmd=".venv/bin/python -m ldpd.evaluate driver=$driver scenario=$s density=$d record.enabled=false env.speed_limit=30 $extra hydra.run.dir=$out"
  echo "$(date -u +%FT%TZ) $cmd"
  # shellcheck disable=SC2086
  $cmd > /dev/null 2>&1 || echo "failed: $name s$s $d"
  rm -f "$out/.hydra/hydra.yaml"
  echo "$cmd" > "$out/command.txt"
done; done
