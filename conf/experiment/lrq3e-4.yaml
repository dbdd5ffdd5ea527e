# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-lrq3e-4).
defaults:
  - paper
experiment:
  name: lrq3e-4
  label: 'Q-network learning rate 3e-4 (paper: 1e-3)'
  compare_to: paper
  plan: [hermpdqn@relay]
optim:
  lr_qvalue: 3e-4
