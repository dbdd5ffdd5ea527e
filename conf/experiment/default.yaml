# @package _global_
# The default: the fastest configuration that learned best within the paper's budgets, per task
# (conf/experiment_task/default/) and per task and algorithm (conf/experiment_algo/default/).
experiment:
  name: default
  label: defaults (fast, tuned)
  compare_to: paper
  # the paper's tasks, then the tasks the paper leaves for future work (docs/beyond_the_paper.md)
  plan: [hermpdqn@direct, herpdqn@direct, mpdqn@direct, pdqn@direct,
         hermpdqn@relay, herpdqn@relay, mpdqn@relay, pdqn@relay,
         hermpdqn@direct_obstacles, herpdqn@direct_obstacles, mpdqn@direct_obstacles, pdqn@direct_obstacles,
         hermpdqn@relay_multi, herpdqn@relay_multi, mpdqn@relay_multi, pdqn@relay_multi,
         hermpdqn@relay_obstacles, herpdqn@relay_obstacles, mpdqn@relay_obstacles, pdqn@relay_obstacles]
