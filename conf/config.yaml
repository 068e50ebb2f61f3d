# ldpd: python -m ldpd.run algo=mappo scenario=2 density=medium
# Every key, its type and its default: ldpd.config (the "ldpd_schema" node, and one schema per
# algorithm stored as the `algo` group's options: maa2c, mappo, maacktr, ldpd). The files here
# pick options and set what an option or an experiment budget changes.
defaults:
  - ldpd_schema
  - algo: maa2c
  - teacher: none
  - logger: csv
  - experiment: paper
  - _self_

# scenario and density are plain values, not config groups: Hydra cannot pick a group option
# from an integer override (scenario=1), and ldpd checks both with the allowed values.
scenario: 1
density: easy
seed: 0
threads: 1

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_s${scenario}_${density}_seed${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}_s${scenario}_${density}_seed${seed}
  job:
    env_set:
      OMP_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
