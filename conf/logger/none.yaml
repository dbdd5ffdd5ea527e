# No W&B: metrics still go to the run directory's metrics.jsonl.
backend: none
mode: disabled
project: hermpdqn
group: null
name: null
