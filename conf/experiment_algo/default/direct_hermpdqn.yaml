# @package _global_
# The Q-network learning rate at 1e-3 instead of the paper's 1e-2: HER-MPDQN's seven seeds
# 0.954 against 0.828 (benchmarks/RESULTS.md, "The paper's ordering at the lower Q learning rate").
optim:
  lr_qvalue: 1.0e-3
