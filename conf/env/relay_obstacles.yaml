# @package _global_
# Relay navigation with 3 circular no-fly zones (the paper's §6 future work): entering one ends
# the episode as a failure. The relay task's budget and hyper-parameters.
defaults:
  - relay
env:
  preset: relay_obstacles
  obstacles: 3
