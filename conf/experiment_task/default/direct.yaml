# @package _global_
# Direct task, every algorithm: 16 UAVs side by side, the compiled update, 4 gradient steps per
# compiled call (the same gradient steps per episode as the paper), bfloat16 products only where
# the CPU runs them fast (optim.matmul_precision=auto, the schema's default).
num_envs: 16
optim:
  compile_update: true
  steps_per_call: 4
