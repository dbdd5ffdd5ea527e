# @package _global_
# The direct task's defaults.
defaults:
  - /experiment_task/default/direct
