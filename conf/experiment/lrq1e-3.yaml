# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-lrq1e-3, herpdqn-lrq1e-3, mpdqn-lrq1e-3, pdqn-lrq1e-3).
defaults:
  - paper
experiment:
  name: lrq1e-3
  label: 'Q-network learning rate 1e-3 (paper: 1e-2)'
  compare_to: paper
  plan: [hermpdqn@direct, herpdqn@direct, mpdqn@direct, pdqn@direct]
optim:
  lr_qvalue: 1e-3
