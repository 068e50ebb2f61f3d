#!/usr/bin/env bash
# One paper-budget population (one process, one core): ALGOS (comma list) x seeds 0, 2000, 2021
# on SCENARIO / DENSITY, in outputs/study/NAME, with the extra overrides EXTRA. Rerun to
# resume: finished runs are skipped, cut ones go on from their last checkpoint.
# Usage: NAME=pop_s1_hard ALGOS=maa2c,ldpd SCENARIO=1 DENSITY=hard EXTRA="..." \
#          experiments/population_study.sh
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
: "${NAME:?NAME=... (the sweep directory under outputs/study)}"
ALGOS=${ALGOS:-maa2c} SCENARIO=${SCENARIO:-1} DENSITY=${DENSITY:-easy} SEEDS=${SEEDS:-0,2000,2021}
# shellcheck disable=SC2086
exec .venv/bin/python -m ldpd.run -m experiment=paper algo=$ALGOS scenario=$SCENARIO \
  density=$DENSITY seed=$SEEDS ${EXTRA:-} hydra/launcher=population \
  hydra.sweep.dir=outputs/study/$NAME train.progress=log
