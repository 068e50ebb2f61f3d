#!/usr/bin/env bash
# (env.speed_limit=20: made before the lineage's HVs became the default, in highway-env's env)
# Issue 13: MAA2C at the paper's budget, scenario 1 easy, 3 seeds x both update schedules, as
# one population (6 runs, one process, one core). Rerun to resume: finished runs are skipped.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
# wait for a run already holding the core (the previous queue's last run)
while pgrep -f "ldpd.run experiment=paper" >/dev/null; do sleep 30; done
exec .venv/bin/python -m ldpd.run -m experiment=paper algo=maa2c scenario=1 density=easy \
  env.num_envs=8 seed=0,2000,2021 train.update_schedule=batch,episode env.speed_limit=20 \
  hydra/launcher=population hydra.sweep.dir=outputs/study/pop_maa2c_s1_easy train.progress=log
