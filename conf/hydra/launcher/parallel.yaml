# Hydra's joblib launcher with one job per core this process may use (its CPU affinity); the
# training app gives each job one torch thread. The default launcher of `-m` (conf/config.yaml).
defaults:
  - joblib
n_jobs: ${hermpdqn_cores:}
