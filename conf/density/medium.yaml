# @package _global_
env:
  density: medium
