# Entry config of `python -m hermpdqn.evaluate`: its schema (hermpdqn/evaluate.py, EvaluateArgs),
# and no run folder or log file of Hydra's own: the command writes only `output` and the plot.
defaults:
  - evaluate_schema
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
  help:
    app_name: hermpdqn.evaluate
    template: |-
      python -m hermpdqn.evaluate checkpoint=PATH [KEY=VALUE ...]: greedy evaluation of a trained
      policy with the paper's protocol (success rate, mean reward, mean length), from a policy.pt,
      a training checkpoint or a run directory alone.

      == Keys (key=default: what it does) ==
      ${hermpdqn_evaluate_help:}
