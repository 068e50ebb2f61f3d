hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_s${scenario}_${density}_seed${seed}
  sweep:
    dir: outputs/study/s1_hard_ldpd_update8_rotating
    subdir: ${hydra.job.num}_${algo.name}_s${scenario}_${density}_seed${seed}
  launcher:
    _target_: hydra_plugins.ldpd_population.population_launcher.PopulationLauncher
    max_runs: null
    processes: 1
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks: {}
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra/launcher=population
    - hydra.sweep.dir=outputs/study/s1_hard_ldpd_update8_rotating
    - hydra.mode=MULTIRUN
    task:
    - experiment=paper
    - algo=ldpd
    - scenario=1
    - density=hard
    - seed=2000
    - teaching.extra_steps=kl
    - teaching.execute=student
    - teacher.expert.cruise_speed=30
    - teacher.expert.time_gap=0.6
    - teaching.update_epochs=8
    - eval.interval_seeds=rotating
    - train.progress=log
  job:
    name: run
    chdir: null
    override_dirname: algo=ldpd,density=hard,eval.interval_seeds=rotating,experiment=paper,scenario=1,seed=2000,teacher.expert.cruise_speed=30,teacher.expert.time_gap=0.6,teaching.execute=student,teaching.extra_steps=kl,teaching.update_epochs=8,train.progress=log
    id: '1'
    num: 1
    config_name: config
    env_set:
      OMP_NUM_THREADS: '1'
      MKL_NUM_THREADS: '1'
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/outputs/study/s1_hard_ldpd_update8_rotating/1_ldpd_s1_hard_seed2000
    choices:
      experiment: paper
      logger: csv
      teacher: none
      algo: ldpd
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: population
      hydra/output: default
  verbose: false
