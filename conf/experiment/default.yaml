# @package _global_
# The default: the fastest configuration that learned best within the paper's budgets, per task
# (conf/experiment_task/default/) and per task and algorithm (conf/experiment_algo/default/).
experiment:
  name: default
  label: defaults (fast, tuned)
  compare_to: paper
  plan: [hermpdqn@direct, herpdqn@direct, mpdqn@direct, pdqn@direct, hermpdqn@relay, herpdqn@relay, mpdqn@relay, pdqn@relay]
