# @package _global_
# The default experiment's HER-MPDQN settings on relay_multi.
defaults:
  - /experiment_algo/default/relay_multi_hermpdqn
