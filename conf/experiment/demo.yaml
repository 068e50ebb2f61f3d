# @package _global_
# What `make run` runs: a short run that shows learning in under 10 minutes on 2 cores.
experiment: demo
train:
  episodes: 600
  eval_every: 100
  eval_episodes: 5
eval:
  seeds: [0, 20, 40, 60, 80, 100, 120, 140, 160, 180]
teaching:
  episodes: 150
