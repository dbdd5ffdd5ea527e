# Entry config of `python -m hermpdqn.train`. The schema (hermpdqn/app/config.py) comes first, so
# a misspelt key or a wrongly typed value fails while composing, before anything is built.
#
# What a run trains is the task preset (conf/env: the paper's task and hyper-parameters), the
# algorithm (conf/algo) and the experiment (conf/experiment, default: `default`, the fastest
# configuration that learned best; `paper`: the paper's protocol, Tables 1-2). An experiment's
# settings that depend on the task, or on the task and the algorithm, live in
# conf/experiment_task/<experiment>/<env>.yaml and conf/experiment_algo/<experiment>/<env>_<algo>.yaml,
# picked by the two interpolated entries below (Hydra's "specializing configuration"); where no
# such file exists, nothing is added.
defaults:
  - train_schema
  - env: direct
  - algo: hermpdqn
  - logger: wandb
  - experiment: default
  - optional experiment_task: ${experiment}/${env}
  - optional experiment_algo: ${experiment}/${env}_${algo}
  # `-m` runs its jobs in parallel: one job per core this process may use, one torch thread
  # each (conf/hydra/launcher/parallel.yaml, hermpdqn.train); `hydra/launcher=basic` runs them
  # one after another.
  - override hydra/launcher: parallel
  - _self_

hydra:
  run:
    dir: outputs/${algo}-${env.preset}/seed${seed}-${now:%Y%m%d-%H%M%S}
  sweep:
    # One folder per sweep, named by its start: it names the sweep's W&B groups too.
    dir: multirun/${now:%Y%m%d-%H%M%S}
    # algo-task-seed<k>, plus the values of any other swept key (hermpdqn.app.config.swept_suffix)
    subdir: ${algo}-${env.preset}-seed${seed}${hermpdqn_swept:${hydra.overrides.task}}
  job:
    chdir: false
  help:
    app_name: hermpdqn.train
    header: |-
      python -m hermpdqn.train [KEY=VALUE ...] [-m]: train HER-MPDQN or a baseline on a UAV
      navigation task. `seed=0..6 -m` sweeps seeds 0 to 6 in parallel; `--cfg job` prints the
      composed config; a bad key or value fails before anything is built.
    footer: |-
      Powered by Hydra (https://hydra.cc). Use --hydra-help for Hydra's own options.
    template: |-
      ${hydra.help.header}

      == Config groups (group=option) ==
      $APP_CONFIG_GROUPS

      == Keys (key=schema default: what it does; `--cfg job` shows the composed values) ==
      ${hermpdqn_help:}

      ${hydra.help.footer}
  callbacks:
    sweep_summary:
      _target_: hermpdqn.app.sweep.SweepSummaryCallback
