#!/usr/bin/env bash
# (env.speed_limit=20: made before the lineage's HVs became the default, in highway-env's env)
# Issue 13: LDPD (teaching.execute=student) at the paper's budget, scenario 1 easy, 3 seeds, one
# update per episode (the default schedule), as one population. Rerun to resume.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
while pgrep -f experiments/drivers.sh >/dev/null; do sleep 20; done
exec .venv/bin/python -m ldpd.run -m experiment=paper algo=ldpd scenario=1 density=easy \
  env.num_envs=8 seed=0,2000,2021 teaching.execute=student env.speed_limit=20 \
  hydra/launcher=population hydra.sweep.dir=outputs/study/pop_ldpd_student_s1_easy train.progress=log
