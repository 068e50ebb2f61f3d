#!/usr/bin/env bash
# Continue a finished sweep's runs to a larger budget: copy outputs/study/SRC's run directories
# (checkpoints, metrics.csv, recordings) to outputs/study/NAME without their eval*.json, whose
# presence marks a run done, then run SRC's own sweep command (its overrides, read from its
# multirun.yaml, so none can be forgotten) with train.episodes=EPISODES: each run resumes from
# its last checkpoint. SRC stays as it was. Nothing in training reads the budget (the teaching
# schedule has its own length), so the extended runs follow the schedule a run of the larger
# budget follows; only the episodes drawn after the resume point differ (the env's stream is
# keyed on it, docs/students.md).
# KEEP=KEY=VALUE extends only the runs that ran with that override (one arm of a sweep over
# KEY): the sweep's KEY takes that one value, and the kept runs are renumbered 0, 1, ... in
# their order, the job numbers Hydra gives them in the narrower sweep.
# Usage: SRC=ablation_s1_hard_execute NAME=s1_hard_ldpd_default EPISODES=20000 \
#          [KEEP=teaching.update_epochs=8] experiments/extend_sweep.sh
#        (rerun to resume; the copy is made once)
set -eu
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
: "${SRC:?SRC=... (a finished sweep under outputs/study)}" "${NAME:?NAME=...}" "${EPISODES:?EPISODES=...}"
[[ $EPISODES =~ ^[1-9][0-9]*$ ]] || { echo "EPISODES=$EPISODES: a positive whole number of episodes" >&2; exit 2; }
KEEP=${KEEP:-}
[ -z "$KEEP" ] || [[ $KEEP == ?*=?* ]] || { echo "KEEP=$KEEP: expected KEY=VALUE" >&2; exit 2; }
src=outputs/study/$SRC dst=outputs/study/$NAME
[ -f "$src/multirun.yaml" ] || { echo "SRC=$SRC: $src/multirun.yaml not found (not a sweep directory)" >&2; exit 2; }
mapfile -t overrides < <(.venv/bin/python - "$src/multirun.yaml" "$KEEP" <<'EOF'
import sys
from omegaconf import OmegaConf
keep = sys.argv[2]
key = keep.split("=")[0] + "=" if keep else None
task = OmegaConf.load(sys.argv[1]).hydra.overrides.task
if key and not any(o.startswith(key) for o in task):
    sys.exit(f"KEEP={keep}: the sweep has no {key[:-1]} override")
for o in task:
    if not o.startswith("train.episodes="):
        print(keep if key and o.startswith(key) else o)
EOF
)
[ ${#overrides[@]} -gt 0 ] || exit 2
if [ ! -d "$dst" ]; then
  tmp=$dst.partial; rm -rf "$tmp"; mkdir -p "$tmp"  # renamed when complete: a cut copy is redone
  n=0
  for run in $(ls -d "$src"/*/ | sort -V); do  # in job order: 0_, 1_, ..., 10_
    [ -f "$run/checkpoints/last.pt" ] || continue
    [ -z "$KEEP" ] || grep -qxF -- "- $KEEP" "$run/.hydra/overrides.yaml" || continue
    name=$(basename "$run"); [ -z "$KEEP" ] || name=${n}_${name#*_}
    cp -r "$run" "$tmp/$name"; rm -f "$tmp/$name"/eval*.json; n=$((n + 1))
  done
  [ $n -gt 0 ] || { rm -rf "$tmp"; echo "SRC=$SRC: no run with checkpoints/last.pt in $src" >&2; exit 2; }
  echo "# $n runs extended from $SRC to $EPISODES episodes on $(date -u '+%F %H:%M') UTC" > "$tmp/EXTENDED.txt"
  mv "$tmp" "$dst"
fi
exec .venv/bin/python -m ldpd.run -m "${overrides[@]}" "train.episodes=$EPISODES" \
  hydra/launcher=population "hydra.sweep.dir=$dst"
