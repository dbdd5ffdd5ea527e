# Entry config of `python -m hermpdqn.train`. The schema (hermpdqn/app/config.py) comes first, so
# a misspelt key or a wrongly typed value fails while composing, before anything is built.
defaults:
  - train_schema
  - env: direct
  - algo: hermpdqn
  - logger: wandb
  - _self_

hydra:
  run:
    dir: outputs/${algo}-${env.preset}/seed${seed}-${now:%Y%m%d-%H%M%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${algo}-${env.preset}-seed${seed}
  job:
    chdir: false
