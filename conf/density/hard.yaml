# @package _global_
env:
  density: hard
