# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs it as herpdqn-gsm).
defaults:
  - paper
experiment:
  name: gsm
  label: goal switching on
  compare_to: paper
env:
  goal_switching: true
