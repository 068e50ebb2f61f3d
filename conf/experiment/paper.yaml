# @package _global_
# The paper's budget: 20 000 episodes, 3 evaluation episodes every 200, 30 final seeds.
# Eight episodes are collected at a time (env.num_envs=8), one update per batch of eight (the
# default train.update_schedule=batch): one run takes ~20-30 min of one core on the batched
# backend. The paper's own schedule, one env and one update per episode, is env.num_envs=1
# (~1.5-3 h a run here); by episode 5 000 it did no better (results/schedule_s1_easy_quarter).
experiment: paper
train:
  episodes: 20000
  eval_every: 200
  eval_episodes: 3
teaching:
  episodes: 2000
env:
  num_envs: 8
