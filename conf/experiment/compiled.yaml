# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs it as hermpdqn-compiled).
defaults:
  - paper
experiment:
  name: compiled
  label: compiled update (`optim.compile_update=true`)
  compare_to: paper
optim:
  compile_update: true
