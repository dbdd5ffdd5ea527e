# @package _global_
# The paper's protocol, as it produced Tables 1-2 of benchmarks/RESULTS.md: the task presets'
# hyper-parameters (paper §5), 8 UAVs side by side, the update compiled only for the relay budget
# (optim.compile_update=null), one gradient step per call, float32 products through torch's
# BLAS with the kernels MKL picks by itself, constant rates.
experiment:
  name: paper
  label: paper's protocol
  compare_to: null
  plan: [hermpdqn@direct, herpdqn@direct, mpdqn@direct, pdqn@direct, hermpdqn@relay, herpdqn@relay, mpdqn@relay, pdqn@relay]
num_envs: 8
mkl_avx512: false
optim:
  compile_update: null
  steps_per_call: 1
  matmul_precision: float32
  matmul_library: blas
  lr_schedule: constant
