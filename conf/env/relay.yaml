# @package _global_
# Relay navigation (paper §3.3, §5.2), with the paper text's behaviour, and its hyper-parameters.
env:
  name: relay
  preset: relay
  max_steps: 100
  eval_max_steps: 100
  out_of_bounds_terminates: true
  negative_acceleration: true
  catch_far_hovers: false
episodes: 30000
agent:
  hidden_sizes: [256, 128, 64]
optim:
  lr_qvalue: 1.0e-3
  lr_actor: 1.0e-5
  batch_size: 128
  updates_from_length: true
  learning_starts: 1000
replay:
  capacity: 150000
exploration:
  eps_initial: 1.0
  eps_final: 0.05
  eps_decay_episodes: 1000
eval:
  interval_episodes: 1000
