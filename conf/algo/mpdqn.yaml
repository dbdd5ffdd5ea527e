# @package _global_
# MP-DQN (Bester et al. 2019) without hindsight replay. It reads the same goal inputs as
# HER-MPDQN (goal switching on), so the two differ only in relabelling.
algo: mpdqn
agent:
  qnet:
    _target_: hermpdqn.modules.MultiPassQNet
replay:
  strategy: none
env:
  goal_switching: true
