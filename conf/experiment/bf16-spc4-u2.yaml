# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-bf16-spc4-u2).
defaults:
  - paper
experiment:
  name: bf16-spc4-u2
  label: bfloat16, 4 steps per call, twice the gradient steps
  compare_to: bf16-spc4
  plan: [hermpdqn@relay]
optim:
  compile_update: true
  matmul_precision: bfloat16
  steps_per_call: 4
  updates_multiplier: 2
