# @package _global_
# Scenario 2: two main lanes + ramp (README).
env:
  scenario: 2
