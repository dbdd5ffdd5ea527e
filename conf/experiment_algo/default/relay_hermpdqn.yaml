# @package _global_
# Both learning rates annealed linearly to 10 % of the paper's over the training episodes
# (benchmarks/RESULTS.md, "Against the relay plateau"). Measured for HER-MPDQN only: the relay
# baselines keep the paper's constant rates.
optim:
  lr_schedule: linear
