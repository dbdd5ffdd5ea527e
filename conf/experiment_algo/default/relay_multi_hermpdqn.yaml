# @package _global_
# As on the relay task.
defaults:
  - /experiment_algo/default/relay_hermpdqn
