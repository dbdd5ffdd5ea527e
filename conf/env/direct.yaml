# @package _global_
# Direct navigation (paper §3, §5.1), with the paper text's behaviour, and its hyper-parameters.
env:
  name: direct
  preset: direct
  max_steps: 100
  eval_max_steps: 100
  out_of_bounds_terminates: true
  negative_acceleration: true
episodes: 2000
agent:
  hidden_sizes: [128, 64]
optim:
  lr_qvalue: 1.0e-2
  lr_actor: 1.0e-3
  batch_size: 128
  updates_per_episode: 40
  updates_from_length: false
  learning_starts: 128
replay:
  capacity: 50000
exploration:
  eps_initial: 0.05
  eps_final: 0.05
  eps_decay_episodes: 1
eval:
  interval_episodes: 200
