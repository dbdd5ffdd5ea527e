# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-reach).
defaults:
  - paper
experiment:
  name: reach
  label: GSM sub-goals reached by flying through (original rule)
  compare_to: paper
  plan: [hermpdqn@relay]
replay:
  gsm_subgoal: reach
