# @package _global_
# HER-MPDQN on the relay task (measured for HER-MPDQN only: the relay baselines keep the
# paper's constant rates and plain Q-networks):
# - both learning rates annealed linearly to 10 % of the paper's over the training episodes
#   (docs/relay_plateau.md);
# - a LayerNorm without learned scale or shift before every hidden activation of the Q-network
#   (docs/seed_failures.md, "Levers tried on the relay task"; chosen on the tuning seeds and
#   confirmed on the second draw of confirmation seeds, docs/seed_selection.md).
optim:
  lr_schedule: linear
agent:
  layer_norm: true
