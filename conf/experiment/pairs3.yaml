# @package _global_
# Three supply-target pairs on the multi-stage relay task (horizon 300), with the defaults'
# settings of relay_multi (docs/beyond_the_paper.md): conf/experiment_task/pairs3/ and
# conf/experiment_algo/pairs3/ take the default experiment's files for the task.
defaults:
  - default
experiment:
  name: pairs3
  label: three supply-target pairs
  compare_to: default
  plan: [hermpdqn@relay_multi]
env:
  pairs: 3
