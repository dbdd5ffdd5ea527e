# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-bf16-spc4).
defaults:
  - paper
experiment:
  name: bf16-spc4
  label: bfloat16 products, compiled, 4 steps per call
  compare_to: bf16
  plan: [hermpdqn@relay]
optim:
  compile_update: true
  matmul_precision: bfloat16
  steps_per_call: 4
