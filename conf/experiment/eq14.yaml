# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-eq14).
defaults:
  - paper
experiment:
  name: eq14
  label: failed terminals from 0 (eq. 14 literally)
  compare_to: paper
  plan: [hermpdqn@direct, hermpdqn@relay]
loss:
  absorbing_failure: false
