#!/usr/bin/env bash
# Collects a finished arm of experiments/ablation_s1_hard.sh into results/ablation_s1_hard/:
# each run as ldpd_<KEY with _ for .>_<value>_seed<S> (an arm whose
# runs do not set KEY, e.g. the execute arm with the default teaching.execute=teacher, is
# named by DEFAULT), through experiments/collect.sh.
# Usage: CODE_COMMIT=abc1234 experiments/collect_ablation.sh ARM KEY DEFAULT "NOTE"
#   e.g. CODE_COMMIT=3ccf039 experiments/collect_ablation.sh execute teaching.execute teacher "..."
set -eu
cd "$(dirname "$0")/.."
arm=$1; key=$2; default=$3; note=${4:-}
sweep=outputs/study/ablation_s1_hard_$arm
log=$sweep.log
[ -d "$sweep" ] || { echo "collect_ablation: $sweep does not exist" >&2; exit 1; }
# the sweep's own command: its first job's overrides with the seeds as the sweep had them
jobs=$(grep "\[HYDRA\] #0 : " "$log" | head -1 | sed 's/.*#0 : //; s/ seed=[0-9]* / seed=0,2000,2021 /; s/ train.progress=log//')
values=$(grep -h "^- $key=" "$sweep"/*/.hydra/overrides.yaml | cut -d= -f2 | sort -un | paste -sd, -)
[ -n "$values" ] && jobs=$(echo "$jobs" | sed "s/ $key=[^ ]*/ $key=$values/")
for r in "$sweep"/*/; do
  ov=$r/.hydra/overrides.yaml
  s=$(grep "^- seed=" "$ov" | cut -d= -f2)
  v=$(grep "^- $key=" "$ov" | cut -d= -f2 || true)
  name=ldpd_${key//./_}_${v:-$default}_seed$s
  CODE_COMMIT=${CODE_COMMIT:-$(git rev-parse --short HEAD)} experiments/collect.sh "$r" \
    "results/ablation_s1_hard/$name" \
    "ARM=$arm experiments/ablation_s1_hard.sh  # = .venv/bin/python -m ldpd.run -m $jobs hydra/launcher=population hydra.sweep.dir=$sweep train.progress=log" \
    "$note"
done
