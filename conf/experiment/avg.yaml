# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-avg).
defaults:
  - paper
experiment:
  name: avg
  label: "scored with an evaluation-only average (τ = 3e-4)"
  compare_to: paper
  plan: [hermpdqn@direct, hermpdqn@relay]
eval:
  networks: average
  average_tau: 3e-4
