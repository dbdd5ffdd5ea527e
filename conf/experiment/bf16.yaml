# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs it as hermpdqn-bf16).
defaults:
  - paper
experiment:
  name: bf16
  label: bfloat16 products (`optim.matmul_precision=bfloat16`)
  compare_to: paper
optim:
  matmul_precision: bfloat16
