# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs it as hermpdqn-nogsm).
defaults:
  - paper
experiment:
  name: nogsm
  label: no goal switching
  compare_to: paper
env:
  goal_switching: false
