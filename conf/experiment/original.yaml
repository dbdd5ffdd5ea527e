# @package _global_
# The paper's protocol on the authors' code's dynamics (conf/env/direct_original.yaml,
# conf/env/relay_original.yaml): `env=relay experiment=original` is `env=relay_original
# experiment=paper`.
defaults:
  - paper
experiment:
  name: original
  label: authors' code's dynamics
  compare_to: paper
  plan: [hermpdqn@direct, hermpdqn@relay]
