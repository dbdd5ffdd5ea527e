# @package _global_
# Relay task, every algorithm: 128 UAVs side by side, the compiled update, 4 gradient steps per
# compiled call (the paper's U per episode), bfloat16 products only where the CPU runs them fast
# (optim.matmul_precision=auto).
num_envs: 128
optim:
  compile_update: true
  steps_per_call: 4
