# @package _global_
# HER-PDQN (Liu & van Kampen 2022): single-pass P-DQN + hindsight replay. As in the paper's
# baseline it uses conventional HER on the relay task (no goal switching); the ablation
# `algo=herpdqn env.goal_switching=true` separates "single pass" from "no GSM".
algo: herpdqn
agent:
  qnet:
    _target_: hermpdqn.modules.SinglePassQNet
replay:
  strategy: future
  k: 4
env:
  goal_switching: false
