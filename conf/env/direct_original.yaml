# @package _global_
# Direct navigation as the authors' code runs it: MOVE only accelerates (c clipped to [0, 1]) and
# the published evaluation used a 200-step horizon.
defaults:
  - direct
env:
  preset: direct_original
  negative_acceleration: false
  eval_max_steps: 200
