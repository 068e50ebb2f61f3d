# @package _global_
# A few episodes, for tests: well under a minute.
experiment: smoke
train:
  episodes: 6
  eval_every: 3
  eval_episodes: 1
  steps_per_batch: 50
eval:
  seeds: [0, 20]
teaching:
  episodes: 3
record:
  train_every: 2
