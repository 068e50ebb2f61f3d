# @package _global_
# The paper's budget: 20 000 episodes, 3 evaluation episodes every 200, 30 final seeds.
# Eight episodes are collected at a time (env.num_envs=8) and the students still update once per
# episode (train.update_schedule=episode), as the paper's A2C does: one run takes ~20-30 min of
# one core on the batched backend, against ~1.5-3 h with one env at a time (~190 frames/s).
experiment: paper
train:
  episodes: 20000
  eval_every: 200
  eval_episodes: 3
teaching:
  episodes: 2000
env:
  num_envs: 8
