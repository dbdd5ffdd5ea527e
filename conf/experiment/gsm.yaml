# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: herpdqn-gsm).
defaults:
  - paper
experiment:
  name: gsm
  label: goal switching on
  compare_to: paper
  plan: [herpdqn@relay]
env:
  goal_switching: true
