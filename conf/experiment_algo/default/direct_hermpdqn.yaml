# @package _global_
# The Q-network learning rate at 1e-3 instead of the paper's 1e-2: HER-MPDQN's seven seeds
# 0.954 against 0.828 (benchmarks/RESULTS.md, "The paper's ordering at the lower Q learning rate").
# A LayerNorm without learned scale or shift before every hidden activation of the Q-network, as
# on the relay task: on the tuning seeds 0.971 against 0.963 with the AVX-512 kernels, 0.973
# against 0.935 with the AVX2 ones, where two seeds of the plain network stalled at 0.798 and
# 0.913 (docs/seed_failures.md, "Levers tried on the direct task"; measured for HER-MPDQN only,
# and on the obstacle task, whose file takes this one).
# Evaluation with a slow Polyak average of the online weights (eval-only: training is bit for bit
# the same): the greedy success of the target networks dips late in training on some seeds, and
# an average over about 250 episodes smooths those dips (docs/learning_rates.md, "Evaluation
# with a slow average of the weights").
optim:
  lr_qvalue: 1.0e-3
agent:
  layer_norm: true
eval:
  networks: average
  average_tau: 1.0e-4
