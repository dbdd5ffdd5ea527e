# @package _global_
# Relay task, every algorithm: 128 UAVs side by side, the compiled update, 4 gradient steps per
# compiled call (the paper's U per episode), the backward pass's large products in bfloat16 only
# where the CPU runs them fast (optim.matmul_precision=auto picks bfloat16_backward there), and
# the other large products through oneDNN on AMD CPUs with AVX-512 (optim.matmul_library=auto).
num_envs: 128
optim:
  compile_update: true
  steps_per_call: 4
