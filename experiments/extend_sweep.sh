#!/usr/bin/env bash
# Continue a finished sweep's runs to a larger budget: copy outputs/study/SRC's run directories
# (checkpoints, metrics.csv, recordings) to outputs/study/NAME without their eval*.json, whose
# presence marks a run done, so that population_study.sh resumes each one from its last
# checkpoint and trains on to train.episodes=EPISODES. SRC stays as it was. Nothing in training
# reads the budget (the teaching schedule has its own length), so the extended runs follow the
# same schedule a run of the larger budget follows; only the episodes drawn after the resume
# point differ (the env's stream is keyed on it, docs/students.md).
# Usage: SRC=ablation_s1_hard_execute NAME=s1_hard_ldpd_default EPISODES=20000 ALGOS=ldpd \
#          SCENARIO=1 DENSITY=hard EXTRA="<SRC's own overrides, without train.episodes>" \
#          experiments/extend_sweep.sh          (rerun to resume; the copy is made once)
set -u
cd "$(dirname "$0")/.."
: "${SRC:?SRC=... (a finished sweep under outputs/study)}" "${NAME:?NAME=...}" "${EPISODES:?EPISODES=...}"
src=outputs/study/$SRC dst=outputs/study/$NAME
[ -d "$src" ] || { echo "SRC=$SRC: no directory $src" >&2; exit 2; }
if [ ! -d "$dst" ]; then
  mkdir -p "$dst"
  for run in "$src"/*/; do
    [ -f "$run/checkpoints/last.pt" ] || continue
    cp -r "$run" "$dst/"
    rm -f "$dst/$(basename "$run")"/eval*.json
  done
  echo "# extended from $SRC to $EPISODES episodes on $(date -u '+%F %H:%M') UTC" > "$dst/EXTENDED.txt"
fi
EXTRA="${EXTRA:-} train.episodes=$EPISODES" NAME=$NAME exec experiments/population_study.sh
