# @package _global_
# As on the direct task, the LayerNorm in the Q-network included: over seeds 0..6, paired,
# 0.844 ± 0.014 against 0.824 ± 0.029 with plain Q-networks (docs/beyond_the_paper.md).
defaults:
  - /experiment_algo/default/direct_hermpdqn
