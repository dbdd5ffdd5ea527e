# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-bf16).
defaults:
  - paper
experiment:
  name: bf16
  label: bfloat16 products (`optim.matmul_precision=bfloat16`)
  compare_to: paper
  plan: [hermpdqn@relay]
optim:
  matmul_precision: bfloat16
