# @package _global_
# Direct navigation with 3 circular no-fly zones (the paper's §6 future work): entering one ends
# the episode as a failure. The direct task's budget and hyper-parameters.
defaults:
  - direct
env:
  preset: direct_obstacles
  obstacles: 3
