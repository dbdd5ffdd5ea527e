# @package _global_
# The relay task's defaults.
defaults:
  - /experiment_task/default/relay
