# @package _global_
# HER-MPDQN (ours): multi-pass Q-network + hindsight replay (future, k = 4) + goal switching.
algo: hermpdqn
agent:
  qnet:
    _target_: hermpdqn.modules.MultiPassQNet
replay:
  strategy: future
  k: 4
env:
  goal_switching: true
