# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-lrdecay).
defaults:
  - paper
experiment:
  name: lrdecay
  label: learning rates annealed linearly to 10 %
  compare_to: paper
  plan: [hermpdqn@direct]
optim:
  lr_schedule: linear
