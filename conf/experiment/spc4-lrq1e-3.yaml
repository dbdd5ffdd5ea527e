# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-spc4-lrq1e-3).
defaults:
  - paper
experiment:
  name: spc4-lrq1e-3
  label: compiled, 4 steps per call, Q learning rate 1e-3
  compare_to: spc4
  plan: [hermpdqn@direct]
optim:
  compile_update: true
  steps_per_call: 4
  lr_qvalue: 1e-3
