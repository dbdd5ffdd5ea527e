# @package _global_
# The default experiment's relay_multi settings.
defaults:
  - /experiment_task/default/relay_multi
