# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-spc4-lrq1e-3-lrdecay).
defaults:
  - paper
experiment:
  name: spc4-lrq1e-3-lrdecay
  label: compiled, 4 steps per call, Q rate 1e-3, annealed
  compare_to: spc4-lrq1e-3
  plan: [hermpdqn@direct]
optim:
  compile_update: true
  steps_per_call: 4
  lr_qvalue: 1e-3
  lr_schedule: linear
