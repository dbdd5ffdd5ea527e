# W&B logging. mode null (default): WANDB_MODE from the environment when set, else offline (no
# network needed; `wandb sync` uploads later). `logger.mode=online` when you have network and
# credentials, `logger=none` for no W&B at all.
backend: wandb
mode: null
project: hermpdqn
group: null
name: null
