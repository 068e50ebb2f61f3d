# @package _global_
# Scenario 1: one main lane + ramp with a 100 m acceleration lane (README).
env:
  scenario: 1
