# @package _global_
# As on the direct task, but with plain Q-networks: the LayerNorm was measured on the direct
# task only, and the obstacle task keeps the configuration its own runs measured.
defaults:
  - /experiment_algo/default/direct_hermpdqn
agent:
  layer_norm: false
