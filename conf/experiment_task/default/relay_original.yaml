# @package _global_
# The authors' code's dynamics train with the relay task's defaults.
defaults:
  - /experiment_task/default/relay
