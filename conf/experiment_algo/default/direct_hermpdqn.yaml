# @package _global_
# The Q-network learning rate at 1e-3 instead of the paper's 1e-2: HER-MPDQN's seven seeds
# 0.954 against 0.828 (benchmarks/RESULTS.md, "The paper's ordering at the lower Q learning rate").
# Evaluation with a slow Polyak average of the online weights (eval-only: training is bit for bit
# the same): the greedy success of the target networks dips late in training on some seeds, and
# an average over about 250 episodes smooths those dips (docs/learning_rates.md, "Evaluation
# with a slow average of the weights").
optim:
  lr_qvalue: 1.0e-3
eval:
  networks: average
  average_tau: 1.0e-4
