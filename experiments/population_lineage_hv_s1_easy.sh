#!/usr/bin/env bash
# Issue 13, the HV speed hypothesis: highway-env 1.12.1's IDM clips an HV's target speed to its
# lane's speed limit (20 m/s here), the lineage's vendored highway-env did not (its HVs cruise at
# their initial 25-27 m/s). env.overrides.speed_limit=30 gives the lineage's HVs (30 is above
# every initial speed). ALGOS=maa2c (default), mappo, maacktr, or ldpd (the students acting and
# the faster expert chosen on non-final seeds) at the paper's budget, scenario 1 easy, 3 seeds,
# one update per batch of 8 episodes, as one population in
# outputs/study/pop_lineage_hv_${ALGOS}_s1_easy. Rerun to resume: finished runs are skipped,
# cut ones go on from their last checkpoint.
set -u
cd "$(dirname "$0")/.."
export LITELLM_LOCAL_MODEL_COST_MAP=True MPLBACKEND=Agg SDL_AUDIODRIVER=dummy WANDB_MODE=disabled OMP_NUM_THREADS=1
ALGOS=${ALGOS:-maa2c}
extra=""
[ "$ALGOS" = ldpd ] && extra="teaching.execute=student teacher.expert.cruise_speed=30 teacher.expert.time_gap=0.6"
# shellcheck disable=SC2086
exec .venv/bin/python -m ldpd.run -m experiment=paper algo=$ALGOS scenario=1 density=easy \
  env.num_envs=8 seed=0,2000,2021 train.update_schedule=batch +env.overrides.speed_limit=30 $extra \
  hydra/launcher=population hydra.sweep.dir=outputs/study/pop_lineage_hv_${ALGOS}_s1_easy \
  train.progress=log
