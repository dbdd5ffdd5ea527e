# @package _global_
# As on the direct task.
defaults:
  - /experiment_algo/default/direct_hermpdqn
