# @package _global_
# The paper's budget: 20 000 episodes, 3 evaluation episodes every 200, 30 final seeds.
experiment: paper
train:
  episodes: 20000
  eval_every: 200
  eval_episodes: 3
teaching:
  episodes: 2000
