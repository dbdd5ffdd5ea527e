# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-bf16-spc4-lrdecay-avg).
defaults:
  - paper
experiment:
  name: bf16-spc4-lrdecay-avg
  label: "bfloat16, 4 steps per call, annealed, average (τ = 5e-5)"
  compare_to: bf16-spc4-lrdecay
  plan: [hermpdqn@relay]
optim:
  compile_update: true
  matmul_precision: bfloat16
  steps_per_call: 4
  lr_schedule: linear
eval:
  networks: average
  average_tau: 5e-5
