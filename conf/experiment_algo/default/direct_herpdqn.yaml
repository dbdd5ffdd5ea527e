# @package _global_
# The Q-network learning rate at 1e-3 instead of the paper's 1e-2: HER-PDQN's seven seeds
# 0.886 against 0.771 (benchmarks/RESULTS.md, "The paper's ordering at the lower Q learning
# rate"). MP-DQN and P-DQN score lower at 1e-3 (0.361 / 0.099 against 0.654 / 0.421), so they
# keep the paper's rate.
optim:
  lr_qvalue: 1.0e-3
