#!/usr/bin/env bash
# How much of the teacher the students' observation carries, per cell: the teacher the tables'
# LDPD students learn from (driver=expert, cruise_speed=30, time_gap=0.6) drives 300 recorded
# episodes (seeds 1000-1299, none of the 30 final evaluation seeds), then `ldpd.imitation` fits
# the students' actor network to its actions on 240 of them and scores it on the other 60.
# Writes results/imitation.md (generated; what it shows is in results/README.md).
# With EXTRA (env overrides for the recordings, e.g. +env.overrides.obs_target_speed=true) and
# TAG, the recordings go to outputs/imitation/teacher_CELL_TAG and the table to
# results/imitation_TAG.md.
# Usage: [CELLS="s1_easy s2_hard"] [EXTRA="..." TAG=name] experiments/imitation.sh
set -eu
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
CELLS=${CELLS:-s1_easy s1_medium s1_hard s2_easy s2_medium s2_hard}
seeds="[$(seq -s, 1000 1299)]"
EXTRA=${EXTRA:-} TAG=${TAG:+_$TAG}
md=results/imitation$TAG.md
{ echo "# How well can a student imitate the teacher from its observation? (\`ldpd.imitation\`)"; echo
  echo "Made by \`experiments/imitation.sh\` (code $(git rev-parse --short HEAD)): per cell, the teacher"
  echo "(\`driver=expert teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6\`) drives 300 episodes"
  echo "(seeds 1000-1299, recorded); the students' actor network (2 x 128) is fitted by cross-entropy to"
  echo "its actions on the first 240 (30 epochs, seed 0) and scored on the last 60. p(teacher): the mean"
  echo "probability the fitted network gives the teacher's action, what a sampling student follows."
  [ -z "$EXTRA" ] || { echo; echo "The recordings' env: \`$EXTRA\`."; }
  for c in $CELLS; do
    out=outputs/imitation/teacher_$c$TAG
    [ -f "$out/eval.json" ] || .venv/bin/python -m ldpd.evaluate driver=expert scenario=${c:1:1} \
      density=${c#*_} teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6 "eval.seeds=$seeds" \
      $EXTRA hydra.run.dir=$out > /dev/null
    echo; echo "## $c (the teacher's reward on these 300: $(python3 -c "import json; print(round(json.load(open('$out/eval.json'))['reward'], 2))"))"
    echo; echo '```'; .venv/bin/python -m ldpd.imitation "$out"; echo '```'
  done; } > "$md"
echo "wrote $md"
