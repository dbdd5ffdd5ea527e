# @package _global_
# Research variant on the paper's protocol (benchmarks/reproduce.py runs `plan`; results label: hermpdqn-spc4).
defaults:
  - paper
experiment:
  name: spc4
  label: compiled update, 4 steps per call (`optim.steps_per_call=4`)
  compare_to: compiled
  plan: [hermpdqn@direct]
optim:
  compile_update: true
  steps_per_call: 4
