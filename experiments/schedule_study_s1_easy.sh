#!/usr/bin/env bash
# (env.speed_limit=20: made before the lineage's HVs became the default, in highway-env's env)
# Issue 13, the update-schedule question: MAA2C on scenario 1 easy at the paper's budget
# (EPISODES, default 20 000), 3 seeds, with the paper's real schedule (one env, one update per episode) against
# eight envs and one update per batch. Each setting is one population (one process, one core).
# Rerun to resume: finished runs are skipped, cut ones resume from their last checkpoint.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
for n in ${NUM_ENVS:-1 8}; do
  sched=batch; [ "$n" = 1 ] && sched=episode  # the same thing at one env
  .venv/bin/python -m ldpd.run -m experiment=paper train.episodes=${EPISODES:-20000} algo=maa2c scenario=1 \
    density=easy env.num_envs=$n seed=0,2000,2021 train.update_schedule=$sched env.speed_limit=20 \
    hydra/launcher=population hydra.sweep.dir=outputs/study/schedule_s1_easy_n$n \
    train.progress=log > outputs/study/schedule_s1_easy_n$n.log 2>&1
done
