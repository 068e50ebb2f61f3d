#!/usr/bin/env bash
# (env.speed_limit=20: made before the lineage's HVs became the default, in highway-env's env)
# Issues 13/14: MAPPO and MAACKTR at the paper's budget, scenario 1 easy, 3 seeds, one update
# per collected batch of 8 episodes (the schedule MAA2C's study favoured at 8 envs), as one
# population (6 runs, one process, one core). Rerun to resume: finished runs are skipped.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
exec .venv/bin/python -m ldpd.run -m experiment=paper algo=mappo,maacktr scenario=1 density=easy \
  env.num_envs=8 seed=0,2000,2021 train.update_schedule=batch env.speed_limit=20 \
  hydra/launcher=population hydra.sweep.dir=outputs/study/pop_baselines_s1_easy train.progress=log
