# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-compiled).
defaults:
  - paper
experiment:
  name: compiled
  label: compiled update (`optim.compile_update=true`)
  compare_to: paper
  plan: [hermpdqn@direct]
optim:
  compile_update: true
