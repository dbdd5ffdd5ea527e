# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-nogsm).
defaults:
  - paper
experiment:
  name: nogsm
  label: no goal switching
  compare_to: paper
  plan: [hermpdqn@relay]
env:
  goal_switching: false
