# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-spc4-lrq1e-3-avg).
defaults:
  - paper
experiment:
  name: spc4-lrq1e-3-avg
  label: "compiled, 4 steps per call, Q rate 1e-3, average (τ = 3e-4)"
  compare_to: spc4-lrq1e-3
  plan: [hermpdqn@direct]
optim:
  compile_update: true
  steps_per_call: 4
  lr_qvalue: 1e-3
eval:
  networks: average
  average_tau: 3e-4
