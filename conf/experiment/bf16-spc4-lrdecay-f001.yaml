# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-bf16-spc4-lrdecay-f001).
defaults:
  - paper
experiment:
  name: bf16-spc4-lrdecay-f001
  label: bfloat16, 4 steps per call, rates annealed to 1 %
  compare_to: bf16-spc4-lrdecay
  plan: [hermpdqn@relay]
optim:
  compile_update: true
  matmul_precision: bfloat16
  steps_per_call: 4
  lr_schedule: linear
  lr_final_fraction: 0.01
