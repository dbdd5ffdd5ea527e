# @package _global_
# Multi-stage relay navigation (the paper's §5.2 future work): env.pairs supply-target pairs in
# order, 100 steps per pair. The relay task's hyper-parameters and episode budget; the buffer
# holds as many episodes as the relay task's (twice the transitions for K = 2).
defaults:
  - relay
env:
  name: relay_multi
  preset: relay_multi
  pairs: 2
  max_steps: ${hermpdqn_horizon:${env.pairs}}
  eval_max_steps: ${env.max_steps}
replay:
  capacity: 300000
