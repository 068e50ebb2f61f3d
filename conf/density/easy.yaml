# @package _global_
env:
  density: easy
