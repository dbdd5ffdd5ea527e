# @package _global_
# P-DQN (Xiong et al. 2018) without hindsight replay: single-pass Q-network, same goal inputs.
algo: pdqn
agent:
  qnet:
    _target_: hermpdqn.modules.SinglePassQNet
replay:
  strategy: none
env:
  goal_switching: true
