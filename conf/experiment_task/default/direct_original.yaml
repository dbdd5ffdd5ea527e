# @package _global_
# The authors' code's dynamics train with the direct task's defaults.
defaults:
  - /experiment_task/default/direct
